//! Elementwise layers, upsampling, timestep embedding, grid sampling and resizes:
//! forward against CPU references from the math, every input gradient against finite
//! differences of that reference, guard regions and poisoned outputs, odd sizes.
mod nn_common;
use dstyle_engine::DType;
use dstyle_kernels::nn::act::{activation, activation_backward, geglu, geglu_backward, upsample2x, upsample2x_backward};
use dstyle_kernels::nn::sample::{grid_sample, grid_sample_backward_with, resize, resize_bilinear_backward};
use dstyle_kernels::nn::{Activation, Linear, LinearW, Resize, TimestepEmbedding};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, round_f16, Rng};
use nn_common::{f64s, fd_grad, inp, out, run};

fn erf(x: f64) -> f64 {
    // Maclaurin series below |x| = 2 (terms stay below e^4, so f64 keeps ~1e-15), the
    // continued fraction of erfc above it (converges fast there).
    if x.abs() >= 2.0 {
        let z = x.abs();
        let mut t = z;
        for k in (1..=80).rev() {
            t = z + (k as f64 / 2.0) / t;
        }
        let erfc = (-z * z).exp() / (std::f64::consts::PI.sqrt() * t);
        return x.signum() * (1.0 - erfc);
    }
    let mut sum = x;
    let mut term = x;
    let x2 = x * x;
    for n in 1..200 {
        term *= -x2 / n as f64;
        let add = term / (2 * n + 1) as f64;
        sum += add;
        if add.abs() < 1e-17 {
            break;
        }
    }
    sum * 2.0 / std::f64::consts::PI.sqrt()
}

fn act_ref(a: Activation, x: f64) -> f64 {
    match a {
        Activation::Silu => x / (1.0 + (-x).exp()),
        Activation::Gelu => 0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2)),
        Activation::QuickGelu => x / (1.0 + (-1.702 * x).exp()),
    }
}

#[test]
fn activations_forward_and_gradient() {
    let n = 1037; // not a multiple of the 256-wide workgroup
    for (ai, a) in [Activation::Silu, Activation::Gelu, Activation::QuickGelu].into_iter().enumerate() {
        for dtype in [DType::F32, DType::F16] {
            let mut rng = Rng::new(10 + ai as u64);
            let round = |v: Vec<f32>| if dtype == DType::F16 { round_f16(&v) } else { v };
            let xv = round(rng.vec(n, -7.0, 7.0));
            let dyv = round(rng.vec(n, -1.0, 1.0));
            let x = inp("act.x", &[n], dtype, &xv);
            let dy = inp("act.dy", &[n], dtype, &dyv);
            let y = out("act.y", &[n], dtype);
            let dx = out("act.dx", &[n], dtype);
            run("act", |g| {
                activation(g, "act", a, &x, &y.t).unwrap();
                activation_backward(g, "act.bwd", a, &x, &dy, &dx.t).unwrap();
            });
            let f = |xx: &[f64]| xx.iter().map(|&v| act_ref(a, v)).collect::<Vec<_>>();
            // f32: exp/erfc approximations ~1e-7 relative; f16: output rounding.
            let tol = if dtype == DType::F16 { 1e-6 } else { 1e-11 };
            assert_nmse(&format!("{a:?} {dtype:?} fwd"), &y.get(), &f(&f64s(&xv)), tol);
            let want = fd_grad(&|xx: &[f64]| f(xx), &f64s(&xv), &f64s(&dyv), 1e-5);
            let tol = if dtype == DType::F16 { 1e-6 } else { 1e-9 };
            assert_nmse(&format!("{a:?} {dtype:?} bwd"), &dx.get(), &want, tol);
        }
    }
    assert_no_validation_errors();
}

#[test]
fn gelu_is_the_erf_form_not_tanh() {
    // At x = -3 the tanh approximation differs from the erf GELU by ~1e-4 relative... and
    // at x = 2.5 by 2.7e-4 absolute: far above the kernel's error.
    let xv = vec![2.5f32, -3.0, 1.0];
    let x = inp("g.x", &[3], DType::F32, &xv);
    let y = out("g.y", &[3], DType::F32);
    run("gelu", |g| activation(g, "gelu", Activation::Gelu, &x, &y.t).unwrap());
    let got = y.get();
    for (i, &v) in xv.iter().enumerate() {
        let exact = act_ref(Activation::Gelu, v as f64);
        let v = v as f64;
        let tanh = 0.5 * v * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (v + 0.044715 * v.powi(3))).tanh());
        assert!((got[i] as f64 - exact).abs() < 2e-6, "gelu({v}) = {} vs {exact}", got[i]);
        assert!((exact - tanh).abs() > 2e-6 || i == 2, "test point {v} cannot tell erf from tanh");
    }
}

