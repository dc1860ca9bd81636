//! GroupNorm forward and input gradient at the shapes one demo-model iteration runs them
//! (the VAE's full-resolution and deepest levels, the UNet's latents), each shape in its
//! own graph of `DSTYLE_BENCH_NORM_REPS` (default 8) forward + backward pairs, so that the
//! per-dispatch floor shows beside the streaming rate.
//! `cargo run --release -p dstyle-bench --example norm_shapes`;
//! `DSTYLE_BENCH_NORM=NxCxHxW,...` sets the shapes (groups of 32).
use dstyle_bench::{device, time_exec};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::core::fill;
use dstyle_kernels::nn::GroupNorm;

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    let shapes: Vec<[usize; 4]> = match std::env::var("DSTYLE_BENCH_NORM") {
        Ok(v) => v
            .split(',')
            .map(|s| {
                let d: Vec<usize> = s.split('x').map(|t| t.trim().parse().expect("DSTYLE_BENCH_NORM=NxCxHxW,...")).collect();
                assert!(d.len() == 4, "DSTYLE_BENCH_NORM=NxCxHxW,...");
                [d[0], d[1], d[2], d[3]]
            })
            .collect(),
        Err(_) => vec![[4, 32, 128, 128], [4, 32, 64, 64], [4, 32, 16, 16], [4, 64, 16, 16], [4, 128, 8, 8], [4, 320, 64, 64]],
    };
    let reps: usize = std::env::var("DSTYLE_BENCH_NORM_REPS").ok().and_then(|v| v.parse().ok()).unwrap_or(8);
    println!("GroupNorm(32), f32, subgroup {}: µs per dispatch (median of 5 replays, {reps} of each)", dev.info().subgroup_size);
    println!("{:<20} {:>10} {:>10} {:>10} {:>10}", "shape", "fwd µs", "bwd µs", "fwd GB/s", "bwd GB/s");
    for s in shapes {
        let gn = GroupNorm { groups: 32, channels: s[1], eps: 1e-5, silu: true };
        let t = |n: &str| Tensor::new(&dev, n, &s, DType::F32).unwrap();
        let (x, y, dx) = (t("x"), t("y"), t("dx"));
        let gamma = Tensor::new(&dev, "gamma", &[s[1]], DType::F32).unwrap();
        let beta = Tensor::new(&dev, "beta", &[s[1]], DType::F32).unwrap();
        let stats = gn.stats(&dev, "stats", s[0]).unwrap();
        let mut g = Graph::new(&dev, "bench.norm");
        fill(&mut g, "fill.x", &x, 0.5).unwrap();
        fill(&mut g, "fill.g", &gamma, 1.0).unwrap();
        fill(&mut g, "fill.b", &beta, 0.0).unwrap();
        for r in 0..reps {
            gn.forward(&mut g, &format!("fwd.{r}"), &x, &gamma, &beta, &y, &stats).unwrap();
            gn.backward_input(&mut g, &format!("bwd.{r}"), &x, &y, &gamma, &beta, &stats, &dx, false).unwrap();
        }
        let exec = g.build().unwrap();
        time_exec(&exec, 1, 5);
        let p = exec.profile().unwrap();
        let (f, b) = (1e3 * p.sum_prefix("fwd.") / reps as f64, 1e3 * p.sum_prefix("bwd.") / reps as f64);
        let bytes = x.bytes() as f64;
        // Forward: x read twice (statistics, normalising) and y written; backward: x and dy
        // read twice, dx written.
        println!(
            "{:<20} {f:>10.1} {b:>10.1} {:>10.2} {:>10.2}",
            format!("{}x{}x{}x{}", s[0], s[1], s[2], s[3]),
            3.0 * bytes / (f * 1e-6) / 1e9,
            5.0 * bytes / (b * 1e-6) / 1e9
        );
    }
}
