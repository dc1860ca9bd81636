//! `dstyle-vk render` end to end on lavapipe with the validation layer on: the outputs of
//! a small render, and a camera too large for the device refused before any GPU work
//! (exit 2, the size and a size that fits named, nothing written; `eval` likewise); and
//! the fit check itself against made-up device limits.
use dstyle_vk::kernels::render::splat::SplatConfig;
use dstyle_vk::render::{check_render_fits, fits_heap, DeviceLimits};
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};
use dstyle_vk::scene::{read_cameras_json, write_cameras_json, Camera, GaussianScene};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_dstyle-vk");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dstyle-render-test-{}", std::process::id())).join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn dstyle(args: &[&str]) -> Output {
    let out = Command::new(BIN).arg("--validate").args(args).output().expect("run the dstyle-vk binary");
    eprintln!("$ dstyle-vk {}\n{}\n{}", args.join(" "), String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// The demo scene (600 Gaussians, 3 cameras at 48×32) as a 3DGS output folder.
fn scene(name: &str) -> PathBuf {
    let d = tmp(name);
    let o = dstyle(&["demo-scene", "--out", p(&d), "--gaussians", "600", "--cameras", "3", "--size", "48x32"]);
    assert!(o.status.success(), "demo-scene failed");
    d
}

#[test]
fn render_writes_every_view_and_the_contact_sheet() {
    let s = scene("small");
    let out = tmp("small-out");
    let o = dstyle(&["render", "--scene", p(&s), "--out", p(&out)]);
    assert!(o.status.success(), "render failed: {}", String::from_utf8_lossy(&o.stderr));
    for i in 0..3 {
        let png = image::open(out.join(format!("view_{i:03}.png"))).expect("a colour PNG per camera");
        assert_eq!((png.width(), png.height()), (48, 32));
        assert!(out.join(format!("view_{i:03}.depth.exr")).is_file(), "a depth EXR per camera");
    }
    assert!(out.join("contact_sheet.png").is_file());
}

#[test]
fn a_camera_too_large_for_the_device_is_refused_before_any_work() {
    let s = scene("huge");
    // Camera 1 at 100000×100000 (1.2·10¹¹ bytes of colour alone), the others as they are.
    let cams_file = s.join("cameras.json");
    let mut cams = read_cameras_json(&cams_file).unwrap();
    cams[1] = cams[1].resized(100_000, 100_000);
    let huge = s.join("huge_cameras.json");
    write_cameras_json(&huge, &cams).unwrap();
    let out = tmp("huge-out");
    let o = dstyle(&["render", "--scene", p(&s), "--cameras", p(&huge), "--out", p(&out)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "a size that does not fit is bad input: {err}");
    assert!(err.contains("100000×100000"), "the message names the size: {err}");
    assert!(err.contains("'view_001'"), "the message names the camera: {err}");
    assert!(err.contains("GiB"), "the message says what is needed and what the device holds: {err}");
    let at = err.find("try --scale ").unwrap_or_else(|| panic!("no --scale suggestion: {err}"));
    let k: f64 = err[at + 12..].split(|c: char| c != '.' && !c.is_ascii_digit()).next().unwrap().parse().unwrap();
    assert!(k > 0.0 && k < 1.0, "suggested scale {k}");
    // The output folder is made only after the check: its absence shows the refusal came first.
    assert!(!out.exists(), "nothing is written on bad input");
    // `eval` renders the same way and refuses the same cameras the same way.
    let json = out.join("eval.json");
    let o = dstyle(&["eval", "--scene", p(&s), "--cameras", p(&huge), "--out", p(&json)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "eval: {err}");
    assert!(err.contains("100000×100000") && err.contains("try --scale "), "eval: {err}");
    assert!(!out.exists(), "eval writes nothing on bad input");
}

/// A demo scene and cameras at 640×480 with a made-up device: 1 GiB heap, 256 MiB per
/// binding and allocation.
fn limits_case() -> (GaussianScene, Vec<Camera>, DeviceLimits) {
    let lim = DeviceLimits { heap: 1 << 30, max_binding: 256 << 20, max_allocation: 256 << 20 };
    (demo_scene(2000), demo_cameras(4, 640, 480), lim)
}

#[test]
fn the_fit_check_passes_what_fits_and_suggests_the_largest_scale_that_does() {
    let (scene, cams, lim) = limits_case();
    let cfg = SplatConfig { slots: 4, ..SplatConfig::new(1, 1) };
    check_render_fits(&lim, &scene, &cams, &cfg).expect("4 views of 640×480 fit 1 GiB");
    // 4 × 8000×6000: 2.3 GB of colour for one binding of 256 MiB.
    let big: Vec<Camera> = cams.iter().map(|c| c.resized(8000, 6000)).collect();
    let e = check_render_fits(&lim, &scene, &big, &cfg).unwrap_err();
    assert_eq!((e.camera.as_str(), e.width, e.height, e.slots), ("view_000", 8000, 6000, 4));
    assert!(e.to_string().contains("8000×6000") && e.to_string().contains("GiB"), "{e}");
    let k = e.fitting_scale.expect("a smaller size fits");
    let scaled = |k: f64| -> Vec<Camera> { big.iter().map(|c| c.scaled(k)).collect() };
    assert_eq!(e.fitting_size, (scaled(k)[0].width, scaled(k)[0].height));
    check_render_fits(&lim, &scene, &scaled(k), &cfg).expect("the suggested scale fits");
    // Two significant digits: 12% more is past the limit.
    assert!(check_render_fits(&lim, &scene, &scaled(k * 1.12), &cfg).is_err(), "scale {k} is not the largest that fits");
    // One view per batch needs a quarter of the colour binding: a larger scale fits.
    let one = SplatConfig { slots: 1, ..cfg.clone() };
    let k1 = check_render_fits(&lim, &scene, &big, &one).unwrap_err().fitting_scale.unwrap();
    assert!(k1 > 1.8 * k, "batch 1 fits at {k1}, batch 4 at {k}");
}

#[test]
fn the_fit_check_counts_the_heap_and_the_scene() {
    let (scene, cams, mut lim) = limits_case();
    let cfg = SplatConfig { slots: 4, ..SplatConfig::new(1, 1) };
    // A heap so small that not even the scene fits: no scale is suggested.
    lim.heap = 1 << 20;
    let e = check_render_fits(&lim, &scene, &cams, &cfg).unwrap_err();
    assert!(e.fitting_scale.is_none() && e.to_string().contains("device memory"), "{e}");
    // The heap rule is run's: nine tenths of the heap.
    assert!(fits_heap(900, 1000) && !fits_heap(901, 1000));
}