#[test]
fn geglu_forward_and_gradient() {
    let (rows, d) = (7, 45);
    let mut rng = Rng::new(3);
    let hv = rng.vec(rows * 2 * d, -3.0, 3.0);
    let dyv = rng.vec(rows * d, -1.0, 1.0);
    let h = inp("ff.proj.out", &[rows, 2 * d], DType::F32, &hv);
    let dy = inp("ff.dy", &[rows, d], DType::F32, &dyv);
    let y = out("ff.geglu", &[rows, d], DType::F32);
    let dh = out("ff.dh", &[rows, 2 * d], DType::F32);
    run("geglu", |g| {
        geglu(g, "ff.net.0", &h, &y.t).unwrap();
        geglu_backward(g, "ff.net.0.bwd", &h, &dy, &dh.t).unwrap();
    });
    let f = |hh: &[f64]| {
        let mut o = vec![0.0; rows * d];
        for r in 0..rows {
            for j in 0..d {
                o[r * d + j] = hh[r * 2 * d + j] * act_ref(Activation::Gelu, hh[r * 2 * d + d + j]);
            }
        }
        o
    };
    assert_nmse("geglu fwd", &y.get(), &f(&f64s(&hv)), 1e-11);
    let want = fd_grad(&f, &f64s(&hv), &f64s(&dyv), 1e-5);
    assert_nmse("geglu bwd", &dh.get(), &want, 1e-9);
    assert_no_validation_errors();
}

#[test]
fn linear_forward_and_gradient() {
    // 37 rows and 70 outputs: not multiples of the GEMM tile. 29 inputs: the element-load
    // GEMM on CPU devices, 30: its pair variant (the weight's rows even); both add the
    // bias in their epilogue there (f16 keeps the separate add). 128 inputs: on CPU
    // devices the loaders' padded weight rows (`LinearW::padded`, stride 144) too.
    for (dtype, fin) in [(DType::F32, 29), (DType::F16, 29), (DType::F32, 30), (DType::F32, 128), (DType::F16, 128)] {
        let (rows, fout) = (37, 70);
        let mut rng = Rng::new(4);
        let round = |v: Vec<f32>| if dtype == DType::F16 { round_f16(&v) } else { v };
        let xv = round(rng.vec(rows * fin, -1.0, 1.0));
        let wv = round(rng.vec(fout * fin, -0.5, 0.5));
        let bv = round(rng.vec(fout, -1.0, 1.0));
        let dyv = round(rng.vec(rows * fout, -1.0, 1.0));
        let lin = Linear::new(fin, fout);
        let x = inp("lin.x", &[rows, fin], dtype, &xv);
        let w = inp("to_q.weight", &[fout, fin], dtype, &wv);
        let b = inp("to_q.bias", &[fout], dtype, &bv);
        let dy = inp("lin.dy", &[rows, fout], dtype, &dyv);
        let y = out("lin.y", &[rows, fout], dtype);
        let dx = out("lin.dx", &[rows, fin], dtype);
        let padded = LinearW { lin, w: w.clone(), b: None }.padded(device()).unwrap();
        let ld = Linear::padded_stride(device(), fin);
        assert_eq!(padded.w.shape(), &[fout, ld]);
        if device().info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU && fin == 128 {
            assert_eq!(ld, 144, "CPU devices pad rows of 128 floats");
        }
        let (yp, dxp) = (out("lin.y.padded", &[rows, fout], dtype), out("lin.dx.padded", &[rows, fin], dtype));
        run("linear", |g| {
            lin.forward(g, "to_q", &x, &w, Some(&b), &y.t, false).unwrap();
            lin.backward_input(g, "to_q.bwd", &dy, &w, &dx.t, false).unwrap();
            lin.forward(g, "to_q.padded", &x, &padded.w, Some(&b), &yp.t, false).unwrap();
            lin.backward_input(g, "to_q.padded.bwd", &dy, &padded.w, &dxp.t, false).unwrap();
        });
        let (wd, bd) = (f64s(&wv), f64s(&bv));
        let f = |xx: &[f64]| {
            let mut o = vec![0.0; rows * fout];
            for r in 0..rows {
                for j in 0..fout {
                    o[r * fout + j] = bd[j] + (0..fin).map(|k| xx[r * fin + k] * wd[j * fin + k]).sum::<f64>();
                }
            }
            o
        };
        let tol = if dtype == DType::F16 { 2e-6 } else { 1e-11 };
        assert_nmse(&format!("linear {dtype:?} fwd"), &y.get(), &f(&f64s(&xv)), tol);
        let want = fd_grad(&f, &f64s(&xv), &f64s(&dyv), 0.5);
        assert_nmse(&format!("linear {dtype:?} bwd"), &dx.get(), &want, tol);
        assert_nmse(&format!("linear {dtype:?} {fin} padded fwd"), &yp.get(), &f(&f64s(&xv)), tol);
        assert_nmse(&format!("linear {dtype:?} {fin} padded bwd"), &dxp.get(), &want, tol);
    }
    assert_no_validation_errors();
}

