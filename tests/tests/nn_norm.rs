//! GroupNorm (plain and fused with SiLU) and LayerNorm: forward against a CPU reference
//! from the definition, input gradient against finite differences of that reference,
//! guard regions, poisoned outputs, odd sizes, f16 storage.
mod nn_common;
use dstyle_engine::DType;
use dstyle_kernels::nn::{GroupNorm, LayerNorm};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, round_f16, Rng};
use nn_common::{f64s, fd_grad, inp, out, run};

fn silu(z: f64) -> f64 {
    z / (1.0 + (-z).exp())
}

/// GroupNorm over `[n, c, hw]`: per (image, group) mean and biased variance.
fn gn_ref(x: &[f64], n: usize, c: usize, hw: usize, groups: usize, eps: f64, gamma: &[f64], beta: &[f64], act: bool) -> Vec<f64> {
    let cpg = c / groups;
    let per = cpg * hw;
    let mut y = vec![0.0; x.len()];
    for gi in 0..n * groups {
        let xs = &x[gi * per..(gi + 1) * per];
        let mean = xs.iter().sum::<f64>() / per as f64;
        let var = xs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / per as f64;
        let rstd = 1.0 / (var + eps).sqrt();
        for (i, v) in xs.iter().enumerate() {
            let ch = (gi % groups) * cpg + i / hw;
            let z = (v - mean) * rstd * gamma[ch] + beta[ch];
            y[gi * per + i] = if act { silu(z) } else { z };
        }
    }
    y
}

fn gn_case(n: usize, c: usize, h: usize, w: usize, groups: usize, silu_on: bool, dtype: DType, seed: u64) {
    let mut rng = Rng::new(seed);
    let round = |v: Vec<f32>| if dtype == DType::F16 { round_f16(&v) } else { v };
    let len = n * c * h * w;
    // A large common offset (3) checks that the variance is not computed as E[x²]−E[x]².
    let xv = round(rng.vec(len, -1.0, 1.0).iter().map(|v| v * 2.0 + 3.0).collect());
    let gv = round(rng.vec(c, 0.5, 1.5));
    let bv = round(rng.vec(c, -0.5, 0.5));
    let dyv = round(rng.vec(len, -1.0, 1.0));
    let gn = GroupNorm { groups, channels: c, eps: 1e-5, silu: silu_on };
    let x = inp("gn.x", &[n, c, h, w], dtype, &xv);
    let gamma = inp("gn.weight", &[c], dtype, &gv);
    let beta = inp("gn.bias", &[c], dtype, &bv);
    let dy = inp("gn.dy", &[n, c, h, w], dtype, &dyv);
    let y = out("gn.y", &[n, c, h, w], dtype);
    let dx = out("gn.dx", &[n, c, h, w], dtype);
    let stats = gn.stats(device(), "gn.stats", n).unwrap();
    let (gd, bd) = (f64s(&gv), f64s(&bv));
    let f = |xx: &[f64]| gn_ref(xx, n, c, h * w, groups, 1e-5, &gd, &bd, silu_on);
    let want_y = f(&f64s(&xv));
    let want_dx = fd_grad(&f, &f64s(&xv), &f64s(&dyv), 1e-4);
    // Both workgroup shapes on every device: one subgroup per group (CPU devices' default,
    // with the `pairs` kernels) and the multi-subgroup workgroup with its barriers.
    for one in [true, false] {
        y.t.upload_f32(device(), &vec![f32::NAN; len]).unwrap();
        dx.t.upload_f32(device(), &vec![f32::NAN; len]).unwrap();
        run("gn", |g| {
            gn.forward_with(g, "unet.down.0.resnets.0.norm1", &x, &gamma, &beta, &y.t, &stats, one).unwrap();
            gn.backward_input_with(g, "unet.down.0.resnets.0.norm1.bwd", &x, &dy, &gamma, &beta, &stats, &dx.t, false, one).unwrap();
        });
        let label = format!("groupnorm n{n} c{c} {h}x{w} g{groups} silu={silu_on} {dtype:?} one_subgroup={one}");
        // f32: two-pass statistics, error ~1e-7 relative; f16: output rounding (2^-11 relative).
        let tol = if dtype == DType::F16 { 2e-6 } else { 1e-10 };
        assert_nmse(&format!("{label} fwd"), &y.get(), &want_y, tol);
        // The gradient subtracts two group means from dy·gamma: cancellation costs a few bits
        // more than the forward; FD truncation with h = 1e-4 is ~1e-8 relative.
        let tol = if dtype == DType::F16 { 1e-5 } else { 1e-8 };
        assert_nmse(&format!("{label} bwd"), &dx.get(), &want_dx, tol);
    }
}

