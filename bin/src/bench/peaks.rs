//! Peak arithmetic rates of known devices, for "% of peak" in `dstyle-vk bench`.
//!
//! Dense (no structured sparsity) TFLOPS from the vendors' datasheets, at boost clock:
//! - NVIDIA H100 SXM5: FP32 67, FP16 Tensor Core 989 (1,979 with sparsity);
//!   H100 PCIe: FP32 51, FP16 Tensor 756 (1,513 sparse); H100 NVL: FP32 60, FP16 835
//!   (1,671 sparse) — "NVIDIA H100 Tensor Core GPU" datasheet.
//! - NVIDIA H200 SXM: FP32 67, FP16 Tensor 989 (1,979 sparse); H200 NVL: FP32 60,
//!   FP16 835 (1,671 sparse) — "NVIDIA H200 Tensor Core GPU" datasheet.
//! - NVIDIA A100 (40/80 GB, SXM and PCIe): FP32 19.5, FP16 Tensor 312 (624 sparse) —
//!   "NVIDIA A100 Tensor Core GPU" datasheet.
//! - NVIDIA L40S: FP32 91.6, FP16 Tensor 362.05 (733 sparse) — "NVIDIA L40S" datasheet.
//! - NVIDIA L20: FP32 59.8, FP16 Tensor 119.5 (239 sparse) — "NVIDIA L20" datasheet.
//! - NVIDIA GeForce RTX 4090: FP32 82.6, FP16 Tensor with FP32 accumulate 165.2 (330.4
//!   sparse; 330.3 dense with FP16 accumulate) — "NVIDIA Ada GPU Architecture" whitepaper,
//!   Appendix A. The cooperative-matrix kernels accumulate in f32, hence 165.2.
//!
//! Anything else (CPU devices such as lavapipe, other GPUs) has an "unknown peak": no
//! estimate from subgroup width and clock is made, because Vulkan reports neither the
//! clock nor the number of SIMD units.
//!
//! Beside the table, every device gets an **attained** f32 rate, measured
//! ([`measure_f32_tflops`]): register-only multiply-add chains (`glsl/bench/peak.comp`),
//! the most a kernel's arithmetic can reach through this driver. On lavapipe it is well
//! below the FMA peak of the CPU (llvmpipe lowers `fma` to a multiply and an add); on a
//! GPU it comes near the datasheet's f32 figure.
use dstyle_engine::{DType, Device, Graph, Spec, Tensor};
use serde::Serialize;

/// One known device's peaks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Peak {
    /// The table entry's name.
    pub name: &'static str,
    /// f32 SIMT (CUDA-core) TFLOPS.
    pub f32_tflops: f64,
    /// f16 matrix (Tensor Core, f32 accumulate) TFLOPS, dense.
    pub f16_matrix_tflops: f64,
}

/// The table: (substrings that must all occur in the lower-cased device name, peak).
/// More specific entries come first (H100 PCIe / NVL before the H100 SXM default).
const TABLE: &[(&[&str], Peak)] = &[
    (&["h100", "pcie"], Peak { name: "H100 PCIe", f32_tflops: 51.0, f16_matrix_tflops: 756.0 }),
    (&["h100", "nvl"], Peak { name: "H100 NVL", f32_tflops: 60.0, f16_matrix_tflops: 835.0 }),
    (&["h100"], Peak { name: "H100 SXM5", f32_tflops: 67.0, f16_matrix_tflops: 989.0 }),
    (&["h200", "nvl"], Peak { name: "H200 NVL", f32_tflops: 60.0, f16_matrix_tflops: 835.0 }),
    (&["h200"], Peak { name: "H200 SXM", f32_tflops: 67.0, f16_matrix_tflops: 989.0 }),
    (&["a100"], Peak { name: "A100", f32_tflops: 19.5, f16_matrix_tflops: 312.0 }),
    (&["l40s"], Peak { name: "L40S", f32_tflops: 91.6, f16_matrix_tflops: 362.05 }),
    (&["l20"], Peak { name: "L20", f32_tflops: 59.8, f16_matrix_tflops: 119.5 }),
    (&["rtx 4090"], Peak { name: "GeForce RTX 4090", f32_tflops: 82.6, f16_matrix_tflops: 165.2 }),
];

