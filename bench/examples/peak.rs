//! The device's attainable multiply-add rate (`glsl/bench/peak.comp`) beside the
//! clock-based estimate: `cargo run -p dstyle-bench --example peak --release`.
//! `DSTYLE_PEAK_CHAINS=8,12,16` sets the independent chains per invocation tried.
use dstyle_bench::{device, measured_peak_gflops, peak_gflops};

fn main() {
    let dev = device();
    println!("device: {} ({})", dev.info().name, dev.info().driver);
    if let Some((p, how)) = peak_gflops(&dev) {
        println!("estimate: {p:.1} GFLOPS ({how})");
    }
    let chains: Vec<u32> = std::env::var("DSTYLE_PEAK_CHAINS")
        .unwrap_or_else(|_| "8,12,16".into())
        .split(',')
        .map(|s| s.trim().parse().expect("DSTYLE_PEAK_CHAINS=8,12"))
        .collect();
    for c in chains {
        match measured_peak_gflops(&dev, c) {
            Ok(gf) => println!("measured, {c:2} chains: {gf:.1} GFLOPS"),
            Err(e) => println!("measured, {c:2} chains: failed: {e}"),
        }
    }
}