#[test]
fn groupnorm_forward_and_input_gradient() {
    // 64 channels in 32 groups (2 per group), odd spatial sizes; and 4 groups of 3 channels.
    // In f32 on CPU devices these take the `pairs` variants too, a channel that starts or
    // ends inside a pair reading that element singly; 1x1 images (the UNet's last level at
    // a small latent) have a single element per channel.
    gn_case(2, 64, 3, 5, 32, false, DType::F32, 1);
    gn_case(2, 64, 1, 1, 8, true, DType::F32, 8);
    gn_case(1, 12, 1, 1, 4, false, DType::F32, 9);
    gn_case(2, 64, 3, 5, 32, true, DType::F32, 2);
    gn_case(1, 12, 7, 9, 4, true, DType::F32, 3);
    gn_case(2, 64, 3, 5, 32, true, DType::F16, 4);
    // Even pixel counts take the `pairs` variants in f32 where the portable kernels read
    // by address (CPU devices): 12 pairs per channel against a 64-invocation workgroup.
    gn_case(2, 64, 4, 6, 32, true, DType::F32, 6);
    gn_case(1, 12, 2, 9, 4, false, DType::F32, 7);
    // Groups of 4 × 1200 = 4800 elements, above SMALL_GROUP: the 256-invocation
    // workgroup, channel boundaries not aligned with it.
    const { assert!(4 * 40 * 30 > dstyle_kernels::nn::norm::SMALL_GROUP) };
    gn_case(1, 8, 40, 30, 2, true, DType::F32, 5);
    assert_no_validation_errors();
}

/// Statistics that E[x²]−E[x]² would get wrong: groups of 4800 and 60 elements around 300
/// with a spread of ±1, a few elements outliers at +5 (some lanes' first elements among
/// them: the shift of the one-pass statistics). f32 forward against the f64 reference;
/// E[x²]−E[x]², even per lane of the workgroup, misses it (NMSE ~1e-6).
#[test]
fn groupnorm_statistics_of_a_large_mean_with_outliers() {
    for (n, c, h, w, groups) in [(1, 8, 40, 30, 2), (2, 12, 4, 5, 4)] {
        let mut rng = Rng::new(40 + c as u64);
        let len = n * c * h * w;
        let xv: Vec<f32> =
            rng.vec(len, -1.0, 1.0).iter().enumerate().map(|(i, v)| 300.0 + v + if i % 331 == 2 { 5.0 } else { 0.0 }).collect();
        let gv = rng.vec(c, 0.5, 1.5);
        let bv = rng.vec(c, -0.5, 0.5);
        let gn = GroupNorm { groups, channels: c, eps: 1e-5, silu: false };
        let x = inp("gn.x", &[n, c, h, w], DType::F32, &xv);
        let gamma = inp("gn.weight", &[c], DType::F32, &gv);
        let beta = inp("gn.bias", &[c], DType::F32, &bv);
        let y = out("gn.y", &[n, c, h, w], DType::F32);
        let stats = gn.stats(device(), "gn.stats", n).unwrap();
        let want = gn_ref(&f64s(&xv), n, c, h * w, groups, 1e-5, &f64s(&gv), &f64s(&bv), false);
        for one in [true, false] {
            run("gn", |g| gn.forward_with(g, "vae.norm", &x, &gamma, &beta, &y.t, &stats, one).unwrap());
            // The f32 rounding of x * a + b at |x * a| ~ 500 (ulp 6e-5 against outputs of ~1)
            // bounds this at ~1e-8, the two-pass statistics alike.
            assert_nmse(&format!("groupnorm large mean n{n} c{c} {h}x{w} g{groups} one_subgroup={one}"), &y.get(), &want, 1e-7);
        }
    }
    assert_no_validation_errors();
}

