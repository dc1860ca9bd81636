//! The family checks of the self-check: each builds its inputs, runs the public op on
//! the device, and compares with [`super::cpu_ref`] / [`super::splat_ref`]. An engine
//! error from the op itself (a missing feature, a failed pipeline) is a failed row, not
//! an abort, so one broken family does not hide the others.
//!
//! Tolerances (NMSE): f32 storage 1e-9 (accumulation-order rounding of f32 against f64,
//! reductions of up to 2880 terms), 1e-6 on the `coopmat` tier (its tile multiply takes
//! f16 operands); f16 storage 1e-6..1e-5 (inputs are rounded in the reference too, the
//! outputs' f16 rounding alone is ~1e-7). A wrong index or a missing term gives 1e-3 and
//! more.
use super::cpu_ref::{attention_head, bilinear_taps, conv_bwd_at, conv_fwd_at, gemm_at, group_norm_ref, stored, ConvShape, Lcg};
use super::{splat_ref, timed, Ctx};
use crate::render::{camera_table_row, upload_scene};
use crate::scene::demo::{demo_cameras, demo_scene};
use dstyle_engine::{DType, Device, Graph, Result, Tensor};
use dstyle_kernels::core::gemm::Gemm;
use dstyle_kernels::nn::attention::{Attention, AttentionGrads, AttentionIo, Keys};
use dstyle_kernels::nn::{Conv2d, GroupNorm};
use dstyle_kernels::render::sort::sort_pairs;
use dstyle_kernels::render::splat::{Splat, SplatConfig};

/// Outputs compared per op at full size where the reference is per-entry.
const SAMPLES: usize = 4096;

fn input(dev: &Device, name: &str, shape: &[usize], dtype: DType, data: &[f32]) -> Result<Tensor> {
    let t = Tensor::new(dev, name, shape, dtype)?;
    t.upload_f32(dev, data)?;
    Ok(t)
}

fn dtypes(dev: &Device) -> Vec<DType> {
    if dev.features().storage_f16 {
        vec![DType::F32, DType::F16]
    } else {
        vec![DType::F32]
    }
}

fn dname(d: DType) -> &'static str {
    match d {
        DType::F32 => "f32",
        DType::F16 => "f16",
        DType::U32 => "u32",
    }
}

fn sampled(k: usize, total: usize) -> String {
    if k < total {
        format!(" ({k} of {total} outputs)")
    } else {
        String::new()
    }
}

fn pick(v: &[f32], at: &[usize]) -> Vec<f32> {
    at.iter().map(|&i| v[i]).collect()
}

impl Ctx<'_> {
    /// The NMSE tolerance for a dtype: `f32` and `f16` as given, f32 widened on the
    /// cooperative-matrix tier (f16 operands).
    fn tol_for(&self, dt: DType, f32_tol: f64, f16_tol: f64) -> f64 {
        match dt {
            DType::F16 => f16_tol,
            _ if self.tier == "coopmat" => f32_tol.max(1e-6),
            _ => f32_tol,
        }
    }

    /// The attention tolerance: [`Ctx::tol_for`], but 2e-5 on the coopmat tier, whose
    /// tile products take f16-rounded Q·scale, K, V, P, dO and dS (the same bound as
    /// tests/tests/attention.rs; a wrong term gives 1e-4 and more).
    fn attn_tol(&self, dt: DType, f32_tol: f64, f16_tol: f64) -> f64 {
        if self.tier == "coopmat" {
            return 2e-5f64.max(f16_tol);
        }
        self.tol_for(dt, f32_tol, f16_tol)
    }
}

