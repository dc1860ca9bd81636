//! The splatting renderer against a CPU reference written from docs/method.md §2 in f64 (not a
//! port of the shaders: per pixel it sorts the Gaussians of its tile by depth and
//! composites them), the SH backward against central differences of that reference,
//! and the renderer's properties (determinism, occlusion, replays, overflow).
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::optim::{adam_step, AdamConfig};
use dstyle_kernels::render::splat::{Splat, SplatConfig};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, Guarded, Rng};
use dstyle_vk::render::{camera_table_row, upload_scene};
use dstyle_vk::scene::demo::demo_cameras;
use dstyle_vk::scene::{Camera, GaussianScene};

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

fn sh_basis(deg: u32, d: [f64; 3]) -> [f64; 16] {
    let [x, y, z] = d;
    let mut b = [0.0; 16];
    b[0] = C0;
    if deg >= 1 {
        b[1] = -C1 * y;
        b[2] = C1 * z;
        b[3] = -C1 * x;
    }
    if deg >= 2 {
        b[4] = C2[0] * x * y;
        b[5] = C2[1] * y * z;
        b[6] = C2[2] * (2.0 * z * z - x * x - y * y);
        b[7] = C2[3] * x * z;
        b[8] = C2[4] * (x * x - y * y);
    }
    if deg >= 3 {
        b[9] = C3[0] * y * (3.0 * x * x - y * y);
        b[10] = C3[1] * x * y * z;
        b[11] = C3[2] * y * (4.0 * z * z - x * x - y * y);
        b[12] = C3[3] * z * (2.0 * z * z - 3.0 * x * x - 3.0 * y * y);
        b[13] = C3[4] * x * (4.0 * z * z - x * x - y * y);
        b[14] = C3[5] * z * (x * x - y * y);
        b[15] = C3[6] * x * (x * x - 3.0 * y * y);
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

struct Projected {
    xy: [f64; 2],
    conic: [f64; 3],
    opacity: f64,
    depth: f64,
    rgb: [f64; 3],
    rect: [i64; 4],
}

/// docs/method.md §2 per Gaussian, in f64. `None`: culled or off screen.
fn project(s: &GaussianScene, i: usize, cam: &Camera, antialias: bool) -> Option<Projected> {
    let (w, h) = (cam.width as f64, cam.height as f64);
    let (r, t) = cam.world_to_camera();
    // Rows of R (glam matrices are column-major), for the hand-written f64 reference.
    let (r, t): (M3, [f64; 3]) = (r.transpose().to_cols_array_2d(), t.to_array());
    let m = s.positions[i].map(|v| v as f64);
    let v: [f64; 3] = [0, 1, 2].map(|k| r[k][0] * m[0] + r[k][1] * m[1] + r[k][2] * m[2] + t[k]);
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
    let (tanx, tany) = (w / (2.0 * cam.fx), h / (2.0 * cam.fy));
    let z = v[2];
    let x = (v[0] / z).clamp(-1.3 * tanx, 1.3 * tanx) * z;
    let y = (v[1] / z).clamp(-1.3 * tany, 1.3 * tany) * z;
    let j: M3 = [[cam.fx / z, 0.0, -cam.fx * x / (z * z)], [0.0, cam.fy / z, -cam.fy * y / (z * z)], [0.0; 3]];
    let tj = mul(&j, &r);
    let cov = mul(&mul(&tj, &sigma), &tr(&tj));
    let det0 = cov[0][0] * cov[1][1] - cov[0][1] * cov[0][1];
    let (a, b, c) = (cov[0][0] + 0.3, cov[0][1], cov[1][1] + 0.3);
    let det = a * c - b * b;
    if det == 0.0 {
        return None;
    }
    let mid = 0.5 * (a + c);
    let lmax = mid + (mid * mid - det).max(0.1).sqrt();
    let radius = (3.0 * lmax.sqrt()).ceil();
    let px = [cam.fx * v[0] / z + (w - 1.0) / 2.0, cam.fy * v[1] / z + (h - 1.0) / 2.0];
    let (tx, ty) = ((w / 16.0).ceil() as i64, (h / 16.0).ceil() as i64);
    // Tile rectangle: [x0, x1) × [y0, y1), truncation toward zero then clamped.
    let rect = [
        (((px[0] - radius) / 16.0) as i64).clamp(0, tx),
        (((px[1] - radius) / 16.0) as i64).clamp(0, ty),
        (((px[0] + radius + 15.0) / 16.0) as i64).clamp(0, tx),
        (((px[1] + radius + 15.0) / 16.0) as i64).clamp(0, ty),
    ];
    if rect[0] == rect[2] || rect[1] == rect[3] {
        return None;
    }
    let dir = [0, 1, 2].map(|k| m[k] - cam.position[k]);
    let dl = dir.iter().map(|x| x * x).sum::<f64>().sqrt();
    let basis = sh_basis(s.sh_degree, dir.map(|x| x / dl));
    let kk = s.sh_coeffs();
    let rgb = [0, 1, 2].map(|ch| ((0..kk).map(|k| basis[k] * s.sh[(i * kk + k) * 3 + ch] as f64).sum::<f64>() + 0.5).max(0.0));
    let aa = if antialias { (det0 / det).max(0.000025).sqrt() } else { 1.0 };
    Some(Projected {
        xy: px,
        conic: [c / det, -b / det, a / det],
        opacity: aa / (1.0 + (-(s.opacity[i] as f64)).exp()),
        depth: z,
        rgb,
        rect,
    })
}

struct CpuRender {
    image: Vec<f64>,
    final_t: Vec<f64>,
    depth: Vec<f64>,
}

/// Front-to-back compositing per pixel over the Gaussians whose tile rectangle covers
/// the pixel's tile, ordered by depth (ties by index, as the stable GPU sort does).
fn cpu_render(s: &GaussianScene, cam: &Camera, bg: [f64; 3]) -> CpuRender {
    cpu_render_aa(s, cam, bg, false)
}

fn cpu_render_aa(s: &GaussianScene, cam: &Camera, bg: [f64; 3], antialias: bool) -> CpuRender {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let proj: Vec<(usize, Projected)> = (0..s.len()).filter_map(|i| project(s, i, cam, antialias).map(|p| (i, p))).collect();
    let mut order: Vec<usize> = (0..proj.len()).collect();
    order.sort_by(|&a, &b| proj[a].1.depth.partial_cmp(&proj[b].1.depth).unwrap().then(proj[a].0.cmp(&proj[b].0)));
    let mut out = CpuRender { image: vec![0.0; 3 * w * h], final_t: vec![0.0; w * h], depth: vec![0.0; w * h] };
    for py in 0..h {
        for px in 0..w {
            let (tx, ty) = ((px / 16) as i64, (py / 16) as i64);
            let (mut t, mut c, mut d) = (1.0f64, [0.0f64; 3], 0.0f64);
            for &o in &order {
                let g = &proj[o].1;
                if tx < g.rect[0] || tx >= g.rect[2] || ty < g.rect[1] || ty >= g.rect[3] {
                    continue;
                }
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
                for (cc, gc) in c.iter_mut().zip(g.rgb) {
                    *cc += gc * alpha * t;
                }
                d += g.depth * alpha * t;
                t *= 1.0 - alpha;
            }
            for ch in 0..3 {
                out.image[ch * w * h + py * w + px] = c[ch] + t * bg[ch];
            }
            out.final_t[py * w + px] = t;
            out.depth[py * w + px] = if 1.0 - t >= 0.5 { d / (1.0 - t) } else { f64::NAN };
        }
    }
    out
}

/// A random scene around the origin seen by ring cameras at radius 4.5: ordinary,
/// tiny, huge, behind-the-camera and border Gaussians, all SH degrees.
fn random_scene(n: usize, degree: u32, seed: u64) -> GaussianScene {
    let mut rng = Rng::new(seed);
    let k = ((degree + 1) * (degree + 1)) as usize;
    let (mut p, mut o, mut s, mut r) = (vec![], vec![], vec![], vec![]);
    for i in 0..n {
        let kind = i % 10;
        let pos = match kind {
            // Behind or beside the cameras (the ring has radius 4.5).
            0 => [rng.uniform(-7.0, 7.0), rng.uniform(-7.0, 7.0), rng.uniform(0.0, 3.0)],
            // Near the edge of the view.
            1 => [rng.uniform(-1.0, 1.0), rng.uniform(-2.2, 2.2), rng.uniform(-1.6, 1.6)],
            _ => [rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-1.0, 1.0)],
        };
        p.push(pos);
        o.push(rng.uniform(-2.0, 4.0));
        let base = match kind {
            2 => -6.0, // tiny: sub-pixel, the 0.3 dilation dominates
            3 => 0.3,  // huge: covers most of the image
            _ => rng.uniform(-3.0, -1.5),
        };
        s.push([base + rng.uniform(-0.5, 0.5), base + rng.uniform(-0.5, 0.5), base + rng.uniform(-0.5, 0.5)]);
        r.push([rng.normal(), rng.normal(), rng.normal(), rng.normal()]);
    }
    let sh: Vec<f32> = (0..n * k * 3).map(|j| if j % (k * 3) < 3 { rng.uniform(-1.5, 2.0) } else { rng.uniform(-0.4, 0.4) }).collect();
    GaussianScene::new(degree, p, o, s, r, sh)
}

/// Renders `cams[views]` on the GPU in one graph; returns (image, final_t, depth) per slot.
fn gpu_render(s: &GaussianScene, cams: &[Camera], views: &[u32], cfg: SplatConfig) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let d = device();
    let sc = upload_scene(d, "t.scene", s).unwrap();
    let splat = Splat::new(d, "t.splat", &sc, cams.len(), SplatConfig { slots: views.len(), ..cfg.clone() }).unwrap();
    let table: Vec<f32> = cams.iter().flat_map(|c| camera_table_row(c, cfg.width, cfg.height)).collect();
    splat.cameras.upload_f32(d, &table).unwrap();
    splat.views.upload_u32(d, views).unwrap();
    let mut g = Graph::new(d, "t.render");
    splat.record_forward(&mut g).unwrap();
    g.build().unwrap().run().unwrap();
    splat.check_overflow(d).unwrap();
    (splat.image.download_f32(d).unwrap(), splat.final_t.download_f32(d).unwrap(), splat.depth_map.download_f32(d).unwrap())
}