#[test]
fn groupnorm_accumulates_into_an_existing_gradient() {
    let (n, c, h, w) = (1, 8, 4, 3);
    let mut rng = Rng::new(9);
    let xv = rng.vec(n * c * h * w, -1.0, 1.0);
    let dyv = rng.vec(n * c * h * w, -1.0, 1.0);
    let prev = rng.vec(n * c * h * w, -1.0, 1.0);
    let ones = vec![1.0; c];
    let zeros = vec![0.0; c];
    let gn = GroupNorm { groups: 2, channels: c, eps: 1e-6, silu: false };
    let x = inp("x", &[n, c, h, w], DType::F32, &xv);
    let dy = inp("dy", &[n, c, h, w], DType::F32, &dyv);
    let gamma = inp("gamma", &[c], DType::F32, &ones);
    let beta = inp("beta", &[c], DType::F32, &zeros);
    let y = out("y", &[n, c, h, w], DType::F32);
    let dx = out("dx", &[n, c, h, w], DType::F32);
    dx.t.upload_f32(device(), &prev).unwrap();
    let stats = gn.stats(device(), "stats", n).unwrap();
    run("gn.acc", |g| {
        gn.forward(g, "gn", &x, &gamma, &beta, &y.t, &stats).unwrap();
        gn.backward_input(g, "gn.bwd", &x, &dy, &gamma, &beta, &stats, &dx.t, true).unwrap();
    });
    let f = |xx: &[f64]| gn_ref(xx, n, c, h * w, 2, 1e-6, &f64s(&ones), &f64s(&zeros), false);
    let mut want = fd_grad(&f, &f64s(&xv), &f64s(&dyv), 1e-4);
    want.iter_mut().zip(&prev).for_each(|(a, b)| *a += *b as f64);
    assert_nmse("groupnorm bwd accumulate", &dx.get(), &want, 1e-8);
    assert_no_validation_errors();
}

/// dx = ∂L/∂x + an addend in one kernel (the gradient of a resnet's input, which its
/// shortcut already has), the addend left as it was.
#[test]
fn groupnorm_input_gradient_onto_an_addend() {
    for (n, c, h, w, groups) in [(1usize, 8usize, 4usize, 3usize, 2usize), (2, 12, 3, 5, 4)] {
        let mut rng = Rng::new(31 + c as u64);
        let len = n * c * h * w;
        let (xv, dyv, prev) = (rng.vec(len, -1.0, 1.0), rng.vec(len, -1.0, 1.0), rng.vec(len, -1.0, 1.0));
        let gv = rng.vec(c, 0.5, 1.5);
        let bv = rng.vec(c, -0.5, 0.5);
        let gn = GroupNorm { groups, channels: c, eps: 1e-6, silu: true };
        let x = inp("x", &[n, c, h, w], DType::F32, &xv);
        let dy = inp("dy", &[n, c, h, w], DType::F32, &dyv);
        let addend = inp("addend", &[n, c, h, w], DType::F32, &prev);
        let gamma = inp("gamma", &[c], DType::F32, &gv);
        let beta = inp("beta", &[c], DType::F32, &bv);
        let y = out("y", &[n, c, h, w], DType::F32);
        let dx = out("dx", &[n, c, h, w], DType::F32);
        let stats = gn.stats(device(), "stats", n).unwrap();
        let mut done = false;
        run("gn.onto", |g| {
            gn.forward(g, "gn", &x, &gamma, &beta, &y.t, &stats).unwrap();
            done = gn.backward_input_onto(g, "gn.bwd", &x, &dy, &gamma, &beta, &stats, &dx.t, &addend).unwrap();
        });
        // CPU devices read f32 by address: the one-pass form applies there.
        let cpu = device().info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU;
        assert_eq!(done, cpu, "backward_input_onto applied: {done}");
        if done {
            let f = |xx: &[f64]| gn_ref(xx, n, c, h * w, groups, 1e-6, &f64s(&gv), &f64s(&bv), true);
            let mut want = fd_grad(&f, &f64s(&xv), &f64s(&dyv), 1e-4);
            want.iter_mut().zip(&prev).for_each(|(a, b)| *a += *b as f64);
            assert_nmse(&format!("groupnorm bwd onto n{n} c{c} {h}x{w}"), &dx.get(), &want, 1e-8);
            let kept = addend.download_f32(device()).unwrap();
            assert!(kept.iter().zip(&prev).all(|(a, b)| a.to_bits() == b.to_bits()), "the addend changed");
        }
    }
    assert_no_validation_errors();
}

fn ln_ref(x: &[f64], c: usize, eps: f64, gamma: &[f64], beta: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; x.len()];
    for (r, row) in x.chunks(c).enumerate() {
        let mean = row.iter().sum::<f64>() / c as f64;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / c as f64;
        let rstd = 1.0 / (var + eps).sqrt();
        for i in 0..c {
            y[r * c + i] = (row[i] - mean) * rstd * gamma[i] + beta[i];
        }
    }
    y
}