/// GEMM `C = A B` (the SD1.5 attention/MLP projection shapes).
pub(super) fn gemm(c: &mut Ctx) -> Result<()> {
    let shapes: &[(usize, usize, usize)] = if c.quick { &[(129, 97, 67)] } else { &[(4096, 320, 2880), (1024, 1280, 640)] };
    let mut rng = Lcg(1);
    let dev = c.dev.clone();
    for &(m, n, k) in shapes {
        for dt in dtypes(&dev) {
            let f16 = dt == DType::F16;
            let (a, b) = (rng.vec(m * k), rng.vec(k * n));
            let at = rng.sample(m * n, SAMPLES);
            let shape = format!("{m}x{n}x{k}{}", sampled(at.len(), m * n));
            let run = || -> Result<(f64, Vec<f32>)> {
                let ta = input(&dev, "selfcheck.gemm.a", &[m, k], dt, &a)?;
                let tb = input(&dev, "selfcheck.gemm.b", &[k, n], dt, &b)?;
                let tc = Tensor::new(&dev, "selfcheck.gemm.c", &[m, n], dt)?;
                let mut g = Graph::new(&dev, "selfcheck.gemm");
                Gemm::new(m, n, k).record(&mut g, "selfcheck.gemm", &ta, &tb, &tc)?;
                let ms = timed(&g.build()?)?;
                Ok((ms, tc.download_f32(&dev)?))
            };
            match run() {
                Ok((ms, got)) => {
                    let want = gemm_at(&stored(&a, f16), &stored(&b, f16), k, n, &at);
                    let tol = c.tol_for(dt, 1e-9, 1e-6);
                    c.nmse("gemm", dname(dt), shape, vec![("C", pick(&got, &at), want)], tol, ms);
                }
                Err(e) => c.failed("gemm", dname(dt), shape, &e),
            }
        }
    }
    Ok(())
}

/// Convolution forward (with bias) and input gradient: 3×3 stride 1, 3×3 stride 2, 1×1.
pub(super) fn conv(c: &mut Ctx) -> Result<()> {
    let (n, cin, cout, hw) = if c.quick { (2, 8, 12, [13, 11]) } else { (1, 320, 320, [64, 64]) };
    let cases =
        [("conv3x3s1", Conv2d::k3(cin, cout)), ("conv3x3s2", Conv2d::new(cin, cout, 3, 2, 1)), ("conv1x1", Conv2d::k1(cin, 2 * cout))];
    let mut rng = Lcg(2);
    let dev = c.dev.clone();
    for (fam, cv) in cases {
        let (ho, wo) = cv.out_hw(hw[0], hw[1]);
        let s = ConvShape { n, cin: cv.cin, cout: cv.cout, hw, out: [ho, wo], k: cv.k[0], stride: cv.stride, pad: [cv.pad[0], cv.pad[2]] };
        for dt in dtypes(&dev) {
            let f16 = dt == DType::F16;
            let x = rng.vec(n * cv.cin * hw[0] * hw[1]);
            let w: Vec<f32> = rng.vec(cv.cout * cv.cin * cv.k[0] * cv.k[1]).iter().map(|v| v * 0.2).collect();
            let bias = rng.vec(cv.cout);
            let dy = rng.vec(n * cv.cout * ho * wo);
            let (ny, nx) = (dy.len(), x.len());
            let (at_y, at_x) = (rng.sample(ny, SAMPLES), rng.sample(nx, SAMPLES));
            let base = format!("{n}x{}x{}x{} -> {}x{ho}x{wo}", cv.cin, hw[0], hw[1], cv.cout);
            let run = || -> Result<(f64, Vec<f32>, f64, Vec<f32>)> {
                let tx = input(&dev, "selfcheck.conv.x", &[n, cv.cin, hw[0], hw[1]], dt, &x)?;
                let tw = input(&dev, "selfcheck.conv.w", &[cv.cout, cv.cin, cv.k[0], cv.k[1]], dt, &w)?;
                let tb = input(&dev, "selfcheck.conv.bias", &[cv.cout], dt, &bias)?;
                let ty = Tensor::new(&dev, "selfcheck.conv.y", &[n, cv.cout, ho, wo], dt)?;
                let tdy = input(&dev, "selfcheck.conv.dy", &[n, cv.cout, ho, wo], dt, &dy)?;
                let tdx = Tensor::new(&dev, "selfcheck.conv.dx", &[n, cv.cin, hw[0], hw[1]], dt)?;
                let mut g = Graph::new(&dev, "selfcheck.conv.fwd");
                cv.forward(&mut g, "selfcheck.conv.fwd", &tx, &tw, Some(&tb), &ty, false)?;
                let ms_f = timed(&g.build()?)?;
                let mut g = Graph::new(&dev, "selfcheck.conv.bwd");
                cv.backward_input(&mut g, "selfcheck.conv.bwd", &tdy, &tw, &tdx, false)?;
                let ms_b = timed(&g.build()?)?;
                Ok((ms_f, ty.download_f32(&dev)?, ms_b, tdx.download_f32(&dev)?))
            };
            let (fwd, bwd) = (format!("{fam}.fwd"), format!("{fam}.bwd"));
            match run() {
                Ok((ms_f, y, ms_b, dx)) => {
                    let (xs, ws, bs, dys) = (stored(&x, f16), stored(&w, f16), stored(&bias, f16), stored(&dy, f16));
                    let tol = c.tol_for(dt, 1e-9, 1e-6);
                    let want = conv_fwd_at(&s, &xs, &ws, &bs, &at_y);
                    c.nmse(&fwd, dname(dt), format!("{base}{}", sampled(at_y.len(), ny)), vec![("y", pick(&y, &at_y), want)], tol, ms_f);
                    let want = conv_bwd_at(&s, &dys, &ws, &at_x);
                    c.nmse(&bwd, dname(dt), format!("{base}{}", sampled(at_x.len(), nx)), vec![("dx", pick(&dx, &at_x), want)], tol, ms_b);
                }
                Err(e) => {
                    c.failed(&fwd, dname(dt), base.clone(), &e);
                    c.failed(&bwd, dname(dt), base, &e);
                }
            }
        }
    }
    Ok(())
}

