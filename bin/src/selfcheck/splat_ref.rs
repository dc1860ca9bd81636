//! The splatting renderer's CPU reference for the self-check (docs/method.md §2), in
//! f64: per Gaussian the EWA projection, SH colour and opacity; per pixel front-to-back
//! compositing of the Gaussians whose tile rectangle covers the pixel's tile, in depth
//! order (ties by index, as the stable device sort orders them). The SH gradient of
//! `L = Σ w ∘ image` is analytic: colour enters the image linearly, so
//! `∂L/∂rgb_i = Σ_p w(p) α_i(p) T_i(p)` and `∂L/∂sh_ik = basis_k · ∂L/∂rgb_i` where the
//! colour is not clamped at zero.
use super::cpu_ref::par_map;
use crate::scene::{Camera, GaussianScene};

const TILE: usize = 16;
const C0: f64 = 0.282_094_791_773_878_14;
const C1: f64 = 0.488_602_511_902_919_9;
const C2: [f64; 5] =
    [1.092_548_430_592_079_2, -1.092_548_430_592_079_2, 0.315_391_565_252_520_05, -1.092_548_430_592_079_2, 0.546_274_215_296_039_6];
const C3: [f64; 7] = [
    -0.590_043_589_926_643_5,
    2.890_611_442_640_554,
    -0.457_045_799_464_465_8,
    0.373_176_332_590_115_4,
    -0.457_045_799_464_465_8,
    1.445_305_721_320_277,
    -0.590_043_589_926_643_5,
];

/// The real SH basis of degree ≤ `deg` at unit direction `d` (the 3DGS sign convention).
fn sh_basis(deg: u32, [x, y, z]: [f64; 3]) -> [f64; 16] {
    let mut b = [0.0; 16];
    b[0] = C0;
    if deg >= 1 {
        b[1..4].copy_from_slice(&[-C1 * y, C1 * z, -C1 * x]);
    }
    if deg >= 2 {
        b[4..9].copy_from_slice(&[
            C2[0] * x * y,
            C2[1] * y * z,
            C2[2] * (2.0 * z * z - x * x - y * y),
            C2[3] * x * z,
            C2[4] * (x * x - y * y),
        ]);
    }
    if deg >= 3 {
        b[9..16].copy_from_slice(&[
            C3[0] * y * (3.0 * x * x - y * y),
            C3[1] * x * y * z,
            C3[2] * y * (4.0 * z * z - x * x - y * y),
            C3[3] * z * (2.0 * z * z - 3.0 * x * x - 3.0 * y * y),
            C3[4] * x * (4.0 * z * z - x * x - y * y),
            C3[5] * z * (x * x - y * y),
            C3[6] * x * (x * x - 3.0 * y * y),
        ]);
    }
    b
}

type M3 = [[f64; 3]; 3];
fn mul(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}
fn tr(a: &M3) -> M3 {
    [0, 1, 2].map(|i| [a[0][i], a[1][i], a[2][i]])
}

/// One Gaussian on screen.
struct Projected {
    index: usize,
    xy: [f64; 2],
    conic: [f64; 3],
    opacity: f64,
    depth: f64,
    rgb: [f64; 3],
    /// Pre-clamp colour > 0 per channel.
    live: [bool; 3],
    basis: [f64; 16],
    /// Tile rectangle `[x0, y0, x1, y1)`.
    rect: [usize; 4],
}

