//! The small SD kernels on their own: token + position embedding (including a table
//! larger than one binding range, bound as two row ranges) and clamp with its gradient.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::core::clamp::{clamp, clamp_backward};
use dstyle_kernels::nn::embed::embedding;
use dstyle_tests::{assert_no_validation_errors, device, input, Guarded, Rng};

#[test]
fn embedding_reads_both_row_ranges_of_a_large_table() {
    let d = device();
    // SD1.5's f32 table: 49408 × 768 floats = 151 MB > 128 MiB of one binding on lavapipe.
    let (vocab, c, t) = (49408usize, 768usize, 7usize);
    let table: Vec<f32> = (0..vocab * c).map(|i| ((i % 1009) as f32) * 1e-3 + (i / c) as f32).collect();
    let pos_v: Vec<f32> = (0..t * c).map(|i| -(i as f32) * 1e-4).collect();
    let ids_v = [0u32, 1, 43_000, 49_406, 49_407, 21_845, 49_407];
    let tt = input("emb.table", &[vocab, c], DType::F32, &table);
    let pos = input("emb.pos", &[t, c], DType::F32, &pos_v);
    let ids = Tensor::new(d, "emb.ids", &[t], DType::U32).unwrap();
    ids.upload_u32(d, &ids_v).unwrap();
    let out = Guarded::new("emb.out", &[t, c], DType::F32);
    let mut g = Graph::new(d, "embedding");
    embedding(&mut g, "emb", &ids, &tt, &pos, &out.t).unwrap();
    g.build().unwrap().run().unwrap();
    let got = out.get();
    for (ti, &id) in ids_v.iter().enumerate() {
        for ch in 0..c {
            let want = table[id as usize * c + ch] + pos_v[ti * c + ch];
            assert_eq!(got[ti * c + ch], want, "token {ti} (id {id}) channel {ch}");
        }
    }
    assert_no_validation_errors();
}

/// The derivative of `clamp(x, lo, hi)`, written from the definition: 1 on (lo, hi), 0
/// outside [lo, hi]; at x == lo and x == hi, where the derivative does not exist, the
/// subgradient 1 that torch.clamp's backward picks (`where(lo <= x && x <= hi, dy, 0)`,
/// checked on torch 2.8: `tests/golden/gen_sd.py`'s `check_clamp_rule`).
fn clamp_slope(x: f32, lo: f32, hi: f32) -> f32 {
    let inside = x > lo && x < hi;
    // No derivative at the bounds: torch's subgradient there is 1.
    let at_bound = x == lo || x == hi;
    if inside || at_bound {
        1.0
    } else {
        0.0
    }
}

/// One clamp case: values at, next to and away from both bounds, and random ones.
fn clamp_values(lo: f32, hi: f32, rng: &mut Rng) -> Vec<f32> {
    let mut x = vec![lo, hi, lo.next_down(), lo.next_up(), hi.next_down(), hi.next_up(), 0.5 * (lo + hi), lo - 1.0, hi + 1.0];
    x.extend([f32::INFINITY, f32::NEG_INFINITY, -0.0, 0.0]);
    if lo == 0.0 && hi == 1.0 {
        // An 8-bit image: 0 and 1 exactly, and every level between.
        x.extend((0..=255).map(|k| k as f32 / 255.0));
    }
    x.extend(rng.vec(1031, lo - 2.0 * (hi - lo), hi + 2.0 * (hi - lo)));
    x
}

#[test]
fn clamp_and_its_gradient() {
    let d = device();
    let mut rng = Rng::new(9);
    let h = 1e-2f32;
    let mut g = Graph::new(d, "clamp");
    let mut cases = vec![];
    // The render clamp to [0, 1] and the latent clamp to ±4.
    for (lo, hi) in [(0.0f32, 1.0f32), (-4.0, 4.0)] {
        let x = clamp_values(lo, hi, &mut rng);
        let n = x.len();
        let dy: Vec<f32> = rng.vec(n, -1.0, 1.0);
        let xp: Vec<f32> = x.iter().map(|v| v + h).collect();
        let xm: Vec<f32> = x.iter().map(|v| v - h).collect();
        let name = |what: &str| format!("clamp[{lo},{hi}].{what}");
        let (tx, tdy) = (input(&name("x"), &[n], DType::F32, &x), input(&name("dy"), &[n], DType::F32, &dy));
        let (txp, txm) = (input(&name("x+h"), &[n], DType::F32, &xp), input(&name("x-h"), &[n], DType::F32, &xm));
        let outs: Vec<Guarded> = ["y", "y+h", "y-h", "dx"].iter().map(|w| Guarded::new(&name(w), &[n], DType::F32)).collect();
        clamp(&mut g, &name("fwd"), &tx, &outs[0].t, lo, hi).unwrap();
        clamp(&mut g, &name("fwd+h"), &txp, &outs[1].t, lo, hi).unwrap();
        clamp(&mut g, &name("fwd-h"), &txm, &outs[2].t, lo, hi).unwrap();
        clamp_backward(&mut g, &name("backward"), &tx, &tdy, &outs[3].t, lo, hi).unwrap();
        cases.push((lo, hi, x, dy, (tx, tdy, txp, txm), outs));
    }
    g.build().unwrap().run().unwrap();
    for (lo, hi, x, dy, _inputs, outs) in &cases {
        let (lo, hi) = (*lo, *hi);
        let (y, yp, ym, dx) = (outs[0].get(), outs[1].get(), outs[2].get(), outs[3].get());
        let (mut at_bounds, mut away) = (0, 0);
        for i in 0..x.len() {
            let what = format!("clamp to [{lo}, {hi}] at x = {:e} (element {i})", x[i]);
            assert_eq!(y[i], x[i].clamp(lo, hi), "{what}");
            // Exactly the definition, bounds included (0 · dy is +0 or −0: compare values).
            assert_eq!(dx[i], clamp_slope(x[i], lo, hi) * dy[i], "gradient of {what}");
            at_bounds += usize::from(x[i] == lo || x[i] == hi);
            // Away from the bounds the gradient is the central difference of the forward
            // kernel: (y(x+h) − y(x−h)) / 2h is 1 inside and 0 outside, up to the rounding
            // of x ± h (≤ 1 ulp of 6 over 2h ≈ 5e-5).
            if (x[i] - lo).abs() > 2.0 * h && (x[i] - hi).abs() > 2.0 * h && x[i].is_finite() {
                let fd = (yp[i] as f64 - ym[i] as f64) / (2.0 * h as f64);
                assert!(
                    (dx[i] as f64 - fd * dy[i] as f64).abs() <= 1e-4,
                    "{what}: gradient {} vs finite difference {}",
                    dx[i],
                    fd * dy[i] as f64
                );
                away += 1;
            }
        }
        assert!(at_bounds >= 2 && away > 500, "[{lo}, {hi}]: {at_bounds} values at the bounds, {away} away from them");
        assert!(x.iter().any(|&v| v < lo - 2.0 * h) && x.iter().any(|&v| v > hi + 2.0 * h));
    }
    assert_no_validation_errors();
}
