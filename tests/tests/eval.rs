//! The geometric consistency metric (docs/method.md §8): CPU checks on synthetic views whose warp
//! is known analytically (identity pose, a textured plane seen by two cameras, an occluder,
//! cameras that do not overlap), the pair/skip bookkeeping, bad input, and the GPU renderer
//! end to end on a procedural plane and on the demo scene.
use dstyle_tests::{assert_no_validation_errors, device, Rng};
use dstyle_vk::eval::{consistency, load_inputs, pair, require_visible, warp, ConsistencyReport, EvalError};
use dstyle_vk::kernels::render::splat::SplatConfig;
use dstyle_vk::render::{render_all, RenderedView};
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};
use dstyle_vk::scene::{write_cameras_json, Camera, GaussianScene};
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dstyle-eval-tests-{}", std::process::id())).join(name);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn unit(a: [f64; 3]) -> [f64; 3] {
    let l = a.iter().map(|v| v * v).sum::<f64>().sqrt();
    a.map(|v| v / l)
}

/// A camera at `pos` looking at `at`; `up` fixes the roll (x right, y down, z forward).
fn look_at(name: &str, pos: [f64; 3], at: [f64; 3], up: [f64; 3], width: u32, height: u32, fov_deg: f64) -> Camera {
    let f = unit([0, 1, 2].map(|i| at[i] - pos[i]));
    let r = unit(cross(f, up));
    let d = cross(f, r);
    let fx = width as f64 / (2.0 * (fov_deg / 2.0).to_radians().tan());
    Camera {
        id: 0,
        img_name: name.into(),
        width,
        height,
        position: pos,
        rotation: [[r[0], d[0], f[0]], [r[1], d[1], f[1]], [r[2], d[2], f[2]]],
        fx,
        fy: fx,
    }
}

/// The world point on the plane z = 0 seen through pixel (x, y) of `cam`, with its
/// camera-space depth; `None` when the ray misses the plane. Ray casting, independent of
/// the lift-from-depth that `warp` does.
fn plane_hit(cam: &Camera, x: f64, y: f64) -> Option<([f64; 3], f64)> {
    let (cx, cy) = ((cam.width as f64 - 1.0) / 2.0, (cam.height as f64 - 1.0) / 2.0);
    let d = [(x - cx) / cam.fx, (y - cy) / cam.fy, 1.0];
    let m = &cam.rotation;
    let dw = [0, 1, 2].map(|i| m[i][0] * d[0] + m[i][1] * d[1] + m[i][2] * d[2]);
    if dw[2].abs() < 1e-12 {
        return None;
    }
    let t = -cam.position[2] / dw[2];
    (t > 0.0).then(|| ([0, 1, 2].map(|i| cam.position[i] + t * dw[i]), t))
}

/// The plane's texture: affine in the world coordinates, inside (0, 1) for |x|, |y| < 3.
fn texture(p: [f64; 3]) -> [f64; 3] {
    [0.5 + 0.12 * p[0], 0.5 + 0.1 * p[1], 0.4 + 0.05 * (p[0] - p[1])]
}

/// A CPU "render" of the textured plane z = 0: colour from [`texture`], exact depth,
/// NaN depth (and black) where the ray misses.
fn plane_view(cam: &Camera) -> RenderedView {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut v = RenderedView { width: cam.width, height: cam.height, colour: vec![0.0; 3 * w * h], depth: vec![f32::NAN; w * h] };
    for y in 0..h {
        for x in 0..w {
            if let Some((p, z)) = plane_hit(cam, x as f64, y as f64) {
                let c = texture(p);
                for (k, ck) in c.iter().enumerate() {
                    v.colour[k * w * h + y * w + x] = *ck as f32;
                }
                v.depth[y * w + x] = z as f32;
            }
        }
    }
    v
}

/// Pixel position of world point `p` in `cam`, and its depth.
fn project(cam: &Camera, p: [f64; 3]) -> (f64, f64, f64) {
    let (r, t) = cam.world_to_camera();
    let q = (r * glam::DVec3::from_array(p) + t).to_array();
    let (cx, cy) = ((cam.width as f64 - 1.0) / 2.0, (cam.height as f64 - 1.0) / 2.0);
    (cam.fx * q[0] / q[2] + cx, cam.fy * q[1] / q[2] + cy, q[2])
}

/// The source camera looks straight down on the plane, so the texture is affine in its
/// pixel coordinates and bilinear sampling reproduces it exactly; the target is tilted.
fn plane_cameras() -> (Camera, Camera) {
    let src = look_at("src", [0.0, 0.0, 3.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0], 64, 48, 60.0);
    let dst = look_at("dst", [0.8, -0.5, 2.6], [0.2, 0.1, 0.0], [0.0, 0.0, 1.0], 56, 40, 50.0);
    (src, dst)
}

