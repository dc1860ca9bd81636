//! Geometry-guided flash attention (`dstyle_kernels::nn::attention`, guided keys,
//! docs/method.md §5), forward
//! and backward, against an explicit materialised CPU reference written from the math in
//! f64 (warped K'/V' built by bilinear sampling, masked softmax, the gradient of every
//! warped key scattered back through the bilinear weights), against the plain flash
//! attention where no other view is visible, and against finite differences.
// The references index rows and head_dim elements explicitly, as the formulas do.
#![allow(clippy::needless_range_loop)]
mod attention_common;
use attention_common::{
    bare, check_gpu_finite_differences, check_gpu_finite_differences_in, check_lse, check_lse_tol, lse_tol, res_of, run_gpu, run_gpu_in,
    run_gpu_nodes, run_gpu_path, sampled_keys_expected, GpuOut, HostIo, HostKeys,
};
use dstyle_engine::{DType, Graph, KernelTier};
use dstyle_kernels::nn::attention::{Attention, AttentionGrads, AttentionIo, AttentionPath, Keys};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, round_f16, Rng};

// ---------------------------------------------------------------- CPU reference (f64)

/// The inputs of one case: Q, K, V, dO `[N, h, nq, d]`, grid `[N, N, res, res, 2]`,
/// visibility `[N, N, res, res]`.
#[derive(Clone)]
struct Inputs {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    dout: Vec<f32>,
    grid: Vec<f32>,
    vis: Vec<f32>,
}

/// The 4 bilinear taps (token of the source view, weight) of key (j, t) of view b, or
/// `None` where it is masked. The own view is token t itself, always visible.
fn taps(a: &Attention, x: &Inputs, b: usize, j: usize, t: usize) -> Option<[(usize, f64); 4]> {
    if j == b {
        return Some([(t, 1.0), (t, 0.0), (t, 0.0), (t, 0.0)]);
    }
    let (n, res) = (a.batch, res_of(a));
    let gi = (b * n + j) * res * res + t;
    if x.vis[gi] <= 0.5 {
        return None;
    }
    let rm1 = (res - 1) as f64;
    let coord = |g: f32| ((g as f64 + 1.0) * 0.5 * rm1).clamp(0.0, rm1);
    let (sx, sy) = (coord(x.grid[2 * gi]), coord(x.grid[2 * gi + 1]));
    let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(res - 1), (y0 + 1).min(res - 1));
    let (lx, ly) = (sx - x0 as f64, sy - y0 as f64);
    Some([
        (y0 * res + x0, (1.0 - lx) * (1.0 - ly)),
        (y0 * res + x1, lx * (1.0 - ly)),
        (y1 * res + x0, (1.0 - lx) * ly),
        (y1 * res + x1, lx * ly),
    ])
}

/// Row `tok` of view `view`, head `h` of a `[N, heads, nq, d]` tensor.
fn row<'a>(a: &Attention, t: &'a [f32], view: usize, h: usize, tok: usize) -> &'a [f32] {
    let d = a.head_dim;
    &t[((view * a.heads + h) * a.nq + tok) * d..][..d]
}

/// The materialised keys of view b, head h: K' and V' `[N·nq][d]` and the taps of each
/// key (`None`: masked).
struct Warped {
    k: Vec<Vec<f64>>,
    v: Vec<Vec<f64>>,
    taps: Vec<Option<[(usize, f64); 4]>>,
}

fn warp(a: &Attention, x: &Inputs, b: usize, h: usize) -> Warped {
    let (d, nq) = (a.head_dim, a.nq);
    let mut w = Warped { k: vec![], v: vec![], taps: vec![] };
    for j in 0..a.batch {
        for t in 0..nq {
            let tp = taps(a, x, b, j, t);
            let mut kr = vec![0.0; d];
            let mut vr = vec![0.0; d];
            for &(tok, wt) in tp.iter().flatten() {
                for e in 0..d {
                    kr[e] += wt * row(a, &x.k, j, h, tok)[e] as f64;
                    vr[e] += wt * row(a, &x.v, j, h, tok)[e] as f64;
                }
            }
            w.k.push(kr);
            w.v.push(vr);
            w.taps.push(tp);
        }
    }
    w
}

