//! Kernel tiers (portable / tiled / coopmat) of the GEMM and the convolution against CPU
//! references from the math: odd shapes (multiples of no tile: 64, 128, BK 8/16, the
//! 32 × 32 subgroup fragments), guard regions, poisoned outputs, f16 storage, transposes,
//! batching, alpha/beta, stride-2 phases, and finite differences of the conv input
//! gradient. On a device without cooperative matrices (lavapipe) the coopmat tier runs
//! its emulated backend: the same staging, fragment layout and epilogue as on hardware.
mod nn_common;
use dstyle_engine::{DType, Graph, KernelTier};
use dstyle_kernels::core::gemm::{Gemm, TileCfg};
use dstyle_kernels::nn::{Conv2d, ConvPlan};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, input, round_f16, Guarded, Rng};
use nn_common::{f64s, fd_grad_at, inp, out, run, spread};

/// The tiers and tiles under test: the device's default tile, both fixed tiles of the
/// `tiled` tier, and the coopmat tier.
fn plans() -> Vec<(&'static str, ConvPlan)> {
    vec![("tiled small", ConvPlan::Tiled(TileCfg::SMALL)), ("tiled large", ConvPlan::Tiled(TileCfg::LARGE)), ("coopmat", ConvPlan::Coopmat)]
}

/// The coopmat tier multiplies f16-rounded operands (exact for f16 storage, a rounding
/// of f32 inputs); the reference takes the same rounded inputs, so every tier is held
/// to the same f32-accumulation tolerance.
fn operand(plan: ConvPlan, v: &[f32]) -> Vec<f32> {
    if plan == ConvPlan::Coopmat {
        round_f16(v)
    } else {
        v.to_vec()
    }
}

fn stored(dtype: DType, v: Vec<f32>) -> Vec<f32> {
    if dtype == DType::F16 {
        round_f16(&v)
    } else {
        v
    }
}

/// f32: summation-order rounding over K ≤ 600 terms, NMSE ~ K·eps² ≪ 1e-10. f16
/// storage: exact f16 inputs, f32 accumulation, one f16 rounding of the output
/// (relative 2^-11, NMSE ≲ 1e-7).
fn tol(dtype: DType) -> f64 {
    if dtype == DType::F16 {
        1e-6
    } else {
        1e-10
    }
}

#[test]
fn tier_api_on_this_device() {
    let d = device();
    assert_eq!(d.supported_tiers(), KernelTier::ALL.to_vec());
    let cpu = d.info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU;
    assert_eq!(d.default_kernel_tier(), if cpu { KernelTier::Portable } else { KernelTier::Tiled });
    // Without an override (the harness sets none unless DSTYLE_KERNELS is exported).
    if std::env::var("DSTYLE_KERNELS").is_err() {
        assert_eq!(d.kernel_tier(), d.default_kernel_tier());
    }
    assert_eq!(d.coopmat_native(), d.features().cooperative_matrix && d.info().coopmat_shape.is_some() && d.features().storage_f16);
}

fn gemm_ref(p: &Gemm, a: &[f32], b: &[f32], c0: &[f32]) -> Vec<f64> {
    let mut c: Vec<f64> = c0.iter().map(|&v| v as f64).collect();
    for bt in 0..p.batch {
        for i in 0..p.m {
            for j in 0..p.n {
                let mut s = 0f64;
                for k in 0..p.k {
                    let av = if p.trans_a { a[bt * p.stride_a + k * p.lda + i] } else { a[bt * p.stride_a + i * p.lda + k] };
                    let bv = if p.trans_b { b[bt * p.stride_b + j * p.ldb + k] } else { b[bt * p.stride_b + k * p.ldb + j] };
                    s += av as f64 * bv as f64;
                }
                let ci = bt * p.stride_c + i * p.ldc + j;
                c[ci] = p.alpha as f64 * s + if p.beta != 0.0 { p.beta as f64 * c[ci] } else { 0.0 };
            }
        }
    }
    c
}

