//! Flash attention forward and backward (4,096 queries × 4,096 keys × 8 heads × 40, the
//! SD1.5 64² self-attention of one view) on the current device, next to PyTorch's
//! `scaled_dot_product_attention` on the CPU (forward, and its backward via autograd) for
//! the same shapes in the same run.
//!
//! `cargo bench -p dstyle-bench --bench attention` (DSTYLE_PYTHON picks the interpreter).
//! Extra arguments `B H NQ NK D` change the shape.
use dstyle_bench::{device, peer, peer_value};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::attention::{Attention, AttentionGrads};
use dstyle_kernels::core::fill;

fn main() {
    let dev = device();
    println!("device: {} ({})", dev.info().name, dev.info().driver);
    let args: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let [b, h, nq, nk, d] = if args.len() == 5 { [args[0], args[1], args[2], args[3], args[4]] } else { [1, 8, 4096, 4096, 40] };
    let a = Attention::new(b, h, nq, nk, d);
    let peer_out = peer("attention.py", &[b, h, nq, nk, d].map(|v| v.to_string()));
    println!(
        "{:<28} {:>6} {:>10} {:>9} {:>11} {:>12} {:>9}",
        "attention b×h×nq×nk×d", "dtype", "pass", "ms", "GFLOPS", "torch GFLOPS", "vs torch"
    );
    for dtype in [DType::F32, DType::F16] {
        let qs = [b, h, nq, d];
        let ks = [b, h, nk, d];
        let t = |n: &str, s: &[usize], dt| Tensor::new(&dev, n, s, dt).unwrap();
        let (q, k, v, o, dout) = (t("q", &qs, dtype), t("k", &ks, dtype), t("v", &ks, dtype), t("o", &qs, dtype), t("dout", &qs, dtype));
        let (dq, dk, dv) = (t("dq", &qs, dtype), t("dk", &ks, dtype), t("dv", &ks, dtype));
        let lse = t("lse", &a.row_shape(), DType::F32);
        let delta = t("delta", &a.row_shape(), DType::F32);
        let mut g = Graph::new(&dev, "bench.attention");
        // Constant inputs give uniform softmax rows: the same work as random ones.
        for (x, val) in [(&q, 0.5), (&k, 0.25), (&v, 1.0), (&dout, 0.125)] {
            fill(&mut g, &format!("fill.{}", x.name()), x, val).unwrap();
        }
        a.forward(&mut g, "attn.fwd", &q, &k, &v, None, &o, &lse).unwrap();
        let grads = AttentionGrads { dout: &dout, delta: &delta, dq: &dq, dk: &dk, dv: &dv };
        a.backward(&mut g, "attn.bwd", &q, &k, &v, None, &o, &lse, grads).unwrap();
        let exec = g.build().unwrap();
        exec.run().unwrap(); // warm-up: pipeline JIT
                             // The slower of 2 replays (per-node device times), after a warm-up replay: each
                             // replay of the full shape takes tens of seconds on lavapipe.
        let mut f = vec![];
        let mut bw = vec![];
        for _ in 0..2 {
            exec.run().unwrap();
            let p = exec.profile().unwrap();
            f.push(p.sum_prefix("attn.fwd"));
            bw.push(p.sum_prefix("attn.bwd"));
        }
        let fwd_ms = dstyle_bench::median(&mut f);
        let bwd_ms = dstyle_bench::median(&mut bw);
        for (pass, ms, flops, key) in
            [("forward", fwd_ms, a.flops_forward(), "torch_fwd_ms"), ("backward", bwd_ms, a.flops_backward(), "torch_bwd_ms")]
        {
            let gf = flops / (ms * 1e-3) / 1e9;
            let th = peer_value(&peer_out, key).map(|v| flops / (v * 1e-3) / 1e9);
            println!(
                "{:<28} {:>6} {:>10} {:>9.1} {:>11.1} {:>12} {:>8}",
                format!("{b}×{h}×{nq}×{nk}×{d}"),
                format!("{dtype:?}"),
                pass,
                ms,
                gf,
                th.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into()),
                th.map(|v| format!("{:.2}x", gf / v)).unwrap_or_else(|| "-".into()),
            );
        }
    }
    if let Some(n) = peer_value(&peer_out, "torch_threads") {
        println!("(torch on {n} CPU threads; backward FLOPs counted as 2.5× forward, as FlashAttention-2 does)");
    }
}
