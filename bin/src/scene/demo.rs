//! The procedural demo scene: a checkered, banded planet with a ring around it, made of
//! flat Gaussians lying on the surfaces, SH degree 3 (a view-dependent sheen in the
//! higher bands), and a ring of cameras looking at it. Deterministic: the same count
//! gives the same bytes on every machine (only integer hashing and f32/f64 arithmetic).
use super::cameras::Camera;
use super::ply::GaussianScene;
use glam::{DMat3, DVec3, DVec4};
use std::f64::consts::PI;

const C0: f64 = 0.282_094_791_773_878_14;

/// SplitMix64: deterministic and dependency-free.
struct Mix(u64);
impl Mix {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Quaternion rotating +z onto the unit vector `n`, in the PLY's (w, x, y, z) order.
fn quat_z_to(n: [f64; 3]) -> [f64; 4] {
    let n = DVec3::from_array(n);
    if n.z < -0.999_999 {
        return [0.0, 1.0, 0.0, 0.0];
    }
    // (w, x, y, z) = (1 + n·ẑ, ẑ × n) normalised: axis ẑ × n, half the angle. Divided by
    // the length (not glam's reciprocal multiply) so the demo's bytes stay the same.
    let q = DVec4::new(1.0 + n.z, -n.y, n.x, 0.0);
    (q / q.length()).to_array()
}

fn planet_colour(n: [f64; 3]) -> [f64; 3] {
    let lat = n[2].asin();
    let lon = n[1].atan2(n[0]);
    let checker = ((lat / (PI / 8.0)).floor() as i64 + (lon / (PI / 8.0)).floor() as i64).rem_euclid(2);
    let band = (lat * 3.0).sin() * 0.5 + 0.5;
    if checker == 0 {
        [0.85, 0.35 + 0.3 * band, 0.15]
    } else {
        [0.1, 0.25 + 0.3 * band, 0.75]
    }
}

/// A demo scene of about `count` Gaussians (three quarters on the planet, the rest in
/// the ring), SH degree 3. Opacity, scale and rotation are stored pre-activation.
pub fn demo_scene(count: usize) -> GaussianScene {
    let count = count.max(16);
    let k = 16;
    let mut rng = Mix(0x5EED);
    let n_planet = count * 3 / 4;
    let n_ring = count - n_planet;
    let (mut pos, mut opa, mut scl, mut rot, mut sh) = (vec![], vec![], vec![], vec![], vec![]);
    let mut push = |p: [f64; 3], normal: [f64; 3], colour: [f64; 3], tangent: f64, o: f64, rng: &mut Mix| {
        pos.push(p.map(|v| v as f32));
        opa.push(o as f32);
        let t = tangent.ln();
        scl.push([t as f32, (t + 0.3 * (rng.next() - 0.5)) as f32, (tangent * 0.08).ln() as f32]);
        rot.push(quat_z_to(normal).map(|v| v as f32));
        for kk in 0..k {
            for (c, &col) in colour.iter().enumerate() {
                let v = if kk == 0 {
                    (col - 0.5) / C0
                } else {
                    // A faint, smooth view-dependent tint, strongest in band 1.
                    let band = (kk as f64).sqrt().floor();
                    0.06 / band * ((kk * 7 + c * 3) as f64 + p[0] * 2.0).sin()
                };
                sh.push(v as f32);
            }
        }
    };
    let golden = PI * (3.0 - 5f64.sqrt());
    let planet_size = (4.0 * PI / n_planet as f64).sqrt() * 0.9;
    for i in 0..n_planet {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / n_planet as f64;
        let r = (1.0 - z * z).sqrt();
        let th = golden * i as f64;
        let n = [r * th.cos(), r * th.sin(), z];
        push(n, n, planet_colour(n), planet_size, 3.0, &mut rng);
    }
    let ring_area = PI * (1.9f64.powi(2) - 1.4f64.powi(2));
    let ring_size = (ring_area / n_ring.max(1) as f64).sqrt() * 0.9;
    for _ in 0..n_ring {
        let rad = (1.4f64.powi(2) + rng.next() * (1.9f64.powi(2) - 1.4f64.powi(2))).sqrt();
        let a = rng.next() * 2.0 * PI;
        let stripes = ((rad - 1.4) * 20.0).floor() as i64 % 3;
        let colour = [[0.9, 0.85, 0.7], [0.7, 0.6, 0.45], [0.95, 0.95, 0.9]][stripes as usize];
        let p = [rad * a.cos(), rad * a.sin(), (rng.next() - 0.5) * 0.01];
        push(p, [0.0, 0.0, 1.0], colour, ring_size, 1.5, &mut rng);
    }
    GaussianScene::new(3, pos, opa, scl, rot, sh)
}

/// A ring of `n` cameras at radius 4.5, height 1.6, looking at the origin, z up,
/// `width`×`height` pixels, 50° horizontal field of view.
pub fn demo_cameras(n: usize, width: u32, height: u32) -> Vec<Camera> {
    let fx = width as f64 / (2.0 * (25f64.to_radians()).tan());
    (0..n)
        .map(|i| {
            let a = 2.0 * PI * i as f64 / n as f64;
            let p = DVec3::new(4.5 * a.cos(), 4.5 * a.sin(), 1.6);
            // Divided by the length rather than glam's normalize (a multiply by the
            // reciprocal), so the demo's bytes stay what they always were.
            let f = -p / p.length();
            let r = f.cross(DVec3::Z);
            let r = r / r.length();
            let d = f.cross(r);
            // Camera-to-world columns are the camera axes (right, down, forward).
            let rotation = DMat3::from_cols(r, d, f).transpose().to_cols_array_2d();
            let p = p.to_array();
            Camera { id: i as i64, img_name: format!("view_{i:03}"), width, height, position: p, rotation, fx, fy: fx }
        })
        .collect()
}
