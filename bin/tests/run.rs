//! End to end: `dstyle-vk run` on the demo scene with a small random-weight model of the
//! SD1.5 layout, on lavapipe with the validation layer on (`--validate`: a validation
//! error fails the run). Checks the outputs, the falling loss, bit-identical geometry, a
//! command buffer recorded once, resume = uninterrupted, and bad inputs.
use dstyle_vk::scene::read_ply;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

const BIN: &str = env!("CARGO_BIN_EXE_dstyle-vk");
const ITERS: usize = 6;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dstyle-run-test-{}", std::process::id())).join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A Hugging Face hub cache with an SD1.5 snapshot in the layout the lookup accepts
/// (`refs/main`, `unet/`, `vae/`, `text_encoder/`, each with `config.json` and a
/// `*.safetensors`) whose files are not a model: a run that picked it up would fail. Every
/// command of these tests sees it through `HF_HUB_CACHE` and `HF_HOME`, so each one must
/// select its model explicitly (`--model random`, the bundled random-weight model) and
/// never depends on a model cache of the machine it runs on.
fn fake_hf_cache() -> &'static PathBuf {
    static C: OnceLock<PathBuf> = OnceLock::new();
    C.get_or_init(|| {
        let cache = tmp("fake-hf-cache");
        let repo = cache.join("models--stable-diffusion-v1-5--stable-diffusion-v1-5");
        std::fs::create_dir_all(repo.join("refs")).unwrap();
        std::fs::write(repo.join("refs").join("main"), "0123abcd").unwrap();
        for part in ["unet", "vae", "text_encoder"] {
            let d = repo.join("snapshots").join("0123abcd").join(part);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("config.json"), "not a config").unwrap();
            std::fs::write(d.join("diffusion_pytorch_model.safetensors"), "not safetensors").unwrap();
        }
        cache
    })
}

/// `dstyle-vk` with the fake model cache as the user's Hugging Face cache.
fn command() -> Command {
    let mut c = Command::new(BIN);
    c.env("HF_HUB_CACHE", fake_hf_cache()).env("HF_HOME", fake_hf_cache());
    c
}

fn dstyle(args: &[&str]) -> Output {
    let out = command().arg("--validate").args(args).output().expect("run the dstyle-vk binary");
    eprintln!("$ dstyle-vk {}\n{}\n{}", args.join(" "), String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// The scene on disk (the demo scene written by `demo-scene`, 3000 Gaussians, 8 cameras).
fn scene() -> &'static PathBuf {
    static S: OnceLock<PathBuf> = OnceLock::new();
    S.get_or_init(|| {
        let d = tmp("scene");
        let o = dstyle(&["demo-scene", "--out", p(&d), "--gaussians", "3000", "--cameras", "8", "--size", "96x96"]);
        assert!(o.status.success(), "demo-scene failed");
        d
    })
}

/// The scene's PLY inside the 3DGS output folder.
fn scene_ply() -> PathBuf {
    dstyle_vk::scene::resolve_scene(scene()).unwrap().ply
}

fn run_args<'a>(scene: &'a str, out: &'a str) -> Vec<&'a str> {
    vec!["run", "--demo", "--model", "random", "--scene", scene, "--size", "64", "--views", "4", "--seed", "7", "--out", out]
}

/// The uninterrupted reference run (shared by the tests).
fn reference() -> &'static PathBuf {
    static R: OnceLock<PathBuf> = OnceLock::new();
    R.get_or_init(|| {
        let out = tmp("reference");
        let trace = tmp("reference-trace");
        let iters = ITERS.to_string();
        let mut a = run_args(p(scene()), p(&out));
        a.extend(["--iters", &iters, "--json-progress", "--trace", p(&trace), "--trace-iters", "2", "--checkpoint-every", "0"]);
        let o = dstyle(&a);
        assert!(o.status.success(), "run failed: {}", String::from_utf8_lossy(&o.stderr));
        // JSON progress: one object per line, an iteration event per iteration.
        let text = String::from_utf8_lossy(&o.stdout);
        let events: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).expect("a JSON progress line")).collect();
        assert_eq!(events.iter().filter(|e| e["event"] == "iteration").count(), ITERS);
        assert!(events.iter().any(|e| e["event"] == "done"));
        out
    })
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

