//! Flash attention (`dstyle_kernels::nn::attention`), forward and backward: against a CPU
//! reference written from the math (f64), against finite differences of the GPU forward,
//! against PyTorch golden values (`tests/golden/gen_attention.py` →
//! `tests/fixtures/attention/golden.safetensors`), with guard regions, poisoned outputs,
//! shapes that are not multiples of the tiles, masks and causal mode.
// The references index rows and head_dim elements explicitly, as the formulas do.
#![allow(clippy::needless_range_loop)]
mod attention_common;
use attention_common::{
    bare, check_gpu_finite_differences, check_gpu_finite_differences_in, check_lse, check_lse_tol, forward_error, lse_tol, run_gpu,
    run_gpu_in, run_gpu_nodes, run_gpu_path, GpuOut, HostIo, HostKeys,
};
use dstyle_engine::{DType, Graph, KernelTier};
use dstyle_kernels::nn::attention::{Attention, AttentionIo, AttentionPath, Keys};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, round_f16, Rng};

// ---------------------------------------------------------------- CPU reference (f64)

/// Whether key j is hidden from query i, and the additive bias otherwise.
fn key_bias(a: &Attention, bias: Option<&[f32]>, b: usize, i: usize, j: usize) -> Option<f64> {
    if a.causal && j > i {
        return None;
    }
    let v = bias.map_or(0.0, |bv| bv[b * a.nk + j] as f64);
    (v > -1e30).then_some(v)
}

/// Row i of P for (b, h) and its logsumexp; `None` entries are masked keys.
fn probs(a: &Attention, q: &[f32], k: &[f32], bias: Option<&[f32]>, b: usize, h: usize, i: usize) -> (Vec<f64>, f64) {
    let d = a.head_dim;
    let bh = b * a.heads + h;
    let qr = &q[(bh * a.nq + i) * d..][..d];
    let s: Vec<Option<f64>> = (0..a.nk)
        .map(|j| {
            key_bias(a, bias, b, i, j).map(|bj| {
                let kr = &k[(bh * a.nk + j) * d..][..d];
                let dot: f64 = qr.iter().zip(kr).map(|(&x, &y)| x as f64 * y as f64).sum();
                a.scale as f64 * dot + bj
            })
        })
        .collect();
    let m = s.iter().flatten().fold(f64::NEG_INFINITY, |m, &x| m.max(x));
    if m == f64::NEG_INFINITY {
        return (vec![0.0; a.nk], f64::NEG_INFINITY);
    }
    let l: f64 = s.iter().flatten().map(|x| (x - m).exp()).sum();
    let lse = m + l.ln();
    (s.iter().map(|x| x.map_or(0.0, |x| (x - lse).exp())).collect(), lse)
}

struct RefFwd {
    o: Vec<f64>,
    lse: Vec<f64>,
}

fn ref_forward(a: &Attention, q: &[f32], k: &[f32], v: &[f32], bias: Option<&[f32]>) -> RefFwd {
    let d = a.head_dim;
    let mut o = vec![0.0; a.batch * a.heads * a.nq * d];
    let mut lse = vec![0.0; a.batch * a.heads * a.nq];
    for b in 0..a.batch {
        for h in 0..a.heads {
            let bh = b * a.heads + h;
            for i in 0..a.nq {
                let (p, l) = probs(a, q, k, bias, b, h, i);
                lse[bh * a.nq + i] = l;
                let orow = &mut o[(bh * a.nq + i) * d..][..d];
                for (j, &pj) in p.iter().enumerate() {
                    if pj != 0.0 {
                        let vr = &v[(bh * a.nk + j) * d..][..d];
                        for (x, &y) in orow.iter_mut().zip(vr) {
                            *x += pj * y as f64;
                        }
                    }
                }
            }
        }
    }
    RefFwd { o, lse }
}