fn check_gemm(p: Gemm, dtype: DType, plan: ConvPlan, label: &str, seed: u64) {
    let d = device();
    let mut rng = Rng::new(seed);
    let a_len = (p.batch - 1) * p.stride_a + if p.trans_a { p.k * p.lda } else { p.m * p.lda };
    let b_len = (p.batch - 1) * p.stride_b + if p.trans_b { p.n * p.ldb } else { p.k * p.ldb };
    let c_len = (p.batch - 1) * p.stride_c + p.m * p.ldc;
    let a = stored(dtype, rng.vec(a_len, -1.0, 1.0));
    let b = stored(dtype, rng.vec(b_len, -1.0, 1.0));
    let c0 = stored(dtype, rng.vec(c_len, -1.0, 1.0));
    let ta = input("gemm.a", &[a_len], dtype, &a);
    let tb = input("gemm.b", &[b_len], dtype, &b);
    let c = Guarded::new("gemm.c", &[c_len], dtype);
    if p.beta != 0.0 {
        c.t.upload_f32(d, &c0).unwrap();
    }
    let mut g = Graph::new(d, "gemm");
    match plan {
        ConvPlan::Tiled(cfg) => p.record_tiles(&mut g, "gemm", &ta, &tb, &c.t, KernelTier::Tiled, cfg).unwrap(),
        ConvPlan::Coopmat => p.record_tier(&mut g, "gemm", &ta, &tb, &c.t, KernelTier::Coopmat).unwrap(),
        ConvPlan::Portable(path) => p.record_with(&mut g, "gemm", &ta, &tb, &c.t, path).unwrap(),
    }
    g.build().unwrap().run().unwrap();
    let got = c.get();
    let want = gemm_ref(&p, &operand(plan, &a), &operand(plan, &b), &c0);
    if p.beta == 0.0 {
        // Only C's elements are written: the gaps between rows (ldc > n) and batches keep
        // the poison.
        let mut gw = (vec![], vec![]);
        for bt in 0..p.batch {
            for i in 0..p.m {
                for j in 0..p.n {
                    let ci = bt * p.stride_c + i * p.ldc + j;
                    gw.0.push(got[ci]);
                    gw.1.push(want[ci]);
                }
            }
        }
        assert_nmse(&format!("gemm {label} {p:?} {dtype:?}"), &gw.0, &gw.1, tol(dtype));
    } else {
        assert_nmse(&format!("gemm {label} {p:?} {dtype:?}"), &got, &want, tol(dtype));
    }
}

#[test]
fn gemm_tiers_odd_shapes_transposes_batches() {
    for (label, plan) in plans() {
        let mut seed = 10;
        // (64, 48, 40): every row of A and B starts 4-aligned, so the staging takes its
        // vec4 loads throughout; the odd shapes mix them with the scalar edge loads.
        for &(m, n, k) in &[(70usize, 45usize, 29usize), (1, 1, 1), (130, 67, 33), (64, 48, 40)] {
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                if (m, n, k) != (70, 45, 29) && (m, n, k) != (64, 48, 40) && (ta || tb) {
                    continue;
                }
                seed += 1;
                check_gemm(Gemm::new(m, n, k).transposed(ta, tb), DType::F32, plan, label, seed);
            }
        }
        // Batched, padded leading dimensions and strides, alpha/beta.
        let mut p = Gemm::new(33, 45, 29).batched(3);
        p.lda = 31;
        p.ldb = 50;
        p.ldc = 47;
        p.stride_a = 33 * 31 + 5;
        p.stride_b = 29 * 50 + 3;
        p.stride_c = 33 * 47 + 7;
        p.alpha = 0.75;
        p.beta = -0.5;
        check_gemm(p, DType::F32, plan, label, 100);
        // A broadcast over the batch (stride 0), beta 0 on poisoned C with ldc > n.
        let mut q = Gemm::new(20, 9, 40).batched(4);
        q.stride_a = 0;
        q.ldc = 11;
        q.stride_c = 20 * 11 + 2;
        check_gemm(q, DType::F32, plan, label, 101);
        check_gemm(Gemm::new(97, 131, 67), DType::F16, plan, label, 102);
        check_gemm(Gemm::new(50, 70, 33).transposed(true, true).batched(2), DType::F16, plan, label, 103);
        // f16vec4 staging: aligned rows, plain and transposed.
        check_gemm(Gemm::new(64, 48, 40), DType::F16, plan, label, 104);
        check_gemm(Gemm::new(64, 48, 40).transposed(true, true).batched(2), DType::F16, plan, label, 105);
    }
    assert_no_validation_errors();
}

