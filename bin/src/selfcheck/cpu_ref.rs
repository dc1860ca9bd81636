//! CPU references for the self-check, written from the math in f64 (not ports of the
//! shaders). Each evaluates only the output entries it is asked for, so a check can
//! subsample outputs whose full reference would take minutes on the host.
use std::ops::Range;

/// A small deterministic generator (64-bit LCG), uniform in [-1, 1).
#[derive(Debug, Clone)]
pub struct Lcg(pub u64);

impl Lcg {
    /// Next value in [-1, 1).
    pub fn uniform(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    /// Next raw 32 bits.
    pub fn bits(&mut self) -> u32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 32) as u32
    }
    /// `n` values in [-1, 1).
    pub fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.uniform()).collect()
    }
    /// `count` distinct-enough sample indices below `n` (all of them when `count >= n`).
    pub fn sample(&mut self, n: usize, count: usize) -> Vec<usize> {
        if count >= n {
            return (0..n).collect();
        }
        let mut v: Vec<usize> = (0..count).map(|_| self.bits() as usize % n).collect();
        v.sort_unstable();
        v.dedup();
        v
    }
}

/// Values as the device stores them: rounded to f16 when `f16`.
pub fn stored(v: &[f32], f16: bool) -> Vec<f32> {
    if f16 {
        v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
    } else {
        v.to_vec()
    }
}

/// Runs `f` over `0..n` split into one contiguous range per host core and concatenates
/// the results in order: the attention and splat references are the only costly ones.
pub fn par_map<T: Send>(n: usize, f: impl Fn(Range<usize>) -> Vec<T> + Sync) -> Vec<T> {
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get()).clamp(1, 32).min(n.max(1));
    let per = n.div_ceil(threads);
    std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads)
            .map(|t| {
                s.spawn({
                    let f = &f;
                    move || f(t * per..((t + 1) * per).min(n))
                })
            })
            .collect();
        hs.into_iter().flat_map(|h| h.join().expect("reference thread")).collect()
    })
}

/// `C[i][j] = Σ_p A[i][p] B[p][j]` (row-major `a: [m, k]`, `b: [k, n]`) at the given
/// flat output indices.
pub fn gemm_at(a: &[f32], b: &[f32], k: usize, n: usize, at: &[usize]) -> Vec<f64> {
    at.iter().map(|&idx| (0..k).map(|p| a[(idx / n) * k + p] as f64 * b[p * n + idx % n] as f64).sum()).collect()
}

/// A convolution's shape for the references (NCHW, weights `[cout, cin, kh, kw]`,
/// symmetric stride, padding top/left as given; the bottom/right padding is implied by
/// the output size).
#[derive(Debug, Clone, Copy)]
pub struct ConvShape {
    /// Images.
    pub n: usize,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Input height, width.
    pub hw: [usize; 2],
    /// Output height, width.
    pub out: [usize; 2],
    /// Kernel size.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Top and left padding.
    pub pad: [usize; 2],
}

/// `y[n][co][oy][ox] = bias[co] + Σ_{ci,ky,kx} w[co][ci][ky][kx] · x[n][ci][oy·s − pt + ky][ox·s − pl + kx]`
/// (zero outside the input) at flat output indices.
pub fn conv_fwd_at(s: &ConvShape, x: &[f32], w: &[f32], bias: &[f32], at: &[usize]) -> Vec<f64> {
    let [h, wd] = s.hw;
    let [ho, wo] = s.out;
    at.iter()
        .map(|&idx| {
            let (ox, oy, co, n) = (idx % wo, (idx / wo) % ho, (idx / (wo * ho)) % s.cout, idx / (wo * ho * s.cout));
            let mut acc = bias[co] as f64;
            for ci in 0..s.cin {
                for ky in 0..s.k {
                    let iy = (oy * s.stride + ky) as isize - s.pad[0] as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    for kx in 0..s.k {
                        let ix = (ox * s.stride + kx) as isize - s.pad[1] as isize;
                        if ix < 0 || ix >= wd as isize {
                            continue;
                        }
                        let xv = x[((n * s.cin + ci) * h + iy as usize) * wd + ix as usize] as f64;
                        acc += w[((co * s.cin + ci) * s.k + ky) * s.k + kx] as f64 * xv;
                    }
                }
            }
            acc
        })
        .collect()
}