/// GroupNorm (32 groups of SD1.5's first resolution) with and without fused SiLU,
/// forward and input gradient.
pub(super) fn group_norm(c: &mut Ctx) -> Result<()> {
    let (n, ch, groups, h, w) = if c.quick { (2, 16, 4, 5, 7) } else { (1, 320, 32, 64, 64) };
    let mut rng = Lcg(3);
    let dev = c.dev.clone();
    for silu in [true, false] {
        let fam = if silu { "group_norm+silu" } else { "group_norm" };
        for dt in dtypes(&dev) {
            let f16 = dt == DType::F16;
            let len = n * ch * h * w;
            let x: Vec<f32> = rng.vec(len).iter().map(|v| 1.5 * v + 0.3).collect();
            let dy = rng.vec(len);
            let gamma: Vec<f32> = rng.vec(ch).iter().map(|v| 1.0 + 0.5 * v).collect();
            let beta = rng.vec(ch);
            let gn = GroupNorm { groups, channels: ch, eps: 1e-5, silu };
            let shape = format!("{n}x{ch}x{h}x{w}, {groups} groups");
            let run = || -> Result<(f64, Vec<f32>, f64, Vec<f32>)> {
                let sh = [n, ch, h, w];
                let tx = input(&dev, "selfcheck.gn.x", &sh, dt, &x)?;
                let tdy = input(&dev, "selfcheck.gn.dy", &sh, dt, &dy)?;
                let tg = input(&dev, "selfcheck.gn.gamma", &[ch], dt, &gamma)?;
                let tb = input(&dev, "selfcheck.gn.beta", &[ch], dt, &beta)?;
                let ty = Tensor::new(&dev, "selfcheck.gn.y", &sh, dt)?;
                let tdx = Tensor::new(&dev, "selfcheck.gn.dx", &sh, dt)?;
                let stats = gn.stats(&dev, "selfcheck.gn.stats", n)?;
                let mut g = Graph::new(&dev, "selfcheck.gn.fwd");
                gn.forward(&mut g, "selfcheck.gn.fwd", &tx, &tg, &tb, &ty, &stats)?;
                let ms_f = timed(&g.build()?)?;
                let mut g = Graph::new(&dev, "selfcheck.gn.bwd");
                gn.backward_input(&mut g, "selfcheck.gn.bwd", &tx, &tdy, &tg, &tb, &stats, &tdx, false)?;
                let ms_b = timed(&g.build()?)?;
                Ok((ms_f, ty.download_f32(&dev)?, ms_b, tdx.download_f32(&dev)?))
            };
            let (fwd, bwd) = (format!("{fam}.fwd"), format!("{fam}.bwd"));
            match run() {
                Ok((ms_f, y, ms_b, dx)) => {
                    let (wy, wdx) = group_norm_ref(
                        &stored(&x, f16),
                        &stored(&dy, f16),
                        &stored(&gamma, f16),
                        &stored(&beta, f16),
                        ch,
                        groups,
                        h * w,
                        1e-5,
                        silu,
                    );
                    let tol = c.tol_for(dt, 1e-9, 1e-5);
                    c.nmse(&fwd, dname(dt), shape.clone(), vec![("y", y, wy)], tol, ms_f);
                    c.nmse(&bwd, dname(dt), shape, vec![("dx", dx, wdx)], tol, ms_b);
                }
                Err(e) => {
                    c.failed(&fwd, dname(dt), shape.clone(), &e);
                    c.failed(&bwd, dname(dt), shape, &e);
                }
            }
        }
    }
    Ok(())
}