#[test]
fn tile_config_errors_are_clear() {
    let d = device();
    let a = input("tile.a", &[16], DType::F32, &[0.0; 16]);
    let mut g = Graph::new(d, "tile.bad");
    let bad = TileCfg { bm: 64, bn: 64, bk: 16, tm: 3, tn: 4 };
    let e = Gemm::new(4, 4, 4).record_tiles(&mut g, "gemm.bad", &a, &a, &a, KernelTier::Tiled, bad).unwrap_err().to_string();
    assert!(e.contains("tile") && e.contains("tm: 3"), "{e}");
    let huge = TileCfg { bm: 1024, bn: 1024, bk: 64, tm: 1, tn: 1 };
    let e = Gemm::new(4, 4, 4).record_tiles(&mut g, "gemm.bad", &a, &a, &a, KernelTier::Tiled, huge).unwrap_err().to_string();
    assert!(e.contains("invocations"), "{e}");
}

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
}

fn cases() -> Vec<Case> {
    vec![
        // 70 output channels (two 64-row tiles), K = 180 (many BK slices, not a multiple
        // of 16), 13 x 17 pixels (not a multiple of 64).
        Case { label: "3x3 s1 p1", conv: Conv2d::k3(20, 70), n: 2, h: 13, w: 17 },
        Case { label: "3x3 s2 p1", conv: Conv2d::new(6, 9, 3, 2, 1), n: 2, h: 9, w: 10 },
        Case { label: "3x3 s2 vae pad (0,1,0,1)", conv: Conv2d::vae_down(7), n: 1, h: 10, w: 9 },
        Case { label: "1x1", conv: Conv2d::k1(13, 11), n: 3, h: 5, w: 7 },
    ]
}

fn conv_forward(c: &Case, plan: ConvPlan, dtype: DType, accumulate: bool, seed: u64) -> (Vec<f32>, Vec<f64>) {
    let cv = c.conv;
    let (ho, wo) = cv.out_hw(c.h, c.w);
    let mut rng = Rng::new(seed);
    let xv = stored(dtype, rng.vec(c.n * cv.cin * c.h * c.w, -1.0, 1.0));
    let wv = stored(dtype, rng.vec(cv.cout * cv.cin * cv.k[0] * cv.k[1], -0.5, 0.5));
    let bv = stored(dtype, rng.vec(cv.cout, -1.0, 1.0));
    let y0 = stored(dtype, rng.vec(c.n * cv.cout * ho * wo, -1.0, 1.0));
    let x = inp("conv.x", &[c.n, cv.cin, c.h, c.w], dtype, &xv);
    let w = inp("conv.w", &[cv.cout, cv.cin, cv.k[0], cv.k[1]], dtype, &wv);
    let b = inp("conv.b", &[cv.cout], dtype, &bv);
    let y = out("conv.y", &[c.n, cv.cout, ho, wo], dtype);
    if accumulate {
        y.t.upload_f32(device(), &y0).unwrap();
    }
    run("conv.fwd", |g| cv.forward_plan(g, "conv", &x, &w, Some(&b), &y.t, accumulate, plan).unwrap());
    let mut want = conv_ref(&cv, c.n, c.h, c.w, &f64s(&operand(plan, &xv)), &f64s(&operand(plan, &wv)), Some(&f64s(&bv)));
    if accumulate {
        want.iter_mut().zip(&y0).for_each(|(a, b)| *a += *b as f64);
    }
    (y.get(), want)
}

