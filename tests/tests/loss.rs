//! The Attention-Aware Loss (docs/method.md §4) against a CPU reference from the math, and its
//! gradient against central finite differences of that reference.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::method::loss::{AttentionLoss, LayerInputs};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, input, Guarded, Rng};

const LAMBDA: f64 = 0.1;

struct Layer {
    dims: [usize; 4],
    a: Vec<f32>,
    s: Vec<f32>,
    c: Vec<f32>,
    m: Vec<f32>,
}

fn normalise(x: &[f64]) -> Vec<f64> {
    let mean = x.iter().sum::<f64>() / x.len() as f64;
    let c: Vec<f64> = x.iter().map(|v| v - mean).collect();
    let r = c.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-6);
    c.iter().map(|v| v / r).collect()
}

/// (L_s, L_c) of one layer from docs/method.md §4, with `a` in f64 so it can be perturbed.
fn layer_loss(l: &Layer, a: &[f64]) -> (f64, f64) {
    let [v, h, t, d] = l.dims;
    let (mut es, mut ec, mut msum) = (0.0, 0.0, 0.0);
    for vi in 0..v {
        for ti in 0..t {
            msum += l.m[vi * t + ti] as f64;
        }
    }
    for vi in 0..v {
        for hi in 0..h {
            for ti in 0..t {
                let row = ((vi * h + hi) * t + ti) * d;
                let m = l.m[vi * t + ti] as f64;
                let na = normalise(&a[row..row + d]);
                let f = |x: &[f32]| normalise(&x[row..row + d].iter().map(|&v| v as f64).collect::<Vec<_>>());
                let (ns, nc) = (f(&l.s), f(&l.c));
                for k in 0..d {
                    es += m * (na[k] - ns[k]).powi(2);
                    ec += m * (na[k] - nc[k]).powi(2);
                }
            }
        }
    }
    let den = (h * d) as f64 * msum + 1e-6;
    (es / den, ec / den)
}

fn random_layer(rng: &mut Rng, dims: [usize; 4], degenerate_row: bool) -> Layer {
    let n: usize = dims.iter().product();
    let mut a = rng.vec(n, -1.0, 1.0);
    if degenerate_row {
        // A row whose centred norm is below 1e-6: the clamp branch of n(x).
        // Row 0 (view 0, head 0, token 0), whose mask is 1.
        for k in 0..dims[3] {
            a[k] = 1e-8 * k as f32;
        }
    }
    let m = (0..dims[0] * dims[2]).map(|i| if i % 3 == 1 { 0.0 } else { 1.0 }).collect();
    Layer { dims, a, s: rng.vec(n, -1.0, 1.0), c: rng.vec(n, -1.0, 1.0), m }
}

fn gpu(layers: &[Layer]) -> (Vec<f32>, Vec<f32>, f32, Vec<Vec<f32>>) {
    let d = device();
    let mut g = Graph::new(d, "loss");
    let mut loss = AttentionLoss::new(&g, "loss", layers.len(), LAMBDA as f32).unwrap();
    loss.begin(&mut g, "loss").unwrap();
    let mut keep = vec![];
    for (i, l) in layers.iter().enumerate() {
        let [v, h, t, dd] = l.dims;
        let ta = input(&format!("loss.{i}.taps"), &l.dims, DType::F32, &l.a);
        let ts = input(&format!("loss.{i}.style"), &l.dims, DType::F32, &l.s);
        let tc = input(&format!("loss.{i}.content"), &l.dims, DType::F32, &l.c);
        let tm = input(&format!("loss.{i}.mask"), &[v, t], DType::F32, &l.m);
        let x = LayerInputs { taps: &ta, style: &ts, content: &tc, mask: &tm };
        loss.forward(&mut g, &format!("loss.{i}"), i, x).unwrap();
        let grad = Guarded::new(&format!("loss.{i}.grad"), &[v, h, t, dd], DType::F32);
        keep.push((ta, ts, tc, tm, grad));
    }
    for (i, (ta, ts, tc, tm, grad)) in keep.iter().enumerate().rev() {
        let x = LayerInputs { taps: ta, style: ts, content: tc, mask: tm };
        loss.backward(&mut g, &format!("loss.{i}.bwd"), i, x, &grad.t, 1.0).unwrap();
    }
    g.build().unwrap().run().unwrap();
    let grads = keep.iter().map(|k| k.4.get()).collect();
    (loss.loss_style.download_f32(d).unwrap(), loss.loss_content.download_f32(d).unwrap(), loss.total.download_f32(d).unwrap()[0], grads)
}