/// The slice of head `h` of batch `b` of a `[batch, heads, rows, d]` tensor.
fn head(v: &[f32], b: usize, h: usize, heads: usize, rows: usize, d: usize) -> &[f32] {
    let o = ((b * heads + h) * rows) * d;
    &v[o..o + rows * d]
}

/// Attention forward and backward on `dev` as two timed graphs: Q, K, V, dO uploaded in
/// `dt` (shaped `att.qshape()`), plain keys or guided ones (`([N, N, res, res], grid,
/// visibility)`); returns (ms, values) of O, LSE, dQ, dK and dV.
fn run_attention(
    dev: &Device,
    name: &str,
    att: &Attention,
    dt: DType,
    [q, k, v, dout]: [&[f32]; 4],
    guided: Option<([usize; 4], &[f32], &[f32])>,
) -> Result<[(f64, Vec<f32>); 5]> {
    let sh = att.qshape();
    let tq = input(dev, &format!("{name}.q"), &sh, dt, q)?;
    let tk = input(dev, &format!("{name}.k"), &sh, dt, k)?;
    let tv = input(dev, &format!("{name}.v"), &sh, dt, v)?;
    let tdo = input(dev, &format!("{name}.dout"), &sh, dt, dout)?;
    let geo = match guided {
        Some((gs, grid, vis)) => Some((
            input(dev, &format!("{name}.grid"), &[gs[0], gs[1], gs[2], gs[3], 2], DType::F32, grid)?,
            input(dev, &format!("{name}.visible"), &gs, DType::F32, vis)?,
        )),
        None => None,
    };
    let keys = || match &geo {
        Some((grid, visible)) => Keys::Guided { grid, visible },
        None => Keys::Plain { bias: None },
    };
    let mk = |w: &str, s: &[usize], dt: DType| Tensor::new(dev, &format!("{name}.{w}"), s, dt);
    let (to, tdq, tdk, tdv) = (mk("o", &sh, dt)?, mk("dq", &sh, dt)?, mk("dk", &sh, dt)?, mk("dv", &sh, dt)?);
    let (lse, delta) = (mk("lse", &att.row_shape(), DType::F32)?, mk("delta", &att.row_shape(), DType::F32)?);
    let (fwd, bwd) = (format!("{name}.fwd"), format!("{name}.bwd"));
    let mut g = Graph::new(dev, &fwd);
    att.forward(&mut g, &fwd, &AttentionIo { q: &tq, k: &tk, v: &tv, keys: keys(), o: &to, lse: &lse })?;
    let ms_f = timed(&g.build()?)?;
    let mut g = Graph::new(dev, &bwd);
    let grads = AttentionGrads { dout: &tdo, delta: &delta, dq: &tdq, dk: &tdk, dv: &tdv };
    att.backward(&mut g, &bwd, &AttentionIo { q: &tq, k: &tk, v: &tv, keys: keys(), o: &to, lse: &lse }, grads)?;
    let ms_b = timed(&g.build()?)?;
    Ok([
        (ms_f, to.download_f32(dev)?),
        (ms_f, lse.download_f32(dev)?),
        (ms_b, tdq.download_f32(dev)?),
        (ms_b, tdk.download_f32(dev)?),
        (ms_b, tdv.download_f32(dev)?),
    ])
}