/// linear + bias + an addend in the GEMM's epilogue (a transformer block's residual,
/// `Linear::forward_onto`): the same f32 adds as the forward and a separate add, so the
/// same bits, the addend kept; applied on CPU devices (the portable by-address GEMMs:
/// element loads at 29 inputs, pairs at 30, padded weight rows at 128).
#[test]
fn linear_forward_onto_an_addend_equals_forward_and_add() {
    // CPU devices read the portable GEMM's operands by address unless DSTYLE_GEMM_LOADS
    // says otherwise: there the epilogue takes the addend.
    let by_address =
        dstyle_kernels::core::gemm::GemmPath::for_dtype(device(), DType::F32).loads != dstyle_kernels::core::gemm::GemmLoads::Bound;
    let cpu = device().info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU && by_address;
    for (fin, bias) in [(29, true), (30, true), (30, false), (128, true)] {
        let (rows, fout) = (37, 70);
        let mut rng = Rng::new(40 + fin as u64);
        let xv = rng.vec(rows * fin, -1.0, 1.0);
        let wv = rng.vec(fout * fin, -0.5, 0.5);
        let bv = rng.vec(fout, -1.0, 1.0);
        let rv = rng.vec(rows * fout, -1.0, 1.0);
        let lin = Linear::new(fin, fout);
        let x = inp("lin.x", &[rows, fin], DType::F32, &xv);
        let w = inp("to_out.weight", &[fout, fin], DType::F32, &wv);
        let w = LinearW { lin, w, b: None }.padded(device()).unwrap().w;
        let b = inp("to_out.bias", &[fout], DType::F32, &bv);
        let r = inp("lin.res", &[rows, fout], DType::F32, &rv);
        let (y1, y2) = (out("lin.y", &[rows, fout], DType::F32), out("lin.y2", &[rows, fout], DType::F32));
        let mut done = false;
        run("linear.onto", |g| {
            lin.forward(g, "to_out", &x, &w, bias.then_some(&b), &y1.t, false).unwrap();
            done = lin.forward_onto(g, "to_out.onto", &x, &w, bias.then_some(&b), &y2.t, &r).unwrap();
        });
        assert!(done || !cpu, "{fin} inputs: forward_onto did not apply on a CPU device");
        if !done {
            continue;
        }
        let want: Vec<u32> = y1.get().iter().zip(&rv).map(|(a, b)| (a + b).to_bits()).collect();
        let got: Vec<u32> = y2.get().iter().map(|v| v.to_bits()).collect();
        assert!(got == want, "{fin} inputs, bias {bias}: linear onto the addend differs from linear + add");
        let kept = r.download_f32(device()).unwrap();
        assert!(kept.iter().zip(&rv).all(|(a, b)| a.to_bits() == b.to_bits()), "{fin} inputs: the addend changed");
    }
    assert_no_validation_errors();
}

