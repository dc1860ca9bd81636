//! Helpers shared by the attention test binaries (`attention`, `attention_gga`): one GPU
//! forward + backward with every output guarded and poisoned, the LSE check, finite
//! differences of the GPU forward, and the shape-error checks of one op.
#![allow(dead_code)]
use dstyle_engine::{DType, Graph, KernelTier, Tensor};
use dstyle_kernels::nn::attention::{Attention, AttentionGrads, AttentionIo, AttentionPath, Keys};
use dstyle_tests::{device, input, Guarded, Rng};

/// Host data of one case: Q, dO `(batch, heads, nq, d)`, K, V per the key kind.
pub struct HostIo<'a> {
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub dout: &'a [f32],
    pub keys: HostKeys<'a>,
}

/// The host side of [`Keys`]: a plain bias `(batch, nk)`, or the guided geometry
/// (grid `[N, N, res, res, 2]`, visibility `[N, N, res, res]`).
#[derive(Clone, Copy)]
pub enum HostKeys<'a> {
    Plain(Option<&'a [f32]>),
    Guided { grid: &'a [f32], vis: &'a [f32] },
}

/// Tokens per side of a guided case (nq = res²).
pub fn res_of(a: &Attention) -> usize {
    (a.nq as f64).sqrt().round() as usize
}

/// The key-side tensors of a case, uploaded.
pub struct KeyTensors {
    bias: Option<Tensor>,
    geometry: Option<(Tensor, Tensor)>,
}

impl KeyTensors {
    pub fn upload(a: &Attention, keys: HostKeys<'_>, name: &str) -> KeyTensors {
        match keys {
            HostKeys::Plain(bias) => {
                KeyTensors { bias: bias.map(|b| input(&format!("{name}.bias"), &[a.batch, a.nk], DType::F32, b)), geometry: None }
            }
            HostKeys::Guided { grid, vis } => {
                let (n, r) = (a.batch, res_of(a));
                let g = input(&format!("{name}.grid"), &[n, n, r, r, 2], DType::F32, grid);
                let v = input(&format!("{name}.vis"), &[n, n, r, r], DType::F32, vis);
                KeyTensors { bias: None, geometry: Some((g, v)) }
            }
        }
    }

    pub fn keys(&self) -> Keys<'_> {
        match &self.geometry {
            Some((grid, visible)) => Keys::Guided { grid, visible },
            None => Keys::Plain { bias: self.bias.as_ref() },
        }
    }
}

/// What the GPU computed.
pub struct GpuOut {
    pub o: Vec<f32>,
    pub lse: Vec<f32>,
    pub dq: Vec<f32>,
    pub dk: Vec<f32>,
    pub dv: Vec<f32>,
}

/// Forward and backward in one graph; every output is guarded and poisoned (dK and dV
/// too: an op that accumulates must zero them itself).
pub fn run_gpu(a: &Attention, dtype: DType, x: &HostIo<'_>, name: &str) -> GpuOut {
    run_gpu_in(a, dtype, x, name, None)
}

/// [`run_gpu`] in an explicit kernel tier (`None`: the device's).
pub fn run_gpu_in(a: &Attention, dtype: DType, x: &HostIo<'_>, name: &str, tier: Option<KernelTier>) -> GpuOut {
    let tier = tier.unwrap_or_else(|| device().kernel_tier());
    run_gpu_how(a, dtype, x, name, How::Tier(tier)).0
}

/// [`run_gpu`] on the portable tier with an explicit path (e.g. without the CPU pair
/// forms), and the graph's node names.
pub fn run_gpu_path(a: &Attention, dtype: DType, x: &HostIo<'_>, name: &str, path: AttentionPath) -> (GpuOut, Vec<String>) {
    run_gpu_how(a, dtype, x, name, How::Path(path))
}

/// The graph's node names of [`run_gpu`] (which kernels the op chose).
pub fn run_gpu_nodes(a: &Attention, dtype: DType, x: &HostIo<'_>, name: &str) -> (GpuOut, Vec<String>) {
    run_gpu_how(a, dtype, x, name, How::Tier(device().kernel_tier()))
}