/// The input gradient of [`conv_fwd_at`]: `dx[n][ci][y][x] = Σ w[co][ci][ky][kx] · dy[n][co][oy][ox]`
/// over the (co, ky, kx) with `oy·s − pt + ky = y` (and likewise x) inside the output.
pub fn conv_bwd_at(s: &ConvShape, dy: &[f32], w: &[f32], at: &[usize]) -> Vec<f64> {
    let [h, wd] = s.hw;
    let [ho, wo] = s.out;
    at.iter()
        .map(|&idx| {
            let (x, y, ci, n) = (idx % wd, (idx / wd) % h, (idx / (wd * h)) % s.cin, idx / (wd * h * s.cin));
            let mut acc = 0f64;
            for ky in 0..s.k {
                let t = (y + s.pad[0]) as isize - ky as isize;
                if t < 0 || t % s.stride as isize != 0 || (t as usize / s.stride) >= ho {
                    continue;
                }
                let oy = t as usize / s.stride;
                for kx in 0..s.k {
                    let u = (x + s.pad[1]) as isize - kx as isize;
                    if u < 0 || u % s.stride as isize != 0 || (u as usize / s.stride) >= wo {
                        continue;
                    }
                    let ox = u as usize / s.stride;
                    for co in 0..s.cout {
                        acc += w[((co * s.cin + ci) * s.k + ky) * s.k + kx] as f64 * dy[((n * s.cout + co) * ho + oy) * wo + ox] as f64;
                    }
                }
            }
            acc
        })
        .collect()
}

/// GroupNorm (+ SiLU) over one NCHW tensor: returns `(y, dx)` in full, where
/// `y = act(γ (x − μ_g)/σ_g + β)`, σ_g = √(var_g + eps) (biased variance), and dx is
/// the input gradient for the output gradient `dy`.
pub fn group_norm_ref(
    x: &[f32],
    dy: &[f32],
    gamma: &[f32],
    beta: &[f32],
    c: usize,
    groups: usize,
    hw: usize,
    eps: f64,
    silu: bool,
) -> (Vec<f64>, Vec<f64>) {
    let n = x.len() / (c * hw);
    let cpg = c / groups;
    let per = cpg * hw;
    let (mut y, mut dx) = (vec![0f64; x.len()], vec![0f64; x.len()]);
    for gi in 0..n * groups {
        let base = gi * per;
        let xs = &x[base..base + per];
        let mean = xs.iter().map(|&v| v as f64).sum::<f64>() / per as f64;
        let var = xs.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / per as f64;
        let rstd = 1.0 / (var + eps).sqrt();
        // g = dL/dxhat for each element; then dx = rstd (g − mean(g) − xhat mean(g xhat)).
        let mut gs = vec![0f64; per];
        let mut xh = vec![0f64; per];
        for i in 0..per {
            let ch = (gi % groups) * cpg + i / hw;
            let xhat = (xs[i] as f64 - mean) * rstd;
            let pre = gamma[ch] as f64 * xhat + beta[ch] as f64;
            let (out, dact) = if silu {
                let sg = 1.0 / (1.0 + (-pre).exp());
                (pre * sg, sg * (1.0 + pre * (1.0 - sg)))
            } else {
                (pre, 1.0)
            };
            y[base + i] = out;
            gs[i] = dy[base + i] as f64 * dact * gamma[ch] as f64;
            xh[i] = xhat;
        }
        let mg = gs.iter().sum::<f64>() / per as f64;
        let mgx = gs.iter().zip(&xh).map(|(g, x)| g * x).sum::<f64>() / per as f64;
        for i in 0..per {
            dx[base + i] = rstd * (gs[i] - mg - xh[i] * mgx);
        }
    }
    (y, dx)
}

/// One attention head's reference outputs, in full.
#[derive(Debug, Clone, Default)]
pub struct HeadRef {
    /// O `[nq, d]`.
    pub o: Vec<f64>,
    /// Row logsumexp `[nq]`.
    pub lse: Vec<f64>,
    /// dQ `[nq, d]`.
    pub dq: Vec<f64>,
    /// dK `[nk, d]` (of the keys as given, i.e. sampled keys for GGA).
    pub dk: Vec<f64>,
    /// dV `[nk, d]`.
    pub dv: Vec<f64>,
}

