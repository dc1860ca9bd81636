//! conv2d forward and input gradient against a CPU reference written from the
//! definition, finite differences of that reference, guard regions, poisoned outputs,
//! odd shapes (not multiples of the 64×32 register tile) and the f16 storage variant.
mod nn_common;
use dstyle_engine::DType;
use dstyle_kernels::core::gemm::{GemmLoads, GemmPath};
use dstyle_kernels::nn::{Conv2d, ConvPlan};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, round_f16, Rng};
use nn_common::{f64s, fd_grad_at, inp, out, run, spread};

/// y[n,co,oy,ox] = b[co] + Σ w[co,ci,ky,kx] x[n,ci,oy·s−pt+ky, ox·s−pl+kx] (zero outside).
fn conv_ref(c: &Conv2d, n: usize, h: usize, w: usize, x: &[f64], wt: &[f64], b: Option<&[f64]>) -> Vec<f64> {
    let (ho, wo) = c.out_hw(h, w);
    let [kh, kw] = c.k;
    let mut y = vec![0.0; n * c.cout * ho * wo];
    for ni in 0..n {
        for co in 0..c.cout {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut s = b.map_or(0.0, |b| b[co]);
                    for ci in 0..c.cin {
                        for ky in 0..kh {
                            let iy = (oy * c.stride + ky) as isize - c.pad[0] as isize;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            for kx in 0..kw {
                                let ix = (ox * c.stride + kx) as isize - c.pad[2] as isize;
                                if ix < 0 || ix >= w as isize {
                                    continue;
                                }
                                s += wt[((co * c.cin + ci) * kh + ky) * kw + kx]
                                    * x[((ni * c.cin + ci) * h + iy as usize) * w + ix as usize];
                            }
                        }
                    }
                    y[((ni * c.cout + co) * ho + oy) * wo + ox] = s;
                }
            }
        }
    }
    y
}

struct Case {
    label: &'static str,
    conv: Conv2d,
    n: usize,
    h: usize,
    w: usize,
    bias: bool,
}

fn cases() -> Vec<Case> {
    vec![
        // 70 output channels and 9x11 pixels: neither fills the 64-row x 32-pixel tile.
        Case { label: "3x3 s1 p1", conv: Conv2d::k3(5, 70), n: 2, h: 9, w: 11, bias: true },
        // Widths that PAIR3_TN (8) divides take the pixel-pair kernels (`bda_pair3`) where
        // f32 is read by address: tiles end mid-row, and the padding rows differ top and
        // bottom; 10 is even but not a multiple of 8 (the `bda` kernels).
        Case { label: "3x3 s1 p1 width 16", conv: Conv2d::k3(5, 70), n: 2, h: 9, w: 16, bias: true },
        Case { label: "3x3 s1 p1 width 10", conv: Conv2d::k3(5, 70), n: 2, h: 9, w: 10, bias: true },
        // The pair kernels read the weights as pairs too and need an even number of them
        // (3 x 10 x 9 here); an odd number (3 x 9 x 9, the next case) takes `bda`.
        Case {
            label: "3x3 s1 pad (0,2,1,1) width 40",
            conv: Conv2d { cin: 3, cout: 10, k: [3, 3], stride: 1, pad: [0, 2, 1, 1] },
            n: 1,
            h: 7,
            w: 40,
            bias: true,
        },
        Case { label: "3x3 s1 p1 width 16, odd weight count", conv: Conv2d::k3(3, 9), n: 1, h: 5, w: 16, bias: true },
        Case { label: "3x3 s2 p1", conv: Conv2d::new(6, 9, 3, 2, 1), n: 2, h: 9, w: 10, bias: true },
        Case { label: "3x3 s2 vae pad (0,1,0,1)", conv: Conv2d::vae_down(7), n: 1, h: 10, w: 9, bias: true },
        // Output widths that PAIR3_TN divides take the stride-2 pair kernel forward
        // (`PAIR_S2`): left padding 1 (the UNet's downsamplers) and 0 (the VAE's), odd
        // heights, 20 channels (a partial 16-channel subgroup tile).
        Case { label: "3x3 s2 p1 width 32", conv: Conv2d::new(6, 20, 3, 2, 1), n: 2, h: 7, w: 32, bias: true },
        Case { label: "3x3 s2 vae pad width 16", conv: Conv2d::vae_down(20), n: 2, h: 9, w: 16, bias: true },
        Case { label: "1x1", conv: Conv2d::k1(13, 11), n: 3, h: 5, w: 7, bias: false },
        // Few input channels (the conv_ins): most of the input gradient's channel tile is
        // past the last channel; 4 channels 3x3, and 1 channel 5x3 with uneven padding.
        Case { label: "3x3 s1 p1 cin 4", conv: Conv2d::k3(4, 19), n: 2, h: 9, w: 13, bias: true },
        Case {
            label: "5x3 s1 pad (2,1,0,2) cin 1",
            conv: Conv2d { cin: 1, cout: 6, k: [5, 3], stride: 1, pad: [2, 1, 0, 2] },
            n: 3,
            h: 8,
            w: 7,
            bias: false,
        },
        // The portable kernels take the kernel size and stride as push constants: a shape
        // no SD layer has (5x3, stride 3, nine input-gradient phases) runs the same pipeline.
        Case {
            label: "5x3 s3 pad (2,1,0,2)",
            conv: Conv2d { cin: 4, cout: 6, k: [5, 3], stride: 3, pad: [2, 1, 0, 2] },
            n: 2,
            h: 11,
            w: 10,
            bias: true,
        },
    ]
}

