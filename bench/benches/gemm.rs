//! GEMM GFLOPS on the current device for 1024³ and 4096×320×2880 (f32 and f16 storage),
//! next to numpy / PyTorch on the CPU for the same shapes in the same run; plus the
//! submit and per-dispatch overheads of the engine.
//!
//! `cargo bench -p dstyle-bench --bench gemm`
use dstyle_bench::{device, peer, peer_value, time_exec};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::core::fill;
use dstyle_kernels::gemm::Gemm;
use std::time::Instant;

fn main() {
    let dev = device();
    println!("device: {} ({})", dev.info().name, dev.info().driver);
    let shapes = [(1024usize, 1024usize, 1024usize), (4096, 320, 2880)];
    println!(
        "{:<22} {:>6} {:>10} {:>10} {:>12} {:>12} {:>9}",
        "gemm m×n×k", "dtype", "ms", "GFLOPS", "numpy GFLOPS", "torch GFLOPS", "vs best"
    );
    for &(m, n, k) in &shapes {
        let args = vec![m.to_string(), n.to_string(), k.to_string()];
        let p = peer("gemm.py", &args);
        for dtype in [DType::F32, DType::F16] {
            let a = Tensor::new(&dev, "a", &[m, k], dtype).unwrap();
            let b = Tensor::new(&dev, "b", &[k, n], dtype).unwrap();
            let c = Tensor::new(&dev, "c", &[m, n], dtype).unwrap();
            let mut g = Graph::new(&dev, "bench.gemm");
            fill(&mut g, "fill.a", &a, 0.5).unwrap();
            fill(&mut g, "fill.b", &b, 0.25).unwrap();
            let gemm = Gemm::new(m, n, k);
            gemm.record(&mut g, "gemm", &a, &b, &c).unwrap();
            let exec = g.build().unwrap();
            let t = time_exec(&exec, 1, 3);
            let ms = exec.profile().unwrap().sum_prefix("gemm");
            let gf = gemm.flops() / (ms * 1e-3) / 1e9;
            let np = peer_value(&p, "numpy_ms").map(|v| gemm.flops() / (v * 1e-3) / 1e9);
            let th = peer_value(&p, "torch_ms").map(|v| gemm.flops() / (v * 1e-3) / 1e9);
            let best = np.into_iter().chain(th).fold(f64::NAN, f64::max);
            let f = |v: Option<f64>| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
            println!(
                "{:<22} {:>6} {:>10.2} {:>10.1} {:>12} {:>12} {:>8.2}x",
                format!("{m}×{n}×{k}"),
                format!("{dtype:?}"),
                ms,
                gf,
                f(np),
                f(th),
                gf / best
            );
            let _ = t;
        }
    }

    // Overheads: an empty-ish graph (one tiny dispatch) submit-to-completion, and the
    // per-dispatch cost from a graph of 1000 tiny independent dispatches.
    let t = Tensor::new(&dev, "tiny", &[64 * 1000], DType::F32).unwrap();
    let mut g = Graph::new(&dev, "bench.submit");
    fill(&mut g, "tiny.0", &t.view("v", 0, &[64]).unwrap(), 1.0).unwrap();
    let one = g.build().unwrap();
    let submit = time_exec(&one, 3, 50);
    let mut g = Graph::new(&dev, "bench.dispatch");
    for i in 0..1000 {
        fill(&mut g, &format!("tiny.{i}"), &t.view("v", i * 64, &[64]).unwrap(), 1.0).unwrap();
    }
    let many = g.build().unwrap();
    let t0 = Instant::now();
    let disp = time_exec(&many, 2, 10);
    let _ = t0;
    println!("submit + wait of a 1-dispatch graph: {:.1} µs (wall)", submit.wall_ms * 1e3);
    println!(
        "per dispatch (1000 independent tiny dispatches): {:.2} µs (wall), {:.2} µs (device timestamps)",
        (disp.wall_ms - submit.wall_ms) * 1e3 / 999.0,
        disp.device_ms * 1e3 / 1000.0
    );
}