fn compare(case: &str, s: &GaussianScene, cam: &Camera, img: &[f32], t: &[f32], depth: &[f32], bg: [f64; 3]) {
    compare_aa(case, s, cam, img, t, depth, bg, false)
}

fn compare_aa(case: &str, s: &GaussianScene, cam: &Camera, img: &[f32], t: &[f32], depth: &[f32], bg: [f64; 3], antialias: bool) {
    let want = cpu_render_aa(s, cam, bg, antialias);
    // f32 against f64: ~1e-7 relative per step; the rare pixel where a threshold
    // (α < 1/255, T < 1e-4) falls differently moves by at most a few percent locally.
    assert_nmse(&format!("{case}: colour"), img, &want.image, 1e-5);
    assert_nmse(&format!("{case}: final T"), t, &want.final_t, 1e-5);
    let (mut got_d, mut want_d, mut disagree) = (vec![], vec![], 0);
    for (g, w) in depth.iter().zip(&want.depth) {
        // The device marks invalid depth with 0 (valid depths are beyond the near plane).
        match (*g <= 0.0, w.is_nan()) {
            (false, false) => {
                got_d.push(*g);
                want_d.push(*w);
            }
            (true, true) => {}
            _ => disagree += 1,
        }
    }
    assert!(disagree * 200 <= depth.len(), "{case}: depth validity differs at {disagree} of {} pixels", depth.len());
    assert!(!got_d.is_empty(), "{case}: no valid depth at all: the test scene is wrong");
    assert_nmse(&format!("{case}: depth"), &got_d, &want_d, 1e-5);
}