#[test]
fn conv2d_forward_tiers() {
    for (label, plan) in plans() {
        for (i, c) in cases().iter().enumerate() {
            let s = 20 + 4 * i as u64;
            let (got, want) = conv_forward(c, plan, DType::F32, false, s);
            assert_nmse(&format!("conv2d fwd {label} {} f32", c.label), &got, &want, tol(DType::F32));
            let (got, want) = conv_forward(c, plan, DType::F32, true, s + 1);
            assert_nmse(&format!("conv2d fwd {label} {} f32 accumulate", c.label), &got, &want, tol(DType::F32));
            let (got, want) = conv_forward(c, plan, DType::F16, false, s + 2);
            assert_nmse(&format!("conv2d fwd {label} {} f16", c.label), &got, &want, tol(DType::F16));
        }
    }
    assert_no_validation_errors();
}

fn conv_backward(c: &Case, plan: ConvPlan, dtype: DType, seed: u64) {
    let cv = c.conv;
    let (ho, wo) = cv.out_hw(c.h, c.w);
    let mut rng = Rng::new(seed);
    let nx = c.n * cv.cin * c.h * c.w;
    let xv = rng.vec(nx, -1.0, 1.0);
    let wv = stored(dtype, rng.vec(cv.cout * cv.cin * cv.k[0] * cv.k[1], -0.5, 0.5));
    let gv = stored(dtype, rng.vec(c.n * cv.cout * ho * wo, -1.0, 1.0));
    let w = inp("conv.w", &[cv.cout, cv.cin, cv.k[0], cv.k[1]], dtype, &wv);
    let dy = inp("conv.dy", &[c.n, cv.cout, ho, wo], dtype, &gv);
    let dx = out("conv.dx", &[c.n, cv.cin, c.h, c.w], dtype);
    run("conv.bwd", |g| cv.backward_input_plan(g, "conv.bwd", &dy, &w, &dx.t, false, plan).unwrap());
    let got = dx.get();
    let (wq, gq) = (operand(plan, &wv), operand(plan, &gv));
    // Reference: the scatter form of the transposed convolution (every forward tap adds
    // w·dy to the input it read), independent of the kernels' per-phase gather form.
    let (kh, kw) = (cv.k[0], cv.k[1]);
    let mut want = vec![0.0f64; nx];
    for ni in 0..c.n {
        for co in 0..cv.cout {
            for oy in 0..ho {
                for ox in 0..wo {
                    let g = gq[((ni * cv.cout + co) * ho + oy) * wo + ox] as f64;
                    for ci in 0..cv.cin {
                        for ky in 0..kh {
                            for kx in 0..kw {
                                let iy = (oy * cv.stride + ky) as isize - cv.pad[0] as isize;
                                let ix = (ox * cv.stride + kx) as isize - cv.pad[2] as isize;
                                if iy >= 0 && ix >= 0 && (iy as usize) < c.h && (ix as usize) < c.w {
                                    want[((ni * cv.cin + ci) * c.h + iy as usize) * c.w + ix as usize] +=
                                        g * wq[((co * cv.cin + ci) * kh + ky) * kw + kx] as f64;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    let what = format!("conv2d bwd {} {} {dtype:?}", c.label, plan_name(plan));
    assert_nmse(&what, &got, &want, tol(dtype));
    // Finite differences of the forward reference at ~40 coordinates (exact up to
    // rounding: the convolution is linear in x, so h = 0.5 has no truncation error).
    let wd = f64s(&wq);
    let f = |xx: &[f64]| conv_ref(&cv, c.n, c.h, c.w, xx, &wd, None);
    let (g_at, fd) = fd_grad_at(&f, &f64s(&xv), &f64s(&gq), 0.5, &spread(nx, 40), &got);
    assert_nmse(&format!("{what} vs finite differences"), &g_at, &fd, tol(dtype));
}

fn plan_name(p: ConvPlan) -> String {
    format!("{p:?}")
}

#[test]
fn conv2d_input_gradient_tiers() {
    for (_, plan) in plans() {
        for (i, c) in cases().iter().enumerate() {
            conv_backward(c, plan, DType::F32, 60 + 2 * i as u64);
            conv_backward(c, plan, DType::F16, 61 + 2 * i as u64);
        }
    }
    assert_no_validation_errors();
}

/// A device opened with `DeviceOptions::kernels` runs the ops' default entry points
/// (`Gemm::record`, `Conv2d::forward`) in that tier. Coopmat is visible in the numbers:
/// its result matches the f16-rounded operands to f32 accuracy and the exact ones only
/// to f16 accuracy, which the portable path would not.
#[test]
fn device_option_selects_the_tier_of_default_entry_points() {
    let opts = dstyle_engine::DeviceOptions { validation: Some(true), kernels: Some(KernelTier::Coopmat), ..Default::default() };
    let d = dstyle_engine::Device::new(&opts).unwrap();
    assert_eq!(d.kernel_tier(), KernelTier::Coopmat);
    let (m, n, k) = (37usize, 29usize, 41usize);
    let mut rng = Rng::new(7);
    let a = rng.vec(m * k, -1.0, 1.0);
    let b = rng.vec(k * n, -1.0, 1.0);
    let up = |name: &str, v: &[f32]| {
        let t = dstyle_engine::Tensor::new(&d, name, &[v.len()], DType::F32).unwrap();
        t.upload_f32(&d, v).unwrap();
        t
    };
    let (ta, tb) = (up("gemm.a", &a), up("gemm.b", &b));
    let tc = dstyle_engine::Tensor::new(&d, "gemm.c", &[m * n], DType::F32).unwrap();
    let cv = Conv2d::k3(3, 5);
    let (h, w) = (6usize, 7usize);
    let xv = rng.vec(3 * h * w, -1.0, 1.0);
    let wv = rng.vec(5 * 3 * 9, -0.5, 0.5);
    let tx = dstyle_engine::Tensor::new(&d, "conv.x", &[1, 3, h, w], DType::F32).unwrap();
    tx.upload_f32(&d, &xv).unwrap();
    let tw = dstyle_engine::Tensor::new(&d, "conv.w", &[5, 3, 3, 3], DType::F32).unwrap();
    tw.upload_f32(&d, &wv).unwrap();
    let ty = dstyle_engine::Tensor::new(&d, "conv.y", &[1, 5, h, w], DType::F32).unwrap();
    let mut g = Graph::new(&d, "tier.option");
    Gemm::new(m, n, k).record(&mut g, "gemm", &ta, &tb, &tc).unwrap();
    cv.forward(&mut g, "conv", &tx, &tw, None, &ty, false).unwrap();
    g.build().unwrap().run().unwrap();
    let got = tc.download_f32(&d).unwrap();
    let p = Gemm::new(m, n, k);
    // f32 accumulation of rounded operands: NMSE ≪ 1e-10; against the exact operands the
    // f16 rounding (relative 2^-12 rms per operand) leaves NMSE ~1e-7, far above 1e-10.
    assert_nmse("gemm coopmat via the device option", &got, &gemm_ref(&p, &round_f16(&a), &round_f16(&b), &[0.0; 37 * 29]), 1e-10);
    assert!(dstyle_tests::nmse(&got, &gemm_ref(&p, &a, &b, &[0.0; 37 * 29])) > 1e-9, "gemm did not run in the coopmat tier");
    let want = conv_ref(&cv, 1, h, w, &f64s(&round_f16(&xv)), &f64s(&round_f16(&wv)), None);
    assert_nmse("conv coopmat via the device option", &ty.download_f32(&d).unwrap(), &want, 1e-10);
    assert_eq!(d.validation().error_count(), 0, "validation errors: {:#?}", d.validation().messages());
}