fn run_forward(c: &Case, dtype: DType, accumulate: bool, seed: u64) -> (Vec<f32>, Vec<f64>) {
    run_forward_plan(c, dtype, accumulate, seed, None)
}

fn run_forward_plan(c: &Case, dtype: DType, accumulate: bool, seed: u64, plan: Option<ConvPlan>) -> (Vec<f32>, Vec<f64>) {
    let cv = c.conv;
    let (ho, wo) = cv.out_hw(c.h, c.w);
    let mut rng = Rng::new(seed);
    let round = |v: Vec<f32>| if dtype == DType::F16 { round_f16(&v) } else { v };
    let xv = round(rng.vec(c.n * cv.cin * c.h * c.w, -1.0, 1.0));
    let wv = round(rng.vec(cv.cout * cv.cin * cv.k[0] * cv.k[1], -0.5, 0.5));
    let bv = round(rng.vec(cv.cout, -1.0, 1.0));
    let y0 = round(rng.vec(c.n * cv.cout * ho * wo, -1.0, 1.0));
    let x = inp("conv.x", &[c.n, cv.cin, c.h, c.w], dtype, &xv);
    let w = inp("conv.w", &[cv.cout, cv.cin, cv.k[0], cv.k[1]], dtype, &wv);
    let b = inp("conv.b", &[cv.cout], dtype, &bv);
    let y = out("conv.y", &[c.n, cv.cout, ho, wo], dtype);
    if accumulate {
        y.t.upload_f32(device(), &y0).unwrap();
    }
    run("conv.fwd", |g| match plan {
        Some(pl) => cv.forward_plan(g, "unet.conv_in", &x, &w, c.bias.then_some(&b), &y.t, accumulate, pl).unwrap(),
        None => cv.forward(g, "unet.conv_in", &x, &w, c.bias.then_some(&b), &y.t, accumulate).unwrap(),
    });
    let mut want = conv_ref(&cv, c.n, c.h, c.w, &f64s(&xv), &f64s(&wv), c.bias.then(|| f64s(&bv)).as_deref());
    if accumulate {
        want.iter_mut().zip(&y0).for_each(|(a, b)| *a += *b as f64);
    }
    (y.get(), want)
}

#[test]
fn conv2d_forward_matches_reference_f32() {
    for c in cases() {
        let (got, want) = run_forward(&c, DType::F32, false, 1);
        // f32 accumulation over ≤ 63 terms of magnitude ≤ 0.5: error ~1e-7 relative.
        assert_nmse(&format!("conv2d fwd {} f32", c.label), &got, &want, 1e-10);
        let (got, want) = run_forward(&c, DType::F32, true, 2);
        assert_nmse(&format!("conv2d fwd {} f32 accumulate", c.label), &got, &want, 1e-10);
    }
    assert_no_validation_errors();
}

