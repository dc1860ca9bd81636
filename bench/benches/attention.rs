//! Flash attention forward and backward (4,096 queries × 4,096 keys × 8 heads × 40, the
//! SD1.5 64² self-attention of one view) on the current device, next to PyTorch's
//! `scaled_dot_product_attention` on the CPU (forward, and its backward via autograd) for
//! the same shapes in the same run.
//!
//! Then the fused geometry-guided attention (docs/method.md §5, [`Keys::Guided`]) next to its
//! materialised equivalent, both forward and backward in the same run (see [`gga`]).
//!
//! `cargo bench -p dstyle-bench --bench attention` (DSTYLE_PYTHON picks the interpreter)
//! runs both parts with their default shapes. Extra arguments `B H NQ NK D` run only the
//! plain part at that shape; `gga [N RES D HEADS]` only the GGA part (default: N = 4 at
//! 32² and 64² tokens, head dims 40 and 80, 1 head).
use dstyle_bench::{device, peer, peer_value};
use dstyle_engine::{DType, Device, Exec, Graph, Tensor};
use dstyle_kernels::core::{copy_strided, fill, Strided4};
use dstyle_kernels::nn::attention::{Attention, AttentionGrads, AttentionIo, Keys};
use dstyle_kernels::nn::sample::{grid_sample, grid_sample_backward};

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    println!("device: {} ({})", dev.info().name, dev.info().driver);
    let raw: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let args: Vec<usize> = raw.iter().filter_map(|a| a.parse().ok()).collect();
    if raw.first().is_some_and(|a| a == "gga") {
        let shapes = if args.len() == 4 { vec![[args[0], args[1], args[2], args[3]]] } else { gga_default_shapes() };
        gga(&dev, &shapes);
        return;
    }
    plain(&dev, &args);
    if args.len() != 5 {
        gga(&dev, &gga_default_shapes());
    }
}