#[test]
fn upsample2x_forward_and_gradient() {
    let (n, c, h, w) = (2, 3, 5, 7);
    let mut rng = Rng::new(5);
    let xv = rng.vec(n * c * h * w, -1.0, 1.0);
    let dyv = rng.vec(n * c * 4 * h * w, -1.0, 1.0);
    let x = inp("up.x", &[n, c, h, w], DType::F32, &xv);
    let dy = inp("up.dy", &[n, c, 2 * h, 2 * w], DType::F32, &dyv);
    let y = out("up.y", &[n, c, 2 * h, 2 * w], DType::F32);
    let dx = out("up.dx", &[n, c, h, w], DType::F32);
    run("up", |g| {
        upsample2x(g, "up_blocks.0.upsamplers.0", &x, &y.t).unwrap();
        upsample2x_backward(g, "up_blocks.0.upsamplers.0.bwd", &dy, &dx.t).unwrap();
    });
    let f = |xx: &[f64]| {
        let mut o = vec![0.0; n * c * 4 * h * w];
        for p in 0..n * c {
            for oy in 0..2 * h {
                for ox in 0..2 * w {
                    o[(p * 2 * h + oy) * 2 * w + ox] = xx[(p * h + oy / 2) * w + ox / 2];
                }
            }
        }
        o
    };
    assert_nmse("upsample fwd", &y.get(), &f(&f64s(&xv)), 0.0);
    assert_nmse("upsample bwd", &dx.get(), &fd_grad(&f, &f64s(&xv), &f64s(&dyv), 0.5), 1e-12);
    assert_no_validation_errors();
}

#[test]
fn timestep_embedding_matches_the_formula() {
    let ts = [1.0f32, 999.0, 0.0, 37.5];
    let te = TimestepEmbedding::sd15(320);
    let t = inp("timesteps", &[4], DType::F32, &ts);
    let e = out("temb", &[4, 320], DType::F32);
    run("temb", |g| te.record(g, "unet.time_proj", &t, &e.t).unwrap());
    let mut want = vec![];
    for &tv in &ts {
        let half = 160;
        let args: Vec<f64> = (0..half).map(|j| tv as f64 * (-(10000f64.ln()) * j as f64 / half as f64).exp()).collect();
        // flip_sin_to_cos: [cos | sin].
        want.extend(args.iter().map(|a| a.cos()));
        want.extend(args.iter().map(|a| a.sin()));
    }
    // GPU sin/cos of arguments up to 999 rad: absolute error ~1e-4 at worst, NMSE ≪ 1e-7.
    assert_nmse("timestep embedding", &e.get(), &want, 1e-7);
    assert_no_validation_errors();
}

fn bilerp(x: &[f64], h: usize, w: usize, fy: f64, fx: f64) -> f64 {
    let (y0, x0) = (fy.floor() as isize, fx.floor() as isize);
    let (ly, lx) = (fy - y0 as f64, fx - x0 as f64);
    let mut s = 0.0;
    for (dy, wy) in [(0, 1.0 - ly), (1, ly)] {
        for (dx, wx) in [(0, 1.0 - lx), (1, lx)] {
            let (yy, xx) = (y0 + dy, x0 + dx);
            if yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < w {
                s += wy * wx * x[yy as usize * w + xx as usize];
            }
        }
    }
    s
}