/// dQ, dK, dV of L = Σ O ∘ dO, from the definitions (the attention matrix is formed).
fn ref_backward(a: &Attention, q: &[f32], k: &[f32], v: &[f32], bias: Option<&[f32]>, dout: &[f32]) -> [Vec<f64>; 3] {
    let d = a.head_dim;
    let mut dq = vec![0.0; q.len()];
    let mut dk = vec![0.0; k.len()];
    let mut dv = vec![0.0; v.len()];
    let sc = a.scale as f64;
    for b in 0..a.batch {
        for h in 0..a.heads {
            let bh = b * a.heads + h;
            for i in 0..a.nq {
                let (p, _) = probs(a, q, k, bias, b, h, i);
                let row = |t: &[f32], n: usize, r: usize| -> Vec<f64> { t[(bh * n + r) * d..][..d].iter().map(|&x| x as f64).collect() };
                let dor = row(dout, a.nq, i);
                let qr = row(q, a.nq, i);
                let dp: Vec<f64> = (0..a.nk).map(|j| row(v, a.nk, j).iter().zip(&dor).map(|(x, y)| x * y).sum()).collect();
                let delta: f64 = p.iter().zip(&dp).map(|(x, y)| x * y).sum();
                for j in 0..a.nk {
                    if p[j] == 0.0 {
                        continue;
                    }
                    let ds = p[j] * (dp[j] - delta);
                    let kr = row(k, a.nk, j);
                    for e in 0..d {
                        dq[(bh * a.nq + i) * d + e] += sc * ds * kr[e];
                        dk[(bh * a.nk + j) * d + e] += sc * ds * qr[e];
                        dv[(bh * a.nk + j) * d + e] += p[j] * dor[e];
                    }
                }
            }
        }
    }
    [dq, dk, dv]
}

// ---------------------------------------------------------------- GPU runs

struct Inputs {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    dout: Vec<f32>,
    bias: Option<Vec<f32>>,
}

impl Inputs {
    fn random(a: &Attention, seed: u64, with_bias: bool) -> Inputs {
        let mut r = Rng::new(seed);
        let nq = a.batch * a.heads * a.nq * a.head_dim;
        let nk = a.batch * a.heads * a.nk * a.head_dim;
        let mut n = |len: usize| (0..len).map(|_| r.normal()).collect::<Vec<f32>>();
        let (q, k, v, dout) = (n(nq), n(nk), n(nk), n(nq));
        let bias = with_bias.then(|| (0..a.batch * a.nk).map(|_| r.uniform(-2.0, 2.0)).collect());
        Inputs { q, k, v, dout, bias }
    }
    /// What an f16 tensor holds (the reference then sees the same inputs as the GPU).
    fn rounded(&self, dtype: DType) -> Inputs {
        let f = |x: &Vec<f32>| if dtype == DType::F16 { round_f16(x) } else { x.clone() };
        Inputs { q: f(&self.q), k: f(&self.k), v: f(&self.v), dout: f(&self.dout), bias: self.bias.clone() }
    }
    fn io(&self) -> HostIo<'_> {
        HostIo { q: &self.q, k: &self.k, v: &self.v, dout: &self.dout, keys: HostKeys::Plain(self.bias.as_deref()) }
    }
}

/// Forward and backward in one graph, every output guarded and poisoned.
fn run(a: &Attention, dtype: DType, x: &Inputs, name: &str) -> GpuOut {
    run_gpu(a, dtype, &x.io(), name)
}

/// [`run`] in an explicit kernel tier.
fn run_in(a: &Attention, dtype: DType, x: &Inputs, name: &str, tier: KernelTier) -> GpuOut {
    run_gpu_in(a, dtype, &x.io(), name, Some(tier))
}

/// NMSE tolerances. f32: the GPU sums in f32 in another order (online softmax, fma), so
/// each output carries a relative error of a few 1e-7 → NMSE ≲ 1e-11; 1e-9 leaves room
/// for the long reductions of the backward (dK, dV sum over every query) without hiding
/// a wrong term (which shows as NMSE ≳ 1e-4). f16: inputs are rounded in the reference
/// too, but outputs are stored in f16 (relative 2⁻¹¹ ≈ 5e-4 → NMSE ≈ 1e-7).
fn tol(dtype: DType) -> f64 {
    match dtype {
        DType::F16 => 2e-6,
        _ => 1e-9,
    }
}