/// Row i of P over the warped keys (0 where masked) and its logsumexp.
fn probs(a: &Attention, x: &Inputs, w: &Warped, b: usize, h: usize, i: usize) -> (Vec<f64>, f64) {
    let qr = row(a, &x.q, b, h, i);
    let s: Vec<Option<f64>> =
        (0..a.nk).map(|kj| w.taps[kj].map(|_| a.scale as f64 * qr.iter().zip(&w.k[kj]).map(|(&q, k)| q as f64 * k).sum::<f64>())).collect();
    let m = s.iter().flatten().fold(f64::NEG_INFINITY, |m, &v| m.max(v));
    let l: f64 = s.iter().flatten().map(|v| (v - m).exp()).sum();
    let lse = m + l.ln();
    (s.iter().map(|v| v.map_or(0.0, |v| (v - lse).exp())).collect(), lse)
}

struct Reference {
    o: Vec<f64>,
    lse: Vec<f64>,
    dq: Vec<f64>,
    dk: Vec<f64>,
    dv: Vec<f64>,
}

/// O, LSE and the gradients of L = Σ O ∘ dO, from the definitions.
fn reference(a: &Attention, x: &Inputs) -> Reference {
    let (d, nq) = (a.head_dim, a.nq);
    let len = x.q.len();
    let mut r = Reference { o: vec![0.0; len], lse: vec![0.0; len / d], dq: vec![0.0; len], dk: vec![0.0; len], dv: vec![0.0; len] };
    let sc = a.scale as f64;
    for b in 0..a.batch {
        for h in 0..a.heads {
            let w = warp(a, x, b, h);
            let mut dkw = vec![vec![0.0; d]; a.nk];
            let mut dvw = vec![vec![0.0; d]; a.nk];
            for i in 0..nq {
                let ri = (b * a.heads + h) * nq + i;
                let (p, lse) = probs(a, x, &w, b, h, i);
                r.lse[ri] = lse;
                let dor = row(a, &x.dout, b, h, i);
                let qr = row(a, &x.q, b, h, i);
                let dp: Vec<f64> = w.v.iter().map(|vr| vr.iter().zip(dor).map(|(v, &g)| v * g as f64).sum()).collect();
                let delta: f64 = p.iter().zip(&dp).map(|(p, dp)| p * dp).sum();
                for kj in 0..a.nk {
                    if p[kj] == 0.0 {
                        continue;
                    }
                    let ds = p[kj] * (dp[kj] - delta);
                    for e in 0..d {
                        r.o[ri * d + e] += p[kj] * w.v[kj][e];
                        r.dq[ri * d + e] += sc * ds * w.k[kj][e];
                        dkw[kj][e] += sc * ds * qr[e] as f64;
                        dvw[kj][e] += p[kj] * dor[e] as f64;
                    }
                }
            }
            // Scatter the warped keys' gradients into their source views' tokens.
            for kj in 0..a.nk {
                let j = kj / nq;
                for &(tok, wt) in w.taps[kj].iter().flatten() {
                    let base = ((j * a.heads + h) * nq + tok) * d;
                    for e in 0..d {
                        r.dk[base + e] += wt * dkw[kj][e];
                        r.dv[base + e] += wt * dvw[kj][e];
                    }
                }
            }
        }
    }
    r
}

// ---------------------------------------------------------------- inputs

/// The identity grid entry of token t (what the producer writes for grid[b][b]).
fn identity(res: usize, t: usize) -> [f32; 2] {
    let c = |i: usize| if res > 1 { 2.0 * i as f32 / (res - 1) as f32 - 1.0 } else { 0.0 };
    [c(t % res), c(t / res)]
}

#[derive(Clone, Copy, Debug)]
enum Geometry {
    /// Every other view invisible; the grid there holds NaN (it must never be read).
    Disjoint,
    /// Every view visible everywhere, uniform random fractional grids.
    AllVisible,
    /// Random visibility (p = 0.6) on random grids, and the first `res` pixels of every
    /// view b invisible in every other view (only the key (b, p) remains there).
    Partial,
    /// Visible grids within 0.03 of the border, exact ±1 and corners among them.
    Border,
}