#[test]
fn render_matches_cpu_reference_every_degree() {
    // Degree 2 twice: with and without the CPU devices' broadcast raster kernel, which
    // must give the same bits (it skips a Gaussian for a subgroup only where every pixel's
    // alpha test fails anyway).
    let mut degree2 = vec![];
    for (degree, cpu_forms) in [(0, true), (1, true), (2, true), (3, true), (2, false)] {
        let s = random_scene(300, degree, 10 + degree as u64);
        // Odd size: partial tiles on the right and bottom.
        let cams = demo_cameras(5, 61, 47);
        let bg = [0.2, 0.5, 0.9];
        // Degrees 1 and 3 bind the SH in chunks of 64 Gaussians (the path scenes beyond
        // one binding take).
        let sh_chunk = (degree % 2 == 1).then_some(64);
        let cfg = SplatConfig { background: bg.map(|v| v as f32), sh_chunk, cpu_forms, ..SplatConfig::new(61, 47) };
        let views = [3u32, 0, 4];
        let (img, t, dep) = gpu_render(&s, &cams, &views, cfg);
        if degree == 2 {
            degree2.push([img.clone(), t.clone(), dep.clone()]);
        }
        let hw = 61 * 47;
        for (slot, &v) in views.iter().enumerate() {
            let cam = &cams[v as usize];
            let case = format!("degree {degree} slot {slot} camera {v} cpu_forms={cpu_forms}");
            compare(
                &case,
                &s,
                cam,
                &img[slot * 3 * hw..(slot + 1) * 3 * hw],
                &t[slot * hw..(slot + 1) * hw],
                &dep[slot * hw..(slot + 1) * hw],
                bg,
            );
        }
    }
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for (what, (a, b)) in ["colour", "final T", "depth"].iter().zip(degree2[0].iter().zip(&degree2[1])) {
        assert!(bits(a) == bits(b), "the broadcast and portable rasterisers' {what} differ");
    }
    assert_no_validation_errors();
}

