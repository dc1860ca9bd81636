//! Shared benchmark helpers: device setup, timing of a recorded graph, and running a
//! CPU peer (PyTorch / numpy) script from `bench/peers/` in the same run.
//!
//! Figures are reported as ratios measured side by side; nothing here asserts a time.
use dstyle_engine::{Device, DeviceOptions, Exec, KernelTier};
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

/// The benchmark device (no validation: it costs time).
pub fn device() -> Device {
    Device::new(&DeviceOptions { validation: Some(false), ..Default::default() }).unwrap_or_else(|e| panic!("no Vulkan device: {e}"))
}

/// For benchmarks that report per-node times: every graph of the process writes a
/// timestamp after each node (`DSTYLE_TIMESTAMPS=nodes`, unless the variable is set).
/// CPU devices time only stages by default, where a timestamp per node costs 20–45 µs
/// (see `dstyle_engine::Timestamps`). Call it first thing in `main`.
pub fn per_node_timestamps() {
    if std::env::var_os("DSTYLE_TIMESTAMPS").is_none() {
        std::env::set_var("DSTYLE_TIMESTAMPS", "nodes");
    }
}

/// Timing of a replayed graph.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    /// Median wall-clock milliseconds per replay (submit to completion).
    pub wall_ms: f64,
    /// Median device milliseconds per replay from the timestamp queries.
    pub device_ms: f64,
}

/// Runs `warmup` replays (pipeline JIT, caches), then `iters` timed ones.
pub fn time_exec(exec: &Exec, warmup: usize, iters: usize) -> Timing {
    for _ in 0..warmup {
        exec.run().unwrap();
    }
    let mut wall = vec![];
    let mut dev = vec![];
    for _ in 0..iters.max(1) {
        let t = Instant::now();
        exec.run().unwrap();
        wall.push(t.elapsed().as_secs_f64() * 1e3);
        dev.push(exec.profile().map(|p| p.total_ms()).unwrap_or(f64::NAN));
    }
    Timing { wall_ms: median(&mut wall), device_ms: median(&mut dev) }
}

/// Median (sorts in place).
pub fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Runs `bench/peers/<script>` with `python3` and returns its stdout lines of the form
/// `key value` (milliseconds), or `None` (with the reason printed) when Python or its
/// packages are missing. The peer runs in the same process tree, on the same machine,
/// right after our kernel.
pub fn peer(script: &str, args: &[String]) -> Option<Vec<(String, f64)>> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("peers").join(script);
    let out = Command::new(std::env::var("DSTYLE_PYTHON").unwrap_or_else(|_| "python3".into())).arg(&path).args(args).output();
    match out {
        Ok(o) if o.status.success() => Some(
            String::from_utf8_lossy(&o.stdout)
                .lines()
                .filter_map(|l| {
                    let mut it = l.split_whitespace();
                    Some((it.next()?.to_string(), it.next()?.parse().ok()?))
                })
                .collect(),
        ),
        Ok(o) => {
            eprintln!("peer {script} failed: {}", String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or(""));
            None
        }
        Err(e) => {
            eprintln!("peer {script} not run: {e}");
            None
        }
    }
}

/// Looks a key up in a peer's output.
pub fn peer_value(p: &Option<Vec<(String, f64)>>, key: &str) -> Option<f64> {
    p.as_ref()?.iter().find(|(k, _)| k == key).map(|(_, v)| *v)
}

/// The tiers a benchmark measures: `DSTYLE_BENCH_TIERS` (comma-separated names), else
/// every tier the device runs.
pub fn bench_tiers(dev: &Device) -> Vec<KernelTier> {
    match std::env::var("DSTYLE_BENCH_TIERS") {
        Ok(v) if !v.trim().is_empty() => {
            v.split(',').map(|s| s.parse::<KernelTier>().unwrap_or_else(|e| panic!("DSTYLE_BENCH_TIERS: {e}"))).collect()
        }
        _ => dev.supported_tiers(),
    }
}

/// The device's f32 FMA peak in GFLOPS and how it was obtained: `DSTYLE_PEAK_GFLOPS`
/// when set (the only source for GPUs: Vulkan reports no clock or core count); for
/// lavapipe an estimate from its SIMD width (in the device name), the worker threads
/// (`LP_NUM_THREADS`, else the CPUs) and the fastest `cpu MHz` in /proc/cpuinfo, assuming
/// two FMA pipes per core (x86 since Haswell).
pub fn peak_gflops(dev: &Device) -> Option<(f64, String)> {
    if let Some(v) = std::env::var("DSTYLE_PEAK_GFLOPS").ok().and_then(|v| v.parse::<f64>().ok()) {
        return Some((v, "DSTYLE_PEAK_GFLOPS".into()));
    }
    if dev.info().device_type != dstyle_engine::vk::PhysicalDeviceType::CPU {
        return None;
    }
    let name = &dev.info().name;
    let bits: f64 = name.split(", ").nth(1)?.split(' ').next()?.parse().ok()?;
    let threads = std::env::var("LP_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get() as f64).unwrap_or(1.0));
    let mhz = std::fs::read_to_string("/proc/cpuinfo")
        .ok()?
        .lines()
        .filter(|l| l.starts_with("cpu MHz"))
        .filter_map(|l| l.split(':').nth(1)?.trim().parse::<f64>().ok())
        .fold(f64::NAN, f64::max);
    if !mhz.is_finite() {
        return None;
    }
    let lanes = bits / 32.0;
    let peak = threads * lanes * 2.0 * 2.0 * mhz / 1e3;
    Some((peak, format!("{threads} threads × {lanes} lanes × 2 FMA pipes × 2 flops × {:.2} GHz (estimate)", mhz / 1e3)))
}

/// The device's attained f32 multiply-add rate in GFLOPS
/// ([`dstyle_vk::bench::peaks::measure_f32_tflops`]: register-only chains of
/// `glsl/bench/peak.comp`): the ceiling a kernel's GFLOPS can be read against beside the
/// clock-based [`peak_gflops`].
pub fn measured_peak_gflops(dev: &Device, chains: u32) -> dstyle_engine::Result<f64> {
    Ok(dstyle_vk::bench::peaks::measure_f32_tflops(dev, chains)? * 1e3)
}

/// Prints the device's peak: the estimate of [`peak_gflops`] and, on CPU devices, the
/// attained rate of [`measured_peak_gflops`] (12 chains). Returns the estimate, which
/// the benchmarks' "% peak" columns use.
pub fn print_peaks(dev: &Device) -> Option<(f64, String)> {
    let peak = peak_gflops(dev);
    match &peak {
        Some((p, how)) => println!("peak: {p:.0} GFLOPS f32 ({how})"),
        None => println!("peak: unknown (set DSTYLE_PEAK_GFLOPS)"),
    }
    if dev.info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU {
        match measured_peak_gflops(dev, 12) {
            Ok(m) => println!("attained multiply-add rate: {m:.0} GFLOPS f32 (glsl/bench/peak.comp, register-only chains)"),
            Err(e) => println!("attained multiply-add rate: not measured ({e})"),
        }
    }
    peak
}