/// Whether this device runs f32 guided keys materialised and plain attention in the pair
/// kernels at even head dims (CPU devices, which read by address; not with
/// `DSTYLE_PAIRS=off`).
pub fn sampled_keys_expected() -> bool {
    use dstyle_kernels::core::gemm::GemmLoads;
    GemmLoads::for_dtype(device(), DType::F32) == GemmLoads::Address && std::env::var("DSTYLE_PAIRS").map_or(true, |v| v.trim() != "off")
}

enum How {
    Tier(KernelTier),
    Path(AttentionPath),
}

fn run_gpu_how(a: &Attention, dtype: DType, x: &HostIo<'_>, name: &str, how: How) -> (GpuOut, Vec<String>) {
    let dev = device();
    let kt = KeyTensors::upload(a, x.keys, name);
    let keys = kt.keys();
    let (qs, ks) = (a.qshape(), a.kshape(&keys));
    let q = input(&format!("{name}.q"), &qs, dtype, x.q);
    let k = input(&format!("{name}.k"), &ks, dtype, x.k);
    let v = input(&format!("{name}.v"), &ks, dtype, x.v);
    let dout = input(&format!("{name}.dout"), &qs, dtype, x.dout);
    let o = Guarded::new(&format!("{name}.o"), &qs, dtype);
    let lse = Guarded::new(&format!("{name}.lse"), &a.row_shape(), DType::F32);
    let delta = Guarded::new(&format!("{name}.delta"), &a.row_shape(), DType::F32);
    let dq = Guarded::new(&format!("{name}.dq"), &qs, dtype);
    let dk = Guarded::new(&format!("{name}.dk"), &ks, dtype);
    let dv = Guarded::new(&format!("{name}.dv"), &ks, dtype);
    let mut g = Graph::new(dev, name);
    let io = AttentionIo { q: &q, k: &k, v: &v, keys, o: &o.t, lse: &lse.t };
    let grads = AttentionGrads { dout: &dout, delta: &delta.t, dq: &dq.t, dk: &dk.t, dv: &dv.t };
    match how {
        How::Tier(tier) => {
            a.forward_tier(&mut g, &format!("{name}.fwd"), &io, tier).unwrap();
            a.backward_tier(&mut g, &format!("{name}.bwd"), &io, grads, tier).unwrap();
        }
        How::Path(path) => {
            a.forward_with(&mut g, &format!("{name}.fwd"), &io, path).unwrap();
            a.backward_with(&mut g, &format!("{name}.bwd"), &io, grads, path).unwrap();
        }
    }
    let exec = g.build().unwrap();
    exec.run().unwrap();
    delta.check_guards();
    let nodes = exec.node_names().to_vec();
    (GpuOut { o: o.get(), lse: lse.get(), dq: dq.get(), dk: dk.get(), dv: dv.get() }, nodes)
}

/// LSE within 1e-4 relative; a fully masked row (−∞ wanted) must be exactly −∞.
pub fn check_lse(case: &str, got: &[f32], want: &[f64]) {
    check_lse_tol(case, got, want, 1e-4)
}

/// The LSE tolerance of a tier (relative): 1e-4, 1e-3 for coopmat.
pub fn lse_tol(tier: KernelTier) -> f64 {
    if tier == KernelTier::Coopmat {
        1e-3
    } else {
        1e-4
    }
}

/// LSE within `rel` relative (the coopmat tier's logits come from f16-rounded operands:
/// 1e-3); a fully masked row must be exactly −∞.
pub fn check_lse_tol(case: &str, got: &[f32], want: &[f64], rel: f64) {
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if w == f64::NEG_INFINITY {
            assert_eq!(g, f32::NEG_INFINITY, "{case}: lse[{i}] of a fully masked row");
        } else {
            assert!((g as f64 - w).abs() <= rel * w.abs().max(1.0), "{case}: lse[{i}] = {g}, want {w}");
        }
    }
}

