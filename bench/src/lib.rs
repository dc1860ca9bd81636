//! Shared benchmark helpers: device setup, timing of a recorded graph, and running a
//! CPU peer (PyTorch / numpy) script from `bench/peers/` in the same run.
//!
//! Figures are reported as ratios measured side by side; nothing here asserts a time.
use dstyle_engine::{Device, DeviceOptions, Exec};
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

/// The benchmark device (no validation: it costs time).
pub fn device() -> Device {
    Device::new(&DeviceOptions { validation: Some(false), ..Default::default() }).unwrap_or_else(|e| panic!("no Vulkan device: {e}"))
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