#[test]
fn warping_a_view_into_its_own_camera_is_exact_and_keeps_every_pixel() {
    let cam = look_at("self", [1.0, 2.0, 0.5], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 37, 23, 55.0);
    let mut rng = Rng::new(3);
    let hw = 37 * 23;
    // Any positive depth works with the identity pose; random colours, some outside [0, 1].
    let v = RenderedView { width: 37, height: 23, colour: rng.vec(3 * hw, -0.2, 1.2), depth: rng.vec(hw, 0.5, 5.0) };
    let w = warp(&v, &cam, &v, &cam);
    assert!(w.valid.iter().all(|&b| b), "rejected: {:?}", w.rejected);
    let max = w.colour.iter().zip(&v.colour).map(|(a, b)| (a - b.clamp(0.0, 1.0)).abs()).fold(0.0f32, f32::max);
    assert!(max < 1e-6, "identity warp changed a colour by {max}");
    let r = consistency(&[v.clone(), v.clone()], &[cam.clone(), cam.clone()]).unwrap();
    let p = &r.short_range.pairs[0];
    assert_eq!((p.valid_pixels, p.target_pixels), (hw as u64, hw as u64));
    assert!(p.rmse.unwrap() < 1e-6, "rmse {:?}", p.rmse);
    assert_eq!(r.short_range.mean_rmse, p.rmse);
}

#[test]
fn textured_plane_warps_to_the_analytic_image() {
    let (src, dst) = plane_cameras();
    let (sv, tv) = (plane_view(&src), plane_view(&dst));
    let w = warp(&sv, &src, &tv, &dst);
    let (tw, th) = (dst.width as usize, dst.height as usize);
    let hw = tw * th;
    // Valid exactly where the target's plane point lands inside the source image (pixels
    // within 0.01 px of the border may go either way).
    let (mut sure, mut maybe, mut max_err) = (0u64, 0u64, 0.0f64);
    for y in 0..th {
        for x in 0..tw {
            let p = y * tw + x;
            let Some((pt, _)) = plane_hit(&dst, x as f64, y as f64) else {
                assert!(!w.valid[p], "pixel ({x}, {y}) misses the plane but is valid");
                continue;
            };
            let (u, v, _) = project(&src, pt);
            let inside = |m: f64| u >= m && v >= m && u <= src.width as f64 - 1.0 - m && v <= src.height as f64 - 1.0 - m;
            if inside(0.01) {
                sure += 1;
                assert!(w.valid[p], "pixel ({x}, {y}) lands inside the source at ({u}, {v}) but was rejected");
            }
            if inside(-0.01) {
                maybe += 1;
            }
            if w.valid[p] {
                // The warped colour is the texture at the target pixel's plane point.
                let want = texture(pt);
                for (k, wk) in want.iter().enumerate() {
                    max_err = max_err.max((w.colour[k * hw + p] as f64 - wk).abs());
                }
            }
        }
    }
    let valid = w.valid.iter().filter(|&&b| b).count() as u64;
    assert!(sure > hw as u64 / 4, "the test's cameras overlap too little ({sure} of {hw})");
    assert!((sure..=maybe).contains(&valid), "{valid} valid pixels, expected {sure}..={maybe}");
    assert!(max_err < 2e-5, "warped colour differs from the analytic texture by {max_err}");
    let r = pair(&[sv.clone(), tv.clone()], &[src.clone(), dst.clone()], 0, 1);
    assert_eq!(r.valid_pixels, valid);
    assert!(r.rmse.unwrap() < 2e-5, "rmse {:?}", r.rmse);
    // A known difference: the target's red channel 0.1 brighter gives sqrt(0.1²/3).
    let mut brighter = tv.clone();
    brighter.colour[..hw].iter_mut().for_each(|c| *c += 0.1);
    let r = pair(&[sv, brighter], &[src, dst], 0, 1);
    let want = 0.1 / 3f64.sqrt();
    assert!((r.rmse.unwrap() - want).abs() < 2e-5, "rmse {:?}, expected {want}", r.rmse);
}