/// NMSE tolerance of a tier: the portable and tiled tiers compute in f32 ([`tol`]); the
/// coopmat tier multiplies f16-rounded operands (Q·scale, K, V, P, dS, dO; relative 2⁻¹²
/// each) with f32 accumulation, so its outputs carry relative errors of ~1e-3 (NMSE
/// ≈ 1e-7 .. 1e-6); 2e-5 stays well under a wrong term (NMSE ≳ 1e-4).
fn tier_tol(dtype: DType, tier: KernelTier) -> f64 {
    match tier {
        KernelTier::Coopmat => 2e-5,
        _ => tol(dtype),
    }
}

fn check_case(a: Attention, dtype: DType, with_bias: bool, seed: u64) {
    check_case_in(a, dtype, with_bias, seed, None)
}

/// [`check_case`] in an explicit kernel tier (`None`: the device's).
fn check_case_in(a: Attention, dtype: DType, with_bias: bool, seed: u64, tier: Option<KernelTier>) {
    let tier = tier.unwrap_or_else(|| device().kernel_tier());
    let case = format!("{a:?} {dtype:?} bias={with_bias} {tier}");
    let raw = Inputs::random(&a, seed, with_bias);
    let x = raw.rounded(dtype);
    let got = run_in(&a, dtype, &raw, &format!("attn.case{seed}"), tier);
    let want = ref_forward(&a, &x.q, &x.k, &x.v, x.bias.as_deref());
    let t = tier_tol(dtype, tier);
    assert_nmse(&format!("{case}: O"), &got.o, &want.o, t);
    check_lse_tol(&case, &got.lse, &want.lse, lse_tol(tier));
    let [dq, dk, dv] = ref_backward(&a, &x.q, &x.k, &x.v, x.bias.as_deref(), &x.dout);
    assert_nmse(&format!("{case}: dQ"), &got.dq, &dq, t);
    assert_nmse(&format!("{case}: dK"), &got.dk, &dk, t);
    assert_nmse(&format!("{case}: dV"), &got.dv, &dv, t);
}

// ---------------------------------------------------------------- tests

/// Shapes that are not multiples of any tile (8-wide subgroups, 32-query workgroups),
/// several heads and batches, the SD head dims and small test dims, with and without a
/// bias.
#[test]
fn forward_and_backward_match_the_reference() {
    check_case(Attention::new(2, 3, 13, 29, 8), DType::F32, true, 1);
    check_case(Attention::new(1, 2, 37, 77, 40), DType::F32, false, 2);
    check_case(Attention::new(1, 1, 5, 3, 8), DType::F32, true, 5);
    assert_no_validation_errors();
}

/// SD1.5's head dimensions 40, 80 and 160 (its three UNet levels), each with the
/// queries per lane its path selects (TQ 4, 2, 1 on 8- and 16-wide subgroups), at small
/// token counts that end inside a query block and a key tile.
#[test]
fn sd_head_dims_match_the_reference() {
    check_case(Attention::new(1, 2, 37, 27, 40), DType::F32, true, 3);
    check_case(Attention::new(2, 1, 19, 21, 80), DType::F32, true, 4);
    check_case(Attention::new(1, 1, 13, 17, 160), DType::F32, false, 6);
    assert_no_validation_errors();
}