fn inputs(a: &Attention, geom: Geometry, seed: u64) -> Inputs {
    let mut r = Rng::new(seed);
    let len = a.batch * a.heads * a.nq * a.head_dim;
    let mut n = |len: usize| (0..len).map(|_| r.normal()).collect::<Vec<f32>>();
    let (q, k, v, dout) = (n(len), n(len), n(len), n(len));
    let (nv, nq) = (a.batch, a.nq);
    let mut grid = vec![0.0f32; nv * nv * nq * 2];
    let mut vis = vec![0.0f32; nv * nv * nq];
    for b in 0..nv {
        for j in 0..nv {
            for t in 0..nq {
                let gi = (b * nv + j) * nq + t;
                let (g, seen) = if b == j {
                    (identity(res_of(a), t), true)
                } else {
                    match geom {
                        Geometry::Disjoint => ([f32::NAN, f32::NAN], false),
                        Geometry::AllVisible => ([r.uniform(-1.0, 1.0), r.uniform(-1.0, 1.0)], true),
                        Geometry::Partial => {
                            let g = [r.uniform(-1.0, 1.0), r.uniform(-1.0, 1.0)];
                            (g, t >= res_of(a) && r.uniform(0.0, 1.0) < 0.6)
                        }
                        Geometry::Border => {
                            let mut edge = || match r.next_u64() % 4 {
                                0 => 1.0,
                                1 => -1.0,
                                2 => 1.0 - r.uniform(0.0, 0.03),
                                _ => -1.0 + r.uniform(0.0, 0.03),
                            };
                            let (e, f) = (edge(), edge());
                            let g = match t % 3 {
                                0 => [e, f],                    // corner region
                                1 => [e, r.uniform(-1.0, 1.0)], // left / right edge
                                _ => [r.uniform(-1.0, 1.0), f], // top / bottom edge
                            };
                            (g, true)
                        }
                    }
                };
                grid[2 * gi] = g[0];
                grid[2 * gi + 1] = g[1];
                vis[gi] = if seen { 1.0 } else { 0.0 };
            }
        }
    }
    Inputs { q, k, v, dout, grid, vis }
}

// ---------------------------------------------------------------- GPU runs

impl Inputs {
    fn io(&self) -> HostIo<'_> {
        HostIo { q: &self.q, k: &self.k, v: &self.v, dout: &self.dout, keys: HostKeys::Guided { grid: &self.grid, vis: &self.vis } }
    }
}

/// Guided forward and backward in one graph in a kernel tier, every output guarded and
/// poisoned (dK and dV too: the op must zero its accumulators itself).
fn run_gga_in(a: &Attention, x: &Inputs, name: &str, tier: KernelTier) -> GpuOut {
    run_gpu_in(a, DType::F32, &x.io(), name, Some(tier))
}

/// f16 storage: Q, K, V, dO rounded to f16 on the host (what the f16 tensors hold, so the
/// reference sees the GPU's inputs), the guided forward and backward in f16.
fn run_gga_f16(a: &Attention, x: &Inputs, name: &str, tier: KernelTier) -> (Inputs, GpuOut) {
    let r = Inputs { q: round_f16(&x.q), k: round_f16(&x.k), v: round_f16(&x.v), dout: round_f16(&x.dout), ..x.clone() };
    let got = run_gpu_in(a, DType::F16, &r.io(), name, Some(tier));
    (r, got)
}

/// The plain flash attention with batch = N on the same Q, K, V (each view attends to
/// its own tokens only).
fn run_plain(a: &Attention, x: &Inputs, name: &str) -> GpuOut {
    let pa = Attention::new(a.batch, a.heads, a.nq, a.nq, a.head_dim);
    let io = HostIo { keys: HostKeys::Plain(None), ..x.io() };
    run_gpu(&pa, DType::F32, &io, name)
}

/// NMSE tolerance against the f64 reference. The GPU sums in f32 in another order (online
/// softmax, fma, the 4-tap blend, atomics in any order for dK/dV), each output carrying a
/// relative error of a few 1e-7 → NMSE ≲ 1e-12; 1e-9 leaves room for the long reductions
/// of the backward without hiding a wrong term, tap or weight (NMSE ≳ 1e-4).
const TOL: f64 = 1e-9;