#[test]
fn grid_sample_forward_and_gradient() {
    let (n, c, h, w, ho, wo) = (2, 3, 6, 9, 5, 7);
    let mut rng = Rng::new(6);
    let xv = rng.vec(n * c * h * w, -1.0, 1.0);
    // Some points outside [-1, 1] (zero padding), and exact corners.
    let mut gv = rng.vec(n * ho * wo * 2, -1.15, 1.15);
    gv[0] = -1.0;
    gv[1] = -1.0;
    gv[2] = 1.0;
    gv[3] = 1.0;
    let dyv = rng.vec(n * c * ho * wo, -1.0, 1.0);
    let x = inp("kv.x", &[n, c, h, w], DType::F32, &xv);
    let grid = inp("kv.grid", &[n, ho, wo, 2], DType::F32, &gv);
    let dy = inp("kv.dy", &[n, c, ho, wo], DType::F32, &dyv);
    let y = out("kv.sampled", &[n, c, ho, wo], DType::F32);
    run("grid", |g| grid_sample(g, "gga.sample", &x, &grid, &y.t).unwrap());
    let f = |xx: &[f64]| {
        let mut o = vec![0.0; n * c * ho * wo];
        for b in 0..n {
            for ch in 0..c {
                for q in 0..ho * wo {
                    let gx = gv[2 * (b * ho * wo + q)] as f64;
                    let gy = gv[2 * (b * ho * wo + q) + 1] as f64;
                    let plane = &xx[(b * c + ch) * h * w..(b * c + ch + 1) * h * w];
                    o[(b * c + ch) * ho * wo + q] =
                        bilerp(plane, h, w, (gy + 1.0) / 2.0 * (h - 1) as f64, (gx + 1.0) / 2.0 * (w - 1) as f64);
                }
            }
        }
        o
    };
    assert_nmse("grid sample fwd", &y.get(), &f(&f64s(&xv)), 1e-11);
    // Linear in x, so finite differences are exact up to rounding. The scatter order is
    // nondeterministic: f32 sums of ≤ 4·(ho·wo) terms.
    let want = fd_grad(&f, &f64s(&xv), &f64s(&dyv), 0.5);
    // Both accumulation paths: the portable CAS loop, and native float atomics where the
    // device has them. The scatter order is nondeterministic: f32 sums of few terms.
    let mut paths = vec![false];
    if device().features().atomic_float_add {
        paths.push(true);
    }
    for native in paths {
        let dx = out("kv.dx", &[n, c, h, w], DType::F32);
        run("grid.bwd", |g| grid_sample_backward_with(g, "gga.sample.bwd", &dy, &grid, &dx.t, false, native).unwrap());
        assert_nmse(&format!("grid sample bwd (native atomics: {native})"), &dx.get(), &want, 1e-11);
    }
    assert_no_validation_errors();
}

fn resize_ref(x: &[f64], planes: usize, h: usize, w: usize, ho: usize, wo: usize, cubic: bool) -> Vec<f64> {
    let sc = |i: usize, o: usize| if o > 1 { (i as f32 - 1.0) / (o as f32 - 1.0) } else { 0.0 };
    let (sy, sx) = (sc(h, ho), sc(w, wo));
    let mut out = vec![0.0; planes * ho * wo];
    let a = -0.75;
    let k = |t: f64| {
        let t = t.abs();
        if t <= 1.0 {
            ((a + 2.0) * t - (a + 3.0)) * t * t + 1.0
        } else if t < 2.0 {
            ((a * t - 5.0 * a) * t + 8.0 * a) * t - 4.0 * a
        } else {
            0.0
        }
    };
    for p in 0..planes {
        let pl = &x[p * h * w..(p + 1) * h * w];
        for oy in 0..ho {
            for ox in 0..wo {
                // PyTorch computes the source coordinate in f32.
                let fy = (oy as f32 * sy) as f64;
                let fx = (ox as f32 * sx) as f64;
                let v = if cubic {
                    let (iy, ix) = (fy.floor(), fx.floor());
                    let mut s = 0.0;
                    for dy in -1..=2 {
                        for dx in -1..=2 {
                            let yy = (iy as isize + dy).clamp(0, h as isize - 1) as usize;
                            let xx = (ix as isize + dx).clamp(0, w as isize - 1) as usize;
                            s += k(fy - iy - dy as f64) * k(fx - ix - dx as f64) * pl[yy * w + xx];
                        }
                    }
                    s
                } else {
                    let (y0, x0) = ((fy as usize).min(h - 1), (fx as usize).min(w - 1));
                    let (y1, x1) = ((y0 + 1).min(h - 1), (x0 + 1).min(w - 1));
                    let (ly, lx) = (fy - y0 as f64, fx - x0 as f64);
                    (1.0 - ly) * ((1.0 - lx) * pl[y0 * w + x0] + lx * pl[y0 * w + x1])
                        + ly * ((1.0 - lx) * pl[y1 * w + x0] + lx * pl[y1 * w + x1])
                };
                out[(p * ho + oy) * wo + ox] = v;
            }
        }
    }
    out
}

