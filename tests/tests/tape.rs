//! The tape: reverse-order backward builders, gradient accumulation at fan-out and at
//! repeated seeds, builders that add nothing where no gradient flows; and the `Net` rules
//! written here first (bilinear resize, channel concatenation).
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::autodiff::{Grads, Net, Tape};
use dstyle_kernels::core;
use dstyle_tests::{assert_no_validation_errors, device, input, Rng};

/// `out = alpha * x` with its backward builder `dx += alpha * dout`.
fn scale_op(g: &mut Graph, tape: &mut Tape, name: &str, x: &Tensor, alpha: f32) -> Tensor {
    let d = g.device().clone();
    let out = Tensor::transient(&d, name, x.shape(), DType::F32);
    core::scale(g, name, x, &out, alpha, 0.0).unwrap();
    let (x2, out2, n) = (x.clone(), out.clone(), name.to_string());
    tape.push(name, move |g, grads| {
        let Some(dout) = grads.get(&out2) else { return Ok(()) };
        let dx = Tensor::transient(g.device(), &format!("{n}.dx"), x2.shape(), DType::F32);
        core::scale(g, &format!("{n}.back"), &dout, &dx, alpha, 0.0)?;
        grads.accumulate(g, &format!("{n}.acc"), &x2, dx)
    });
    out
}

#[test]
fn backward_accumulates_at_fan_out_and_skips_dead_branches() {
    let d = device();
    let n = 333;
    let x = input("tape.x", &[n], DType::F32, &vec![1.0; n]);
    let u = input("tape.u", &[n], DType::F32, &vec![1.0; n]);
    let mut g = Graph::new(d, "tape");
    let mut tape = Tape::new();
    let y1 = scale_op(&mut g, &mut tape, "tape.y1", &x, 2.0);
    let y2 = scale_op(&mut g, &mut tape, "tape.y2", &x, 3.0);
    let z = scale_op(&mut g, &mut tape, "tape.z", &y1, -1.0);
    // A branch nothing downstream needs: its builder must add no node.
    let _w = scale_op(&mut g, &mut tape, "tape.w", &u, 7.0);
    // loss gradient seeds: dL/dz = 1, dL/dy2 = 0.5
    let dz = input("tape.dz", &[n], DType::F32, &vec![1.0; n]);
    let dy2 = input("tape.dy2", &[n], DType::F32, &vec![0.5; n]);
    let mut grads = Grads::new();
    grads.seed(&mut g, &z, dz).unwrap();
    grads.seed(&mut g, &y2, dy2).unwrap();
    let before = g.len();
    tape.backward(&mut g, &mut grads).unwrap();
    assert!(!grads.has(&u), "no gradient may reach the dead branch");
    // z.back, y2.back, y1.back, and one accumulation into dx.
    assert_eq!(g.len() - before, 4);
    let dx = grads.get(&x).unwrap();
    let out = Tensor::new(d, "tape.dx.out", &[n], DType::F32).unwrap();
    core::copy(&mut g, "tape.dx.copy", &dx, &out).unwrap();
    g.build().unwrap().run().unwrap();
    // dL/dx = dz·(-1)·2 + dy2·3 = -2 + 1.5
    assert!(out.download_f32(d).unwrap().iter().all(|&v| v == -0.5));
    assert_no_validation_errors();
}

/// Downloads `t` (a transient of `g`) through a copy into a persistent tensor.
fn keep(g: &mut Graph, t: &Tensor) -> Tensor {
    let out = Tensor::new(device(), &format!("{}.keep", t.name()), t.shape(), t.dtype()).unwrap();
    core::copy(g, &format!("{}.keep", t.name()), t, &out).unwrap();
    out
}

#[test]
fn seeding_a_tensor_twice_adds_the_seeds() {
    let d = device();
    let n = 77;
    let x = input("seed2.x", &[n], DType::F32, &vec![1.0; n]);
    let mut g = Graph::new(d, "seed2");
    let mut tape = Tape::new();
    let y = scale_op(&mut g, &mut tape, "seed2.y", &x, 3.0);
    // Two losses reading the same tensor: dL/dy = 1 + 0.25.
    let mut grads = Grads::new();
    grads.seed(&mut g, &y, input("seed2.d1", &[n], DType::F32, &vec![1.0; n])).unwrap();
    let before = g.len();
    grads.seed(&mut g, &y, input("seed2.d2", &[n], DType::F32, &vec![0.25; n])).unwrap();
    assert_eq!(g.len() - before, 1, "the second seed is summed in one node");
    tape.backward(&mut g, &mut grads).unwrap();
    let dx = grads.get(&x).unwrap();
    let out = keep(&mut g, &dx);
    g.build().unwrap().run().unwrap();
    assert!(out.download_f32(d).unwrap().iter().all(|&v| v == 3.75), "dL/dx = 3 · (1 + 0.25)");
    assert_no_validation_errors();
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum()
}

