//! Farm operation of the CLI on lavapipe with the validation layer on: SIGTERM / SIGHUP
//! checkpoint (or stop the setup) and exit 143 / 129, `--resume auto` (resume, then exit 0
//! at once on the finished folder), errors as JSON events, Open Job Description progress
//! lines, and `batch` (two demo jobs on one device, a failing one, rerun = skipped).
//!
//! Behind `DSTYLE_FARM_TESTS=1` and `--ignored`: the OpenJD template validated and run
//! through openjd-cli (PyPI).
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;

const BIN: &str = env!("CARGO_BIN_EXE_dstyle-vk");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dstyle-farm-test-{}", std::process::id())).join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn command() -> Command {
    let mut c = Command::new(BIN);
    c.arg("--validate");
    c
}

fn dstyle(args: &[&str]) -> Output {
    let out = command().args(args).output().expect("run the dstyle-vk binary");
    eprintln!("$ dstyle-vk {}\n{}\n{}", args.join(" "), String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

/// The demo scene on disk (3000 Gaussians, 8 cameras at 96², as the run tests use).
fn scene() -> &'static PathBuf {
    static S: OnceLock<PathBuf> = OnceLock::new();
    S.get_or_init(|| {
        let d = tmp("scene");
        let o = dstyle(&["demo-scene", "--out", p(&d), "--gaussians", "3000", "--cameras", "8", "--size", "96x96"]);
        assert!(o.status.success(), "demo-scene failed");
        d
    })
}

fn run_args<'a>(out: &'a str, iters: &'a str) -> Vec<&'a str> {
    vec![
        "run",
        "--demo",
        "--model",
        "random",
        "--scene",
        p(scene()),
        "--size",
        "64",
        "--views",
        "4",
        "--seed",
        "7",
        "--iters",
        iters,
        "--out",
        out,
    ]
}

/// Spawns `dstyle-vk` with JSON progress, sends `signal` when a stdout line satisfies
/// `when`, and returns the exit code and the lines.
fn signalled(args: &[&str], signal: &str, when: impl Fn(&serde_json::Value) -> bool) -> (Option<i32>, Vec<serde_json::Value>) {
    let mut child = command().args(args).stdout(Stdio::piped()).spawn().expect("spawn dstyle-vk");
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let mut seen = vec![];
    loop {
        let l = lines.next().expect("progress ended before the signal was due").unwrap();
        let v: serde_json::Value = serde_json::from_str(&l).unwrap_or_else(|e| panic!("not a JSON line: {l}: {e}"));
        let due = when(&v);
        seen.push(v);
        if due {
            break;
        }
    }
    assert!(Command::new("kill").args([&format!("-{signal}"), &child.id().to_string()]).status().unwrap().success());
    for l in lines {
        seen.push(serde_json::from_str(&l.unwrap()).unwrap());
    }
    (child.wait().unwrap().code(), seen)
}

#[test]
fn sigterm_checkpoints_exit_143_and_resume_auto_finishes() {
    let out = tmp("sigterm");
    let mut a = run_args(p(&out), "4");
    a.extend(["--json-progress", "--resume", "auto"]);
    // --resume auto on an empty folder: a fresh run.
    let (code, ev) = signalled(&a, "TERM", |v| v["event"] == "iteration");
    assert_eq!(code, Some(143), "SIGTERM exits 143");
    let stopped = ev.iter().find(|e| e["event"] == "stopped").expect("a stopped event");
    assert_eq!(stopped["detail"]["signal"], 15);
    let at = stopped["detail"]["iteration"].as_u64().unwrap();
    assert!((1..=4).contains(&at), "stopped at {at}");
    assert!(out.join("checkpoint/state.safetensors").is_file());
    assert!(!out.join("run.json").exists() && !out.join("point_cloud.ply").exists());
    // Requeued: the same command line resumes from the checkpoint, with OpenJD lines.
    let mut b = run_args(p(&out), "4");
    b.extend(["--progress", "openjd", "--resume", "auto"]);
    let o = dstyle(&b);
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    let progress: Vec<f64> = text.lines().filter_map(|l| l.strip_prefix("openjd_progress: ")).map(|v| v.parse().unwrap()).collect();
    // One line per iteration left (none when the signal came after the last one).
    assert_eq!(progress.len() as u64, 4 - at, "{text}");
    assert!(progress.windows(2).all(|w| w[0] < w[1]), "{text}");
    if at < 4 {
        assert_eq!(progress.last(), Some(&100.0), "{text}");
    }
    assert!(text.lines().any(|l| l.starts_with("openjd_status: setup: ")), "{text}");
    assert!(text.lines().any(|l| l.starts_with("openjd_status: done: ")), "{text}");
    assert!(text.lines().all(|l| l.starts_with("openjd_")), "every stdout line is an OpenJD message: {text}");
    let rj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert_eq!(rj["resumed_from"], at);
    assert_eq!(rj["iterations"], 4);
    assert!(!out.join("checkpoint").exists());
    // Requeued again: the run is finished, exit 0 at once, nothing rewritten.
    let before = std::fs::metadata(out.join("run.json")).unwrap().modified().unwrap();
    let t = std::time::Instant::now();
    let mut c = run_args(p(&out), "4");
    c.extend(["--json-progress", "--resume", "auto"]);
    let o = dstyle(&c);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains("\"finished\""));
    assert!(t.elapsed().as_secs_f64() < 20.0, "a finished run must not be set up again");
    assert_eq!(std::fs::metadata(out.join("run.json")).unwrap().modified().unwrap(), before);
}