/// The Mip-Splatting opacity compensation (Inria's 2024 `antialiasing` flag).
#[test]
fn antialiased_mode_matches_cpu_reference() {
    let s = random_scene(300, 1, 21);
    let cams = demo_cameras(3, 50, 40);
    let cfg = SplatConfig { antialias: true, ..SplatConfig::new(50, 40) };
    let (img, t, dep) = gpu_render(&s, &cams, &[2], cfg);
    compare_aa("antialiased", &s, &cams[2], &img, &t, &dep, [0.0; 3], true);
    // And it differs from the plain mode (tiny Gaussians lose opacity).
    let (plain, _, _) = gpu_render(&s, &cams, &[2], SplatConfig::new(50, 40));
    assert!(dstyle_tests::nmse(&plain, &img.iter().map(|&v| v as f64).collect::<Vec<_>>()) > 1e-4, "antialias changed nothing");
    assert_no_validation_errors();
}

/// `render_all` over cameras of two sizes in batches; PNG and EXR written and read back
/// (depth NaN where invalid survives), the contact sheet holds every view.
#[test]
fn render_outputs_png_exr_and_contact_sheet() {
    use dstyle_vk::render::{contact_sheet, render_all, to_rgb8, write_depth_exr, write_png};
    let d = device();
    let s = dstyle_vk::scene::demo::demo_scene(4000);
    let mut cams = demo_cameras(5, 48, 32);
    cams[3] = cams[3].resized(40, 40);
    let cfg = SplatConfig { slots: 2, ..SplatConfig::new(1, 1) };
    let mut progress = vec![];
    let views = render_all(d, &s, &cams, &cfg, |n| progress.push(n)).unwrap();
    assert_eq!(progress.last(), Some(&5));
    assert_eq!((views[3].width, views[3].height, views[0].width), (40, 40, 48));
    let want = cpu_render(&s, &cams[3], [0.0; 3]);
    assert_nmse("render_all camera 3", &views[3].colour, &want.image, 1e-5);
    let dir = std::env::temp_dir().join(format!("dstyle-render-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let v = &views[1];
    write_png(&dir.join("v.png"), v.width, v.height, &to_rgb8(v)).unwrap();
    let png = image::open(dir.join("v.png")).unwrap().to_rgb8();
    assert_eq!(png.as_raw(), &to_rgb8(v));
    write_depth_exr(&dir.join("v.exr"), v.width, v.height, &v.depth).unwrap();
    let exr = exr::prelude::read_first_flat_layer_from_file(dir.join("v.exr")).unwrap();
    let z: Vec<f32> = exr.layer_data.channel_data.list[0].sample_data.values_as_f32().collect();
    assert_eq!(z.len(), v.depth.len());
    assert!(z.iter().zip(&v.depth).all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())), "EXR depth differs");
    assert!(z.iter().any(|x| x.is_nan()) && z.iter().any(|x| x.is_finite()), "expected both valid and invalid depth");
    let (w, h, sheet) = contact_sheet(&views, 64);
    assert_eq!((w, h, sheet.len()), (3 * 64, 2 * 64, (3 * 64 * 2 * 64 * 3) as usize));
    assert!(sheet.iter().any(|&b| b > 0));
    assert_no_validation_errors();
}