fn project(s: &GaussianScene, i: usize, cam: &Camera) -> Option<Projected> {
    let (w, h) = (cam.width as f64, cam.height as f64);
    let (rm, tv) = cam.world_to_camera();
    // Row-major rows of the world-to-camera rotation (glam matrices are column-major).
    let r: M3 = rm.transpose().to_cols_array_2d();
    let t = tv.to_array();
    let m = s.positions[i].map(|v| v as f64);
    let v: [f64; 3] = [0, 1, 2].map(|k| r[k][0] * m[0] + r[k][1] * m[1] + r[k][2] * m[2] + t[k]);
    // Near plane.
    if v[2] <= 0.2 {
        return None;
    }
    let q = s.rotations[i].map(|x| x as f64);
    let l = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    let [qw, qx, qy, qz] = q.map(|x| x / l);
    let rot: M3 = [
        [1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy)],
        [2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx)],
        [2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)],
    ];
    let sc = s.scales[i].map(|x| (x as f64).exp());
    let s2: M3 = [[sc[0] * sc[0], 0.0, 0.0], [0.0, sc[1] * sc[1], 0.0], [0.0, 0.0, sc[2] * sc[2]]];
    let sigma = mul(&mul(&rot, &s2), &tr(&rot));
    // EWA: the Jacobian of the projection at the mean, its view-space x/y clamped to
    // 1.3× the frustum as Inria does.
    let (tanx, tany) = (w / (2.0 * cam.fx), h / (2.0 * cam.fy));
    let z = v[2];
    let x = (v[0] / z).clamp(-1.3 * tanx, 1.3 * tanx) * z;
    let y = (v[1] / z).clamp(-1.3 * tany, 1.3 * tany) * z;
    let j: M3 = [[cam.fx / z, 0.0, -cam.fx * x / (z * z)], [0.0, cam.fy / z, -cam.fy * y / (z * z)], [0.0; 3]];
    let tj = mul(&j, &r);
    let cov = mul(&mul(&tj, &sigma), &tr(&tj));
    // The 0.3 px² low-pass dilation.
    let (a, b, c) = (cov[0][0] + 0.3, cov[0][1], cov[1][1] + 0.3);
    let det = a * c - b * b;
    if det == 0.0 {
        return None;
    }
    let mid = 0.5 * (a + c);
    let lmax = mid + (mid * mid - det).max(0.1).sqrt();
    let radius = (3.0 * lmax.sqrt()).ceil();
    let px = [cam.fx * v[0] / z + (w - 1.0) / 2.0, cam.fy * v[1] / z + (h - 1.0) / 2.0];
    let (tx, ty) = ((w / TILE as f64).ceil() as i64, (h / TILE as f64).ceil() as i64);
    let tl = TILE as f64;
    let rect = [
        (((px[0] - radius) / tl) as i64).clamp(0, tx),
        (((px[1] - radius) / tl) as i64).clamp(0, ty),
        (((px[0] + radius + tl - 1.0) / tl) as i64).clamp(0, tx),
        (((px[1] + radius + tl - 1.0) / tl) as i64).clamp(0, ty),
    ];
    if rect[0] == rect[2] || rect[1] == rect[3] {
        return None;
    }
    let dir = [0, 1, 2].map(|k| m[k] - cam.position[k]);
    let dl = dir.iter().map(|x| x * x).sum::<f64>().sqrt();
    let basis = sh_basis(s.sh_degree, dir.map(|x| x / dl));
    let kk = s.sh_coeffs();
    let pre = [0, 1, 2].map(|ch| (0..kk).map(|k| basis[k] * s.sh[(i * kk + k) * 3 + ch] as f64).sum::<f64>() + 0.5);
    Some(Projected {
        index: i,
        xy: px,
        conic: [c / det, -b / det, a / det],
        opacity: 1.0 / (1.0 + (-(s.opacity[i] as f64)).exp()),
        depth: z,
        rgb: pre.map(|p| p.max(0.0)),
        live: pre.map(|p| p > 0.0),
        basis,
        rect: rect.map(|r| r as usize),
    })
}

/// One view's reference: colour `[3, H, W]` (black background), final transmittance
/// `[H, W]`, and `∂L/∂sh` of `L = Σ weights ∘ colour` (`[n, (D+1)², 3]`).
#[derive(Debug, Clone)]
pub struct SplatRef {
    /// Colour, channel-major.
    pub image: Vec<f64>,
    /// Final transmittance.
    pub final_t: Vec<f64>,
    /// SH gradient.
    pub d_sh: Vec<f64>,
    /// Per Gaussian: its depth is within [`TIE`] of the next or previous one on screen,
    /// so the device (which sorts by its own f32 depth) may composite the pair in the
    /// other order. Colour hardly notices, but the two Gaussians' gradients each change by
    /// their mutual occlusion; a swap of neighbours changes no other Gaussian's.
    pub depth_tie: Vec<bool>,
}

