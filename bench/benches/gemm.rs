//! GEMM GFLOPS on the current device for 1024³ and 4096×320×2880 (f32 and f16 storage)
//! in every kernel tier (portable / tiled / coopmat, emulated where the device has no
//! cooperative matrices), as a share of the device's peak, next to numpy / PyTorch on the
//! CPU for the same shapes in the same run; plus the submit and per-dispatch overheads of
//! the engine.
//!
//! `cargo bench -p dstyle-bench --bench gemm`; `DSTYLE_BENCH_GEMM=MxNxK` runs one shape,
//! `DSTYLE_BENCH_TIERS=portable,tiled` some tiers, `DSTYLE_PEAK_GFLOPS` sets the peak.
use dstyle_bench::{bench_tiers, device, peer, peer_value, time_exec};
use dstyle_engine::{DType, Graph, Tensor, Timestamps};
use dstyle_kernels::core::fill;
use dstyle_kernels::core::gemm::Gemm;

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    println!("device: {} ({}), default tier {}", dev.info().name, dev.info().driver, dev.kernel_tier());
    let peak = dstyle_bench::print_peaks(&dev);
    let shapes: Vec<(usize, usize, usize)> = match std::env::var("DSTYLE_BENCH_GEMM") {
        Ok(v) => {
            let d: Vec<usize> = v.split('x').map(|s| s.trim().parse().expect("DSTYLE_BENCH_GEMM=MxNxK")).collect();
            assert!(d.len() == 3, "DSTYLE_BENCH_GEMM=MxNxK");
            vec![(d[0], d[1], d[2])]
        }
        Err(_) => vec![(1024, 1024, 1024), (4096, 320, 2880)],
    };
    let tiers = bench_tiers(&dev);
    println!(
        "{:<22} {:>6} {:>9} {:>10} {:>10} {:>7} {:>12} {:>12} {:>9}",
        "gemm m×n×k", "dtype", "tier", "ms", "GFLOPS", "% peak", "numpy GFLOPS", "torch GFLOPS", "vs best"
    );
    for &(m, n, k) in &shapes {
        let args = vec![m.to_string(), n.to_string(), k.to_string()];
        let p = peer("gemm.py", &args);
        for dtype in [DType::F32, DType::F16] {
            for &tier in &tiers {
                let a = Tensor::new(&dev, "a", &[m, k], dtype).unwrap();
                let b = Tensor::new(&dev, "b", &[k, n], dtype).unwrap();
                let c = Tensor::new(&dev, "c", &[m, n], dtype).unwrap();
                let mut g = Graph::new(&dev, "bench.gemm");
                fill(&mut g, "fill.a", &a, 0.5).unwrap();
                fill(&mut g, "fill.b", &b, 0.25).unwrap();
                let gemm = Gemm::new(m, n, k);
                gemm.record_tier(&mut g, "gemm", &a, &b, &c, tier).unwrap();
                let exec = g.build().unwrap();
                time_exec(&exec, 1, 3);
                let ms = exec.profile().unwrap().sum_prefix("gemm");
                let gf = gemm.flops() / (ms * 1e-3) / 1e9;
                let np = peer_value(&p, "numpy_ms").map(|v| gemm.flops() / (v * 1e-3) / 1e9);
                let th = peer_value(&p, "torch_ms").map(|v| gemm.flops() / (v * 1e-3) / 1e9);
                let best = np.into_iter().chain(th).fold(f64::NAN, f64::max);
                let f = |v: Option<f64>| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
                let pct = peak.as_ref().map(|(pk, _)| format!("{:.1}", 100.0 * gf / pk)).unwrap_or_else(|| "-".into());
                let tname = if tier == dstyle_engine::KernelTier::Coopmat && !dev.coopmat_native() {
                    "coop-emu".to_string()
                } else {
                    tier.to_string()
                };
                println!(
                    "{:<22} {:>6} {:>9} {:>10.2} {:>10.1} {:>7} {:>12} {:>12} {:>8.2}x",
                    format!("{m}×{n}×{k}"),
                    format!("{dtype:?}"),
                    tname,
                    ms,
                    gf,
                    pct,
                    f(np),
                    f(th),
                    gf / best
                );
            }
        }
    }

    // Overheads: an empty-ish graph (one tiny dispatch) submit-to-completion, and the
    // per-dispatch cost from a graph of 1000 tiny independent dispatches, with a timestamp
    // after every node and with timestamps per stage (one here: the graph has no stages).
    let t = Tensor::new(&dev, "tiny", &[64 * 1000], DType::F32).unwrap();
    for ts in [Timestamps::Nodes, Timestamps::Stages] {
        let mut g = Graph::new(&dev, "bench.submit");
        g.set_timestamps(ts);
        fill(&mut g, "tiny.0", &t.view("v", 0, &[64]).unwrap(), 1.0).unwrap();
        let one = g.build().unwrap();
        let submit = time_exec(&one, 3, 50);
        let mut g = Graph::new(&dev, "bench.dispatch");
        g.set_timestamps(ts);
        for i in 0..1000 {
            fill(&mut g, &format!("tiny.{i}"), &t.view("v", i * 64, &[64]).unwrap(), 1.0).unwrap();
        }
        let many = g.build().unwrap();
        let disp = time_exec(&many, 2, 10);
        println!("timestamps {ts:?}: submit + wait of a 1-dispatch graph: {:.1} µs (wall)", submit.wall_ms * 1e3);
        println!(
            "timestamps {ts:?}: per dispatch (1000 independent tiny dispatches): {:.2} µs (wall), {:.2} µs (device timestamps)",
            (disp.wall_ms - submit.wall_ms) * 1e3 / 999.0,
            disp.device_ms * 1e3 / 1000.0
        );
    }
}