/// The plain kernels with and without the CPU pair forms (`pairs` variants: K, V, Q, dO
/// by address as 64-bit pairs, dQ with TQ queries per lane) on the same cases: both
/// against the reference, and the pair kernels chosen where the device takes them.
#[test]
fn pair_and_bound_kernels_match_the_reference() {
    let bound = AttentionPath { pairs: false, ..AttentionPath::for_device(device()) };
    for (a, bias, seed) in [(Attention::new(2, 3, 13, 29, 8), true, 1), (Attention::new(1, 2, 37, 27, 40), true, 3)] {
        let case = format!("{a:?}");
        let x = Inputs::random(&a, seed, bias);
        let want = ref_forward(&a, &x.q, &x.k, &x.v, x.bias.as_deref());
        let [dq, dk, dv] = ref_backward(&a, &x.q, &x.k, &x.v, x.bias.as_deref(), &x.dout);
        let (pairs, _) = run_gpu_nodes(&a, DType::F32, &x.io(), &format!("attn.pairs{seed}"));
        let (plain, _) = run_gpu_path(&a, DType::F32, &x.io(), &format!("attn.bound{seed}"), bound);
        for (form, got) in [("pairs", &pairs), ("bound", &plain)] {
            assert_nmse(&format!("{case} {form}: O"), &got.o, &want.o, tol(DType::F32));
            check_lse(&format!("{case} {form}"), &got.lse, &want.lse);
            assert_nmse(&format!("{case} {form}: dQ"), &got.dq, &dq, tol(DType::F32));
            assert_nmse(&format!("{case} {form}: dK"), &got.dk, &dk, tol(DType::F32));
            assert_nmse(&format!("{case} {form}: dV"), &got.dv, &dv, tol(DType::F32));
        }
    }
    assert_no_validation_errors();
}

#[test]
fn f16_storage_matches_the_reference() {
    check_case(Attention::new(2, 2, 41, 23, 40), DType::F16, true, 11);
    assert_no_validation_errors();
}

/// CLIP's causal self-attention: 77 tokens, and queries ≠ keys (top-left aligned).
#[test]
fn causal_attention_with_77_tokens() {
    check_case(Attention::new(1, 2, 77, 77, 40).causal(true), DType::F32, false, 21);
    check_case(Attention::new(2, 1, 20, 11, 8).causal(true), DType::F32, true, 22);
    assert_no_validation_errors();
}

/// One key: O = V for every query, the gradient of every logit is 0, so dQ = dK = 0.
#[test]
fn attention_with_one_key() {
    let a = Attention::new(2, 2, 19, 1, 8);
    let x = Inputs::random(&a, 31, false);
    let got = run(&a, DType::F32, &x, "attn.onekey");
    for bh in 0..4 {
        for i in 0..19 {
            for e in 0..8 {
                assert_eq!(got.o[(bh * 19 + i) * 8 + e], x.v[bh * 8 + e], "O = V (bh {bh}, query {i})");
            }
        }
    }
    assert!(got.dq.iter().chain(&got.dk).all(|g| g.abs() < 1e-6), "one key: dQ and dK vanish");
    check_case(a, DType::F32, true, 32);
    assert_no_validation_errors();
}

/// −∞ over a whole key tile (and a tile boundary), a −1e4 bias that is just a logit, and
/// one batch whose every key is masked: its rows are O = 0, lse = −∞ and zero gradients,
/// never NaN.
#[test]
fn masked_key_blocks_and_fully_masked_rows() {
    masked_case(device().kernel_tier());
    assert_no_validation_errors();
}