/// The peaks of a device by its Vulkan name, or `None` (unknown peak).
pub fn lookup(device_name: &str) -> Option<Peak> {
    let n = device_name.to_ascii_lowercase();
    // "L20" must not match "L40S" or e.g. "RTX A2000"; require a word boundary after it.
    TABLE.iter().find(|(keys, _)| keys.iter().all(|k| contains_word(&n, k))).map(|(_, p)| *p)
}

fn contains_word(hay: &str, word: &str) -> bool {
    hay.match_indices(word).any(|(i, _)| {
        let before = hay[..i].chars().next_back().is_none_or(|c| !c.is_ascii_alphanumeric());
        let after = hay[i + word.len()..].chars().next().is_none_or(|c| !c.is_ascii_alphanumeric());
        before && after
    })
}

/// What the benchmarks' percentages are read against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peaks {
    /// The datasheet entry of a known device.
    pub table: Option<Peak>,
    /// The f32 multiply-add rate measured on the device ([`measure_f32_tflops`]).
    pub attained_f32_tflops: Option<f64>,
}

/// The device's attained f32 multiply-add rate in TFLOPS: `glsl/bench/peak.comp`
/// (`chains` independent `a = a * x + y` chains per invocation, 8 steps per loop trip,
/// registers only), the median of three replays after a first (JIT) one
/// ([`super::median_ms`]). 12 chains cover
/// a multiply's and an add's latency on current x86 cores with 16 vector registers
/// (llvmpipe: 94-97 GFLOPS on a 2-core AMD EPYC VM for 8, 12 and 16 chains alike).
pub fn measure_f32_tflops(dev: &Device, chains: u32) -> dstyle_engine::Result<f64> {
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    struct Push {
        x: f32,
        y: f32,
        iters: u32,
    }
    let wg = 64u32;
    // Enough invocations for every worker thread or GPU core many times over, and enough
    // steps per invocation to hide the dispatch.
    let cpu = dev.info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU;
    let groups = if cpu { 256u32 } else { 16384 };
    let iters = 4096u32;
    let k = dev.kernel_with("bench/peak", "", &[("local_size_x", Spec::U32(wg)), ("CHAINS", Spec::U32(chains))], None)?;
    let out = Tensor::new(dev, "peak.out", &[(groups * wg) as usize], DType::F32)?;
    let mut g = Graph::new(dev, "bench.peak");
    g.dispatch("peak", &k, [groups, 1, 1], &Push { x: 0.999, y: 1e-3, iters }, &[("o", out.write())])?;
    let ms = super::median_ms(&g.build()?, 1, 3)?;
    let flops = 2.0 * f64::from(groups * wg) * f64::from(iters) * 8.0 * f64::from(chains);
    Ok(flops / (ms * 1e-3) * 1e-12)
}

/// Percent of `peak_tflops` that `flops` in `ms` reach.
pub fn percent(flops: f64, ms: f64, peak_tflops: f64) -> f64 {
    flops / (ms * 1e-3) / (peak_tflops * 1e12) * 100.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vulkan_names_map_to_their_datasheet_entries() {
        let cases = [
            ("NVIDIA H100 80GB HBM3", Some("H100 SXM5")),
            ("NVIDIA H100 PCIe", Some("H100 PCIe")),
            ("NVIDIA H100 NVL", Some("H100 NVL")),
            ("NVIDIA H200", Some("H200 SXM")),
            ("NVIDIA A100-SXM4-80GB", Some("A100")),
            ("NVIDIA A100 80GB PCIe", Some("A100")),
            ("NVIDIA L40S", Some("L40S")),
            ("NVIDIA L20", Some("L20")),
            ("NVIDIA GeForce RTX 4090", Some("GeForce RTX 4090")),
            ("llvmpipe (LLVM 15.0.6, 256 bits)", None),
            ("NVIDIA L4", None),
            ("NVIDIA L40", None),
        ];
        for (name, want) in cases {
            assert_eq!(lookup(name).map(|p| p.name), want, "{name}");
        }
        assert!((percent(67e12, 1000.0, 67.0) - 100.0).abs() < 1e-9);
    }
}