/// Plain self-attention at SD1.5's three head dims and their token counts at 512²
/// (40: 4096, 80: 1024, 160: 256), 2 heads, forward and backward.
pub(super) fn attention(c: &mut Ctx) -> Result<()> {
    let cases: &[(usize, usize)] = if c.quick { &[(8, 37), (16, 45)] } else { &[(40, 4096), (80, 1024), (160, 256)] };
    let heads = 2;
    let mut rng = Lcg(4);
    let dev = c.dev.clone();
    for &(d, t) in cases {
        for dt in dtypes(&dev) {
            // Quick mode: f16 at the smallest head dim only (lavapipe compiles every
            // head-dim pipeline for seconds).
            if c.quick && dt == DType::F16 && d != cases[0].0 {
                continue;
            }
            let f16 = dt == DType::F16;
            let len = heads * t * d;
            let q: Vec<f32> = rng.vec(len).iter().map(|v| 2.0 * v).collect();
            let (k, v, dout) = (rng.vec(len), rng.vec(len), rng.vec(len));
            let att = Attention::new(1, heads, t, t, d);
            let shape = format!("1x{heads}x{t}x{d}");
            let run = || run_attention(&dev, "selfcheck.attn", &att, dt, [&q, &k, &v, &dout], None);
            match run() {
                Ok([(ms_f, o), (_, lse), (ms_b, dq), (_, dk), (_, dv)]) => {
                    let (qs, ks, vs, ds) = (stored(&q, f16), stored(&k, f16), stored(&v, f16), stored(&dout, f16));
                    let mut want: [Vec<f64>; 5] = Default::default();
                    for h in 0..heads {
                        let r = attention_head(
                            head(&qs, 0, h, heads, t, d),
                            head(&ks, 0, h, heads, t, d),
                            head(&vs, 0, h, heads, t, d),
                            head(&ds, 0, h, heads, t, d),
                            None,
                            d,
                            att.scale as f64,
                        );
                        for (w, part) in want.iter_mut().zip([r.o, r.lse, r.dq, r.dk, r.dv]) {
                            w.extend(part);
                        }
                    }
                    let [wo, wl, wq, wk, wv] = want;
                    let tol = c.attn_tol(dt, 1e-9, 1e-5);
                    c.nmse("attention.fwd", dname(dt), shape.clone(), vec![("O", o, wo), ("LSE", lse, wl)], tol, ms_f);
                    c.nmse("attention.bwd", dname(dt), shape, vec![("dQ", dq, wq), ("dK", dk, wk), ("dV", dv, wv)], tol, ms_b);
                }
                Err(e) => {
                    c.failed("attention.fwd", dname(dt), shape.clone(), &e);
                    c.failed("attention.bwd", dname(dt), shape, &e);
                }
            }
        }
    }
    Ok(())
}