fn plain(dev: &Device, args: &[usize]) {
    let dev = dev.clone();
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
        let io = AttentionIo { q: &q, k: &k, v: &v, keys: Keys::Plain { bias: None }, o: &o, lse: &lse };
        a.forward(&mut g, "attn.fwd", &io).unwrap();
        let grads = AttentionGrads { dout: &dout, delta: &delta, dq: &dq, dk: &dk, dv: &dv };
        a.backward(&mut g, "attn.bwd", &io, grads).unwrap();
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

// ---------------------------------------------------------------- geometry-guided attention

/// N = 4 views at 32² and 64² tokens, head dims 40 and 80 (SD1.5's 64² and 32² layers),
/// one head: on lavapipe (2 CPU cores) the 64² shapes take minutes per replay with the
/// SD's 8 heads, and times scale linearly with heads. `gga N RES D HEADS` for others.
fn gga_default_shapes() -> Vec<[usize; 4]> {
    vec![[4, 32, 40, 1], [4, 32, 80, 1], [4, 64, 40, 1], [4, 64, 80, 1]]
}

/// Synthetic partially overlapping views: view j is view b shifted by 0.5·(j − b) of the
/// normalised width (so 75 %, 50 %, 25 % overlap at distance 1, 2, 3) and by a third of a
/// token vertically (fractional bilinear weights); a token is visible where the shifted
/// position stays inside [−1, 1]². Returns the grid, the visibility and the bias of the
/// materialised path (0 visible, −∞ not).
fn gga_geometry(n: usize, res: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let nq = res * res;
    let c = |i: usize| 2.0 * i as f32 / (res - 1) as f32 - 1.0;
    let mut grid = vec![0.0f32; n * n * nq * 2];
    let mut vis = vec![0.0f32; n * n * nq];
    let mut bias = vec![f32::NEG_INFINITY; n * n * nq];
    for b in 0..n {
        for j in 0..n {
            for t in 0..nq {
                let gi = (b * n + j) * nq + t;
                let (mut gx, mut gy) = (c(t % res), c(t / res));
                if j != b {
                    gx += 0.5 * (j as f32 - b as f32);
                    gy += 2.0 / (3.0 * (res - 1) as f32);
                }
                let seen = j == b || (gx.abs() <= 1.0 && gy.abs() <= 1.0);
                if seen {
                    grid[2 * gi] = gx;
                    grid[2 * gi + 1] = gy;
                    vis[gi] = 1.0;
                    bias[gi] = 0.0;
                }
            }
        }
    }
    (grid, vis, bias)
}

struct GgaRun {
    fwd_ms: f64,
    bwd_ms: f64,
    peak_mib: f64,
    work_mib: f64,
}

/// Warm-up replay (pipeline JIT), then the median of `reps` replays' per-node device times
/// (`DSTYLE_BENCH_PROFILE=1` prints every replay's nodes).
fn time_gga(exec: &Exec, reps: usize, fwd: &str, bwd: &str) -> GgaRun {
    exec.run().unwrap();
    let (mut f, mut b) = (vec![], vec![]);
    for _ in 0..reps {
        exec.run().unwrap();
        let p = exec.profile().unwrap();
        f.push(p.sum_prefix(fwd));
        b.push(p.sum_prefix(bwd));
        if std::env::var_os("DSTYLE_BENCH_PROFILE").is_some() {
            println!("{p}");
        }
    }
    let m = exec.memory();
    let mib = |x: u64| x as f64 / (1u64 << 20) as f64;
    GgaRun {
        fwd_ms: dstyle_bench::median(&mut f),
        bwd_ms: dstyle_bench::median(&mut b),
        peak_mib: mib(m.peak_bytes()),
        work_mib: mib(m.arena_bytes),
    }
}

/// The fused kernels against the materialised path, forward and backward, for each
/// `[N, RES, D, HEADS]`. The materialised path builds the warped K'/V' `[N, h, N·nq, d]`
/// with existing kernels (transpose to channels-first, `grid_sample` per view pair,
/// permute to j-major keys), runs the plain flash attention over N·nq keys with a −∞
/// bias on invisible keys, and in the backward scatters dK'/dV' back with
/// `grid_sample_backward` (float atomics) and transposes. Both graphs hold the same
/// persistent inputs/outputs; their intermediates are transients, whose planned arena is
/// the "work" memory.
fn gga(dev: &Device, shapes: &[[usize; 4]]) {
    println!();
    println!("geometry-guided attention, fused kernel vs materialised warped K/V (device times, ms; memory MiB)");
    println!(
        "{:<18} {:>8} {:>10} {:>10} {:>10} {:>10} {:>9} {:>9} {:>9} {:>9}",
        "N×h×res²×d", "path", "forward", "backward", "peak MiB", "work MiB", "fwd ×", "bwd ×", "peak ×", "vis keys"
    );
    for &[n, res, d, h] in shapes {
        let a = Attention::guided(n, h, res, d);
        let nq = a.nq;
        let (grid_h, vis_h, bias_h) = gga_geometry(n, res);
        let reps = if nq >= 4096 { 1 } else { 3 };
        let t = |nm: &str, s: &[usize]| Tensor::new(dev, nm, s, DType::F32).unwrap();
        let qs = a.qshape();
        let (q, k, v, dout) = (t("q", &qs), t("k", &qs), t("v", &qs), t("dout", &qs));
        let (o, dq, dk, dv) = (t("o", &qs), t("dq", &qs), t("dk", &qs), t("dv", &qs));
        let grid = t("grid", &[n, n, res, res, 2]);
        let vis = t("vis", &[n, n, res, res]);
        grid.upload_f32(dev, &grid_h).unwrap();
        vis.upload_f32(dev, &vis_h).unwrap();
        // Random inputs (uploaded once), so that the two paths' outputs can be compared.
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        for x in [&q, &k, &v, &dout] {
            let vals: Vec<f32> = (0..x.len())
                .map(|_| {
                    seed ^= seed << 13;
                    seed ^= seed >> 7;
                    seed ^= seed << 17;
                    (seed >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
                })
                .collect();
            x.upload_f32(dev, &vals).unwrap();
        }
        let outs = || [&o, &dq, &dk, &dv].map(|x| x.download_f32(dev).unwrap());
        let tr = |nm: &str, s: &[usize]| Tensor::transient(dev, nm, s, DType::F32);

        // Fused.
        let mut g = Graph::new(dev, "bench.gga.fused");
        let (lse, delta) = (tr("lse", &a.row_shape()), tr("delta", &a.row_shape()));
        let io = AttentionIo { q: &q, k: &k, v: &v, keys: Keys::Guided { grid: &grid, visible: &vis }, o: &o, lse: &lse };
        a.forward(&mut g, "fused.fwd", &io).unwrap();
        let grads = AttentionGrads { dout: &dout, delta: &delta, dq: &dq, dk: &dk, dv: &dv };
        a.backward(&mut g, "fused.bwd", &io, grads).unwrap();
        let fused = time_gga(&g.build().unwrap(), reps, "fused.fwd", "fused.bwd");
        let fused_out = outs();

        // Materialised.
        let nk = n * nq;
        let pa = Attention::new(n, h, nq, nk, d);
        let bias = t("bias", &[n, nk]);
        bias.upload_f32(dev, &bias_h).unwrap();
        let mut g = Graph::new(dev, "bench.gga.mat");
        let hd = h * d;
        // [N, h, nq, d] <-> [N, h, d, nq] (NCHW planes of h·d channels per view).
        let to_cf = Strided4 {
            shape: [1, n * h, nq, d],
            src_stride: [0, nq * d, d, 1],
            dst_stride: [0, d * nq, 1, nq],
            src_offset: 0,
            dst_offset: 0,
        };
        let to_cl = Strided4 { src_stride: to_cf.dst_stride, dst_stride: to_cf.src_stride, ..to_cf };
        // Per reference view b: warped [j, h, d, t] <-> keys [h, j, t, d] (j-major keys).
        let to_keys = |b: usize| Strided4 {
            shape: [h, n, nq, d],
            src_stride: [d * nq, hd * nq, 1, nq],
            dst_stride: [n * nq * d, nq * d, d, 1],
            src_offset: b * n * hd * nq,
            dst_offset: b * h * nk * d,
        };
        let from_keys = |b: usize| {
            let s = to_keys(b);
            Strided4 { src_stride: s.dst_stride, dst_stride: s.src_stride, src_offset: s.dst_offset, dst_offset: s.src_offset, ..s }
        };
        let plane = |x: &Tensor, i: usize| x.view(x.name(), i * hd * nq, &[1, hd, res, res]).unwrap();
        let gview = |b: usize, j: usize| grid.view("grid", (b * n + j) * nq * 2, &[1, res, res, 2]).unwrap();
        let (kp, vp) = (tr("kp", &[n, h, nk, d]), tr("vp", &[n, h, nk, d]));
        let (lse, delta) = (tr("mlse", &pa.row_shape()), tr("mdelta", &pa.row_shape()));
        for (x, xp, nm) in [(&k, &kp, "k"), (&v, &vp, "v")] {
            let cf = tr(&format!("{nm}.cf"), &[n, h, d, nq]);
            copy_strided(&mut g, &format!("mat.fwd.{nm}.cf"), x, &cf, &to_cf).unwrap();
            let warped = tr(&format!("{nm}.warped"), &[n, n, hd, nq]);
            for b in 0..n {
                for j in 0..n {
                    grid_sample(&mut g, &format!("mat.fwd.{nm}.sample.{b}.{j}"), &plane(&cf, j), &gview(b, j), &plane(&warped, b * n + j))
                        .unwrap();
                }
                copy_strided(&mut g, &format!("mat.fwd.{nm}.keys.{b}"), &warped, xp, &to_keys(b)).unwrap();
            }
        }
        let io = AttentionIo { q: &q, k: &kp, v: &vp, keys: Keys::Plain { bias: Some(&bias) }, o: &o, lse: &lse };
        pa.forward(&mut g, "mat.fwd.attention", &io).unwrap();
        let (dkp, dvp) = (tr("dkp", &[n, h, nk, d]), tr("dvp", &[n, h, nk, d]));
        let grads = AttentionGrads { dout: &dout, delta: &delta, dq: &dq, dk: &dkp, dv: &dvp };
        pa.backward(&mut g, "mat.bwd.attention", &io, grads).unwrap();
        for (dxp, dx, nm) in [(&dkp, &dk, "dk"), (&dvp, &dv, "dv")] {
            let warped = tr(&format!("{nm}.warped"), &[n, n, hd, nq]);
            let cf = tr(&format!("{nm}.cf"), &[n, h, d, nq]);
            for b in 0..n {
                copy_strided(&mut g, &format!("mat.bwd.{nm}.unkeys.{b}"), dxp, &warped, &from_keys(b)).unwrap();
                for j in 0..n {
                    let name = format!("mat.bwd.{nm}.scatter.{b}.{j}");
                    grid_sample_backward(&mut g, &name, &plane(&warped, b * n + j), &gview(b, j), &plane(&cf, j), b > 0).unwrap();
                }
            }
            copy_strided(&mut g, &format!("mat.bwd.{nm}.cl"), &cf, dx, &to_cl).unwrap();
        }
        let mat = time_gga(&g.build().unwrap(), reps, "mat.fwd", "mat.bwd");
        let mat_out = outs();
        let nmse: Vec<String> = fused_out
            .iter()
            .zip(&mat_out)
            .map(|(f, m)| {
                let num: f64 = f.iter().zip(m).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum();
                let den: f64 = m.iter().map(|&y| (y as f64).powi(2)).sum();
                format!("{:.1e}", num / den.max(1e-30))
            })
            .collect();

        let visible = vis_h.iter().filter(|&&x| x > 0.5).count() as f64 / vis_h.len() as f64;
        let shape = format!("{n}×{h}×{res}²×{d}");
        for (path, r) in [("fused", &fused), ("mat.", &mat)] {
            let ratio = |x: f64, y: f64| if path == "fused" { format!("{:.2}", x / y) } else { "1".into() };
            println!(
                "{:<18} {:>8} {:>10.1} {:>10.1} {:>10.1} {:>10.2} {:>9} {:>9} {:>9} {:>8.0}%",
                shape,
                path,
                r.fwd_ms,
                r.bwd_ms,
                r.peak_mib,
                r.work_mib,
                ratio(r.fwd_ms, mat.fwd_ms),
                ratio(r.bwd_ms, mat.bwd_ms),
                ratio(r.peak_mib, mat.peak_mib),
                100.0 * visible
            );
        }
        println!("{:<18} fused vs materialised NMSE: O {}, dQ {}, dK {}, dV {}", "", nmse[0], nmse[1], nmse[2], nmse[3]);
    }
    println!("(× = fused / materialised; work = planned transient arena; vis keys = visible share of the N·nq keys of a view)");
}