#[test]
fn render_is_deterministic_and_replays_new_views_without_rerecording() {
    let d = device();
    let s = random_scene(2000, 3, 77);
    let cams = demo_cameras(6, 96, 80);
    let sc = upload_scene(d, "det.scene", &s).unwrap();
    let splat = Splat::new(d, "det", &sc, cams.len(), SplatConfig { slots: 2, ..SplatConfig::new(96, 80) }).unwrap();
    let table: Vec<f32> = cams.iter().flat_map(|c| camera_table_row(c, 96, 80)).collect();
    splat.cameras.upload_f32(d, &table).unwrap();
    let mut g = Graph::new(d, "det");
    splat.record_forward(&mut g).unwrap();
    let exec = g.build().unwrap();
    let mut renders = vec![];
    for views in [[1u32, 2], [1, 2], [5, 1]] {
        splat.views.upload_u32(d, &views).unwrap();
        exec.run().unwrap();
        renders.push(splat.image.download_f32(d).unwrap());
    }
    assert_eq!(exec.recordings(), 1);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert!(bits(&renders[0]) == bits(&renders[1]), "two replays of the same views differ");
    let hw = 96 * 80 * 3;
    // Camera 1 rendered in slot 0 earlier and in slot 1 now: bit-identical.
    assert!(bits(&renders[0][..hw]) == bits(&renders[2][hw..]), "camera 1 differs between slots");
    assert!(bits(&renders[0][hw..]) != bits(&renders[2][..hw]), "different cameras gave the same image");
    let cpu = cpu_render(&s, &cams[5], [0.0; 3]);
    assert_nmse("replayed camera 5", &renders[2][..hw], &cpu.image, 1e-5);
    assert_no_validation_errors();
}

/// An opaque wall (three layers of big, 0.99-opacity Gaussians) in front; adding
/// Gaussians behind it must not change a single bit of the image.
#[test]
fn gaussians_hidden_behind_opaque_ones_do_not_change_the_image() {
    let cam = &demo_cameras(1, 64, 48)[0];
    let (r, _) = cam.world_to_camera();
    let fwd = r.row(2).to_array();
    let mut wall = GaussianScene::new(0, vec![], vec![], vec![], vec![], vec![]);
    let add = |s: &mut GaussianScene, dist: f64, scale: f32, colour: f32| {
        s.positions.push([0, 1, 2].map(|k| (cam.position[k] + fwd[k] * dist) as f32));
        s.opacity.push(8.0);
        s.scales.push([scale; 3]);
        s.rotations.push([1.0, 0.0, 0.0, 0.0]);
        s.sh.extend([colour; 3]);
    };
    for layer in 0..3 {
        add(&mut wall, 1.0 + 0.01 * layer as f64, 1.5, 0.7);
    }
    let mut behind = wall.clone();
    let mut rng = Rng::new(3);
    for _ in 0..200 {
        add(&mut behind, rng.uniform(1.5, 6.0) as f64, rng.uniform(-3.0, 0.0), rng.uniform(-2.0, 2.0));
    }
    let cfg = SplatConfig::new(64, 48);
    let (a, _, _) = gpu_render(&wall, std::slice::from_ref(cam), &[0], cfg.clone());
    let (b, _, _) = gpu_render(&behind, std::slice::from_ref(cam), &[0], cfg);
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "hidden Gaussians changed the image");
    assert!(a.iter().all(|&v| (v - (0.7 * C0 as f32 + 0.5)).abs() < 0.01), "the wall does not cover the view");
    assert_no_validation_errors();
}

