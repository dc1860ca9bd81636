//! Two versions of some kernels, timed side by side in one process on the whole iteration:
//! the `bench --what iteration` graph built twice, A with the shaders as built and B with
//! `DSTYLE_BENCH_AB=from=to,...` aliased ([`dstyle_engine::set_kernel_aliases`]: a kernel
//! requested from shader `from` is built from `to`), then replayed alternately
//! in A B, B A, ... order (`DSTYLE_BENCH_AB_ROUNDS`, default 6), per-node timestamps
//! summed by node name as in
//! `examples/iteration_nodes` (`DSTYLE_BENCH_ITER=SIZE,VIEWS,GAUSSIANS`, default 128,4,6000).
//!
//! Timings of separate runs on a shared VM move with its state by up to 2× (an Adam
//! rewrite once looked faster in alternating runs of two binaries and was 1.1–1.2× slower
//! side by side); A and B alternating replay by replay see the same states. The usual
//! workflow: copy the old text of a shader to a new file beside it, say
//! `glsl/nn/conv2d_ab.comp` (the build compiles every `.comp`; do not commit it), build,
//! and run with `DSTYLE_BENCH_AB=nn/conv2d=nn/conv2d_ab`: A is the new version, B the old.
//! `cargo run --release -p dstyle-bench --example ab_kernels`
use dstyle_bench::device;
use dstyle_engine::set_kernel_aliases;
use dstyle_vk::bench::iteration::{build, Model, Spec};
use std::collections::HashMap;

/// The node's name with its layer indices folded (`unet.down.1.res.0.conv1` → `unet.down.#.res.#.conv1`).
fn fold(name: &str) -> String {
    name.split('.').map(|s| if s.chars().all(|c| c.is_ascii_digit()) { "#" } else { s }).collect::<Vec<_>>().join(".")
}

fn main() {
    dstyle_bench::per_node_timestamps();
    let ab = std::env::var("DSTYLE_BENCH_AB").unwrap_or_default();
    let pairs: Vec<(&str, &str)> = ab.split(',').filter(|s| !s.is_empty()).filter_map(|s| s.split_once('=')).collect();
    if pairs.is_empty() {
        eprintln!("DSTYLE_BENCH_AB=from=to[,from=to...] names the shaders B takes instead (e.g. nn/conv2d=nn/conv2d_ab)");
        std::process::exit(2);
    }
    let dev = device();
    let arg = std::env::var("DSTYLE_BENCH_ITER").unwrap_or_else(|_| "128,4,6000".into());
    let v: Vec<usize> = arg.split(',').map(|s| s.trim().parse().expect("DSTYLE_BENCH_ITER=SIZE,VIEWS,GAUSSIANS")).collect();
    let rounds: usize = std::env::var("DSTYLE_BENCH_AB_ROUNDS").ok().and_then(|v| v.parse().ok()).unwrap_or(6);
    let spec = Spec { size: v[0], views: v[1], gaussians: v[2], model: Model::Demo, f16: false, warmup: 1, iters: 2, peer_dir: None };
    let (a, model, _sda) = build(&dev, &spec).unwrap();
    set_kernel_aliases(&pairs);
    let b = build(&dev, &spec);
    set_kernel_aliases(&[]);
    let (b, _, _sdb) = b.unwrap();
    for st in [&a, &b] {
        st.wait(st.submit().unwrap()).unwrap();
    }
    println!("{model}, {}², N = {}, {} Gaussians; B: {ab}", spec.size, spec.views, spec.gaussians);
    let mut rows: HashMap<String, [f64; 2]> = HashMap::new();
    let mut totals = [0.0f64; 2];
    for r in 0..rounds {
        let mut line = format!("round {r}:");
        // A B, B A, A B, ...: neither version always runs second.
        let order = if r % 2 == 0 { [0, 1] } else { [1, 0] };
        for i in order {
            let st = [&a, &b][i];
            st.wait(st.submit().unwrap()).unwrap();
            let p = st.exec().profile().unwrap();
            for n in &p.nodes {
                rows.entry(fold(&n.name)).or_default()[i] += n.ms;
            }
            totals[i] += p.total_ms();
            line += &format!("  {} {:.1} ms", ["A", "B"][i], p.total_ms());
        }
        println!("{line}");
    }
    let k = rounds as f64;
    println!("mean per iteration: A {:.1} ms, B {:.1} ms, B/A {:.3}", totals[0] / k, totals[1] / k, totals[1] / totals[0]);
    // The rows that differ most (mean ms per iteration).
    let mut rows: Vec<_> = rows.into_iter().collect();
    rows.sort_by(|x, y| (y.1[1] - y.1[0]).abs().total_cmp(&(x.1[1] - x.1[0]).abs()));
    // What the aliases do not explain: the rows of at least 1 ms (most of them untouched)
    // have a median B/A (the two graphs' own offset: their memory lies elsewhere) and a
    // median distance from it (the noise floor).
    let mut ratios: Vec<f64> = rows.iter().filter(|r| r.1[0] / k >= 1.0).map(|r| r.1[1] / r.1[0]).collect();
    ratios.sort_by(f64::total_cmp);
    if !ratios.is_empty() {
        let med = ratios[ratios.len() / 2];
        let mut dist: Vec<f64> = ratios.iter().map(|r| (r - med).abs()).collect();
        dist.sort_by(f64::total_cmp);
        println!(
            "rows of at least 1 ms: {}, median B/A {med:.3} (the graphs' own offset), median distance from it {:.3} (the noise floor)",
            ratios.len(),
            dist[dist.len() / 2]
        );
    }
    let top = std::env::var("DSTYLE_BENCH_ROWS").ok().and_then(|v| v.parse().ok()).unwrap_or(15);
    println!("{:>10} {:>10} {:>7}  node", "A ms", "B ms", "B/A");
    for (name, [ta, tb]) in rows.iter().take(top) {
        println!("{:>10.2} {:>10.2} {:>7.3}  {name}", ta / k, tb / k, tb / ta);
    }
}
