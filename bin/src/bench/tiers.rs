//! Kernel tiers as the self-check and the benchmarks loop over them: the one place that
//! knows how a tier is named, which tiers a device offers and how a device is opened on
//! one. Until the engine grows selectable tiers every device runs its single portable
//! path, reported as `portable`.
use dstyle_engine::{Device, DeviceOptions, Result};

/// Every tier name this build knows, slowest first.
pub fn known() -> Vec<String> {
    vec!["portable".to_string()]
}

/// The tiers `device` can run (a subset of [`known`]).
pub fn supported(_device: &Device) -> Vec<String> {
    known()
}

/// The tier `device` runs.
pub fn current(_device: &Device) -> String {
    "portable".to_string()
}

/// Opens a device like `base` whose kernels run `tier` (one of [`known`]).
pub fn open(base: &DeviceOptions, tier: &str) -> Result<Device> {
    let dev = Device::new(base)?;
    debug_assert_eq!(current(&dev), tier);
    Ok(dev)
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
