//! Kernel tiers as the self-check and the benchmarks loop over them: the one place that
//! knows how a tier is named, which tiers a device offers, how a device is opened on one
//! and which op families depend on the tier (the engine's [`KernelTier`]: today the GEMM,
//! the convolution and the attention, plain and geometry-guided; the others run the same
//! kernels on every tier, so they are checked and timed once, on the first tier).
use dstyle_engine::{Device, DeviceOptions, KernelTier, Result};

/// Every tier name this build knows, slowest first.
pub fn known() -> Vec<String> {
    KernelTier::ALL.iter().map(|t| t.name().to_string()).collect()
}

/// The tiers `device` can run (a subset of [`known`]; `coopmat` runs emulated where the
/// device has no cooperative matrices).
pub fn supported(device: &Device) -> Vec<String> {
    device.supported_tiers().iter().map(|t| t.name().to_string()).collect()
}

/// The tier `device` runs.
pub fn current(device: &Device) -> String {
    device.kernel_tier().name().to_string()
}

/// Whether an op family's kernels differ between tiers.
pub fn tiered(family: &str) -> bool {
    family.starts_with("gemm") || family.starts_with("conv") || family.starts_with("attention")
}

/// Opens a device like `base` whose kernels run `tier` (one of [`known`]).
pub fn open(base: &DeviceOptions, tier: &str) -> Result<Device> {
    let kernels =
        tier.parse::<KernelTier>().map_err(|e| dstyle_engine::EngineError::BadOption { option: "--tier".into(), reason: e.to_string() })?;
    Device::new(&DeviceOptions { kernels: Some(kernels), ..base.clone() })
}

/// Resolves a user's tier list: empty or `all` means every tier the device supports;
/// names it does not support are reported back as skipped.
pub fn resolve(device: &Device, asked: &[String]) -> std::result::Result<(Vec<String>, Vec<String>), String> {
    let sup = supported(device);
    if asked.is_empty() || asked.iter().any(|a| a == "all") {
        return Ok((sup, vec![]));
    }
    let known = known();
    let mut run = vec![];
    let mut skipped = vec![];
    for a in asked {
        let a = a.trim().to_ascii_lowercase();
        if !known.contains(&a) {
            return Err(format!("unknown kernel tier '{a}' (this build knows: {})", known.join(", ")));
        }
        if sup.contains(&a) {
            if !run.contains(&a) {
                run.push(a);
            }
        } else {
            skipped.push(a);
        }
    }
    Ok((run, skipped))
}