fn masked_case(tier: KernelTier) {
    let a = Attention::new(3, 2, 21, 40, 8);
    let mut x = Inputs::random(&a, 41, true);
    let bias = x.bias.as_mut().unwrap();
    for j in 8..24 {
        bias[j] = f32::NEG_INFINITY; // batch 0: two full tiles of 8 keys
    }
    for j in 0..40 {
        bias[40 + j] = if j % 3 == 0 { -1e4 } else { f32::NEG_INFINITY }; // batch 1
        bias[80 + j] = f32::NEG_INFINITY; // batch 2: every key masked
    }
    let got = run_in(&a, DType::F32, &x, "attn.masked", tier);
    let want = ref_forward(&a, &x.q, &x.k, &x.v, x.bias.as_deref());
    check_lse_tol(&format!("masked {tier}"), &got.lse, &want.lse, lse_tol(tier));
    let [dq, dk, dv] = ref_backward(&a, &x.q, &x.k, &x.v, x.bias.as_deref(), &x.dout);
    // Batch 1's logits are −1e4 + O(1): in f32 their spacing is 2⁻¹⁰ ≈ 1e-3, so the
    // probabilities carry a relative error of up to ~5e-4 (NMSE ≲ 3e-7) in any f32
    // implementation (PyTorch's too); batches 0 and 2 keep the f32 tolerance.
    let (qn, kn) = (2 * 21 * 8, 2 * 40 * 8);
    for b in 0..3 {
        let t = if b == 1 { 1e-6 } else { tol(DType::F32) }.max(tier_tol(DType::F32, tier));
        let (qr, kr) = (b * qn..(b + 1) * qn, b * kn..(b + 1) * kn);
        assert_nmse(&format!("masked {tier} b{b}: O"), &got.o[qr.clone()], &want.o[qr.clone()], t);
        assert_nmse(&format!("masked {tier} b{b}: dQ"), &got.dq[qr.clone()], &dq[qr], t);
        assert_nmse(&format!("masked {tier} b{b}: dK"), &got.dk[kr.clone()], &dk[kr.clone()], t);
        assert_nmse(&format!("masked {tier} b{b}: dV"), &got.dv[kr.clone()], &dv[kr], t);
    }
    let per_batch = 2 * 21 * 8;
    let kb = 2 * 40 * 8;
    assert!(got.o[2 * per_batch..].iter().all(|&v| v == 0.0), "fully masked rows give O = 0");
    assert!(got.lse[2 * 2 * 21..].iter().all(|&v| v == f32::NEG_INFINITY));
    assert!(got.dq[2 * per_batch..].iter().all(|&v| v == 0.0));
    assert!(got.dk[2 * kb..].iter().chain(&got.dv[2 * kb..]).all(|&v| v == 0.0));
    // Masked keys of batch 0 get no gradient; batch 1's −1e4 keys are ordinary ones.
    for h in 0..2 {
        for j in 8..24 {
            assert!(got.dv[(h * 40 + j) * 8..][..8].iter().all(|&v| v == 0.0), "masked key {j}");
        }
    }
    assert!(got.dv[kb..2 * kb].iter().any(|&v| v.abs() > 1e-3), "−1e4 keys are not masked");
}

/// The `tiled` and `coopmat` tiers (on lavapipe coopmat runs its emulated tile multiply:
/// the same tiling, staging and masking as on hardware) against the reference: 32-query
/// workgroups and 32-key tiles ended mid-tile (13/29, 37/77, 19/21, 45/45 tokens), head
/// dims 3 (odd, under the SIMT K slice), 8, SD1.5's 40, 80 and 160 (160 splits over
/// head-dim chunks on the key side), a bias, causal masking and f16 storage.
#[test]
fn tiers_match_the_reference() {
    for tier in [KernelTier::Tiled, KernelTier::Coopmat] {
        check_case_in(Attention::new(2, 3, 13, 29, 8), DType::F32, true, 1, Some(tier));
        check_case_in(Attention::new(1, 2, 37, 77, 40), DType::F32, false, 2, Some(tier));
        check_case_in(Attention::new(2, 1, 19, 21, 80), DType::F32, true, 4, Some(tier));
        check_case_in(Attention::new(1, 1, 13, 17, 160), DType::F32, false, 6, Some(tier));
        check_case_in(Attention::new(1, 2, 9, 11, 3), DType::F32, true, 7, Some(tier));
        check_case_in(Attention::new(1, 1, 45, 45, 40).causal(true), DType::F32, true, 21, Some(tier));
        check_case_in(Attention::new(2, 2, 41, 23, 40), DType::F16, true, 11, Some(tier));
    }
    assert_no_validation_errors();
}

/// Whole masked tiles, −1e4 logits and fully masked rows (O = 0, lse = −∞, zero
/// gradients) in the `tiled` and `coopmat` tiers.
#[test]
fn tiers_masked_key_blocks_and_fully_masked_rows() {
    for tier in [KernelTier::Tiled, KernelTier::Coopmat] {
        masked_case(tier);
    }
    assert_no_validation_errors();
}

/// The `tiled` tier's backward agrees with central differences of its forward (plain,
/// bias, causal; the coopmat tier shares its tiling and is checked against the
/// reference above).
#[test]
fn tiled_backward_matches_finite_differences() {
    for (a, with_bias) in [(Attention::new(1, 2, 11, 13, 8), true), (Attention::new(1, 1, 35, 35, 8).causal(true), false)] {
        let x = Inputs::random(&a, 61, with_bias);
        check_gpu_finite_differences_in(&a, &x.io(), "attn.tiled.fd", Some(KernelTier::Tiled));
    }
    assert_no_validation_errors();
}