#[test]
fn loss_and_gradient_match_the_math() {
    let mut rng = Rng::new(5);
    let layers = vec![random_layer(&mut rng, [2, 3, 5, 4], true), random_layer(&mut rng, [1, 2, 7, 40], false)];
    let (ls, lc, total, grads) = gpu(&layers);
    let mut want_total = 0.0;
    for (i, l) in layers.iter().enumerate() {
        let a: Vec<f64> = l.a.iter().map(|&v| v as f64).collect();
        let (s, c) = layer_loss(l, &a);
        // f32 sums of O(1) terms: relative error ~1e-6.
        assert!((ls[i] as f64 - s).abs() <= 1e-5 * s.abs().max(1e-3), "L_s[{i}] {} vs {s}", ls[i]);
        assert!((lc[i] as f64 - c).abs() <= 1e-5 * c.abs().max(1e-3), "L_c[{i}] {} vs {c}", lc[i]);
        want_total += s + LAMBDA * c;
        // Central differences of the f64 reference, every element.
        let eps = 1e-6;
        let mut fd = vec![0f64; a.len()];
        for k in 0..a.len() {
            // Rows in the clamp branch scale by 1/eps_norm = 1e6: use a smaller step there.
            let step = if l.dims[3] == 4 && k < 4 { 1e-11 } else { eps };
            let mut ap = a.clone();
            ap[k] += step;
            let (sp, cp) = layer_loss(l, &ap);
            ap[k] -= 2.0 * step;
            let (sm, cm) = layer_loss(l, &ap);
            fd[k] = ((sp + LAMBDA * cp) - (sm + LAMBDA * cm)) / (2.0 * step);
        }
        // f32 gradient vs f64 differences: NMSE well under 1e-8.
        assert_nmse(&format!("dL/dtaps layer {i}"), &grads[i], &fd, 1e-8);
        if i == 0 {
            // The clamped row has a large, non-zero gradient of its own.
            assert_nmse("clamped row", &grads[0][..4], &fd[..4], 1e-8);
            assert!(fd[..4].iter().any(|g| g.abs() > 1.0));
        }
        // Masked-out tokens get no gradient.
        let [_, h, t, d] = l.dims;
        for (j, &m) in l.m.iter().enumerate() {
            if m == 0.0 {
                let (v, tt) = (j / t, j % t);
                for hh in 0..h {
                    let row = ((v * h + hh) * t + tt) * d;
                    assert!(grads[i][row..row + d].iter().all(|&g| g == 0.0), "masked token {j} has a gradient");
                }
            }
        }
    }
    assert!((total as f64 - want_total).abs() <= 1e-5 * want_total, "total {total} vs {want_total}");
    assert_no_validation_errors();
}

#[test]
fn identical_targets_give_zero_loss_and_mismatched_shapes_are_errors() {
    let d = device();
    let mut rng = Rng::new(6);
    let mut l = random_layer(&mut rng, [1, 2, 3, 8], false);
    // Targets that differ from the taps only by an affine map per row normalise equally.
    l.s = l.a.iter().map(|v| 2.0 * v + 0.5).collect();
    l.c = l.a.clone();
    let (ls, lc, _, grads) = gpu(&[l]);
    assert!(ls[0].abs() < 1e-6 && lc[0].abs() < 1e-6, "{ls:?} {lc:?}");
    assert!(grads[0].iter().all(|g| g.abs() < 1e-4));
    let mut g = Graph::new(d, "loss.bad");
    let mut loss = AttentionLoss::new(&g, "loss.bad", 1, 0.1).unwrap();
    let a = Tensor::new(d, "bad.taps", &[1, 2, 3, 8], DType::F32).unwrap();
    let m = Tensor::new(d, "bad.mask", &[1, 4], DType::F32).unwrap();
    let e = loss.forward(&mut g, "loss.bad", 0, LayerInputs { taps: &a, style: &a, content: &a, mask: &m }).unwrap_err().to_string();
    assert!(e.contains("bad.mask") && e.contains("[1, 3]"), "{e}");
}