#[test]
fn key_overflow_is_reported_not_silently_rendered() {
    let d = device();
    let s = random_scene(3000, 0, 5);
    let cams = demo_cameras(2, 128, 128);
    let sc = upload_scene(d, "ovf.scene", &s).unwrap();
    let splat = Splat::new(d, "ovf", &sc, 2, SplatConfig { capacity: Some(128), ..SplatConfig::new(128, 128) }).unwrap();
    let table: Vec<f32> = cams.iter().flat_map(|c| camera_table_row(c, 128, 128)).collect();
    splat.cameras.upload_f32(d, &table).unwrap();
    splat.views.upload_u32(d, &[1]).unwrap();
    let mut g = Graph::new(d, "ovf");
    splat.record_forward(&mut g).unwrap();
    g.build().unwrap().run().unwrap();
    let err = splat.check_overflow(d).unwrap_err().to_string();
    assert!(err.contains("view slot 0") && err.contains("128") && err.contains("capacity"), "{err}");
    assert_no_validation_errors();
}

/// L = Σ w ⊙ image over two views; GPU dL/dsh against central differences of the f64
/// CPU reference (colour is smooth in SH away from the clamp, which the reference shares).
fn check_sh_gradient(degree: u32, deterministic: bool, portable: bool, cpu_forms: bool, fused: bool) -> Vec<f32> {
    let d = device();
    // 100 Gaussians: two SH chunks of 64 for degree 1.
    let mut s = random_scene(100, degree, 100 + degree as u64);
    let k = s.sh_coeffs();
    // Gaussian 5: DC far below zero: every channel clamped in every view.
    for c in 0..3 {
        s.sh[5 * k * 3 + c] = -8.0;
    }
    let (w, h) = (40u32, 36u32);
    let cams = demo_cameras(4, w, h);
    let views = [0u32, 2];
    let mut rng = Rng::new(degree as u64);
    let hw = (w * h) as usize;
    let weights: Vec<f32> = rng.vec(views.len() * 3 * hw, -1.0, 1.0);
    let sc = upload_scene(d, "grad.scene", &s).unwrap();
    let cfg = SplatConfig {
        slots: 2,
        deterministic,
        portable_atomics: portable,
        cpu_forms,
        sh_chunk: Some(if degree == 1 { 1 } else { 1 << 20 }),
        fused_sh_backward: fused,
        ..SplatConfig::new(w, h)
    };
    let splat = Splat::new(d, "grad", &sc, cams.len(), cfg).unwrap();
    let table: Vec<f32> = cams.iter().flat_map(|c| camera_table_row(c, w, h)).collect();
    splat.cameras.upload_f32(d, &table).unwrap();
    splat.views.upload_u32(d, &views).unwrap();
    let d_image = Tensor::new(d, "grad.d_image", splat.image.shape(), DType::F32).unwrap();
    d_image.upload_f32(d, &weights).unwrap();
    let d_sh = Guarded::new("grad.d_sh", sc.sh.shape(), DType::F32);
    let mut g = Graph::new(d, "grad");
    splat.record_forward(&mut g).unwrap();
    splat.record_backward(&mut g, &d_image, &d_sh.t).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap();
    let got = d_sh.get();
    if deterministic {
        // Fixed-point sums do not depend on the order of the atomic adds: a replay gives
        // the same bits.
        exec.run().unwrap();
        let again = d_sh.get();
        assert!(got.iter().zip(&again).all(|(a, b)| a.to_bits() == b.to_bits()), "deterministic gradients differ between replays");
    }
    let loss = |s: &GaussianScene| -> f64 {
        views
            .iter()
            .enumerate()
            .map(|(slot, &v)| {
                let img = cpu_render(s, &cams[v as usize], [0.0; 3]).image;
                img.iter().zip(&weights[slot * 3 * hw..]).map(|(a, &b)| a * b as f64).sum::<f64>()
            })
            .sum()
    };
    // Every coefficient of the first 8 Gaussians (5 is the clamped one), and every 13th
    // parameter of the rest: the CPU differences dominate the test's time.
    let checked: Vec<usize> = (0..s.sh.len()).filter(|&j| j < 8 * k * 3 || j % 13 == 0).collect();
    let got: Vec<f32> = checked.iter().map(|&j| got[j]).collect();
    let mut want = vec![0.0; checked.len()];
    for (&j, wv) in checked.iter().zip(want.iter_mut()) {
        let eps = 1e-3;
        let mut sp = s.clone();
        sp.sh[j] += eps;
        let lp = loss(&sp);
        sp.sh[j] -= 2.0 * eps;
        let lm = loss(&sp);
        *wv = (lp - lm) / (2.0 * eps as f64);
    }
    // f32 accumulation of hundreds of pixel terms against f64 central differences
    // (the colour is linear in SH, so the difference quotient is exact up to rounding).
    assert_nmse(
        &format!("dL/dsh degree {degree} deterministic={deterministic} portable={portable} cpu_forms={cpu_forms} fused={fused}"),
        &got,
        &want,
        1e-6,
    );
    for c in 0..3 {
        assert_eq!(got[5 * k * 3 + c], 0.0, "clamped channel {c} of Gaussian 5 got a gradient");
    }
    let nonzero = got.iter().filter(|v| **v != 0.0).count();
    assert!(nonzero > got.len() / 4, "only {nonzero} of {} gradients are nonzero: the test scene is too empty", got.len());
    got
}