#[test]
fn bilinear_resize_forward_and_gradient_up_and_down() {
    // Downscaling ~2.3x (renders to the working size), upscaling, 1-pixel outputs.
    // Also a 1-row input (scale 0: every output row reads row 0).
    for (h, w, ho, wo) in [(23, 19, 10, 8), (5, 6, 17, 13), (7, 9, 1, 4), (1, 5, 4, 9)] {
        let planes = 3;
        let mut rng = Rng::new((h * 100 + ho) as u64);
        let xv = rng.vec(planes * h * w, -1.0, 1.0);
        let dyv = rng.vec(planes * ho * wo, -1.0, 1.0);
        let x = inp("render", &[1, planes, h, w], DType::F32, &xv);
        let dy = inp("render.dy", &[1, planes, ho, wo], DType::F32, &dyv);
        let y = out("render.resized", &[1, planes, ho, wo], DType::F32);
        let dx = out("render.dx", &[1, planes, h, w], DType::F32);
        run("resize", |g| {
            resize(g, "resize", Resize::Bilinear, &x, &y.t).unwrap();
            resize_bilinear_backward(g, "resize.bwd", &dy, &dx.t).unwrap();
        });
        let f = |xx: &[f64]| resize_ref(xx, planes, h, w, ho, wo, false);
        let case = format!("bilinear {h}x{w} -> {ho}x{wo}");
        assert_nmse(&format!("{case} fwd"), &y.get(), &f(&f64s(&xv)), 1e-11);
        assert_nmse(&format!("{case} bwd"), &dx.get(), &fd_grad(&f, &f64s(&xv), &f64s(&dyv), 0.5), 1e-11);
    }
    assert_no_validation_errors();
}

#[test]
fn bicubic_resize_forward() {
    for (h, w, ho, wo) in [(10, 12, 16, 7), (31, 17, 8, 8)] {
        let planes = 3;
        let mut rng = Rng::new(77 + h as u64);
        let xv = rng.vec(planes * h * w, 0.0, 1.0);
        let x = inp("style", &[1, planes, h, w], DType::F32, &xv);
        let y = out("style.resized", &[1, planes, ho, wo], DType::F32);
        run("bicubic", |g| resize(g, "style.resize", Resize::Bicubic, &x, &y.t).unwrap());
        let want = resize_ref(&f64s(&xv), planes, h, w, ho, wo, true);
        assert_nmse(&format!("bicubic {h}x{w} -> {ho}x{wo}"), &y.get(), &want, 1e-11);
    }
    assert_no_validation_errors();
}

#[test]
fn channel_concat_is_views_for_one_image_and_copies_for_several() {
    use dstyle_kernels::core::fill;
    use dstyle_kernels::nn::ChannelConcat;
    for n in [1usize, 3] {
        let (c1, c2, h, w) = (3, 5, 4, 3);
        let cat = ChannelConcat::new(device(), "up.0.cat", n, &[c1, c2], h, w, DType::F32).unwrap();
        assert_eq!(cat.is_view(), n == 1);
        let mut g = dstyle_engine::Graph::new(device(), "cat");
        fill(&mut g, "h", cat.part(0), 1.0).unwrap();
        fill(&mut g, "skip", cat.part(1), 2.0).unwrap();
        let before = g.len();
        cat.record(&mut g, "up.0.cat").unwrap();
        assert_eq!(g.len() - before, if n == 1 { 0 } else { 2 }, "views need no node");
        g.build().unwrap().run().unwrap();
        let got = cat.out.download_f32(device()).unwrap();
        let mut want = vec![];
        for _ in 0..n {
            want.extend(vec![1.0; c1 * h * w]);
            want.extend(vec![2.0; c2 * h * w]);
        }
        assert_eq!(got, want, "n = {n}");
        // Gradient split: the parts' gradients are the matching channel ranges.
        let mut rng = Rng::new(n as u64);
        let dv = rng.vec(n * (c1 + c2) * h * w, -1.0, 1.0);
        let dout = inp("dcat", &[n, c1 + c2, h, w], DType::F32, &dv);
        let mut g = dstyle_engine::Graph::new(device(), "cat.bwd");
        let grads = cat.split_grad(&mut g, "up.0.cat.bwd", &dout).unwrap();
        g.build().unwrap().run().unwrap();
        for (i, (c0, c)) in [(0, c1), (c1, c2)].into_iter().enumerate() {
            let got = grads[i].download_f32(device()).unwrap();
            let mut want = vec![];
            for b in 0..n {
                let s = (b * (c1 + c2) + c0) * h * w;
                want.extend_from_slice(&dv[s..s + c * h * w]);
            }
            assert_eq!(got, want, "n = {n}, part {i}");
        }
    }
    assert_no_validation_errors();
}