fn check_case(a: Attention, geom: Geometry, seed: u64) -> (Inputs, GpuOut) {
    check_case_in(a, geom, seed, device().kernel_tier())
}

/// [`check_case`] in a kernel tier. The coopmat tier multiplies f16-rounded operands with
/// f32 accumulation (relative errors ~1e-3, NMSE ≈ 1e-7 .. 1e-6): tolerance 2e-5, still
/// well under a wrong tap or weight (NMSE ≳ 1e-4).
fn check_case_in(a: Attention, geom: Geometry, seed: u64, tier: KernelTier) -> (Inputs, GpuOut) {
    let case = format!("{a:?} {geom:?} {tier}");
    let x = inputs(&a, geom, seed);
    let got = run_gga_in(&a, &x, &format!("gga.case{seed}"), tier);
    let want = reference(&a, &x);
    let t = if tier == KernelTier::Coopmat { 2e-5 } else { TOL };
    assert_nmse(&format!("{case}: O"), &got.o, &want.o, t);
    check_lse_tol(&case, &got.lse, &want.lse, lse_tol(tier));
    assert_nmse(&format!("{case}: dQ"), &got.dq, &want.dq, t);
    assert_nmse(&format!("{case}: dK"), &got.dk, &want.dk, t);
    assert_nmse(&format!("{case}: dV"), &got.dv, &want.dv, t);
    (x, got)
}

/// Same computation, same f32 arithmetic up to the key-tile order and the ×1 / ×0 of the
/// own view's taps: the two kernels agree to a few ulps (NMSE ≲ 1e-13).
fn check_equals_plain(case: &str, a: &Attention, x: &Inputs, got: &GpuOut, seed: u64) {
    let plain = run_plain(a, x, &format!("gga.plain{seed}"));
    let t = 1e-11;
    assert_nmse(&format!("{case} vs plain: O"), &got.o, &plain.o.iter().map(|&v| v as f64).collect::<Vec<_>>(), t);
    check_lse(&format!("{case} vs plain"), &got.lse, &plain.lse.iter().map(|&v| v as f64).collect::<Vec<_>>());
    for (what, g, p) in [("dQ", &got.dq, &plain.dq), ("dK", &got.dk, &plain.dk), ("dV", &got.dv, &plain.dv)] {
        assert_nmse(&format!("{case} vs plain: {what}"), g, &p.iter().map(|&v| v as f64).collect::<Vec<_>>(), t);
    }
}

// ---------------------------------------------------------------- tests

/// Views that do not overlap at all (every other view invisible, NaN grids there): each
/// view attends to its own tokens only, which is the plain attention with batch = N.
/// res 5 gives 25 tokens per view, so key tiles of 8 straddle two views.
#[test]
fn disjoint_views_match_the_reference_and_plain_attention() {
    for (a, seed) in [(Attention::guided(3, 2, 4, 8), 1), (Attention::guided(2, 2, 5, 12), 2)] {
        let (x, got) = check_case(a, Geometry::Disjoint, seed);
        check_equals_plain(&format!("{a:?} disjoint"), &a, &x, &got, seed);
    }
    assert_no_validation_errors();
}

/// One view: the keys are the view's own tokens, the plain self-attention.
#[test]
fn one_view_matches_plain_attention() {
    for (a, seed) in [(Attention::guided(1, 2, 6, 12), 11), (Attention::guided(1, 3, 3, 8), 12)] {
        let (x, got) = check_case(a, Geometry::AllVisible, seed);
        check_equals_plain(&format!("{a:?} one view"), &a, &x, &got, seed);
    }
    assert_no_validation_errors();
}

/// Fully overlapping views: every key of every view visible at random fractional grid
/// positions (4 taps each, dK/dV gathered from every reference view by atomics).
#[test]
fn fully_overlapping_views_with_fractional_grids() {
    check_case(Attention::guided(4, 2, 4, 8), Geometry::AllVisible, 21);
    check_case(Attention::guided(2, 1, 5, 12), Geometry::AllVisible, 22);
    assert_no_validation_errors();
}