fn ln_case(rows: usize, c: usize, dtype: DType, seed: u64) {
    let mut rng = Rng::new(seed);
    let round = |v: Vec<f32>| if dtype == DType::F16 { round_f16(&v) } else { v };
    let xv = round(rng.vec(rows * c, -2.0, 2.0).iter().map(|v| v + 1.0).collect());
    let gv = round(rng.vec(c, 0.5, 1.5));
    let bv = round(rng.vec(c, -0.5, 0.5));
    let dyv = round(rng.vec(rows * c, -1.0, 1.0));
    let ln = LayerNorm { channels: c, eps: 1e-5 };
    let x = inp("ln.x", &[rows, c], dtype, &xv);
    let gamma = inp("ln.weight", &[c], dtype, &gv);
    let beta = inp("ln.bias", &[c], dtype, &bv);
    let dy = inp("ln.dy", &[rows, c], dtype, &dyv);
    let y = out("ln.y", &[rows, c], dtype);
    let dx = out("ln.dx", &[rows, c], dtype);
    let stats = ln.stats(device(), "ln.stats", rows).unwrap();
    run("ln", |g| {
        ln.forward(g, "unet.mid.attentions.0.transformer_blocks.0.norm1", &x, &gamma, &beta, &y.t, &stats).unwrap();
        ln.backward_input(g, "unet.mid.attentions.0.transformer_blocks.0.norm1.bwd", &x, &dy, &gamma, &stats, &dx.t, false).unwrap();
    });
    let (gd, bd) = (f64s(&gv), f64s(&bv));
    let f = |xx: &[f64]| ln_ref(xx, c, 1e-5, &gd, &bd);
    let tol = if dtype == DType::F16 { 2e-6 } else { 1e-10 };
    assert_nmse(&format!("layernorm {rows}x{c} {dtype:?} fwd"), &y.get(), &f(&f64s(&xv)), tol);
    let want = fd_grad(&f, &f64s(&xv), &f64s(&dyv), 1e-4);
    let tol = if dtype == DType::F16 { 1e-5 } else { 1e-8 };
    assert_nmse(&format!("layernorm {rows}x{c} {dtype:?} bwd"), &dx.get(), &want, tol);
}

#[test]
fn layernorm_forward_and_input_gradient() {
    // 77 rows like CLIP's sequence; widths below, at and above the 64-wide workgroup.
    ln_case(77, 40, DType::F32, 1);
    ln_case(5, 200, DType::F32, 2);
    ln_case(9, 64, DType::F16, 3);
    // Even f32 widths take the one-subgroup-per-row `rows` variants where the portable
    // kernels read by address (CPU devices); an odd width the workgroup kernels.
    ln_case(6, 33, DType::F32, 4);
    assert_no_validation_errors();
}

#[test]
fn layernorm_accumulates_into_an_existing_gradient() {
    let (rows, c) = (11, 32);
    let mut rng = Rng::new(10);
    let xv = rng.vec(rows * c, -1.0, 1.0);
    let gv = rng.vec(c, 0.5, 1.5);
    let bv = rng.vec(c, -0.5, 0.5);
    let dyv = rng.vec(rows * c, -1.0, 1.0);
    let prev = rng.vec(rows * c, -1.0, 1.0);
    let ln = LayerNorm { channels: c, eps: 1e-5 };
    let x = inp("ln.x", &[rows, c], DType::F32, &xv);
    let gamma = inp("ln.weight", &[c], DType::F32, &gv);
    let beta = inp("ln.bias", &[c], DType::F32, &bv);
    let dy = inp("ln.dy", &[rows, c], DType::F32, &dyv);
    let y = out("ln.y", &[rows, c], DType::F32);
    let dx = out("ln.dx", &[rows, c], DType::F32);
    dx.t.upload_f32(device(), &prev).unwrap();
    let stats = ln.stats(device(), "ln.stats", rows).unwrap();
    run("ln.acc", |g| {
        ln.forward(g, "ln", &x, &gamma, &beta, &y.t, &stats).unwrap();
        ln.backward_input(g, "ln.bwd", &x, &dy, &gamma, &stats, &dx.t, true).unwrap();
    });
    let (gd, bd) = (f64s(&gv), f64s(&bv));
    let f = |xx: &[f64]| ln_ref(xx, c, 1e-5, &gd, &bd);
    let mut want = fd_grad(&f, &f64s(&xv), &f64s(&dyv), 1e-4);
    want.iter_mut().zip(&prev).for_each(|(a, b)| *a += *b as f64);
    assert_nmse("layernorm bwd accumulate", &dx.get(), &want, 1e-8);
    assert_no_validation_errors();
}

