//! `Net::gga_attention` (the tape wrapper of the geometry-guided attention): its forward
//! and its tape backward equal the attention op's with guided keys (which `attention_gga.rs` checks
//! against the math), and gradients of a tensor used twice (K = V) accumulate.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::autodiff::{Grads, Net, Tape};
use dstyle_kernels::nn::attention::{Attention, AttentionGrads, AttentionIo, Keys};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, input, Rng};

struct Case {
    a: Attention,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    dout: Tensor,
    grid: Tensor,
    vis: Tensor,
}

fn case(seed: u64) -> Case {
    let a = Attention::guided(3, 2, 4, 8);
    let mut r = Rng::new(seed);
    let len = a.qshape().iter().product();
    let f = DType::F32;
    let mut t = |n: &str| input(n, &a.qshape(), f, &(0..len).map(|_| r.normal()).collect::<Vec<_>>());
    let (q, k, v, dout) = (t("net.q"), t("net.k"), t("net.v"), t("net.dout"));
    let nq = a.nq;
    let mut grid = vec![0.0f32; 3 * 3 * nq * 2];
    let mut vis = vec![0.0f32; 3 * 3 * nq];
    for (i, g) in grid.iter_mut().enumerate() {
        *g = r.uniform(-1.0, 1.0);
        vis[i / 2] = if r.uniform(0.0, 1.0) < 0.7 { 1.0 } else { 0.0 };
    }
    let grid = input("net.grid", &[3, 3, 4, 4, 2], f, &grid);
    let vis = input("net.vis", &[3, 3, 4, 4], f, &vis);
    Case { a, q, k, v, dout, grid, vis }
}

fn keep(g: &mut Graph, t: &Tensor, name: &str) -> Tensor {
    let out = Tensor::new(device(), name, t.shape(), DType::F32).unwrap();
    dstyle_kernels::core::copy(g, name, t, &out).unwrap();
    out
}

/// O, dQ, dK, dV through the Net and its tape (`shared`: K and V are one tensor).
fn via_net(c: &Case, shared: bool) -> Vec<Vec<f32>> {
    let d = device();
    let mut g = Graph::new(d, "net.gga");
    let mut tape = Tape::new();
    let v = if shared { &c.k } else { &c.v };
    let o = {
        let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: true };
        net.gga_attention("net.gga", &c.q, &c.k, v, &c.grid, &c.vis).unwrap()
    };
    let mut grads = Grads::new();
    grads.seed(&mut g, &o, c.dout.clone()).unwrap();
    tape.backward(&mut g, &mut grads).unwrap();
    assert!(!grads.has(&c.grid) && !grads.has(&c.vis), "the geometry gets no gradient");
    let mut outs = vec![keep(&mut g, &o, "net.keep.o"), keep(&mut g, &grads.get(&c.q).unwrap(), "net.keep.dq")];
    outs.push(keep(&mut g, &grads.get(&c.k).unwrap(), "net.keep.dk"));
    if !shared {
        outs.push(keep(&mut g, &grads.get(v).unwrap(), "net.keep.dv"));
    }
    g.build().unwrap().run().unwrap();
    outs.iter().map(|t| t.download_f32(d).unwrap()).collect()
}

/// O, dQ, dK, dV from the op directly.
fn via_op(c: &Case) -> Vec<Vec<f32>> {
    let d = device();
    let t = |n: &str, s: &[usize]| Tensor::new(d, n, s, DType::F32).unwrap();
    let qs = c.a.qshape();
    let (o, lse, delta) = (t("op.o", &qs), t("op.lse", &c.a.row_shape()), t("op.delta", &c.a.row_shape()));
    let (dq, dk, dv) = (t("op.dq", &qs), t("op.dk", &qs), t("op.dv", &qs));
    let mut g = Graph::new(d, "op.gga");
    let io = AttentionIo { q: &c.q, k: &c.k, v: &c.v, keys: Keys::Guided { grid: &c.grid, visible: &c.vis }, o: &o, lse: &lse };
    c.a.forward(&mut g, "op.fwd", &io).unwrap();
    let gr = AttentionGrads { dout: &c.dout, delta: &delta, dq: &dq, dk: &dk, dv: &dv };
    c.a.backward(&mut g, "op.bwd", &io, gr).unwrap();
    g.build().unwrap().run().unwrap();
    [o, dq, dk, dv].iter().map(|t| t.download_f32(d).unwrap()).collect()
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// Same kernels on the same inputs; only the atomics' summation order differs (dK/dV),
/// so agreement is to f32 rounding (NMSE ≲ 1e-13; 1e-11 allowed).
#[test]
fn net_gga_attention_equals_the_op_and_accumulates() {
    let c = case(1);
    let net = via_net(&c, false);
    let op = via_op(&c);
    for (i, what) in ["O", "dQ", "dK", "dV"].iter().enumerate() {
        assert_nmse(&format!("net vs op: {what}"), &net[i], &f64s(&op[i]), 1e-11);
    }
    // K = V: the tensor's gradient is dK + dV of the op run with v = k.
    let mut c2 = case(2);
    c2.v = c2.k.clone();
    let shared = via_net(&c2, true);
    let op2 = via_op(&c2);
    let sum: Vec<f64> = op2[2].iter().zip(&op2[3]).map(|(&a, &b)| a as f64 + b as f64).collect();
    assert_nmse("K = V: accumulated gradient", &shared[2], &sum, 1e-11);
    assert_no_validation_errors();
}
