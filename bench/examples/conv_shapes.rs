//! 3×3 stride-1 convolutions (forward and input gradient, f32, the device's default plan:
//! the `bda_pair3` kernels on CPU devices) at the shapes one demo-model iteration runs
//! them (the VAE's 32 channels at 128² and 64² for 4 views) and at SD1.5's widths, each
//! shape in its own graph of `DSTYLE_BENCH_CONV_REPS` (default 4) forward + gradient pairs.
//! `cargo run --release -p dstyle-bench --example conv_shapes`;
//! `DSTYLE_BENCH_CONVS=NxCxHxW,...` sets the shapes (C → C channels).
use dstyle_bench::{device, time_exec};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::core::fill;
use dstyle_kernels::nn::Conv2d;

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    let shapes: Vec<[usize; 4]> = match std::env::var("DSTYLE_BENCH_CONVS") {
        Ok(v) => v
            .split(',')
            .map(|s| {
                let d: Vec<usize> = s.split('x').map(|t| t.trim().parse().expect("DSTYLE_BENCH_CONVS=NxCxHxW,...")).collect();
                assert!(d.len() == 4, "DSTYLE_BENCH_CONVS=NxCxHxW,...");
                [d[0], d[1], d[2], d[3]]
            })
            .collect(),
        Err(_) => vec![[4, 32, 128, 128], [4, 32, 64, 64], [4, 64, 16, 16], [1, 128, 128, 128], [1, 320, 64, 64]],
    };
    let reps: usize = std::env::var("DSTYLE_BENCH_CONV_REPS").ok().and_then(|v| v.parse().ok()).unwrap_or(4);
    println!("conv 3x3 stride 1, f32, subgroup {}: ms per dispatch (median of 5 replays, {reps} of each)", dev.info().subgroup_size);
    println!("{:<20} {:>10} {:>10} {:>10} {:>10}", "shape", "fwd ms", "bwd ms", "fwd GFLOPS", "bwd GFLOPS");
    for s in shapes {
        let [n, c, h, w] = s;
        let conv = Conv2d::k3(c, c);
        let t = |nm: &str, sh: &[usize]| Tensor::new(&dev, nm, sh, DType::F32).unwrap();
        let (x, y, dx) = (t("x", &s), t("y", &s), t("dx", &s));
        let wt = t("w", &[c, c, 3, 3]);
        let b = t("b", &[c]);
        let mut g = Graph::new(&dev, "bench.conv");
        fill(&mut g, "fill.x", &x, 0.5).unwrap();
        fill(&mut g, "fill.w", &wt, 0.01).unwrap();
        fill(&mut g, "fill.b", &b, 0.1).unwrap();
        for r in 0..reps {
            conv.forward(&mut g, &format!("fwd.{r}"), &x, &wt, Some(&b), &y, false).unwrap();
            conv.backward_input(&mut g, &format!("bwd.{r}"), &y, &wt, &dx, false).unwrap();
        }
        let exec = g.build().unwrap();
        time_exec(&exec, 1, 5);
        let p = exec.profile().unwrap();
        let (f, bw) = (p.sum_prefix("fwd.") / reps as f64, p.sum_prefix("bwd.") / reps as f64);
        let flops = conv.flops(n, h, w);
        println!(
            "{:<20} {f:>10.2} {bw:>10.2} {:>10.1} {:>10.1}",
            format!("{n}x{c}x{h}x{w}"),
            flops / (f * 1e-3) / 1e9,
            flops / (bw * 1e-3) / 1e9
        );
    }
}