#[test]
fn points_the_source_sees_something_else_at_are_occluded_not_compared() {
    let (src, dst) = plane_cameras();
    let (mut sv, tv) = (plane_view(&src), plane_view(&dst));
    // An occluder only the source sees: a block at half the plane's depth, painted white.
    let (sw, shw) = (src.width as usize, (src.width * src.height) as usize);
    let block = |x: usize, y: usize| (20..40).contains(&x) && (10..30).contains(&y);
    for y in 0..src.height as usize {
        for x in 0..sw {
            if block(x, y) {
                sv.depth[y * sw + x] *= 0.5;
                (0..3).for_each(|k| sv.colour[k * shw + y * sw + x] = 1.0);
            }
        }
    }
    let r = pair(&[sv, tv.clone()], &[src.clone(), dst.clone()], 0, 1);
    // Target pixels whose nearest source pixel is in the block (pixels 20..40 × 10..30),
    // with a margin either way for rounding.
    let (tw, th) = (dst.width as usize, dst.height as usize);
    let (mut inner, mut outer) = (0u64, 0u64);
    for y in 0..th {
        for x in 0..tw {
            let Some((pt, _)) = plane_hit(&dst, x as f64, y as f64) else { continue };
            let (u, v, _) = project(&src, pt);
            let near = |m: f64| u >= 19.5 + m && u < 39.5 - m && v >= 9.5 + m && v < 29.5 - m;
            inner += near(0.01) as u64;
            outer += near(-0.01) as u64;
        }
    }
    assert!(inner > 50, "the block covers too little of the target ({inner})");
    assert!((inner..=outer).contains(&r.rejected.occluded), "{} occluded, expected {inner}..={outer}", r.rejected.occluded);
    // Next to the block the white taps are left out of the sample: what remains is the
    // texture from the plane's taps alone, off by at most half a source pixel
    // (0.12/unit × 0.054 units/px × 0.5 ≈ 0.003) on a thin border; white would add ~0.5.
    assert!(r.rmse.unwrap() < 1e-3, "colour from the occluder mixed in: rmse {:?}", r.rmse);
    let clean = pair(&[plane_view(&src), tv], &[src, dst], 0, 1);
    assert_eq!(clean.valid_pixels, r.valid_pixels + r.rejected.occluded);
}

#[test]
fn cameras_that_do_not_overlap_report_zero_valid_pixels_not_nan() {
    let (_, dst) = plane_cameras();
    // One camera looks at the plane, the other straight up: the plane is behind it.
    let up = look_at("up", [0.0, 0.0, 3.0], [0.0, 0.0, 9.0], [0.0, 1.0, 0.0], 32, 24, 50.0);
    // Another looks at a far part of the plane the target does not see.
    let far = look_at("far", [30.0, 0.0, 2.0], [30.0, 0.5, 0.0], [0.0, 0.0, 1.0], 32, 24, 30.0);
    let tv = plane_view(&dst);
    let r = consistency(&[plane_view(&up), tv.clone()], &[up, dst.clone()]).unwrap();
    let p = &r.short_range.pairs[0];
    assert_eq!((p.valid_pixels, p.rmse), (0, None));
    assert!(p.rejected.behind_source > 0 && p.rejected.behind_source + p.rejected.no_target_depth == p.target_pixels, "{:?}", p.rejected);
    assert_eq!((r.short_range.pairs_measured, r.short_range.mean_rmse, r.short_range.pooled_rmse), (0, None, None));
    let json = r.to_json();
    assert!(json.contains("\"rmse\": null") && !json.to_lowercase().contains("nan"), "{json}");
    let back = ConsistencyReport::from_json(&json).unwrap();
    assert_eq!(back, r);
    let r = consistency(&[plane_view(&far), tv], &[far, dst]).unwrap();
    let p = &r.short_range.pairs[0];
    assert_eq!(p.valid_pixels, 0);
    assert!(p.rejected.outside_source > 0, "{:?}", p.rejected);
    // The table prints a dash, not NaN.
    assert!(!r.table().contains("NaN"));
}

/// n cameras strafing along x above the plane, each its own CPU render.
fn strip(n: usize) -> (Vec<RenderedView>, Vec<Camera>) {
    let cams: Vec<Camera> = (0..n)
        .map(|i| {
            let x = -0.7 + 0.2 * i as f64;
            look_at(&format!("c{i}"), [x, -0.3, 2.5], [x * 0.8, 0.2, 0.0], [0.0, 0.0, 1.0], 24, 16, 60.0)
        })
        .collect();
    (cams.iter().map(plane_view).collect(), cams)
}

