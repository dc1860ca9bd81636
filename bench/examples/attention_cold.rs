//! The cold cost (graph build + first replay, lavapipe's JIT included) and the warm time of
//! the attention forward + backward per kernel tier, plain or geometry-guided keys, at one
//! head dim: what a first run pays for each tier's attention kernels.
//! `cargo run -p dstyle-bench --example attention_cold --release`; run it with
//! `MESA_SHADER_CACHE_DISABLE=true` for a cold driver cache.
//! `DSTYLE_ATTN=guided|plain`, `DSTYLE_ATTN_D=80` (head dim), `DSTYLE_ATTN_RES=16` (guided:
//! tokens per side; plain: tokens = res²), `DSTYLE_ATTN_VIEWS=4`,
//! `DSTYLE_ATTN_TIERS=portable,tiled`, `DSTYLE_ATTN_FWD_ONLY=1` (the forward alone).
use dstyle_bench::device;
use dstyle_engine::{DType, Graph, KernelTier, Tensor};
use dstyle_kernels::core::fill;
use dstyle_kernels::nn::attention::{Attention, AttentionGrads, AttentionIo, Keys};
use std::time::Instant;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.trim().parse().ok()).unwrap_or(default)
}

fn main() {
    let dev = device();
    let guided = std::env::var("DSTYLE_ATTN").map_or(true, |v| v != "plain");
    let (d, res, views) = (env("DSTYLE_ATTN_D", 80), env("DSTYLE_ATTN_RES", 16), env("DSTYLE_ATTN_VIEWS", 4));
    let tiers = std::env::var("DSTYLE_ATTN_TIERS").unwrap_or_else(|_| "portable,tiled".into());
    let heads = 2;
    let att = if guided { Attention::guided(views, heads, res, d) } else { Attention::new(views, heads, res * res, res * res, d) };
    let sh = att.qshape();
    let t = |name: &str, s: &[usize]| Tensor::new(&dev, name, s, DType::F32).unwrap();
    let (q, k, v, dout) = (t("q", &sh), t("k", &sh), t("v", &sh), t("dout", &sh));
    let (o, dq, dk, dv) = (t("o", &sh), t("dq", &sh), t("dk", &sh), t("dv", &sh));
    let (lse, delta) = (t("lse", &att.row_shape()), t("delta", &att.row_shape()));
    let grid = t("grid", &[views, views, res, res, 2]);
    let vis = t("visible", &[views, views, res, res]);
    println!(
        "{} attention, {views} × {heads} heads × {} queries × d {d}, subgroup {}",
        if guided { "guided" } else { "plain" },
        res * res,
        dev.info().subgroup_size
    );
    for tier in tiers.split(',') {
        let tier: KernelTier = tier.trim().parse().expect("a tier: portable, tiled or coopmat");
        let mut g = Graph::new(&dev, "attn");
        for (i, x) in [&q, &k, &v, &dout].into_iter().enumerate() {
            fill(&mut g, &format!("fill{i}"), x, 0.01 * (i + 1) as f32).unwrap();
        }
        fill(&mut g, "fill.grid", &grid, 0.25).unwrap();
        fill(&mut g, "fill.vis", &vis, 1.0).unwrap();
        let keys = if guided { Keys::Guided { grid: &grid, visible: &vis } } else { Keys::Plain { bias: None } };
        let io = AttentionIo { q: &q, k: &k, v: &v, keys, o: &o, lse: &lse };
        let t0 = Instant::now();
        att.forward_tier(&mut g, "fwd", &io, tier).unwrap();
        let grads = AttentionGrads { dout: &dout, delta: &delta, dq: &dq, dk: &dk, dv: &dv };
        if std::env::var("DSTYLE_ATTN_FWD_ONLY").map_or(true, |v| v != "1") {
            att.backward_tier(&mut g, "bwd", &io, grads, tier).unwrap();
        }
        let exec = g.build().unwrap();
        exec.run().unwrap();
        let cold = t0.elapsed().as_secs_f64();
        let mut warm = vec![];
        for _ in 0..3 {
            let w = Instant::now();
            exec.run().unwrap();
            warm.push(w.elapsed().as_secs_f64() * 1e3);
        }
        warm.sort_by(f64::total_cmp);
        println!("{tier:>9}: cold (build + first replay) {cold:8.2} s, warm {:9.2} ms (median of 3)", warm[1]);
    }
}