/// Random visibility, and key tokens (the first row of every view) whose other sources
/// are all invisible: only the own view's key survives at those pixels.
#[test]
fn partial_visibility_and_tokens_seen_by_no_other_view() {
    check_case(Attention::guided(3, 2, 5, 8), Geometry::Partial, 31);
    check_case(Attention::guided(4, 1, 4, 12), Geometry::Partial, 32);
    assert_no_validation_errors();
}

/// Visible grid positions within 0.03 of the border, exact ±1 and corners (x1 / y1
/// clamped to the last token, zero-weight taps).
#[test]
fn grids_near_the_borders() {
    check_case(Attention::guided(4, 1, 4, 12), Geometry::Border, 41);
    check_case(Attention::guided(3, 2, 7, 8), Geometry::Border, 42);
    assert_no_validation_errors();
}

/// The f64 reference backward agrees with central differences of the f64 reference
/// forward for every input element of a tiny case (so the reference, scatter included,
/// is right).
#[test]
fn reference_backward_matches_finite_differences() {
    let a = Attention::guided(2, 1, 3, 3);
    let x = inputs(&a, Geometry::Partial, 51);
    let want = reference(&a, &x);
    let loss = |y: &Inputs| -> f64 { reference(&a, y).o.iter().zip(&x.dout).map(|(o, &w)| o * w as f64).sum() };
    let h = 1e-3f32;
    for (ti, g) in [&want.dq, &want.dk, &want.dv].into_iter().enumerate() {
        for e in 0..g.len() {
            let bump = |delta: f32| {
                let mut y = x.clone();
                [&mut y.q, &mut y.k, &mut y.v][ti][e] += delta;
                loss(&y)
            };
            let fd = (bump(h) - bump(-h)) / (2.0 * h as f64);
            assert!((fd - g[e]).abs() <= 1e-4 + 1e-3 * g[e].abs(), "tensor {ti} element {e}: fd {fd} vs {}", g[e]);
        }
    }
}

/// The GPU backward agrees with central differences of the GPU forward (L = Σ O ∘ dO,
/// attention_common) on fractional grids seen by every view.
#[test]
fn gpu_backward_matches_finite_differences_of_the_gpu_forward() {
    let a = Attention::guided(3, 1, 3, 8);
    let x = inputs(&a, Geometry::AllVisible, 61);
    check_gpu_finite_differences(&a, &x.io(), "gga.fd");
    assert_no_validation_errors();
}

/// Shape and dtype errors name the tensor and both shapes; nothing is recorded.
#[test]
fn wrong_shapes_and_dtypes_are_errors_naming_the_tensor() {
    let dev = device();
    let a = Attention::guided(2, 2, 3, 8);
    let t = bare;
    let qs = a.qshape();
    let (q, k, v, o) = (t("err.q", &qs, DType::F32), t("err.k", &qs, DType::F32), t("err.v", &qs, DType::F32), t("err.o", &qs, DType::F32));
    let lse = t("err.lse", &a.row_shape(), DType::F32);
    let grid = t("err.grid", &[2, 2, 3, 3, 2], DType::F32);
    let vis = t("err.vis", &[2, 2, 3, 3], DType::F32);
    let io = AttentionIo { q: &q, k: &k, v: &v, keys: Keys::Guided { grid: &grid, visible: &vis }, o: &o, lse: &lse };
    let mut g = Graph::new(dev, "gga.errors");
    let err = |g: &mut Graph, io: AttentionIo<'_>| a.forward(g, "n", &io).unwrap_err().to_string();
    let bad_grid = t("err.grid2", &[2, 2, 3, 3], DType::F32);
    let e = err(&mut g, AttentionIo { keys: Keys::Guided { grid: &bad_grid, visible: &vis }, ..io });
    assert!(e.contains("err.grid2") && e.contains("[2, 2, 3, 3, 2]") && e.contains("[2, 2, 3, 3]"), "{e}");
    let bad_vis = t("err.vis2", &[2, 3, 3], DType::F32);
    let e = err(&mut g, AttentionIo { keys: Keys::Guided { grid: &grid, visible: &bad_vis }, ..io });
    assert!(e.contains("err.vis2"), "{e}");
    let k16 = t("err.k16", &qs, DType::F16);
    let e = err(&mut g, AttentionIo { k: &k16, ..io });
    assert!(e.contains("err.k16") && e.contains("differs"), "{e}");
    let v_bad = t("err.v2", &[2, 2, 8, 8], DType::F32);
    let e = err(&mut g, AttentionIo { v: &v_bad, ..io });
    assert!(e.contains("err.v2") && e.contains("[2, 2, 9, 8]"), "{e}");
    let lse_bad = t("err.lse2", &[2, 2, 8], DType::F32);
    let e = err(&mut g, AttentionIo { lse: &lse_bad, ..io });
    assert!(e.contains("err.lse2"), "{e}");
    // No causal mode, and a token count that is not a square, are errors too.
    let e = a.causal(true).forward(&mut g, "n", &io).unwrap_err().to_string();
    assert!(e.contains("causal"), "{e}");
    let e = Attention { nq: 8, nk: 16, ..a }.forward(&mut g, "n", &io).unwrap_err().to_string();
    assert!(e.contains("err.q") && e.contains("square"), "{e}");
    let delta = t("err.delta", &a.row_shape(), DType::F32);
    let dk_bad = t("err.dk", &[2, 2, 18, 8], DType::F32);
    let grads = AttentionGrads { dout: &o, delta: &delta, dq: &q, dk: &dk_bad, dv: &v };
    let e = a.backward(&mut g, "n", &io, grads).unwrap_err().to_string();
    assert!(e.contains("err.dk") && e.contains("[2, 2, 18, 8]"), "{e}");
    assert!(g.is_empty(), "failed ops add no node");
    assert_no_validation_errors();
}