/// The f64 reference backward agrees with central differences of the f64 reference
/// forward (so the reference itself is right), for every input element of a tiny case.
#[test]
fn reference_backward_matches_finite_differences() {
    for a in [Attention::new(1, 2, 5, 7, 3), Attention::new(1, 1, 6, 6, 4).causal(true)] {
        let x = Inputs::random(&a, 51, true);
        let loss = |q: &[f32], k: &[f32], v: &[f32]| -> f64 {
            let f = ref_forward(&a, q, k, v, x.bias.as_deref());
            f.o.iter().zip(&x.dout).map(|(o, w)| o * *w as f64).sum()
        };
        let grads = ref_backward(&a, &x.q, &x.k, &x.v, x.bias.as_deref(), &x.dout);
        let h = 1e-3f32;
        for (ti, g) in grads.iter().enumerate() {
            let base = [&x.q, &x.k, &x.v][ti];
            for e in 0..base.len() {
                let mut plus = [x.q.clone(), x.k.clone(), x.v.clone()];
                let mut minus = plus.clone();
                plus[ti][e] += h;
                minus[ti][e] -= h;
                let fd = (loss(&plus[0], &plus[1], &plus[2]) - loss(&minus[0], &minus[1], &minus[2])) / (2.0 * h as f64);
                assert!((fd - g[e]).abs() <= 1e-4 + 1e-3 * g[e].abs(), "{a:?} tensor {ti} element {e}: fd {fd} vs {}", g[e]);
            }
        }
    }
}

/// Golden values from PyTorch's `scaled_dot_product_attention` (float64 math backend on
/// the fixture's float32 inputs; `tests/golden/gen_attention.py`, pinned in
/// `tests/golden/requirements-attention.txt`): O, LSE and the autograd gradients.
#[test]
fn matches_pytorch_golden_values() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/attention/golden.safetensors");
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e} (regenerate with tests/golden/gen_attention.py)"));
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let cases = meta.metadata().as_ref().and_then(|m| m.get("cases").cloned()).expect("metadata 'cases'");
    let get = |name: &str| -> (Vec<usize>, Vec<f32>) {
        let t = st.tensor(name).unwrap_or_else(|e| panic!("{path}: tensor '{name}': {e}"));
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
        (t.shape().to_vec(), bytemuck::pod_collect_to_vec(t.data()))
    };
    let mut n = 0;
    for case in cases.split(',') {
        let (name, causal) = case.split_once(':').unwrap();
        let (qs, q) = get(&format!("{name}.q"));
        let (ks, k) = get(&format!("{name}.k"));
        let a = Attention::new(qs[0], qs[1], qs[2], ks[2], qs[3]).causal(causal == "1");
        let bias = st.tensor(&format!("{name}.bias")).is_ok().then(|| get(&format!("{name}.bias")).1);
        let x = Inputs { q, k, v: get(&format!("{name}.v")).1, dout: get(&format!("{name}.dout")).1, bias };
        let got = run(&a, DType::F32, &x, &format!("attn.golden.{name}"));
        let want = |key: &str| get(&format!("{name}.{key}")).1.iter().map(|&v| v as f64).collect::<Vec<f64>>();
        // The golden values are f64 results rounded to f32 (relative 6e-8): the f32
        // tolerance applies, except for the case with −1e4 logits (see the masked test).
        let t = if name == "bias" || name == "d80" { 1e-6 } else { tol(DType::F32) };
        assert_nmse(&format!("golden {name}: O"), &got.o, &want("o"), t);
        check_lse(&format!("golden {name}"), &got.lse, &want("lse"));
        assert_nmse(&format!("golden {name}: dQ"), &got.dq, &want("dq"), t);
        assert_nmse(&format!("golden {name}: dK"), &got.dk, &want("dk"), t);
        assert_nmse(&format!("golden {name}: dV"), &got.dv, &want("dv"), t);
        n += 1;
    }
    assert!(n >= 5, "the fixture lists {n} cases");
    assert_no_validation_errors();
}