#[test]
fn norm_shape_errors_name_the_tensor() {
    let d = device();
    let gn = GroupNorm { groups: 32, channels: 64, eps: 1e-5, silu: false };
    let x = dstyle_engine::Tensor::new(d, "vae.mid.norm.x", &[1, 60, 4, 4], DType::F32).unwrap();
    let g1 = dstyle_engine::Tensor::new(d, "vae.mid.norm.weight", &[64], DType::F32).unwrap();
    let st = gn.stats(d, "s", 1).unwrap();
    let mut g = dstyle_engine::Graph::new(d, "bad");
    let e = gn.forward(&mut g, "n", &x, &g1, &g1, &x, &st).unwrap_err().to_string();
    assert!(e.contains("vae.mid.norm.x") && e.contains("[1, 60, 4, 4]"), "{e}");
}

/// 3 images of 64 channels at 512² (201 MB of f32) exceed one binding's range (128 MiB
/// on lavapipe): GroupNorm splits the work into chunks of whole groups. The groups on
/// both sides of the chunk boundary (and the first and last) are checked against the
/// definition, forward and input gradient (with dy = x, so no fourth buffer is needed).
#[test]
fn groupnorm_splits_work_beyond_max_storage_buffer_range() {
    let d = device();
    let (n, c, h, w, groups) = (3usize, 64usize, 512usize, 512usize, 32usize);
    let len = n * c * h * w;
    assert!(len * 4 > d.info().max_storage_buffer_range as usize);
    let mut rng = Rng::new(17);
    let xv: Vec<f32> = rng.vec(len, -1.0, 1.0).iter().map(|v| v + 0.5).collect();
    let gv = rng.vec(c, 0.5, 1.5);
    let bv = rng.vec(c, -0.5, 0.5);
    let gn = GroupNorm { groups, channels: c, eps: 1e-6, silu: true };
    let x = inp("vae.down.0.norm.x", &[n, c, h, w], DType::F32, &xv);
    let gamma = inp("vae.down.0.norm.weight", &[c], DType::F32, &gv);
    let beta = inp("vae.down.0.norm.bias", &[c], DType::F32, &bv);
    let y = dstyle_engine::Tensor::new(d, "vae.down.0.norm.y", &[n, c, h, w], DType::F32).unwrap();
    let dx = dstyle_engine::Tensor::new(d, "vae.down.0.norm.dx", &[n, c, h, w], DType::F32).unwrap();
    let stats = gn.stats(d, "vae.down.0.norm.stats", n).unwrap();
    run("gn.big", |g| {
        gn.forward(g, "vae.down.0.norm", &x, &gamma, &beta, &y, &stats).unwrap();
        gn.backward_input(g, "vae.down.0.norm.bwd", &x, &x, &gamma, &beta, &stats, &dx, false).unwrap();
    });
    let (gy, gdx) = (y.download_f32(d).unwrap(), dx.download_f32(d).unwrap());
    let per = (c / groups) * h * w;
    let chunk = d.info().max_storage_buffer_range as usize / 4 / per;
    assert!(chunk < n * groups, "the test must cross a chunk boundary");
    for gi in [0, chunk - 1, chunk, n * groups - 1] {
        // One group as its own 1-image, 1-group problem with that group's channels.
        let c0 = (gi % groups) * (c / groups);
        let (gg, bb) = (f64s(&gv[c0..c0 + c / groups]), f64s(&bv[c0..c0 + c / groups]));
        let xs = f64s(&xv[gi * per..(gi + 1) * per]);
        let want = gn_ref(&xs, 1, c / groups, h * w, 1, 1e-6, &gg, &bb, true);
        assert_nmse(&format!("big groupnorm fwd, group {gi}"), &gy[gi * per..(gi + 1) * per], &want, 1e-9);
        // Input gradient from the closed form (dy = x), checked against the kernel.
        let mean = xs.iter().sum::<f64>() / per as f64;
        let var = xs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / per as f64;
        let rstd = 1.0 / (var + 1e-6).sqrt();
        let hw = h * w;
        let gd: Vec<f64> = (0..per)
            .map(|i| {
                let xh = (xs[i] - mean) * rstd;
                let z = xh * gg[i / hw] + bb[i / hw];
                let s = 1.0 / (1.0 + (-z).exp());
                xs[i] * s * (1.0 + z * (1.0 - s)) * gg[i / hw]
            })
            .collect();
        let m1 = gd.iter().sum::<f64>() / per as f64;
        let m2 = gd.iter().zip(&xs).map(|(g, x)| g * (x - mean) * rstd).sum::<f64>() / per as f64;
        let want: Vec<f64> = (0..per).map(|i| rstd * (gd[i] - m1 - (xs[i] - mean) * rstd * m2)).collect();
        // f32 sums over half a million elements: ~1e-6 relative.
        assert_nmse(&format!("big groupnorm bwd, group {gi}"), &gdx[gi * per..(gi + 1) * per], &want, 1e-8);
    }
    assert_no_validation_errors();
}
