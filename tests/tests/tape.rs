//! The tape: reverse-order backward builders, gradient accumulation at fan-out, and
//! builders that add nothing where no gradient flows.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::core;
use dstyle_kernels::tape::{Grads, Tape};
use dstyle_tests::{assert_no_validation_errors, device, input};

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
    grads.seed(&z, dz);
    grads.seed(&y2, dy2);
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