/// Geometry-guided attention (docs/method.md §5): N views of res² tokens attend to the
/// keys of every view sampled at random correspondences, with random visibility.
pub(super) fn attention_gga(c: &mut Ctx) -> Result<()> {
    let (views, heads) = if c.quick { (3, 1) } else { (2, 2) };
    let cases: &[(usize, usize)] = if c.quick { &[(8, 5)] } else { &[(40, 32), (80, 16), (160, 8)] };
    let mut rng = Lcg(5);
    let dev = c.dev.clone();
    for &(d, res) in cases {
        for dt in dtypes(&dev) {
            // Quick mode: f16 at the smallest head dim only (as the plain attention).
            if c.quick && dt == DType::F16 && d != cases[0].0 {
                continue;
            }
            let f16 = dt == DType::F16;
            let att = Attention::guided(views, heads, res, d);
            let nq = att.nq;
            let len = views * heads * nq * d;
            let q: Vec<f32> = rng.vec(len).iter().map(|v| 2.0 * v).collect();
            let (k, v, dout) = (rng.vec(len), rng.vec(len), rng.vec(len));
            let grid = rng.vec(views * views * nq * 2);
            let visible: Vec<f32> = (0..views * views * nq).map(|_| if rng.bits() % 10 < 7 { 1.0 } else { 0.0 }).collect();
            let shape = format!("{views} views x{heads}x{res}²x{d}");
            let geometry = ([views, views, res, res], &grid[..], &visible[..]);
            let run = || run_attention(&dev, "selfcheck.gga", &att, dt, [&q, &k, &v, &dout], Some(geometry));
            match run() {
                Ok([(ms_f, o), (_, lse), (ms_b, dq), (_, dk), (_, dv)]) => {
                    // The reference sees what the tensors hold (f16-rounded inputs in f16).
                    let (q, k, v, dout) = (stored(&q, f16), stored(&k, f16), stored(&v, f16), stored(&dout, f16));
                    let (mut wo, mut wl, mut wq) = (vec![0f64; len], vec![0f64; views * heads * nq], vec![0f64; len]);
                    let (mut wk, mut wv) = (vec![0f64; len], vec![0f64; len]);
                    for b in 0..views {
                        for h in 0..heads {
                            // The keys of view b: every view's tokens, sampled where j ≠ b.
                            let (mut kp, mut vp, mut mask) =
                                (vec![0f32; views * nq * d], vec![0f32; views * nq * d], vec![true; views * nq]);
                            let mut taps = vec![];
                            for j in 0..views {
                                let (kj, vj) = (head(&k, j, h, heads, nq, d), head(&v, j, h, heads, nq, d));
                                for t in 0..nq {
                                    let key = j * nq + t;
                                    let tp = if j == b {
                                        [(t, 1.0), (0, 0.0), (0, 0.0), (0, 0.0)]
                                    } else {
                                        let gi = ((b * views + j) * nq + t) * 2;
                                        mask[key] = visible[(b * views + j) * nq + t] > 0.5;
                                        bilinear_taps(grid[gi], grid[gi + 1], res)
                                    };
                                    for ch in 0..d {
                                        kp[key * d + ch] = tp.iter().map(|&(s, w)| w * kj[s * d + ch] as f64).sum::<f64>() as f32;
                                        vp[key * d + ch] = tp.iter().map(|&(s, w)| w * vj[s * d + ch] as f64).sum::<f64>() as f32;
                                    }
                                    taps.push(tp);
                                }
                            }
                            let r = attention_head(
                                head(&q, b, h, heads, nq, d),
                                &kp,
                                &vp,
                                head(&dout, b, h, heads, nq, d),
                                Some(&mask),
                                d,
                                att.scale as f64,
                            );
                            let o0 = (b * heads + h) * nq;
                            wo[o0 * d..(o0 + nq) * d].copy_from_slice(&r.o);
                            wq[o0 * d..(o0 + nq) * d].copy_from_slice(&r.dq);
                            wl[o0..o0 + nq].copy_from_slice(&r.lse);
                            // Sampled-key gradients go back to the tokens they were sampled from.
                            for (key, tp) in taps.iter().enumerate() {
                                let j0 = ((key / nq) * heads + h) * nq;
                                for &(s, w) in tp {
                                    for ch in 0..d {
                                        wk[(j0 + s) * d + ch] += w * r.dk[key * d + ch];
                                        wv[(j0 + s) * d + ch] += w * r.dv[key * d + ch];
                                    }
                                }
                            }
                        }
                    }
                    let tol = c.attn_tol(dt, 1e-9, 1e-5);
                    c.nmse("attention_gga.fwd", dname(dt), shape.clone(), vec![("O", o, wo), ("LSE", lse, wl)], tol, ms_f);
                    let parts = vec![("dQ", dq, wq), ("dK", dk, wk), ("dV", dv, wv)];
                    c.nmse("attention_gga.bwd", dname(dt), shape, parts, tol, ms_b);
                }
                Err(e) => {
                    c.failed("attention_gga.fwd", dname(dt), shape.clone(), &e);
                    c.failed("attention_gga.bwd", dname(dt), shape, &e);
                }
            }
        }
    }
    Ok(())
}