#[test]
fn demo_run_outputs_loss_and_geometry() {
    let out = reference();
    let rj = read_json(&out.join("run.json"));
    // run.json is complete.
    for key in [
        "config",
        "inputs",
        "model",
        "device",
        "scene",
        "content_targets",
        "memory",
        "timings",
        "graph",
        "iterations",
        "consistency",
        "outputs",
    ] {
        assert!(!rj[key].is_null(), "run.json lacks '{key}': {rj:#}");
    }
    assert_eq!(rj["iterations"], ITERS);
    // The kernel tier in use is recorded (lavapipe's default is portable, unless the
    // environment chose another).
    let want_tier = std::env::var("DSTYLE_KERNELS").ok().filter(|v| !v.trim().is_empty()).unwrap_or("portable".into());
    assert_eq!(rj["device"]["kernels"], want_tier.trim(), "{:#}", rj["device"]);
    assert_eq!(rj["config"]["size"], 64);
    assert_eq!(rj["config"]["iters"], ITERS);
    // The precision: f32 is lavapipe's default (a CPU device), recorded in the config
    // (and so in the checkpoint) and beside the kernel tier.
    assert_eq!(rj["config"]["precision"], "f32", "{:#}", rj["config"]);
    assert_eq!(rj["device"]["precision"], "f32", "{:#}", rj["device"]);
    // One command buffer, recorded once and replayed every iteration.
    assert_eq!(rj["graph"]["command_buffer_recordings"], 1, "{:#}", rj["graph"]);
    assert_eq!(rj["graph"]["replays"], ITERS);
    // The loss falls.
    let first = rj["first_loss"].as_f64().unwrap();
    let last = rj["final_loss"].as_f64().unwrap();
    assert!(first.is_finite() && last.is_finite() && last < first, "loss did not fall: {first} → {last}");
    let csv = std::fs::read_to_string(out.join("loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), ITERS + 1, "{csv}");
    // Every picture opens.
    for f in ["contact_sheet.png", "loss.png"] {
        image::open(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
    for which in ["before", "after"] {
        let n = std::fs::read_dir(out.join("renders").join(which)).unwrap().count();
        assert_eq!(n, 8, "renders/{which}");
        image::open(out.join("renders").join(which).join("view_000.png")).unwrap();
    }
    // The stylised PLY: same layout, geometry bit-identical, colours changed.
    let src = read_ply(&scene_ply()).unwrap();
    let dst = read_ply(&out.join("point_cloud.ply")).unwrap();
    assert_eq!(src.len(), dst.len());
    assert_eq!(src.sh_degree, dst.sh_degree);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    assert_eq!(bits(&flat(&src.positions)), bits(&flat(&dst.positions)), "positions changed");
    assert_eq!(bits(&flat(&src.scales)), bits(&flat(&dst.scales)), "scales changed");
    assert_eq!(bits(&src.opacity), bits(&dst.opacity), "opacity changed");
    let rot = |v: &[[f32; 4]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    assert_eq!(bits(&rot(&src.rotations)), bits(&rot(&dst.rotations)), "rotations changed");
    assert_ne!(bits(&src.sh), bits(&dst.sh), "colours unchanged");
    // Outside the colour fields the file's bytes are the original's.
    let (a, b) = (std::fs::read(scene_ply()).unwrap(), std::fs::read(out.join("point_cloud.ply")).unwrap());
    assert_eq!(a.len(), b.len(), "PLY size differs");
    let end = a.windows(11).position(|w| w == b"end_header\n").expect("a PLY header") + 11;
    assert_eq!(a[..end], b[..end], "PLY header differs");
    let props: Vec<String> =
        std::str::from_utf8(&a[..end]).unwrap().lines().filter_map(|l| l.strip_prefix("property float ").map(str::to_string)).collect();
    let stride = 4 * props.len();
    assert_eq!((a.len() - end) % stride, 0, "the demo PLY is all floats");
    let mut colour_differs = false;
    for (ra, rb) in a[end..].chunks(stride).zip(b[end..].chunks(stride)) {
        for (k, name) in props.iter().enumerate() {
            let (fa, fb) = (&ra[4 * k..4 * k + 4], &rb[4 * k..4 * k + 4]);
            if name.starts_with("f_") {
                colour_differs |= fa != fb;
            } else {
                assert_eq!(fa, fb, "field '{name}' changed");
            }
        }
    }
    assert!(colour_differs, "no colour field changed");
    // No checkpoint is left behind by a finished run.
    assert!(!out.join("checkpoint").exists());
}

#[test]
fn trace_has_the_probe_tensors() {
    let _ = reference();
    let trace = std::env::temp_dir().join(format!("dstyle-run-test-{}", std::process::id())).join("reference-trace");
    for it in 0..2 {
        let f = trace.join(format!("iter_{it:05}.safetensors"));
        let bytes = std::fs::read(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let names: Vec<String> = st.names().into_iter().map(|s| s.to_string()).collect();
        for want in ["loss", "loss_style", "loss_content", "render", "depth", "grad_sh_dc", "grad_sh_rest", "sh_dc", "sh_rest", "views"] {
            assert!(names.iter().any(|n| n == want), "{}: no '{want}' in {names:?}", f.display());
        }
        for prefix in ["mask_g.", "grid.", "visible."] {
            assert!(names.iter().any(|n| n.starts_with(prefix)), "{}: no '{prefix}*'", f.display());
        }
        let render = st.tensor("render").unwrap();
        assert_eq!(render.shape(), &[4, 3, 96, 96]);
        let grid = st.tensor("grid.8").unwrap();
        assert_eq!(grid.shape(), &[4, 4, 8, 8, 2]);
        // View 0's geometry-aware mask keeps every token.
        let m: Vec<f32> = bytemuck::pod_collect_to_vec(st.tensor("mask_g.8").unwrap().data());
        assert!(m[..64].iter().all(|&x| x == 1.0), "M_G of view 0 must be all ones");
    }
    assert!(!trace.join("iter_00002.safetensors").exists(), "only --trace-iters iterations are traced");
}

#[test]
fn resume_equals_uninterrupted() {
    let reference = reference();
    let out = tmp("resumed");
    let iters = ITERS.to_string();
    let mut a = run_args(p(scene()), p(&out));
    a.extend(["--iters", &iters, "--stop-after", "3"]);
    let o = dstyle(&a);
    assert!(o.status.success());
    assert!(out.join("checkpoint/state.safetensors").is_file(), "no checkpoint after an interrupted run");
    assert!(!out.join("point_cloud.ply").exists(), "an unfinished run must not write the result");
    // A resumed run keeps its checkpoint's precision: another one is refused.
    let o = dstyle(&["run", "--resume", p(&out), "--out", p(&out), "--precision", "f16"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--precision") && err.contains("f32"), "{err}");
    let o = dstyle(&["run", "--resume", p(&out), "--out", p(&out)]);
    assert!(o.status.success());
    // stderr is a pipe here, not a terminal: progress comes as plain lines a log can
    // read (setup phases, then iterations, the last one always), not as a bar.
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(log.lines().any(|l| l.starts_with("setup: ")), "no setup progress lines in: {log}");
    assert!(log.lines().any(|l| l.starts_with(&format!("iteration {ITERS}/{ITERS}  loss "))), "no final iteration line in: {log}");
    let want = read_ply(&reference.join("point_cloud.ply")).unwrap();
    let got = read_ply(&out.join("point_cloud.ply")).unwrap();
    // Gradient sums are deterministic (fixed-point accumulation), so the resumed run
    // reproduces the uninterrupted one bit for bit.
    assert!(want.sh.iter().zip(&got.sh).all(|(a, b)| a.to_bits() == b.to_bits()), "resumed SH differ from the uninterrupted run");
    assert_eq!(std::fs::read(reference.join("point_cloud.ply")).unwrap(), std::fs::read(out.join("point_cloud.ply")).unwrap());
    let (lw, lg) = (read_json(&reference.join("run.json")), read_json(&out.join("run.json")));
    assert_eq!(lw["final_loss"], lg["final_loss"]);
    assert_eq!(lg["resumed_from"], 3);
    // The loss history (iteration, loss, style, content; not the timings) is the same.
    let cols = |p: &Path| -> Vec<String> {
        std::fs::read_to_string(p).unwrap().lines().map(|l| l.split(',').take(4).collect::<Vec<_>>().join(",")).collect()
    };
    assert_eq!(cols(&reference.join("loss.csv")), cols(&out.join("loss.csv")));
}

#[test]
fn bad_inputs_fail_clearly_and_write_nothing() {
    let sc = p(scene()).to_string();
    // A missing style file.
    let out = tmp("bad-style");
    let o = dstyle(&["run", "--model", "random", "--scene", &sc, "--style", "/nonexistent/style.png", "--size", "64", "--out", p(&out)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/style.png"));
    assert!(!out.exists(), "partial output left behind");
    // An unreadable (truncated) scene.
    let bad = tmp("bad-scene");
    std::fs::create_dir_all(&bad).unwrap();
    let ply = std::fs::read(scene_ply()).unwrap();
    std::fs::write(bad.join("point_cloud.ply"), &ply[..ply.len() / 2]).unwrap();
    std::fs::copy(scene().join("cameras.json"), bad.join("cameras.json")).unwrap();
    let out = tmp("bad-scene-out");
    let o = dstyle(&[
        "run",
        "--demo",
        "--model",
        "random",
        "--scene",
        p(&bad.join("point_cloud.ply")),
        "--cameras",
        p(&bad.join("cameras.json")),
        "--size",
        "64",
        "--out",
        p(&out),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("point_cloud.ply"), "{e}");
    assert!(!out.exists());
    // Cameras of another scene: every camera looks away from it.
    let far = tmp("far-cameras");
    std::fs::create_dir_all(&far).unwrap();
    let mut cams: serde_json::Value = read_json(&scene().join("cameras.json"));
    for c in cams.as_array_mut().unwrap() {
        let pos = c["position"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() * -20.0).collect::<Vec<_>>();
        c["position"] = serde_json::json!(pos);
    }
    std::fs::write(far.join("cameras.json"), serde_json::to_string(&cams).unwrap()).unwrap();
    let out = tmp("far-out");
    let o = dstyle(&[
        "run",
        "--demo",
        "--model",
        "random",
        "--scene",
        &sc,
        "--cameras",
        p(&far.join("cameras.json")),
        "--size",
        "64",
        "--out",
        p(&out),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("sees none of the scene"));
    assert!(!out.exists());
    // An out-of-memory size: refused before any work, with a suggestion.
    let out = tmp("oom");
    let o = dstyle(&["run", "--demo", "--model", "random", "--scene", &sc, "--size", "16384", "--views", "8", "--out", p(&out)]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("device memory") && e.contains("--size"), "{e}");
    assert!(!out.exists());
}

#[test]
fn ctrl_c_checkpoints_and_exits_130() {
    use std::io::BufRead;
    let out = tmp("interrupted");
    let mut a = run_args(p(scene()), p(&out));
    a.extend(["--iters", "50", "--json-progress"]);
    let mut child = command().args(&a).stdout(std::process::Stdio::piped()).spawn().expect("spawn dstyle-vk");
    let stdout = child.stdout.take().unwrap();
    let mut lines = std::io::BufReader::new(stdout).lines();
    // Wait for the first finished iteration, then interrupt.
    loop {
        let l = lines.next().expect("progress ended before the first iteration").unwrap();
        if l.contains("\"iteration\"") && l.contains("\"event\"") && l.contains("\"loss\"") {
            break;
        }
    }
    let st = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(st.success());
    for _ in lines {}
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "an interrupted run exits 130");
    let ck = out.join("checkpoint/state.safetensors");
    let bytes = std::fs::read(&ck).unwrap_or_else(|e| panic!("{}: {e}", ck.display()));
    let t = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let it: Vec<f32> = bytemuck::pod_collect_to_vec(t.tensor("iteration").unwrap().data());
    assert!(it[0] >= 1.0 && it[0] < 50.0, "checkpoint at iteration {}", it[0]);
    assert!(!out.join("point_cloud.ply").exists(), "an interrupted run must not write the result");
}

#[test]
fn content_targets_recomputed_or_from_photos() {
    let reference = reference();
    let cols = |p: &Path, n: usize| -> Vec<String> {
        std::fs::read_to_string(p).unwrap().lines().take(n + 1).map(|l| l.split(',').take(4).collect::<Vec<_>>().join(",")).collect()
    };
    // Recomputed in the graph from a frozen copy of the original colours: the same
    // targets as the cache, so the same losses bit for bit.
    let out = tmp("recomputed");
    let mut a = run_args(p(scene()), p(&out));
    a.extend(["--iters", "2", "--recompute-content"]);
    assert!(dstyle(&a).status.success());
    assert_eq!(read_json(&out.join("run.json"))["content_targets"]["mode"], "recomputed");
    assert_eq!(read_json(&reference.join("run.json"))["content_targets"]["mode"], "cached");
    assert_eq!(cols(&out.join("loss.csv"), 2), cols(&reference.join("loss.csv"), 2));
    // Photos matched to the cameras by image name (here: the original renders as PNGs).
    let photos = tmp("photos");
    std::fs::create_dir_all(&photos).unwrap();
    for e in std::fs::read_dir(reference.join("renders/before")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), photos.join(e.file_name())).unwrap();
    }
    let out = tmp("photos-out");
    let mut a = run_args(p(scene()), p(&out));
    a.extend(["--iters", "1", "--content-images", p(&photos)]);
    assert!(dstyle(&a).status.success());
    let rj = read_json(&out.join("run.json"));
    let (got, want) = (rj["first_loss"].as_f64().unwrap(), read_json(&reference.join("run.json"))["first_loss"].as_f64().unwrap());
    // 8-bit photos of the same renders: nearly the same content targets.
    assert!((got - want).abs() <= 0.05 * want, "loss with photo targets {got} vs rendered targets {want}");
    // A photo missing for a camera is a clear error.
    std::fs::remove_file(photos.join("view_003.png")).unwrap();
    let out = tmp("photos-missing");
    let mut a = run_args(p(scene()), p(&out));
    a.extend(["--iters", "1", "--content-images", p(&photos)]);
    let o = dstyle(&a);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("view_003"));
    assert!(!out.exists());
}

#[test]
fn explicit_random_model_ignores_a_populated_model_cache() {
    let cache = fake_hf_cache();
    // The reference run (`--demo --model random`, the fake cache in HF_HUB_CACHE and
    // HF_HOME) used the bundled random model and said so.
    let rj = read_json(&reference().join("run.json"));
    assert_eq!(rj["model"], "random small SD1.5-layout model (demo)", "{:#}", rj["model"]);
    assert_eq!(rj["inputs"]["model"], "random");
    // The fake cache is one the lookup takes: `--demo` without `--model` finds its
    // snapshot and fails on its files, so the explicit choice above really bypassed it.
    let out = tmp("cache-picked-up");
    let o = dstyle(&["run", "--demo", "--scene", p(scene()), "--size", "64", "--iters", "1", "--out", p(&out)]);
    assert!(!o.status.success(), "a run on the fake cache's non-model must fail");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains(p(cache)) && e.contains("0123abcd"), "the error names the cached snapshot: {e}");
    assert!(!out.exists());
    // `random` is the exact word: a path to a folder of that name is looked up as a model.
    let o = dstyle(&["run", "--model", "./random", "--demo", "--scene", p(scene()), "--size", "64", "--out", p(&out)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("./random"));
    // The probe has no random model: a clear error, not a lookup.
    let o = dstyle(&[
        "probe",
        "--model",
        "random",
        "--scene",
        p(scene()),
        "--views",
        "0,1,2,3",
        "--style",
        "/nonexistent.png",
        "--out",
        p(&out),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("only available to `dstyle-vk run`"));
}
