//! `dstyle-vk bench`: kernel timings per tier at SD1.5 shapes ([`kernels`]) and one
//! whole iteration split by stage ([`iteration`]), with FLOPs and percent of the
//! device's peak where the device is in the table of [`peaks`], and of the f32 rate
//! measured on the device. The `cargo bench`
//! targets in `bench/` measure the same kernels beside their CPU peers; this is the
//! shipped, GPU-facing form.
pub mod flops;
pub mod iteration;
pub mod kernels;
pub mod peaks;
pub mod peer;
pub mod tiers;

use dstyle_engine::{Exec, Result};
use serde::Serialize;
use std::time::Instant;

/// One kernel timing.
#[derive(Debug, Clone, Serialize)]
pub struct KernelRow {
    /// Op and direction.
    pub op: String,
    /// Kernel tier.
    pub tier: String,
    /// Storage dtype.
    pub dtype: String,
    /// Shape.
    pub shape: String,
    /// FLOPs of one run, in 10⁹.
    pub gflop: f64,
    /// Median device milliseconds (wall-clock without timestamps).
    pub ms: f64,
    /// Achieved TFLOPS.
    pub tflops: f64,
    /// Percent of the f32 SIMT peak, if the device is known.
    pub pct_f32_peak: Option<f64>,
    /// Percent of the f16 matrix peak (f16 rows of known devices).
    pub pct_f16_matrix_peak: Option<f64>,
    /// Percent of the f32 multiply-add rate measured on the device
    /// ([`peaks::measure_f32_tflops`]).
    pub pct_f32_attained: Option<f64>,
}

/// Median milliseconds of `reps` replays after `warmup` untimed ones: device time from
/// the timestamps where the device has them, else wall-clock.
pub fn median_ms(exec: &Exec, warmup: usize, reps: usize) -> Result<f64> {
    for _ in 0..warmup {
        exec.run()?;
    }
    let mut v = vec![];
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        exec.run()?;
        let wall = t.elapsed().as_secs_f64() * 1e3;
        let dev = exec.profile().map(|p| p.total_ms()).unwrap_or(f64::NAN);
        v.push(if dev.is_finite() && dev > 0.0 { dev } else { wall });
    }
    v.sort_by(f64::total_cmp);
    Ok(v[v.len() / 2])
}

/// "12.3" or "—" for an optional percentage.
pub fn pct(v: Option<f64>) -> String {
    v.map_or_else(|| "—".to_string(), |p| format!("{p:.1}"))
}