/// Stable radix sort of 40-bit keys with their values (the splat's key sort; 2^21
/// pairs is 16 keys per Gaussian of a 130k scene).
pub(super) fn sort(c: &mut Ctx) -> Result<()> {
    let n = if c.quick { 10_007 } else { 1 << 21 };
    let mut rng = Lcg(6);
    let lo: Vec<u32> = (0..n).map(|_| rng.bits()).collect();
    // Few distinct high words: many equal keys, so stability is tested.
    let hi: Vec<u32> = (0..n).map(|_| rng.bits() & 0x3).collect();
    let lo: Vec<u32> = lo.iter().enumerate().map(|(i, &l)| if i % 3 == 0 { l & 0xff } else { l }).collect();
    let dev = c.dev.clone();
    let shape = format!("{n} pairs, 40-bit keys");
    type Sorted = (f64, Vec<u32>, Vec<u32>, Vec<u32>);
    let run = || -> Result<Sorted> {
        let mk = |name: &str, data: &[u32]| -> Result<Tensor> {
            let t = Tensor::new(&dev, name, &[n], DType::U32)?;
            t.upload_u32(&dev, data)?;
            Ok(t)
        };
        let vals: Vec<u32> = (0..n as u32).collect();
        let (tl, th, tv) = (mk("selfcheck.sort.lo", &lo)?, mk("selfcheck.sort.hi", &hi)?, mk("selfcheck.sort.vals", &vals)?);
        let mut g = Graph::new(&dev, "selfcheck.sort");
        sort_pairs(&mut g, "selfcheck.sort", &tl, &th, &tv, 40)?;
        let ms = timed(&g.build()?)?;
        Ok((ms, tl.download_u32(&dev)?, th.download_u32(&dev)?, tv.download_u32(&dev)?))
    };
    match run() {
        Ok((ms, gl, gh, gv)) => {
            let key = |i: usize| (hi[i] as u64) << 32 | lo[i] as u64;
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by_key(|&i| key(i));
            let mut want: Vec<u64> = order.iter().map(|&i| key(i) << 24 | i as u64).collect();
            let got: Vec<u64> = (0..n).map(|i| ((gh[i] as u64) << 32 | gl[i] as u64) << 24 | gv[i] as u64).collect();
            c.exact("sort", shape, &got, &mut want, ms);
        }
        Err(e) => c.failed("sort", "u32", shape, &e),
    }
    Ok(())
}

