//! The materialised attention path (GEMMs + row softmax, for head dims beyond the flash
//! kernels) agrees with the flash path forward and backward, and with the math at a
//! 300-wide head.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::autodiff::{Grads, Net, Tape};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, input, Rng};

fn run(shape: [usize; 4], nk: usize, materialise: bool, seed: u64) -> (Vec<f32>, Vec<Vec<f32>>) {
    let d = device();
    let mut rng = Rng::new(seed);
    let [b, h, nq, hd] = shape;
    let q = input("ap.q", &shape, DType::F32, &rng.vec(b * h * nq * hd, -1.0, 1.0));
    let k = input("ap.k", &[b, h, nk, hd], DType::F32, &rng.vec(b * h * nk * hd, -1.0, 1.0));
    let v = input("ap.v", &[b, h, nk, hd], DType::F32, &rng.vec(b * h * nk * hd, -1.0, 1.0));
    let dout = input("ap.dout", &shape, DType::F32, &rng.vec(b * h * nq * hd, -1.0, 1.0));
    let mut g = Graph::new(d, "attention_paths");
    let mut tape = Tape::new();
    let o = {
        let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: true };
        if materialise {
            net.attention_materialised("ap", &q, &k, &v).unwrap()
        } else {
            net.attention("ap", &q, &k, &v).unwrap()
        }
    };
    let mut grads = Grads::new();
    grads.seed(&mut g, &o, dout).unwrap();
    tape.backward(&mut g, &mut grads).unwrap();
    let outs: Vec<Tensor> = [&o, &grads.get(&q).unwrap(), &grads.get(&k).unwrap(), &grads.get(&v).unwrap()]
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let keep = Tensor::new(d, &format!("ap.keep.{i}"), t.shape(), DType::F32).unwrap();
            dstyle_kernels::core::copy(&mut g, &format!("ap.keep.{i}"), t, &keep).unwrap();
            keep
        })
        .collect();
    g.build().unwrap().run().unwrap();
    let all: Vec<Vec<f32>> = outs.iter().map(|t| t.download_f32(d).unwrap()).collect();
    (all[0].clone(), all[1..].to_vec())
}

#[test]
fn materialised_equals_flash_forward_and_backward() {
    // 29 keys: the workgroup softmax; 30 and 40: on CPU devices the one-subgroup-per-row
    // `rows` kernels (pairs; 15 and 20 pairs a row, so lanes take one or several), with
    // 222 rows ending mid-workgroup.
    for nk in [29, 30, 40] {
        let (of, gf) = run([2, 3, 37, 16], nk, false, 1);
        let (om, gm) = run([2, 3, 37, 16], nk, true, 1);
        let f = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
        // Two f32 evaluations of the same math in different orders.
        assert_nmse(&format!("output, {nk} keys"), &om, &f(&of), 1e-10);
        for (i, w) in ["dq", "dk", "dv"].iter().enumerate() {
            assert_nmse(&format!("{w}, {nk} keys"), &gm[i], &f(&gf[i]), 1e-9);
        }
    }
    assert_no_validation_errors();
}

#[test]
fn materialised_wide_head_matches_the_math() {
    let (b, h, nq, nk, hd) = (1, 1, 9, 11, 300);
    let (o, _) = run([b, h, nq, hd], nk, true, 2);
    let mut rng = Rng::new(2);
    let q = rng.vec(nq * hd, -1.0, 1.0);
    let k = rng.vec(nk * hd, -1.0, 1.0);
    let v = rng.vec(nk * hd, -1.0, 1.0);
    let mut want = vec![0f64; nq * hd];
    for i in 0..nq {
        let s: Vec<f64> =
            (0..nk).map(|j| (0..hd).map(|c| q[i * hd + c] as f64 * k[j * hd + c] as f64).sum::<f64>() / (hd as f64).sqrt()).collect();
        let m = s.iter().cloned().fold(f64::MIN, f64::max);
        let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
        for j in 0..nk {
            let pj = (s[j] - m).exp() / z;
            for c in 0..hd {
                want[i * hd + c] += pj * v[j * hd + c] as f64;
            }
        }
    }
    assert_nmse("wide head", &o, &want, 1e-10);
    assert_no_validation_errors();
}