#[test]
fn long_range_needs_eight_cameras_and_pairs_follow_file_order() {
    let (v, c) = strip(7);
    let r = consistency(&v, &c).unwrap();
    assert_eq!(
        r.short_range.pairs.iter().map(|p| (p.source, p.target)).collect::<Vec<_>>(),
        (0..6).map(|i| (i, i + 1)).collect::<Vec<_>>()
    );
    assert!(r.long_range.pairs.is_empty());
    let why = r.long_range.skipped.as_deref().expect("long range skipped");
    assert!(why.contains('8') && why.contains('7'), "{why}");
    assert!(r.table().contains("skipped"));
    assert_eq!(r.long_range.mean_rmse, None);
    // Every pair of a consistent scene is near zero, with valid pixels.
    assert!(r.short_range.pairs.iter().all(|p| p.valid_pixels > 100 && p.rmse.unwrap() < 1e-3), "{:?}", r.short_range.pairs);
    let (v, c) = strip(8);
    let r = consistency(&v, &c).unwrap();
    assert_eq!(r.short_range.pairs.len(), 7);
    assert_eq!(r.long_range.pairs.iter().map(|p| (p.source, p.target, p.target_name.as_str())).collect::<Vec<_>>(), vec![(0, 7, "c7")]);
    assert_eq!(r.long_range.skipped, None);
    // The mean is over pairs, the pooled value over pixels.
    let s = &r.short_range;
    let mean = s.pairs.iter().map(|p| p.rmse.unwrap()).sum::<f64>() / 7.0;
    assert!((s.mean_rmse.unwrap() - mean).abs() < 1e-15);
    assert_eq!(s.valid_pixels, s.pairs.iter().map(|p| p.valid_pixels).sum::<u64>());
    let r = consistency(&v[..1], &c[..1]).unwrap();
    assert!(r.short_range.skipped.is_some() && r.long_range.skipped.is_some());
}

#[test]
fn bad_input_gets_clear_errors() {
    let (v, c) = strip(3);
    let e = consistency(&v, &c[..2]).unwrap_err();
    assert!(matches!(e, EvalError::CountMismatch { views: 3, cameras: 2 }));
    assert!(e.to_string().contains("3 rendered views for 2 cameras"), "{e}");
    let mut short = v.clone();
    short[1].depth.pop();
    let e = consistency(&short, &c).unwrap_err().to_string();
    assert!(e.contains("view 1") && e.contains("'c1'") && e.contains("depth"), "{e}");
    let mut nan = v.clone();
    nan[2].colour[5] = f32::NAN;
    let e = consistency(&nan, &c).unwrap_err().to_string();
    assert!(e.contains("'c2'") && e.contains("non-finite"), "{e}");
    let mut empty = v.clone();
    empty.iter_mut().for_each(|v| v.depth.iter_mut().for_each(|z| *z = f32::NAN));
    let e = require_visible(&empty).unwrap_err().to_string();
    assert!(e.contains("none of the 3 cameras"), "{e}");
    require_visible(&v).unwrap();
    // Missing files and a PLY without cameras.
    let dir = tmp("bad");
    let e = load_inputs(&dir.join("nope.ply"), None).unwrap_err().to_string();
    assert!(e.contains("nope.ply") && e.contains("no such file"), "{e}");
    let ply = dir.join("scene.ply");
    demo_scene(64).write_ply(&ply).unwrap();
    let e = load_inputs(&ply, None).unwrap_err().to_string();
    assert!(e.contains("scene.ply") && e.contains("--cameras"), "{e}");
    let e = load_inputs(&ply, Some(&dir.join("cams.json"))).unwrap_err().to_string();
    assert!(e.contains("cams.json") && e.contains("no such file"), "{e}");
    std::fs::write(dir.join("broken.json"), "[{\"id\": 0}]").unwrap();
    let e = load_inputs(&ply, Some(&dir.join("broken.json"))).unwrap_err().to_string();
    assert!(e.contains("broken.json") && e.contains("cameras.json"), "{e}");
    write_cameras_json(&dir.join("ok.json"), &c).unwrap();
    let (s, cams, p) = load_inputs(&ply, Some(&dir.join("ok.json"))).unwrap();
    assert_eq!((s.len(), cams.len(), p), (64, 3, dir.join("ok.json")));
}

/// A dense carpet of flat, nearly opaque degree-0 Gaussians on z = 0 with the affine
/// [`texture`] as colour.
fn plane_scene(n: usize, half: f64) -> GaussianScene {
    let c0 = 0.282_094_791_773_878_14;
    let step = 2.0 * half / n as f64;
    let (mut pos, mut opa, mut scl, mut rot, mut sh) = (vec![], vec![], vec![], vec![], vec![]);
    for j in 0..n {
        for i in 0..n {
            let p = [-half + (i as f64 + 0.5) * step, -half + (j as f64 + 0.5) * step, 0.0];
            pos.push(p.map(|v| v as f32));
            opa.push(5.0);
            let s = (0.7 * step).ln() as f32;
            scl.push([s, s, (1e-3f64).ln() as f32]);
            rot.push([1.0, 0.0, 0.0, 0.0]);
            sh.extend(texture(p).map(|c| ((c - 0.5) / c0) as f32));
        }
    }
    GaussianScene::new(0, pos, opa, scl, rot, sh)
}