#[test]
fn sh_gradient_matches_finite_differences_every_degree() {
    let mut bcast = vec![];
    for degree in 0..=3 {
        bcast.push(check_sh_gradient(degree, true, false, true, true));
    }
    // The per-pixel fixed-point kernel (GPUs), the float-atomic and compare-and-swap
    // accumulations.
    let fixed = check_sh_gradient(2, true, false, false, true);
    // The CPU devices' broadcast kernel (which skips the Gaussians that cannot reach a
    // subgroup's pixels) and the per-pixel one add the same fixed-point terms: the same bits.
    assert!(bcast[2].iter().zip(&fixed).all(|(a, b)| a.to_bits() == b.to_bits()), "fixed_bcast and fixed gradients differ");
    // The SH backward one dispatch per slot (summing through d_sh) against all slots in
    // one (summing in registers): the same adds in the same order, the same bits; degree 1
    // in SH chunks of 64 Gaussians, degree 3 whole.
    for degree in [1, 3] {
        let per_slot = check_sh_gradient(degree, true, false, true, false);
        let same = per_slot.iter().zip(&bcast[degree as usize]).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "degree {degree}: the fused SH backward differs from the per-slot one");
    }
    check_sh_gradient(1, false, false, true, true);
    check_sh_gradient(2, false, true, true, false);
    assert_no_validation_errors();
}