/// The GPU backward agrees with central differences of the GPU forward (L = Σ O ∘ dO,
/// attention_common), with a bias and in causal mode.
#[test]
fn gpu_backward_matches_finite_differences_of_the_gpu_forward() {
    for (a, with_bias) in [(Attention::new(1, 2, 11, 13, 8), true), (Attention::new(1, 1, 10, 10, 8).causal(true), false)] {
        let x = Inputs::random(&a, 61, with_bias);
        check_gpu_finite_differences(&a, &x.io(), "attn.fd");
    }
    assert_no_validation_errors();
}

/// 4,096 queries × 16,384 keys (one SD 64² view attending to four views' tokens), with a
/// bias: sampled query rows (O, LSE, dQ) and sampled keys (dK, dV) against the f64
/// reference, whose full forward (for every query's LSE and D) runs on two threads.
/// On lavapipe (2 cores, otherwise idle) it takes about 25–30 s, GPU passes and CPU
/// reference together; run with `--ignored`.
#[test]
#[ignore]
fn long_sequences_4096_by_16384() {
    let a = Attention::new(1, 1, 4096, 16384, 40);
    let x = Inputs::random(&a, 71, true);
    let got = run(&a, DType::F32, &x, "attn.long");
    let d = a.head_dim;
    let o_row = |p: &[f64]| -> Vec<f64> {
        let mut o = vec![0.0; d];
        for (j, &pj) in p.iter().enumerate() {
            for e in 0..d {
                o[e] += pj * x.v[j * d + e] as f64;
            }
        }
        o
    };
    // Every query's LSE and D = dO·O, rows split over two threads (the P rows are not kept).
    let rows: Vec<(f64, f64)> = std::thread::scope(|s| {
        let halves: Vec<_> = [0..a.nq / 2, a.nq / 2..a.nq]
            .into_iter()
            .map(|r| {
                let (a, x, o_row) = (&a, &x, &o_row);
                s.spawn(move || {
                    r.map(|i| {
                        let (p, lse) = probs(a, &x.q, &x.k, x.bias.as_deref(), 0, 0, i);
                        let delta = o_row(&p).iter().zip(&x.dout[i * d..][..d]).map(|(o, w)| o * *w as f64).sum();
                        (lse, delta)
                    })
                    .collect::<Vec<_>>()
                })
            })
            .collect();
        halves.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    let delta: Vec<f64> = rows.iter().map(|r| r.1).collect();
    let sc = a.scale as f64;
    let dp = |i: usize, j: usize| -> f64 { (0..d).map(|e| x.dout[i * d + e] as f64 * x.v[j * d + e] as f64).sum() };
    let p_ij = |i: usize, j: usize| -> f64 {
        let s: f64 = (0..d).map(|e| x.q[i * d + e] as f64 * x.k[j * d + e] as f64).sum();
        key_bias(&a, x.bias.as_deref(), 0, i, j).map_or(0.0, |b| (sc * s + b - rows[i].0).exp())
    };
    let mut rng = Rng::new(72);
    let (mut go, mut wo, mut gdq, mut wdq) = (vec![], vec![], vec![], vec![]);
    for _ in 0..48 {
        let i = (rng.next_u64() % a.nq as u64) as usize;
        let (p, w_lse) = probs(&a, &x.q, &x.k, x.bias.as_deref(), 0, 0, i);
        let g_lse = got.lse[i] as f64;
        assert!((g_lse - w_lse).abs() <= 1e-4 * w_lse.abs().max(1.0), "lse[{i}] {g_lse} vs {w_lse}");
        go.extend_from_slice(&got.o[i * d..][..d]);
        wo.extend(o_row(&p));
        let mut dq = vec![0.0; d];
        for (j, &pj) in p.iter().enumerate() {
            let ds = pj * (dp(i, j) - delta[i]);
            for e in 0..d {
                dq[e] += sc * ds * x.k[j * d + e] as f64;
            }
        }
        gdq.extend_from_slice(&got.dq[i * d..][..d]);
        wdq.extend(dq);
    }
    let (mut gk, mut wk, mut gv, mut wv) = (vec![], vec![], vec![], vec![]);
    for _ in 0..32 {
        let j = (rng.next_u64() % a.nk as u64) as usize;
        let (mut dk, mut dv) = (vec![0.0; d], vec![0.0; d]);
        for i in 0..a.nq {
            let pij = p_ij(i, j);
            let ds = pij * (dp(i, j) - delta[i]);
            for e in 0..d {
                dk[e] += sc * ds * x.q[i * d + e] as f64;
                dv[e] += pij * x.dout[i * d + e] as f64;
            }
        }
        gk.extend_from_slice(&got.dk[j * d..][..d]);
        wk.extend(dk);
        gv.extend_from_slice(&got.dv[j * d..][..d]);
        wv.extend(dv);
    }
    // Sums over 16,384 keys / 4,096 queries in f32: still far below 1e-8.
    assert_nmse("long: O", &go, &wo, 1e-8);
    assert_nmse("long: dQ", &gdq, &wdq, 1e-8);
    assert_nmse("long: dK", &gk, &wk, 1e-8);
    assert_nmse("long: dV", &gv, &wv, 1e-8);
    assert_no_validation_errors();
}

/// Shape and dtype errors name the tensor and both shapes; nothing is recorded.
#[test]
fn wrong_shapes_and_dtypes_are_errors_naming_the_tensor() {
    let a = Attention::new(1, 2, 9, 7, 8);
    let t = bare;
    let q = t("err.q", &[1, 2, 9, 8], DType::F32);
    let k = t("err.k", &[1, 2, 7, 8], DType::F32);
    let v_bad = t("err.v", &[1, 2, 8, 8], DType::F32);
    let v = t("err.v", &[1, 2, 7, 8], DType::F32);
    let o = t("err.o", &[1, 2, 9, 8], DType::F32);
    let lse = t("err.lse", &[1, 2, 9], DType::F32);
    let plain = Keys::Plain { bias: None };
    let io = AttentionIo { q: &q, k: &k, v: &v, keys: plain, o: &o, lse: &lse };
    let mut g = Graph::new(device(), "attn.errors");
    let e = forward_error(&a, &mut g, AttentionIo { v: &v_bad, ..io });
    assert!(e.contains("err.v") && e.contains("[1, 2, 7, 8]") && e.contains("[1, 2, 8, 8]"), "{e}");
    let bias16 = t("err.bias", &[1, 7], DType::F16);
    let e = forward_error(&a, &mut g, AttentionIo { keys: Keys::Plain { bias: Some(&bias16) }, ..io });
    assert!(e.contains("err.bias") && e.contains("f32"), "{e}");
    let bias_bad = t("err.bias2", &[2, 7], DType::F32);
    let e = forward_error(&a, &mut g, AttentionIo { keys: Keys::Plain { bias: Some(&bias_bad) }, ..io });
    assert!(e.contains("err.bias2") && e.contains("[2, 7]"), "{e}");
    let k16 = t("err.k16", &[1, 2, 7, 8], DType::F16);
    let e = forward_error(&a, &mut g, AttentionIo { k: &k16, ..io });
    assert!(e.contains("err.k16"), "{e}");
    let lse_bad = t("err.lse2", &[1, 2, 8], DType::F32);
    let e = forward_error(&a, &mut g, AttentionIo { lse: &lse_bad, ..io });
    assert!(e.contains("err.lse2"), "{e}");
    // Geometry on a plain shape (nk ≠ batch·nq) is an error naming K.
    let grid = t("err.grid", &[1, 1, 3, 3, 2], DType::F32);
    let vis = t("err.vis", &[1, 1, 3, 3], DType::F32);
    let e = forward_error(&a, &mut g, AttentionIo { keys: Keys::Guided { grid: &grid, visible: &vis }, ..io });
    assert!(e.contains("err.k") && e.contains("nk = 7"), "{e}");
    assert!(g.is_empty(), "failed ops add no node");
    assert_no_validation_errors();
}