/// `O = softmax(scale Q Kᵀ + mask) V` with masked keys (`visible[j] = false`) left out,
/// its row logsumexp and the gradients of `Σ dO ∘ O`, all in f64:
/// `P = exp(S − lse)`, `D_i = dO_i·O_i`, `dS = P ∘ (dO Vᵀ − D)`, `dQ = scale dS K`,
/// `dK = scale dSᵀ Q`, `dV = Pᵀ dO`. Rows run on every host core.
pub fn attention_head(q: &[f32], k: &[f32], v: &[f32], dout: &[f32], visible: Option<&[bool]>, d: usize, scale: f64) -> HeadRef {
    let (nq, nk) = (q.len() / d, k.len() / d);
    let vis = |j: usize| visible.is_none_or(|m| m[j]);
    // Each thread owns a range of rows: it writes their O, lse, dQ and accumulates its
    // own dK/dV partial sums, added up afterwards.
    struct Part {
        o: Vec<f64>,
        lse: f64,
        dq: Vec<f64>,
        dkdv: Option<(Vec<f64>, Vec<f64>)>,
    }
    let parts = par_map(nq, |rows| {
        let (mut dk, mut dv) = (vec![0f64; nk * d], vec![0f64; nk * d]);
        let mut out = Vec::with_capacity(rows.len());
        let mut s = vec![0f64; nk];
        for i in rows {
            let qi = &q[i * d..(i + 1) * d];
            let mut m = f64::NEG_INFINITY;
            for j in 0..nk {
                s[j] = if vis(j) { scale * (0..d).map(|c| qi[c] as f64 * k[j * d + c] as f64).sum::<f64>() } else { f64::NEG_INFINITY };
                m = m.max(s[j]);
            }
            let sum: f64 = s.iter().map(|&x| (x - m).exp()).sum();
            let lse = m + sum.ln();
            let mut o = vec![0f64; d];
            for j in 0..nk {
                let p = (s[j] - lse).exp();
                if p > 0.0 {
                    for c in 0..d {
                        o[c] += p * v[j * d + c] as f64;
                    }
                }
            }
            let doi = &dout[i * d..(i + 1) * d];
            let delta: f64 = (0..d).map(|c| doi[c] as f64 * o[c]).sum();
            let mut dq = vec![0f64; d];
            for j in 0..nk {
                let p = (s[j] - lse).exp();
                if p == 0.0 {
                    continue;
                }
                let dp: f64 = (0..d).map(|c| doi[c] as f64 * v[j * d + c] as f64).sum();
                let ds = p * (dp - delta);
                for c in 0..d {
                    dq[c] += scale * ds * k[j * d + c] as f64;
                    dk[j * d + c] += scale * ds * qi[c] as f64;
                    dv[j * d + c] += p * doi[c] as f64;
                }
            }
            out.push(Part { o, lse, dq, dkdv: None });
        }
        if let Some(last) = out.last_mut() {
            last.dkdv = Some((dk, dv));
        }
        out
    });
    let mut r = HeadRef { dk: vec![0.0; nk * d], dv: vec![0.0; nk * d], ..Default::default() };
    for p in parts {
        r.o.extend(p.o);
        r.lse.push(p.lse);
        r.dq.extend(p.dq);
        if let Some((dk, dv)) = p.dkdv {
            for (a, b) in r.dk.iter_mut().zip(dk) {
                *a += b;
            }
            for (a, b) in r.dv.iter_mut().zip(dv) {
                *a += b;
            }
        }
    }
    r
}

/// The 4 bilinear taps `(token, weight)` of an align-corners sample at normalised
/// `(gx, gy)` on a res×res token grid (position clamped to the grid).
pub fn bilinear_taps(gx: f32, gy: f32, res: usize) -> [(usize, f64); 4] {
    let r1 = (res - 1) as f64;
    let sx = ((gx as f64 + 1.0) * 0.5 * r1).clamp(0.0, r1);
    let sy = ((gy as f64 + 1.0) * 0.5 * r1).clamp(0.0, r1);
    let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(res - 1), (y0 + 1).min(res - 1));
    let (fx, fy) = (sx - x0 as f64, sy - y0 as f64);
    [(y0 * res + x0, (1.0 - fx) * (1.0 - fy)), (y0 * res + x1, fx * (1.0 - fy)), (y1 * res + x0, (1.0 - fx) * fy), (y1 * res + x1, fx * fy)]
}