#[test]
fn sighup_during_setup_exits_129_and_writes_nothing() {
    let out = tmp("sighup");
    let mut a = run_args(p(&out), "4");
    a.push("--json-progress");
    let (code, ev) = signalled(&a, "HUP", |v| v["event"] == "setup");
    assert_eq!(code, Some(129), "SIGHUP exits 129");
    assert!(!ev.iter().any(|e| e["event"] == "iteration"), "no iteration after a signal in the setup");
    assert!(!out.exists(), "a run stopped in its setup writes nothing");
}

#[test]
fn errors_are_json_events_with_their_exit_code() {
    let out = tmp("bad");
    let o = dstyle(&[
        "run",
        "--model",
        "random",
        "--scene",
        p(scene()),
        "--style",
        "/nonexistent/style.png",
        "--out",
        p(&out),
        "--json-progress",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let text = String::from_utf8_lossy(&o.stdout);
    let ev: serde_json::Value = serde_json::from_str(text.lines().last().expect("an error event")).unwrap();
    assert_eq!(ev["event"], "error");
    assert_eq!(ev["exit_code"], 2);
    assert_eq!(ev["retryable"], false);
    assert!(ev["message"].as_str().unwrap().contains("/nonexistent/style.png"));
    // --resume auto with neither a checkpoint nor a scene: a usage error.
    let o = dstyle(&["run", "--resume", "auto", "--out", p(&out)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--scene"));
}

#[test]
fn batch_runs_jobs_on_one_device_and_skips_finished_ones() {
    let dir = tmp("batch");
    std::fs::create_dir_all(&dir).unwrap();
    let manifest = dir.join("manifest.json");
    let m = serde_json::json!({
        "model": "random",
        "model_seed": 7,
        "jobs": [
            {"name": "a", "demo": true, "scene": scene(), "out": "out/a", "options": ["--iters", "2", "--size", "64", "--seed", "7"]},
            {"name": "broken", "scene": scene(), "style": "missing.png", "out": "out/broken", "options": ["--iters", "2", "--size", "64"]},
            {"name": "b", "demo": true, "scene": scene(), "out": "out/b", "options": ["--iters", "2", "--size", "64", "--seed", "7", "--view-order", "shuffle"]}
        ]
    });
    std::fs::write(&manifest, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    let o = dstyle(&["batch", p(&manifest), "--count"]);
    assert!(o.status.success());
    assert_eq!(String::from_utf8_lossy(&o.stdout).trim(), "3");
    let summary = dir.join("summary.json");
    let o = dstyle(&["batch", p(&manifest), "--summary", p(&summary)]);
    assert_eq!(o.status.code(), Some(2), "a failed job (bad input) fails the batch with its code");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let status: Vec<&str> = s["jobs"].as_array().unwrap().iter().map(|j| j["status"].as_str().unwrap()).collect();
    assert_eq!(status, ["finished", "failed", "finished"]);
    assert_eq!(s["failed"], 1);
    assert!(s["jobs"][1]["error"].as_str().unwrap().contains("missing.png"));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.lines().any(|l| l.contains(" broken ") && l.contains("failed")), "summary table: {stderr}");
    for j in ["a", "b"] {
        let rj: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("out").join(j).join("run.json")).unwrap()).unwrap();
        assert_eq!(rj["iterations"], 2);
        assert!(dir.join("out").join(j).join("point_cloud.ply").is_file());
    }
    assert!(!dir.join("out/broken").exists(), "a job with bad input writes nothing");
    // The same job alone through `run` gives the same colours (one shared model and
    // device change nothing).
    let alone = tmp("alone");
    let o = dstyle(&run_args(p(&alone), "2"));
    assert!(o.status.success());
    assert_eq!(std::fs::read(alone.join("point_cloud.ply")).unwrap(), std::fs::read(dir.join("out/a/point_cloud.ply")).unwrap());
    // Rerun only the finished job b (an array task): skipped at once.
    let o = dstyle(&["batch", p(&manifest), "--task", "2", "--json-progress"]);
    assert!(o.status.success());
    let last: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&o.stdout).lines().last().unwrap()).unwrap();
    assert_eq!(last["event"], "batch");
    assert_eq!(last["detail"]["jobs"][0]["status"], "skipped");
    // A bad manifest is a clear error naming it.
    std::fs::write(&manifest, r#"{"jobs": [{"name": "x"}]}"#).unwrap();
    let o = dstyle(&["batch", p(&manifest)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("manifest.json"));
}

/// The OpenJD template, validated and run by openjd-cli from PyPI (installed into a venv
/// under target/ on first use): two tasks, one demo job each, through `batch --task`.
/// Behind `DSTYLE_FARM_TESTS=1` (it needs PyPI and takes a few minutes).
#[test]
#[ignore = "needs PyPI (openjd-cli); DSTYLE_FARM_TESTS=1 and --ignored"]
fn openjd_template_runs_two_tasks() {
    if std::env::var("DSTYLE_FARM_TESTS").ok().as_deref() != Some("1") {
        eprintln!("skipped: set DSTYLE_FARM_TESTS=1");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let venv = root.join("target").join("openjd-venv");
    let openjd = venv.join("bin").join("openjd");
    if !openjd.exists() {
        assert!(Command::new("python3").args(["-m", "venv", p(&venv)]).status().unwrap().success(), "python3 -m venv");
        assert!(
            Command::new(venv.join("bin/pip")).args(["install", "-q", "openjd-cli"]).status().unwrap().success(),
            "pip install openjd-cli"
        );
    }
    let template = root.join("farm/openjd/dstyle.template.yaml");
    let o = Command::new(&openjd).args(["check", p(&template)]).output().unwrap();
    assert!(o.status.success(), "openjd check: {}", String::from_utf8_lossy(&o.stdout));
    let dir = tmp("openjd");
    std::fs::create_dir_all(&dir).unwrap();
    let manifest = dir.join("manifest.json");
    let job = |name: &str, seed: &str| {
        serde_json::json!({"name": name, "demo": true, "scene": scene(), "out": format!("out/{name}"),
        "options": ["--iters", "2", "--size", "64", "--seed", seed]})
    };
    let m = serde_json::json!({"model": "random", "jobs": [job("t0", "1"), job("t1", "2")]});
    std::fs::write(&manifest, serde_json::to_string(&m).unwrap()).unwrap();
    let o = Command::new(&openjd)
        .args(["run", p(&template), "--job-param", &format!("Manifest={}", p(&manifest)), "--job-param", "Tasks=0-1"])
        .args(["--job-param", &format!("DstyleVk={BIN}")])
        .output()
        .unwrap();
    eprintln!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "openjd run failed");
    for t in ["t0", "t1"] {
        let rj: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("out").join(t).join("run.json")).unwrap()).unwrap();
        assert_eq!(rj["iterations"], 2);
    }
}
