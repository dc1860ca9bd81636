//! nn kernels on the current device next to PyTorch on the CPU (same shapes, same run):
//! 3×3 convolution 320→320 at 64×64 (forward and input gradient, f32 and f16 storage)
//! in GFLOPS per kernel tier (portable / tiled / coopmat, emulated without cooperative
//! matrices) with the share of the device's peak (and the stride-2 input gradient,
//! counting useful flops), and GroupNorm(32) over [4, 320, 64, 64] as effective bandwidth (one read of
//! x and one write of y for the forward; reads of x, dy and one write of dx for the backward).
//!
//! `cargo bench -p dstyle-bench --bench nn` (set DSTYLE_PYTHON to a Python with torch);
//! `DSTYLE_BENCH_CONV=CxHxW` changes the conv case, `DSTYLE_BENCH_TIERS` the tiers.
use dstyle_bench::{bench_tiers, device, peer, peer_value, time_exec};
use dstyle_engine::{DType, Graph, KernelTier, Tensor};
use dstyle_kernels::core::fill;
use dstyle_kernels::nn::{Conv2d, ConvPlan, GroupNorm};

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    println!("device: {} ({}), default tier {}", dev.info().name, dev.info().driver, dev.kernel_tier());
    let peak = dstyle_bench::print_peaks(&dev);
    let (c, h, w) = match std::env::var("DSTYLE_BENCH_CONV") {
        Ok(v) => {
            let d: Vec<usize> = v.split('x').map(|s| s.trim().parse().expect("DSTYLE_BENCH_CONV=CxHxW")).collect();
            assert!(d.len() == 3, "DSTYLE_BENCH_CONV=CxHxW");
            (d[0], d[1], d[2])
        }
        Err(_) => (320, 64, 64),
    };
    let n = 1usize;
    let p = peer("nn.py", &[n, c, h, w].map(|v| v.to_string()));
    let conv = Conv2d::k3(c, c);
    let flops = conv.flops(n, h, w);
    let f = |v: Option<f64>| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
    println!(
        "{:<34} {:>6} {:>9} {:>9} {:>9} {:>7} {:>13} {:>8}",
        format!("conv 3x3 {c}->{c} {h}x{w} (n=1)"),
        "dtype",
        "tier",
        "ms",
        "GFLOPS",
        "% peak",
        "torch GFLOPS",
        "ratio"
    );
    for (dtype, tier) in [DType::F32, DType::F16].into_iter().flat_map(|d| bench_tiers(&dev).into_iter().map(move |t| (d, t))) {
        let plan = ConvPlan::for_tier(&dev, tier);
        let tname = if tier == KernelTier::Coopmat && !dev.coopmat_native() { "coop-emu".to_string() } else { tier.to_string() };
        let x = Tensor::new(&dev, "x", &[n, c, h, w], dtype).unwrap();
        let wt = Tensor::new(&dev, "w", &[c, c, 3, 3], dtype).unwrap();
        let b = Tensor::new(&dev, "b", &[c], dtype).unwrap();
        let y = Tensor::new(&dev, "y", &[n, c, h, w], dtype).unwrap();
        let dx = Tensor::new(&dev, "dx", &[n, c, h, w], dtype).unwrap();
        let mut g = Graph::new(&dev, "bench.conv");
        fill(&mut g, "fill.x", &x, 0.5).unwrap();
        fill(&mut g, "fill.w", &wt, 0.01).unwrap();
        fill(&mut g, "fill.b", &b, 0.1).unwrap();
        conv.forward_plan(&mut g, "conv.fwd", &x, &wt, Some(&b), &y, false, plan).unwrap();
        conv.backward_input_plan(&mut g, "conv.bwd", &y, &wt, &dx, false, plan).unwrap();
        let down = Conv2d::new(c, c, 3, 2, 1);
        let (ho2, wo2) = down.out_hw(h, w);
        let dy2 = Tensor::new(&dev, "dy2", &[n, c, ho2, wo2], dtype).unwrap();
        fill(&mut g, "fill.dy2", &dy2, 0.5).unwrap();
        down.backward_input_plan(&mut g, "conv_s2.bwd", &dy2, &wt, &dx, false, plan).unwrap();
        let exec = g.build().unwrap();
        time_exec(&exec, 1, 3);
        let prof = exec.profile().unwrap();
        let rows = [
            ("forward", "conv.fwd", "conv_fwd_ms", flops),
            ("input gradient", "conv.bwd", "conv_bwd_ms", flops),
            ("stride-2 input gradient (useful)", "conv_s2.bwd", "conv_s2_bwd_ms", down.flops(n, h, w)),
        ];
        for (key, node, peer_key, flops) in rows {
            let ms = prof.sum_prefix(node);
            let gf = flops / (ms * 1e-3) / 1e9;
            let th = peer_value(&p, peer_key).map(|v| flops / (v * 1e-3) / 1e9);
            let ratio = th.map(|t| format!("{:.2}x", gf / t)).unwrap_or_else(|| "-".into());
            let pct = peak.as_ref().map(|(pk, _)| format!("{:.1}", 100.0 * gf / pk)).unwrap_or_else(|| "-".into());
            println!("{:<34} {:>6} {:>9} {:>9.2} {:>9.1} {:>7} {:>13} {:>8}", key, format!("{dtype:?}"), tname, ms, gf, pct, f(th), ratio);
        }
    }

    let gn_n = 4;
    let pg = peer("nn.py", &[gn_n, c, h, w].map(|v| v.to_string()));
    let gn = GroupNorm { groups: 32, channels: c, eps: 1e-5, silu: false };
    let x = Tensor::new(&dev, "x", &[gn_n, c, h, w], DType::F32).unwrap();
    let y = Tensor::new(&dev, "y", &[gn_n, c, h, w], DType::F32).unwrap();
    let dx = Tensor::new(&dev, "dx", &[gn_n, c, h, w], DType::F32).unwrap();
    let gamma = Tensor::new(&dev, "gamma", &[c], DType::F32).unwrap();
    let beta = Tensor::new(&dev, "beta", &[c], DType::F32).unwrap();
    let stats = gn.stats(&dev, "stats", gn_n).unwrap();
    let mut g = Graph::new(&dev, "bench.gn");
    fill(&mut g, "fill.x", &x, 0.5).unwrap();
    fill(&mut g, "fill.g", &gamma, 1.0).unwrap();
    fill(&mut g, "fill.b", &beta, 0.0).unwrap();
    gn.forward(&mut g, "gn.fwd", &x, &gamma, &beta, &y, &stats).unwrap();
    gn.backward_input(&mut g, "gn.bwd", &x, &y, &gamma, &beta, &stats, &dx, false).unwrap();
    let exec = g.build().unwrap();
    time_exec(&exec, 1, 5);
    let prof = exec.profile().unwrap();
    let bytes = x.bytes() as f64;
    let fwd = prof.sum_prefix("gn.fwd");
    let bwd = prof.sum_prefix("gn.bwd");
    let gbs = |b: f64, ms: f64| b / (ms * 1e-3) / 1e9;
    println!("{:<34} {:>9} {:>9} {:>13} {:>8}", format!("groupnorm(32) [4,{c},{h},{w}] f32"), "ms", "GB/s", "torch GB/s", "ratio");
    let tf = peer_value(&pg, "gn_fwd_ms");
    let ours = gbs(2.0 * bytes, fwd);
    let th = tf.map(|v| gbs(2.0 * bytes, v));
    println!(
        "{:<34} {:>9.2} {:>9.2} {:>13} {:>8}",
        "forward",
        fwd,
        ours,
        f(th),
        th.map(|t| format!("{:.2}x", ours / t)).unwrap_or("-".into())
    );
    // torch's backward timing includes its recomputed forward; compare fwd+bwd with fwd+bwd.
    let tfb = peer_value(&pg, "gn_fwdbwd_ms");
    let ours_fb = gbs(5.0 * bytes, fwd + bwd);
    let th_fb = tfb.map(|v| gbs(5.0 * bytes, v));
    println!(
        "{:<34} {:>9.2} {:>9.2} {:>13} {:>8}",
        "forward + input gradient",
        fwd + bwd,
        ours_fb,
        f(th_fb),
        th_fb.map(|t| format!("{:.2}x", ours_fb / t)).unwrap_or("-".into())
    );
}