/// `accumulate = true` adds to what the output holds (residual adds and gradient sums
/// fused into the op): linear forward and input gradient, conv input gradient, LayerNorm
/// input gradient, each equal to the previous contents plus the plain result.
#[test]
fn accumulate_flags_add_to_existing_outputs() {
    use dstyle_kernels::nn::{Conv2d, LayerNorm};
    let d = device();
    let mut rng = Rng::new(99);
    let (rows, fin, fout) = (9, 12, 20);
    let lin = Linear::new(fin, fout);
    let x = inp("x", &[rows, fin], DType::F32, &rng.vec(rows * fin, -1.0, 1.0));
    let w = inp("w", &[fout, fin], DType::F32, &rng.vec(fout * fin, -1.0, 1.0));
    let b = inp("b", &[fout], DType::F32, &rng.vec(fout, -1.0, 1.0));
    let dy = inp("dy", &[rows, fout], DType::F32, &rng.vec(rows * fout, -1.0, 1.0));
    let cv = Conv2d::new(3, 4, 3, 2, 1);
    let cw = inp("cw", &[4, 3, 3, 3], DType::F32, &rng.vec(108, -1.0, 1.0));
    let cdy = inp("cdy", &[2, 4, 3, 4], DType::F32, &rng.vec(96, -1.0, 1.0));
    let ln = LayerNorm { channels: fout, eps: 1e-5 };
    let lx = inp("lx", &[rows, fout], DType::F32, &rng.vec(rows * fout, -1.0, 1.0));
    let lg = inp("lg", &[fout], DType::F32, &rng.vec(fout, 0.5, 1.5));
    let stats = ln.stats(d, "ls", rows).unwrap();
    let shapes: [&[usize]; 4] = [&[rows, fout], &[rows, fin], &[2, 3, 5, 7], &[rows, fout]];
    let plain: Vec<_> = shapes.iter().map(|s| dstyle_engine::Tensor::new(d, "plain", s, DType::F32).unwrap()).collect();
    let acc: Vec<_> = shapes.iter().map(|s| out("acc", s, DType::F32)).collect();
    let prev: Vec<Vec<f32>> = shapes.iter().map(|s| rng.vec(s.iter().product(), -1.0, 1.0)).collect();
    for (a, p) in acc.iter().zip(&prev) {
        a.t.upload_f32(d, p).unwrap();
    }
    let ly = dstyle_engine::Tensor::new(d, "ly", &[rows, fout], DType::F32).unwrap();
    run("acc", |g| {
        for (k, (t, accumulate)) in [(&plain, false), (&acc.iter().map(|a| a.t.clone()).collect::<Vec<_>>(), true)].into_iter().enumerate()
        {
            let n = |s: &str| format!("{s}.{k}");
            lin.forward(g, &n("lin"), &x, &w, Some(&b), &t[0], accumulate).unwrap();
            lin.backward_input(g, &n("lin.bwd"), &dy, &w, &t[1], accumulate).unwrap();
            cv.backward_input(g, &n("conv.bwd"), &cdy, &cw, &t[2], accumulate).unwrap();
            ln.forward(g, &n("ln"), &lx, &lg, &lg, &ly, &stats).unwrap();
            ln.backward_input(g, &n("ln.bwd"), &lx, &dy, &lg, &stats, &t[3], accumulate).unwrap();
        }
    });
    for (i, what) in ["linear fwd", "linear bwd", "conv bwd", "layernorm bwd"].into_iter().enumerate() {
        let p = plain[i].download_f32(d).unwrap();
        let want: Vec<f64> = p.iter().zip(&prev[i]).map(|(a, b)| (*a + *b) as f64).collect();
        assert_nmse(&format!("{what} accumulate"), &acc[i].get(), &want, 1e-12);
    }
    assert_no_validation_errors();
}