#[test]
fn gpu_renders_of_a_textured_plane_are_consistent_and_a_perturbed_view_is_not() {
    let d = device();
    let scene = plane_scene(110, 2.5);
    let (_, cams) = strip(9);
    let cams: Vec<Camera> = cams.iter().map(|c| c.resized(64, 44)).collect();
    let cfg = SplatConfig { slots: 3, ..SplatConfig::new(1, 1) };
    let views = render_all(d, &scene, &cams, &cfg, |_| {}).unwrap();
    require_visible(&views).unwrap();
    let r = consistency(&views, &cams).unwrap();
    eprint!("{}", r.table());
    // The splatted colour is the texture blurred by the Gaussians' footprints and the
    // depth an alpha-weighted mean of flat splats: close to the CPU plane, not exact.
    for p in r.short_range.pairs.iter().chain(&r.long_range.pairs) {
        assert!(p.valid_pixels as f64 > 0.3 * p.target_pixels as f64, "pair {}->{}: {} valid", p.source, p.target, p.valid_pixels);
    }
    let short = r.short_range.mean_rmse.unwrap();
    let long = r.long_range.mean_rmse.unwrap();
    assert!(short < 0.01 && long < 0.01, "consistent renders: short {short}, long {long}");
    // The renders agree with the analytic plane where both are defined.
    let cpu = plane_view(&cams[4]);
    let hw = cpu.depth.len();
    let (mut n, mut dz) = (0, 0.0f64);
    for p in 0..hw {
        if cpu.depth[p].is_finite() && views[4].depth[p].is_finite() {
            n += 1;
            dz = dz.max(((views[4].depth[p] - cpu.depth[p]) / cpu.depth[p]).abs() as f64);
        }
    }
    assert!(n > hw / 2 && dz < 5e-3, "{n} pixels, relative depth error {dz}");
    // An inconsistent "stylisation": view 4 alone gets 0.2 more green. Its two short pairs
    // rise to about 0.2/sqrt(3) = 0.115; the others stay put.
    let mut bad = views.clone();
    bad[4].colour[hw..2 * hw].iter_mut().for_each(|c| *c = (*c + 0.2).min(1.0));
    let rb = consistency(&bad, &cams).unwrap();
    for p in &rb.short_range.pairs {
        let rm = p.rmse.unwrap();
        if p.source == 4 || p.target == 4 {
            assert!((rm - 0.2 / 3f64.sqrt()).abs() < 0.015, "pair {}->{}: {rm}", p.source, p.target);
        } else {
            assert_eq!(Some(rm), r.short_range.pairs[p.source].rmse);
        }
    }
    assert_no_validation_errors();
}

#[test]
fn gpu_demo_scene_is_more_consistent_than_its_flipped_views() {
    let d = device();
    let scene = demo_scene(6000);
    let cams = demo_cameras(12, 96, 72);
    let cfg = SplatConfig { slots: 4, ..SplatConfig::new(1, 1) };
    let views = render_all(d, &scene, &cams, &cfg, |_| {}).unwrap();
    let r = consistency(&views, &cams).unwrap();
    eprint!("{}", r.table());
    assert_eq!((r.short_range.pairs.len(), r.long_range.pairs.len()), (11, 5));
    assert!(r.short_range.pairs.iter().all(|p| p.valid_pixels > 0));
    // A control with the same colour statistics: every view's colour turned upside down
    // (depth kept), so the warped colours come from the wrong places.
    let mut flipped = views.clone();
    for (f, v) in flipped.iter_mut().zip(&views) {
        let (w, h) = (v.width as usize, v.height as usize);
        for c in 0..3 {
            for y in 0..h {
                let (dst, src) = ((c * h + y) * w, (c * h + h - 1 - y) * w);
                f.colour[dst..dst + w].copy_from_slice(&v.colour[src..src + w]);
            }
        }
    }
    let rf = consistency(&flipped, &cams).unwrap();
    let (a, b) = (r.short_range.mean_rmse.unwrap(), rf.short_range.mean_rmse.unwrap());
    assert!(a < 0.5 * b, "consistent {a} vs flipped {b}");
    assert_no_validation_errors();
}