/// The GPU backward agrees with central differences of the GPU forward (L = Σ O ∘ dO)
/// for 6 sampled elements each of Q, K and V. h = 1e-2 on N(0, 1) inputs: the truncation
/// error (h²/6 · L‴ ≈ 1e-4) and the f32 rounding of L (≈ 1e-6 / 2h ≈ 5e-5) both stay well
/// under the 2e-3 + 1% tolerance, while a wrong factor such as a missing 1/√d, a wrong
/// bilinear weight or a missing scatter is off by tens of percent.
pub fn check_gpu_finite_differences(a: &Attention, x: &HostIo<'_>, name: &str) {
    check_gpu_finite_differences_in(a, x, name, None)
}

/// [`check_gpu_finite_differences`] in an explicit kernel tier (`None`: the device's). For
/// f32 tiers only: the coopmat tier rounds its operands to f16, noise that differences
/// at h = 1e-2 amplify past the tolerance (its backward is checked against the reference).
pub fn check_gpu_finite_differences_in(a: &Attention, x: &HostIo<'_>, name: &str, tier: Option<KernelTier>) {
    let dev = device();
    let tier = tier.unwrap_or_else(|| dev.kernel_tier());
    let grads = run_gpu_in(a, DType::F32, x, &format!("{name}.grads"), Some(tier));
    let kt = KeyTensors::upload(a, x.keys, name);
    let keys = kt.keys();
    let (qs, ks) = (a.qshape(), a.kshape(&keys));
    let q = input(&format!("{name}.q"), &qs, DType::F32, x.q);
    let k = input(&format!("{name}.k"), &ks, DType::F32, x.k);
    let v = input(&format!("{name}.v"), &ks, DType::F32, x.v);
    let o = Guarded::new(&format!("{name}.o"), &qs, DType::F32);
    let lse = Guarded::new(&format!("{name}.lse"), &a.row_shape(), DType::F32);
    let mut g = Graph::new(dev, name);
    a.forward_tier(&mut g, &format!("{name}.fwd"), &AttentionIo { q: &q, k: &k, v: &v, keys, o: &o.t, lse: &lse.t }, tier).unwrap();
    let exec = g.build().unwrap();
    let inputs = [(&q, x.q), (&k, x.k), (&v, x.v)];
    let loss = |ti: usize, e: usize, delta: f32| -> f64 {
        let mut vals = inputs[ti].1.to_vec();
        vals[e] += delta;
        inputs[ti].0.upload_f32(dev, &vals).unwrap();
        exec.run().unwrap();
        inputs[ti].0.upload_f32(dev, inputs[ti].1).unwrap();
        o.get().iter().zip(x.dout).map(|(&o, &w)| o as f64 * w as f64).sum()
    };
    let analytic = [&grads.dq, &grads.dk, &grads.dv];
    let mut rng = Rng::new(62);
    let h = 1e-2f32;
    for ti in 0..3 {
        for _ in 0..6 {
            let e = (rng.next_u64() % inputs[ti].1.len() as u64) as usize;
            let fd = (loss(ti, e, h) - loss(ti, e, -h)) / (2.0 * h as f64);
            let an = analytic[ti][e] as f64;
            assert!(
                (fd - an).abs() <= 2e-3 + 1e-2 * an.abs(),
                "{a:?}: d{} [{e}]: finite difference {fd:.6} vs backward {an:.6}",
                ["Q", "K", "V"][ti]
            );
        }
    }
}

/// Tensors for error tests: `t(name, shape, dtype)` without data.
pub fn bare(name: &str, shape: &[usize], dtype: DType) -> Tensor {
    Tensor::new(device(), name, shape, dtype).unwrap()
}

/// The forward's error message for `io` (it must fail).
pub fn forward_error(a: &Attention, g: &mut Graph, io: AttentionIo<'_>) -> String {
    a.forward(g, "n", &io).unwrap_err().to_string()
}