#[test]
fn adam_matches_reference_with_two_groups_and_device_step() {
    let d = device();
    let (n, k) = (1000usize, 4usize);
    let mut rng = Rng::new(8);
    let p0 = rng.vec(n * k * 3, -1.0, 1.0);
    let grads: Vec<Vec<f32>> = (0..3).map(|_| rng.vec(n * k * 3, -0.1, 0.1)).collect();
    let param = Tensor::new(d, "adam.p", &[n * k * 3], DType::F32).unwrap();
    param.upload_f32(d, &p0).unwrap();
    let grad = Tensor::new(d, "adam.g", &[n * k * 3], DType::F32).unwrap();
    let m = Tensor::new(d, "adam.m", &[n * k * 3], DType::F32).unwrap();
    let v = Tensor::new(d, "adam.v", &[n * k * 3], DType::F32).unwrap();
    m.upload_f32(d, &vec![0.0; n * k * 3]).unwrap();
    v.upload_f32(d, &vec![0.0; n * k * 3]).unwrap();
    let step = Tensor::new(d, "adam.step", &[1], DType::U32).unwrap();
    step.upload_u32(d, &[0]).unwrap();
    let cfg = AdamConfig::sh(k);
    let mut g = Graph::new(d, "adam");
    adam_step(&mut g, "adam", &param, &grad, &m, &v, &step, &cfg).unwrap();
    let exec = g.build().unwrap();
    let (mut p, mut mm, mut vv) = (p0.iter().map(|&x| x as f64).collect::<Vec<_>>(), vec![0.0f64; n * k * 3], vec![0.0f64; n * k * 3]);
    for (t, gr) in grads.iter().enumerate() {
        grad.upload_f32(d, gr).unwrap();
        exec.run().unwrap();
        let t = t as i32 + 1;
        for i in 0..p.len() {
            let gi = gr[i] as f64;
            mm[i] = 0.9 * mm[i] + 0.1 * gi;
            vv[i] = 0.999 * vv[i] + 0.001 * gi * gi;
            let lr = if i % (3 * k) < 3 { 0.02 } else { 0.02 / 120.0 };
            p[i] -= lr / (1.0 - 0.9f64.powi(t)) * mm[i] / (vv[i].sqrt() / (1.0 - 0.999f64.powi(t)).sqrt() + 1e-15);
        }
    }
    assert_eq!(step.download_u32(d).unwrap(), vec![3]);
    let got = param.download_f32(d).unwrap();
    let delta_got: Vec<f32> = got.iter().zip(&p0).map(|(a, b)| a - b).collect();
    let delta_want: Vec<f64> = p.iter().zip(&p0).map(|(a, &b)| a - b as f64).collect();
    // The update is ~lr per step; f32 rounding of p (~1e-7 absolute) against deltas of
    // 1e-4..6e-2 gives a relative error well under 1e-4.
    assert_nmse("adam parameter update", &delta_got, &delta_want, 1e-6);
    assert_no_validation_errors();
}

/// The real Mip-Splatting donut (non-Inria property order, degree 0) renders like the
/// reference from a ring camera that sees it whole.
#[test]
fn real_donut_ply_renders_like_the_reference() {
    let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/real/donut_mipsplatting_fused.ply"));
    let s = dstyle_vk::scene::read_ply(path).unwrap();
    let centre = [0.004, 0.014, 0.05];
    let (w, h) = (64u32, 48u32);
    let mut cam = demo_cameras(3, w, h)[1].clone();
    // Move the ring camera to radius 0.3, height 0.16 above the donut; keep its rotation
    // but re-aim it at the centre.
    let a = 2.0 * std::f64::consts::PI / 3.0;
    cam.position = [centre[0] + 0.3 * a.cos(), centre[1] + 0.3 * a.sin(), centre[2] + 0.16];
    let f = {
        let d = [0, 1, 2].map(|k| centre[k] - cam.position[k]);
        let l = d.iter().map(|x| x * x).sum::<f64>().sqrt();
        d.map(|x| x / l)
    };
    let r = {
        let c = [f[1], -f[0], 0.0];
        let l = (c[0] * c[0] + c[1] * c[1]).sqrt();
        c.map(|x| x / l)
    };
    let dn = [f[1] * r[2] - f[2] * r[1], f[2] * r[0] - f[0] * r[2], f[0] * r[1] - f[1] * r[0]];
    cam.rotation = [[r[0], dn[0], f[0]], [r[1], dn[1], f[1]], [r[2], dn[2], f[2]]];
    let (img, t, dep) = gpu_render(&s, std::slice::from_ref(&cam), &[0], SplatConfig::new(w, h));
    let covered = t.iter().filter(|&&v| v < 0.5).count();
    assert!(covered > (w * h / 10) as usize, "the donut covers only {covered} pixels");
    compare("real donut", &s, &cam, &img, &t, &dep, [0.0; 3]);
    assert_no_validation_errors();
}