/// SD1.5's head dimension 40 (its 64² level) with the 4 queries per lane its path
/// selects, partial visibility against the reference.
#[test]
fn sd_head_dim_40() {
    check_case(Attention::guided(3, 1, 4, 40), Geometry::Partial, 51);
    assert_no_validation_errors();
}

/// SD1.5's head dimension 160 (its 16² and 8² levels; the `rolled` kernels, see
/// `rolled_policy`): partial visibility against the reference.
#[test]
fn sd_head_dim_160() {
    check_case(Attention::guided(2, 1, 3, 160), Geometry::Partial, 53);
    assert_no_validation_errors();
}

/// On CPU devices the guided keys run materialised (sampled K', V' and a mask bias,
/// the plain pair kernels, then the bilinear scatter of dK', dV'); elsewhere, and with
/// the CPU forms off, the fused kernels sample inside every key tile. Both against the
/// reference on partial, border and disjoint geometry (head dims 8 and 12, tiles that
/// straddle views), and the nodes of each graph show which form ran.
#[test]
fn materialised_and_fused_guided_keys_match_the_reference() {
    let fused = AttentionPath { pairs: false, ..AttentionPath::for_device(device()) };
    for (a, geom, seed) in [
        (Attention::guided(3, 2, 5, 8), Geometry::Partial, 31),
        (Attention::guided(4, 1, 4, 12), Geometry::Border, 41),
        (Attention::guided(2, 2, 5, 12), Geometry::Disjoint, 2),
    ] {
        let case = format!("{a:?} {geom:?}");
        let x = inputs(&a, geom, seed);
        let want = reference(&a, &x);
        let (mat, mat_nodes) = run_gpu_nodes(&a, DType::F32, &x.io(), &format!("gga.mat{seed}"));
        let (fus, fus_nodes) = run_gpu_path(&a, DType::F32, &x.io(), &format!("gga.fused{seed}"), fused);
        let sampled =
            |nodes: &[String]| nodes.iter().any(|n| n.ends_with(".fwd.keys")) && nodes.iter().any(|n| n.ends_with(".bwd.scatter"));
        assert_eq!(sampled(&mat_nodes), sampled_keys_expected(), "{case}: materialised keys where the device takes them: {mat_nodes:?}");
        assert!(!sampled(&fus_nodes), "{case}: the fused kernels without the CPU forms: {fus_nodes:?}");
        for (form, got) in [("materialised", &mat), ("fused", &fus)] {
            assert_nmse(&format!("{case} {form}: O"), &got.o, &want.o, TOL);
            check_lse(&format!("{case} {form}"), &got.lse, &want.lse);
            assert_nmse(&format!("{case} {form}: dQ"), &got.dq, &want.dq, TOL);
            assert_nmse(&format!("{case} {form}: dK"), &got.dk, &want.dk, TOL);
            assert_nmse(&format!("{case} {form}: dV"), &got.dv, &want.dv, TOL);
        }
    }
    assert_no_validation_errors();
}