/// The resize is linear, so its input-gradient rule must be its adjoint:
/// ⟨dy, resize(x)⟩ = ⟨rule(dy), x⟩ for any x and dy. Up in one axis, down in the other.
#[test]
fn resize_bilinear_rule_is_the_adjoint_of_the_forward() {
    let d = device();
    let mut rng = Rng::new(5);
    let (n, c, h, w, ho, wo) = (2, 3, 5, 11, 9, 4);
    let xv = rng.vec(n * c * h * w, -1.0, 1.0);
    let dyv = rng.vec(n * c * ho * wo, -1.0, 1.0);
    let x = input("rs.x", &[n, c, h, w], DType::F32, &xv);
    let mut g = Graph::new(d, "rs");
    let mut tape = Tape::new();
    let (y, same) = {
        let mut net = Net::new(&mut g, &mut tape, DType::F32, true);
        let same = net.resize_bilinear("rs.same", &x, h, w).unwrap();
        (net.resize_bilinear("rs.y", &x, ho, wo).unwrap(), same)
    };
    assert_eq!(same.key(), x.key(), "a resize to the same size is the input itself");
    assert_eq!(tape.len(), 1, "the identity pushes no rule");
    let mut grads = Grads::new();
    grads.seed(&mut g, &y, input("rs.dy", &[n, c, ho, wo], DType::F32, &dyv)).unwrap();
    tape.backward(&mut g, &mut grads).unwrap();
    let dx = grads.get(&x).unwrap();
    let (yk, dxk) = (keep(&mut g, &y), keep(&mut g, &dx));
    g.build().unwrap().run().unwrap();
    let (yv, dxv) = (yk.download_f32(d).unwrap(), dxk.download_f32(d).unwrap());
    let (lhs, rhs) = (dot(&dyv, &yv), dot(&dxv, &xv));
    assert!((lhs - rhs).abs() <= 1e-5 * lhs.abs().max(1.0), "<dy, Ax> = {lhs}, <A^T dy, x> = {rhs}");
    // Corners are kept exactly with align_corners.
    assert_eq!(yv[0], xv[0]);
    assert_eq!(yv[ho * wo - 1], xv[h * w - 1]);
    assert_no_validation_errors();
}

/// `Net::concat_channels` joins along channels for one and several images, and its rule
/// hands each part the matching channel range of the gradient.
#[test]
fn concat_channels_joins_and_splits_the_gradient() {
    let d = device();
    for n in [1usize, 2] {
        let mut rng = Rng::new(n as u64);
        let (ca, cb, hw) = (2, 3, 6);
        let av = rng.vec(n * ca * hw, -1.0, 1.0);
        let bv = rng.vec(n * cb * hw, -1.0, 1.0);
        let dyv = rng.vec(n * (ca + cb) * hw, -1.0, 1.0);
        let a = input("cat.a", &[n, ca, 2, 3], DType::F32, &av);
        let b = input("cat.b", &[n, cb, 2, 3], DType::F32, &bv);
        let mut g = Graph::new(d, "cat");
        let mut tape = Tape::new();
        let y = Net::new(&mut g, &mut tape, DType::F32, true).concat_channels("cat", &a, &b).unwrap();
        assert_eq!(y.shape(), &[n, ca + cb, 2, 3]);
        let mut grads = Grads::new();
        grads.seed(&mut g, &y, input("cat.dy", y.shape(), DType::F32, &dyv)).unwrap();
        tape.backward(&mut g, &mut grads).unwrap();
        let (da, db) = (grads.get(&a).unwrap(), grads.get(&b).unwrap());
        let (yk, dak, dbk) = (keep(&mut g, &y), keep(&mut g, &da), keep(&mut g, &db));
        g.build().unwrap().run().unwrap();
        let (mut want_y, mut want_da, mut want_db) = (vec![], vec![], vec![]);
        for i in 0..n {
            want_y.extend_from_slice(&av[i * ca * hw..(i + 1) * ca * hw]);
            want_y.extend_from_slice(&bv[i * cb * hw..(i + 1) * cb * hw]);
            let row = &dyv[i * (ca + cb) * hw..(i + 1) * (ca + cb) * hw];
            want_da.extend_from_slice(&row[..ca * hw]);
            want_db.extend_from_slice(&row[ca * hw..]);
        }
        assert_eq!(yk.download_f32(d).unwrap(), want_y, "n = {n}");
        assert_eq!(dak.download_f32(d).unwrap(), want_da, "n = {n}");
        assert_eq!(dbk.download_f32(d).unwrap(), want_db, "n = {n}");
    }
    assert_no_validation_errors();
}