/// conv + bias + an addend in the epilogue (a resnet's shortcut, `Conv2d::forward_onto`):
/// the same f32 adds as the forward and a separate add, so the same bits, the addend kept.
#[test]
fn conv2d_forward_onto_an_addend_equals_forward_and_add() {
    let mut applied = 0;
    for (ci, c) in cases().iter().enumerate() {
        let cv = c.conv;
        let (ho, wo) = cv.out_hw(c.h, c.w);
        let mut rng = Rng::new(70 + ci as u64);
        let xv = rng.vec(c.n * cv.cin * c.h * c.w, -1.0, 1.0);
        let wv = rng.vec(cv.cout * cv.cin * cv.k[0] * cv.k[1], -0.5, 0.5);
        let bv = rng.vec(cv.cout, -1.0, 1.0);
        let rv = rng.vec(c.n * cv.cout * ho * wo, -1.0, 1.0);
        let x = inp("conv.x", &[c.n, cv.cin, c.h, c.w], DType::F32, &xv);
        let w = inp("conv.w", &[cv.cout, cv.cin, cv.k[0], cv.k[1]], DType::F32, &wv);
        let b = inp("conv.b", &[cv.cout], DType::F32, &bv);
        let r = inp("conv.res", &[c.n, cv.cout, ho, wo], DType::F32, &rv);
        let (y1, y2) = (out("conv.y", &[c.n, cv.cout, ho, wo], DType::F32), out("conv.y2", &[c.n, cv.cout, ho, wo], DType::F32));
        let mut done = false;
        run("conv.onto", |g| {
            cv.forward(g, "vae.conv2", &x, &w, c.bias.then_some(&b), &y1.t, false).unwrap();
            done = cv.forward_onto(g, "vae.conv2.onto", &x, &w, c.bias.then_some(&b), &y2.t, &r).unwrap();
        });
        if !done {
            continue;
        }
        applied += 1;
        let want: Vec<u32> = y1.get().iter().zip(&rv).map(|(a, b)| (a + b).to_bits()).collect();
        let got: Vec<u32> = y2.get().iter().map(|v| v.to_bits()).collect();
        assert!(got == want, "{}: conv onto the addend differs from conv + add", c.label);
        let kept = r.download_f32(device()).unwrap();
        assert!(kept.iter().zip(&rv).all(|(a, b)| a.to_bits() == b.to_bits()), "{}: the addend changed", c.label);
    }
    // CPU devices read f32 by address: the stride-1 and stride-2 pair cases take it.
    if device().info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU {
        assert!(applied >= 4, "forward_onto applied in {applied} cases only");
    }
    assert_no_validation_errors();
}

#[test]
fn conv2d_forward_matches_reference_f16_storage() {
    for c in cases() {
        let (got, want) = run_forward(&c, DType::F16, false, 3);
        // Inputs are exact f16 values and the sum is f32; only the output's rounding to
        // f16 (relative 2^-11, NMSE ~1e-7) remains.
        assert_nmse(&format!("conv2d fwd {} f16", c.label), &got, &want, 1e-6);
    }
    assert_no_validation_errors();
}

fn run_backward(c: &Case, dtype: DType, seed: u64) -> (Vec<f32>, Vec<f64>) {
    run_backward_plan(c, dtype, seed, None)
}