/// SD1.5's head dimension 80 (TQ 2): disjoint views against the plain attention and the
/// reference. Heavy on lavapipe: the unrolled guided head-dim-80 pipelines take minutes of
/// cold JIT (the guided dQ at head dim 40 alone took 233 s on the loaded 2-core machine);
/// run with `--ignored` or `DSTYLE_HEAVY=1 scripts/test.sh`. The plain head-dim-80
/// kernels are in the default suite (tests/tests/attention.rs), and so are the guided
/// tiers at 80 (`tiers_match_the_reference` below).
#[test]
#[ignore]
fn sd_head_dim_80() {
    let a = Attention::guided(2, 1, 3, 80);
    let (x, got) = check_case(a, Geometry::Disjoint, 52);
    check_equals_plain("disjoint d80", &a, &x, &got, 52);
    assert_no_validation_errors();
}

/// The `tiled` and `coopmat` tiers of the guided keys (coopmat emulated on lavapipe)
/// against the reference: disjoint, partial and border geometry, 9- and 25-token views
/// whose key tiles of 32 straddle views, head dims 12 and SD1.5's 40, 80 and 160 (the
/// guided dK/dV scatter split over head-dim chunks).
#[test]
fn tiers_match_the_reference() {
    for tier in [KernelTier::Tiled, KernelTier::Coopmat] {
        check_case_in(Attention::guided(2, 2, 5, 12), Geometry::Disjoint, 2, tier);
        check_case_in(Attention::guided(3, 1, 4, 40), Geometry::Partial, 51, tier);
        check_case_in(Attention::guided(2, 1, 3, 80), Geometry::Border, 52, tier);
        check_case_in(Attention::guided(2, 1, 3, 160), Geometry::Partial, 53, tier);
    }
    assert_no_validation_errors();
}

/// f16 storage (the `guided_f16` variants) against the f64 reference on the same
/// f16-rounded inputs, in every tier (coopmat emulated on lavapipe): head dim 8 with
/// partial visibility, SD1.5's 160 with border grids (both the portable tier's `rolled`
/// kernels; the tile kernels split 160 into head-dim chunks). The outputs are stored
/// in f16 (relative 2⁻¹¹ → NMSE ≈ 1e-7): tolerance 2e-6 (attention.rs's f16 tolerance),
/// 2e-5 for coopmat's f16 operands.
#[test]
fn f16_storage_matches_the_reference() {
    for tier in [KernelTier::Portable, KernelTier::Tiled, KernelTier::Coopmat] {
        for (a, geom, seed) in
            [(Attention::guided(3, 2, 4, 8), Geometry::Partial, 81), (Attention::guided(2, 1, 3, 160), Geometry::Border, 82)]
        {
            let case = format!("{a:?} {geom:?} {tier} f16");
            let (x, got) = run_gga_f16(&a, &inputs(&a, geom, seed), &format!("gga.f16.{seed}"), tier);
            let want = reference(&a, &x);
            let t = if tier == KernelTier::Coopmat { 2e-5 } else { 2e-6 };
            assert_nmse(&format!("{case}: O"), &got.o, &want.o, t);
            check_lse_tol(&case, &got.lse, &want.lse, lse_tol(tier));
            assert_nmse(&format!("{case}: dQ"), &got.dq, &want.dq, t);
            assert_nmse(&format!("{case}: dK"), &got.dk, &want.dk, t);
            assert_nmse(&format!("{case}: dV"), &got.dv, &want.dv, t);
        }
    }
    assert_no_validation_errors();
}

/// The `tiled` tier's guided backward agrees with central differences of its forward.
#[test]
fn tiled_backward_matches_finite_differences() {
    let a = Attention::guided(2, 1, 3, 8);
    let x = inputs(&a, Geometry::AllVisible, 71);
    check_gpu_finite_differences_in(&a, &x.io(), "gga.tiled.fd", Some(KernelTier::Tiled));
    assert_no_validation_errors();
}