/// Relative depth difference below which two Gaussians count as tied: a few f32 ulps,
/// the disagreement between the device's f32 view-space depth and this f64 one.
pub const TIE: f64 = 4e-7;

/// Renders `cam` (at its own size) and back-propagates `weights` (`[3, H, W]`).
pub fn render(s: &GaussianScene, cam: &Camera, weights: &[f32]) -> SplatRef {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut proj: Vec<Projected> = (0..s.len()).filter_map(|i| project(s, i, cam)).collect();
    // The device sorts by f32 depth bits, ties by index (stable).
    proj.sort_by(|a, b| (a.depth as f32).total_cmp(&(b.depth as f32)).then(a.index.cmp(&b.index)));
    let (tx, ty) = (w.div_ceil(TILE), h.div_ceil(TILE));
    let mut bins: Vec<Vec<u32>> = vec![vec![]; tx * ty];
    for (o, g) in proj.iter().enumerate() {
        for y in g.rect[1]..g.rect[3] {
            for x in g.rect[0]..g.rect[2] {
                bins[y * tx + x].push(o as u32);
            }
        }
    }
    // Per pixel row: colour, T and the (Gaussian, channel weight·α·T) contributions.
    let rows = par_map(h, |ys| {
        let mut out = vec![];
        for py in ys {
            let mut row = (vec![[0f64; 3]; w], vec![0f64; w]);
            let mut contrib: Vec<(u32, [f64; 3])> = vec![];
            for px in 0..w {
                let (mut t, mut c) = (1.0f64, [0.0f64; 3]);
                for &o in &bins[(py / TILE) * tx + px / TILE] {
                    let g = &proj[o as usize];
                    let (dx, dy) = (g.xy[0] - px as f64, g.xy[1] - py as f64);
                    let power = -0.5 * (g.conic[0] * dx * dx + g.conic[2] * dy * dy) - g.conic[1] * dx * dy;
                    if power > 0.0 {
                        continue;
                    }
                    let alpha = (g.opacity * power.exp()).min(0.99);
                    if alpha < 1.0 / 255.0 {
                        continue;
                    }
                    if t * (1.0 - alpha) < 1e-4 {
                        break;
                    }
                    let wt = alpha * t;
                    for (cc, rgb) in c.iter_mut().zip(g.rgb) {
                        *cc += rgb * wt;
                    }
                    let pw = [0, 1, 2].map(|ch| weights[ch * w * h + py * w + px] as f64 * wt);
                    contrib.push((o, pw));
                    t *= 1.0 - alpha;
                }
                row.0[px] = c;
                row.1[px] = t;
            }
            out.push((row.0, row.1, contrib));
        }
        out
    });
    let mut r =
        SplatRef { image: vec![0.0; 3 * w * h], final_t: vec![0.0; w * h], d_sh: vec![0.0; s.sh.len()], depth_tie: vec![false; s.len()] };
    for pair in proj.windows(2) {
        if (pair[1].depth - pair[0].depth).abs() <= TIE * pair[0].depth.abs() {
            r.depth_tie[pair[0].index] = true;
            r.depth_tie[pair[1].index] = true;
        }
    }
    let mut d_rgb = vec![[0f64; 3]; proj.len()];
    for (py, (c, t, contrib)) in rows.into_iter().enumerate() {
        for (px, (cp, tp)) in c.iter().zip(&t).enumerate() {
            for (ch, v) in cp.iter().enumerate() {
                r.image[ch * w * h + py * w + px] = *v;
            }
            r.final_t[py * w + px] = *tp;
        }
        for (o, pw) in contrib {
            for ch in 0..3 {
                d_rgb[o as usize][ch] += pw[ch];
            }
        }
    }
    let kk = s.sh_coeffs();
    for (g, d) in proj.iter().zip(&d_rgb) {
        for (k, b) in g.basis.iter().take(kk).enumerate() {
            for ((out, live), dc) in r.d_sh[(g.index * kk + k) * 3..][..3].iter_mut().zip(g.live).zip(d) {
                if live {
                    *out += b * dc;
                }
            }
        }
    }
    r
}