fn run_backward_plan(c: &Case, dtype: DType, seed: u64, plan: Option<ConvPlan>) -> (Vec<f32>, Vec<f64>) {
    let cv = c.conv;
    let (ho, wo) = cv.out_hw(c.h, c.w);
    let mut rng = Rng::new(seed);
    let round = |v: Vec<f32>| if dtype == DType::F16 { round_f16(&v) } else { v };
    let nx = c.n * cv.cin * c.h * c.w;
    let xv = rng.vec(nx, -1.0, 1.0);
    let wv = round(rng.vec(cv.cout * cv.cin * cv.k[0] * cv.k[1], -0.5, 0.5));
    let gv = round(rng.vec(c.n * cv.cout * ho * wo, -1.0, 1.0));
    let w = inp("conv.w", &[cv.cout, cv.cin, cv.k[0], cv.k[1]], dtype, &wv);
    let dy = inp("conv.dy", &[c.n, cv.cout, ho, wo], dtype, &gv);
    let dx = out("conv.dx", &[c.n, cv.cin, c.h, c.w], dtype);
    run("conv.bwd", |g| match plan {
        Some(pl) => cv.backward_input_plan(g, "unet.conv_in.bwd", &dy, &w, &dx.t, false, pl).unwrap(),
        None => cv.backward_input(g, "unet.conv_in.bwd", &dy, &w, &dx.t, false).unwrap(),
    });
    let got = dx.get();
    // Reference: the scatter form of the transposed convolution (every forward tap adds
    // w·dy to the input it read), independent of the kernel's gather form.
    let (kh, kw) = (cv.k[0], cv.k[1]);
    let mut want = vec![0.0f64; nx];
    for ni in 0..c.n {
        for co in 0..cv.cout {
            for oy in 0..ho {
                for ox in 0..wo {
                    let g = gv[((ni * cv.cout + co) * ho + oy) * wo + ox] as f64;
                    for ci in 0..cv.cin {
                        for ky in 0..kh {
                            for kx in 0..kw {
                                let iy = (oy * cv.stride + ky) as isize - cv.pad[0] as isize;
                                let ix = (ox * cv.stride + kx) as isize - cv.pad[2] as isize;
                                if iy >= 0 && ix >= 0 && (iy as usize) < c.h && (ix as usize) < c.w {
                                    want[((ni * cv.cin + ci) * c.h + iy as usize) * c.w + ix as usize] +=
                                        g * wv[((co * cv.cin + ci) * kh + ky) * kw + kx] as f64;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    // And finite differences of the forward reference at ~40 coordinates (exact up to
    // rounding: the convolution is linear in x).
    let wd = f64s(&wv);
    let f = |xx: &[f64]| conv_ref(&cv, c.n, c.h, c.w, xx, &wd, None);
    let (g_at, fd) = fd_grad_at(&f, &f64s(&xv), &f64s(&gv), 0.5, &spread(nx, 40), &got);
    let tol = if dtype == DType::F16 { 1e-6 } else { 1e-10 };
    assert_nmse(&format!("conv2d bwd {} {dtype:?} vs finite differences", c.label), &g_at, &fd, tol);
    (got, want)
}

#[test]
fn conv2d_input_gradient_matches_finite_differences() {
    for c in cases() {
        let (got, want) = run_backward(&c, DType::F32, 4);
        assert_nmse(&format!("conv2d bwd {} f32", c.label), &got, &want, 1e-10);
        let (got, want) = run_backward(&c, DType::F16, 5);
        assert_nmse(&format!("conv2d bwd {} f16", c.label), &got, &want, 1e-6);
    }
    assert_no_validation_errors();
}

/// `dx += ...` (accumulate) onto a prefilled input gradient: the pair kernels (width 16),
/// the `bda` ones, and few input channels.
#[test]
fn conv2d_input_gradient_accumulates() {
    for c in cases().into_iter().filter(|c| c.label.starts_with("3x3 s1 p1")) {
        let cv = c.conv;
        let (ho, wo) = cv.out_hw(c.h, c.w);
        let mut rng = Rng::new(21);
        let nx = c.n * cv.cin * c.h * c.w;
        let wv = rng.vec(cv.cout * cv.cin * 9, -0.5, 0.5);
        let gv = rng.vec(c.n * cv.cout * ho * wo, -1.0, 1.0);
        let prev = rng.vec(nx, -2.0, 2.0);
        let w = inp("conv.w", &[cv.cout, cv.cin, 3, 3], DType::F32, &wv);
        let dy = inp("conv.dy", &[c.n, cv.cout, ho, wo], DType::F32, &gv);
        let acc = inp("conv.dx.acc", &[c.n, cv.cin, c.h, c.w], DType::F32, &prev);
        let fresh = out("conv.dx", &[c.n, cv.cin, c.h, c.w], DType::F32);
        run("conv.bwd.acc", |g| {
            cv.backward_input(g, "vae.conv_in.bwd", &dy, &w, &acc, true).unwrap();
            cv.backward_input(g, "vae.conv_in.bwd2", &dy, &w, &fresh.t, false).unwrap();
        });
        let got = acc.download_f32(device()).unwrap();
        let want: Vec<f64> = fresh.get().iter().zip(&prev).map(|(&a, &b)| a as f64 + b as f64).collect();
        assert_nmse(&format!("conv2d bwd accumulate {}", c.label), &got, &want, 1e-12);
    }
    assert_no_validation_errors();
}

/// The portable kernels both ways they read x/dy and w: storage-buffer bindings (every
/// device) and buffer device addresses (the `bda` variants, the default on CPU devices),
/// whichever the default is.
#[test]
fn conv2d_storage_buffer_and_address_loads_match_the_reference() {
    let d = device();
    let mut modes = vec![GemmLoads::Bound];
    if d.features().buffer_device_address {
        modes.push(GemmLoads::Address);
    }
    for loads in modes {
        let plan = ConvPlan::Portable(GemmPath { loads, ..GemmPath::for_device(d) });
        for c in cases() {
            for (dtype, tol) in [(DType::F32, 1e-10), (DType::F16, 1e-6)] {
                let (got, want) = run_forward_plan(&c, dtype, true, 6, Some(plan));
                assert_nmse(&format!("conv2d fwd {} {dtype:?} {loads:?}", c.label), &got, &want, tol);
                let (got, want) = run_backward_plan(&c, dtype, 7, Some(plan));
                assert_nmse(&format!("conv2d bwd {} {dtype:?} {loads:?}", c.label), &got, &want, tol);
            }
        }
    }
    assert_no_validation_errors();
}

#[test]
fn conv2d_bad_shapes_are_errors_naming_the_tensor() {
    let d = device();
    let cv = Conv2d::k3(4, 8);
    let x = dstyle_engine::Tensor::new(d, "down.0.x", &[1, 3, 8, 8], DType::F32).unwrap();
    let w = dstyle_engine::Tensor::new(d, "down.0.conv.weight", &[8, 4, 3, 3], DType::F32).unwrap();
    let y = dstyle_engine::Tensor::new(d, "down.0.y", &[1, 8, 8, 8], DType::F32).unwrap();
    let mut g = dstyle_engine::Graph::new(d, "bad");
    let e = cv.forward(&mut g, "n", &x, &w, None, &y, false).unwrap_err().to_string();
    assert!(e.contains("down.0.x") && e.contains("4 input channels"), "{e}");
    let x = dstyle_engine::Tensor::new(d, "down.0.x", &[1, 4, 8, 8], DType::F32).unwrap();
    let wb = dstyle_engine::Tensor::new(d, "down.0.conv.weight", &[8, 4, 1, 1], DType::F32).unwrap();
    let e = cv.forward(&mut g, "n", &x, &wb, None, &y, false).unwrap_err().to_string();
    assert!(e.contains("down.0.conv.weight") && e.contains("[8, 4, 3, 3]"), "{e}");
    let yb = dstyle_engine::Tensor::new(d, "down.0.y", &[1, 8, 4, 4], DType::F32).unwrap();
    let e = cv.forward(&mut g, "n", &x, &w, None, &yb, false).unwrap_err().to_string();
    assert!(e.contains("down.0.y") && e.contains("[1, 8, 8, 8]"), "{e}");
}

/// An input of 130 channels at 512² (136 MB of f32) exceeds one binding's range on
/// lavapipe (128 MiB): the forward splits the input channels (accumulating the second
/// range into the output) and the input gradient splits the channels it writes. Checked
/// at ~300 output positions spread over the image against the definition.
#[test]
fn conv2d_splits_work_beyond_max_storage_buffer_range() {
    let d = device();
    let (cin, cout, h, w) = (130usize, 8usize, 512usize, 512usize);
    let max = d.info().max_storage_buffer_range as usize;
    assert!(cin * h * w * 4 > max, "the test needs an input beyond one binding ({max} bytes)");
    let cv = Conv2d::k3(cin, cout);
    let mut rng = Rng::new(42);
    let xv = rng.vec(cin * h * w, -1.0, 1.0);
    let wv = rng.vec(cout * cin * 9, -0.1, 0.1);
    let bv = rng.vec(cout, -1.0, 1.0);
    let x = inp("vae.down.0.x", &[1, cin, h, w], DType::F32, &xv);
    let wt = inp("vae.down.0.conv.weight", &[cout, cin, 3, 3], DType::F32, &wv);
    let b = inp("vae.down.0.conv.bias", &[cout], DType::F32, &bv);
    let y = out("vae.down.0.y", &[1, cout, h, w], DType::F32);
    let dyv = rng.vec(cout * h * w, -1.0, 1.0);
    let dy = inp("vae.down.0.dy", &[1, cout, h, w], DType::F32, &dyv);
    let dx = dstyle_engine::Tensor::new(d, "vae.down.0.dx", &[1, cin, h, w], DType::F32).unwrap();
    // The same convolution onto an addend (dy): split over input-channel chunks, only the
    // first adds it, the later ones accumulate.
    let y2 = out("vae.down.0.y2", &[1, cout, h, w], DType::F32);
    let mut g = dstyle_engine::Graph::new(d, "big");
    cv.forward(&mut g, "vae.down.0.conv", &x, &wt, Some(&b), &y.t, false).unwrap();
    let onto = cv.forward_onto(&mut g, "vae.down.0.conv.onto", &x, &wt, Some(&b), &y2.t, &dy).unwrap();
    cv.backward_input(&mut g, "vae.down.0.conv.bwd", &dy, &wt, &dx, false).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap();
    let got = y.get();
    // CPU devices read f32 by address: the pair kernel, and so the addend, apply here.
    assert!(onto || d.info().device_type != dstyle_engine::vk::PhysicalDeviceType::CPU, "forward_onto did not apply");
    if onto {
        let got2 = y2.get();
        let bad = got.iter().zip(&dyv).zip(&got2).filter(|((a, r), o)| (*a + *r).to_bits() != o.to_bits()).count();
        assert_eq!(bad, 0, "conv onto an addend, split over input channels: {bad} elements differ from conv + add");
    }
    let gdx = dx.download_f32(d).unwrap();
    let px = |c: usize, yy: isize, xx: isize, plane: &[f32]| -> f64 {
        if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
            0.0
        } else {
            plane[(c * h + yy as usize) * w + xx as usize] as f64
        }
    };
    let (mut gy, mut wy, mut gx, mut wx) = (vec![], vec![], vec![], vec![]);
    for s in spread(h * w, 300) {
        let (oy, ox) = ((s / w) as isize, (s % w) as isize);
        for co in [0, cout - 1] {
            let mut acc = bv[co] as f64;
            for ci in 0..cin {
                for ky in 0..3isize {
                    for kx in 0..3isize {
                        let wgt = wv[(co * cin + ci) * 9 + (ky * 3 + kx) as usize] as f64;
                        acc += wgt * px(ci, oy + ky - 1, ox + kx - 1, &xv);
                    }
                }
            }
            gy.push(got[co * h * w + s]);
            wy.push(acc);
        }
        // dx[ci, iy, ix] = Σ_co Σ_taps w[co, ci, ky, kx] dy[co, iy + 1 - ky, ix + 1 - kx]
        for ci in [0, 127, 128, cin - 1] {
            let mut acc = 0.0;
            for co in 0..cout {
                for ky in 0..3isize {
                    for kx in 0..3isize {
                        let wgt = wv[(co * cin + ci) * 9 + (ky * 3 + kx) as usize] as f64;
                        acc += wgt * px(co, oy + 1 - ky, ox + 1 - kx, &dyv);
                    }
                }
            }
            gx.push(gdx[ci * h * w + s]);
            wx.push(acc);
        }
    }
    assert_nmse("conv2d fwd over split input channels", &gy, &wy, 1e-10);
    assert_nmse("conv2d bwd over split output channels", &gx, &wx, 1e-10);
    assert_no_validation_errors();
}