/// Splatting forward (colour, final transmittance) and SH backward of `Σ w ∘ image`
/// over two views of the demo scene.
pub(super) fn splat(c: &mut Ctx) -> Result<()> {
    let (count, w, h) = if c.quick { (2000, 64, 48) } else { (100_000, 256, 256) };
    let scene = demo_scene(count);
    let cams = demo_cameras(8, w, h);
    let views = [1u32, 5];
    let hw = (w * h) as usize;
    let mut rng = Lcg(7);
    let weights = rng.vec(views.len() * 3 * hw);
    let dev = c.dev.clone();
    let shape = format!("{} Gaussians SH{}, 2 views {w}x{h}", scene.len(), scene.sh_degree);
    type Rendered = (f64, Vec<f32>, Vec<f32>, f64, Vec<f32>);
    let run = || -> Result<Rendered> {
        let sc = upload_scene(&dev, "selfcheck.splat.scene", &scene)?;
        let cfg = SplatConfig { slots: views.len(), ..SplatConfig::new(w, h) };
        let splat = Splat::new(&dev, "selfcheck.splat", &sc, cams.len(), cfg)?;
        let table: Vec<f32> = cams.iter().flat_map(|cam| camera_table_row(cam, w, h)).collect();
        splat.cameras.upload_f32(&dev, &table)?;
        splat.views.upload_u32(&dev, &views)?;
        let d_image = input(&dev, "selfcheck.splat.d_image", splat.image.shape(), DType::F32, &weights)?;
        let d_sh = Tensor::new(&dev, "selfcheck.splat.d_sh", sc.sh.shape(), DType::F32)?;
        let mut g = Graph::new(&dev, "selfcheck.splat.fwd");
        splat.record_forward(&mut g)?;
        let ms_f = timed(&g.build()?)?;
        splat.check_overflow(&dev)?;
        let mut g = Graph::new(&dev, "selfcheck.splat.bwd");
        splat.record_backward(&mut g, &d_image, &d_sh)?;
        let ms_b = timed(&g.build()?)?;
        Ok((ms_f, splat.image.download_f32(&dev)?, splat.final_t.download_f32(&dev)?, ms_b, d_sh.download_f32(&dev)?))
    };
    match run() {
        Ok((ms_f, image, final_t, ms_b, d_sh)) => {
            let (mut wi, mut wt, mut wg) = (vec![], vec![], vec![0f64; scene.sh.len()]);
            let mut tie = vec![false; scene.len()];
            for (slot, &v) in views.iter().enumerate() {
                let r = splat_ref::render(&scene, &cams[v as usize], &weights[slot * 3 * hw..(slot + 1) * 3 * hw]);
                wi.extend(r.image);
                wt.extend(r.final_t);
                wg.iter_mut().zip(r.d_sh).for_each(|(a, b)| *a += b);
                tie.iter_mut().zip(r.depth_tie).for_each(|(a, b)| *a |= b);
            }
            // Gaussians in a depth tie may be composited in either order (see
            // `SplatRef::depth_tie`): their gradients are left out of the comparison.
            let per = scene.sh.len() / scene.len();
            let keep: Vec<usize> = (0..scene.sh.len()).filter(|&j| !tie[j / per]).collect();
            let ties = tie.iter().filter(|&&t| t).count();
            let (d_sh, wg): (Vec<f32>, Vec<f64>) = keep.iter().map(|&j| (d_sh[j], wg[j])).unzip();
            // f32 against f64: the rare pixel where a threshold (α < 1/255, T < 1e-4) falls
            // the other way moves by a few percent locally.
            c.nmse("splat.fwd", "f32", shape.clone(), vec![("colour", image, wi), ("final T", final_t, wt)], 1e-5, ms_f);
            let shape = format!("{shape} ({ties} Gaussians in depth ties not compared)");
            c.nmse("splat.bwd", "f32", shape, vec![("dL/dsh", d_sh, wg)], 1e-5, ms_b);
        }
        Err(e) => {
            c.failed("splat.fwd", "f32", shape.clone(), &e);
            c.failed("splat.bwd", "f32", shape, &e);
        }
    }
    Ok(())
}
