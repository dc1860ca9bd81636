//! Where one whole iteration's device time goes, by kernel: the `bench --what iteration`
//! graph replayed, its per-node timestamps summed by node name with the layer indices
//! taken out (so `unet.down.1.res.0.conv1` and `unet.down.2.res.1.conv1` are one row),
//! with the count of dispatches each row stands for.
//! `cargo run --release -p dstyle-bench --example iteration_nodes`
//! (`DSTYLE_BENCH_ITER=SIZE,VIEWS,GAUSSIANS`, default 64,4,3000; demo model, f32;
//! `DSTYLE_BENCH_ROWS=n` rows, default 40; `DSTYLE_BENCH_SORT=count` orders the rows by
//! their dispatch count instead of their time, to find where dispatches add up);
//! `DSTYLE_BENCH_AROUND=text` also lists the nodes in recorded order around the slowest
//! whose name contains `text`; `DSTYLE_BENCH_MATCH=text` lists every node whose name
//! contains `text`, unfolded.
use dstyle_bench::device;
use dstyle_vk::bench::iteration::{build, Model, Spec};
use std::collections::HashMap;

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    let arg = std::env::var("DSTYLE_BENCH_ITER").unwrap_or_else(|_| "64,4,3000".into());
    let v: Vec<usize> = arg.split(',').map(|s| s.trim().parse().expect("a number")).collect();
    let spec = Spec { size: v[0], views: v[1], gaussians: v[2], model: Model::Demo, f16: false, warmup: 1, iters: 2, peer_dir: None };
    let (st, model, _sd) = build(&dev, &spec).unwrap();
    st.wait(st.submit().unwrap()).unwrap();
    st.wait(st.submit().unwrap()).unwrap();
    let p = st.exec().profile().unwrap();
    let total = p.total_ms();
    let mut rows: HashMap<String, (f64, usize)> = HashMap::new();
    for n in &p.nodes {
        let key: String =
            n.name.split('.').map(|s| if s.chars().all(|c| c.is_ascii_digit()) { "#" } else { s }).collect::<Vec<_>>().join(".");
        let e = rows.entry(key).or_default();
        e.0 += n.ms;
        e.1 += 1;
    }
    let mut rows: Vec<_> = rows.into_iter().collect();
    if std::env::var("DSTYLE_BENCH_SORT").is_ok_and(|v| v == "count") {
        rows.sort_by(|a, b| b.1 .1.cmp(&a.1 .1).then(b.1 .0.total_cmp(&a.1 .0)));
    } else {
        rows.sort_by(|a, b| b.1 .0.total_cmp(&a.1 .0));
    }
    println!("{model}, {}², N = {}, {} Gaussians: {total:.1} ms in {} dispatches", spec.size, spec.views, spec.gaussians, p.nodes.len());
    for (lo, hi) in [(0.0, 0.1), (0.1, 0.5), (0.5, 2.0), (2.0, 10.0), (10.0, 1e9)] {
        let sel: Vec<f64> = p.nodes.iter().map(|n| n.ms).filter(|&m| m >= lo && m < hi).collect();
        println!("nodes of {lo}..{hi} ms: {} of them, {:.1} ms", sel.len(), sel.iter().sum::<f64>());
    }
    // DSTYLE_BENCH_AROUND=text: the nodes in recorded order around the slowest node whose
    // name contains `text` (what ran just before and after it).
    if let Ok(pat) = std::env::var("DSTYLE_BENCH_AROUND") {
        let slowest = p.nodes.iter().enumerate().filter(|(_, n)| n.name.contains(&pat)).max_by(|a, b| a.1.ms.total_cmp(&b.1.ms));
        if let Some((i, _)) = slowest {
            for n in &p.nodes[i.saturating_sub(6)..(i + 4).min(p.nodes.len())] {
                println!("  {:>9.1} µs  {}", 1e3 * n.ms, n.name);
            }
        }
    }
    // DSTYLE_BENCH_MATCH=text: every node whose name contains `text`, unfolded, in order.
    if let Ok(pat) = std::env::var("DSTYLE_BENCH_MATCH") {
        for n in p.nodes.iter().filter(|n| n.name.contains(&pat)) {
            println!("  {:>9.1} µs  {}", 1e3 * n.ms, n.name);
        }
    }
    let top = std::env::var("DSTYLE_BENCH_ROWS").ok().and_then(|v| v.parse().ok()).unwrap_or(40);
    for (name, (ms, count)) in rows.iter().take(top) {
        println!("{ms:>9.2} ms {:>5.1}% {count:>5}× {:>7.1} µs each  {name}", 100.0 * ms / total, 1e3 * ms / *count as f64);
    }
}
