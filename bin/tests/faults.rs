//! Faults and interruptions of `dstyle-vk run` (the `DSTYLE_FAULT` test hook, kill -9, a
//! full disk, SIGINT, two processes on one device), on the demo scene with the small
//! random model on lavapipe, validation on. Every case checks the exit code, the one-line
//! error, that the last checkpoint is intact, that no partial output is left, and that a
//! resumed run ends bit for bit where an uninterrupted one does.
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_dstyle-vk");
const ITERS: &str = "4";

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dstyle-faults-test-{}", std::process::id())).join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// `dstyle-vk --validate` with `DSTYLE_FAULT` set to `fault` (empty: none).
fn command(fault: &str) -> Command {
    let mut c = Command::new(BIN);
    c.arg("--validate").env("DSTYLE_FAULT", fault).env_remove("HF_HUB_CACHE");
    // A short watchdog for the hang (after the reference run compiled every pipeline, so
    // no first-dispatch JIT pause is mistaken for one); the default elsewhere.
    if fault.starts_with("hang") {
        c.env("DSTYLE_TIMEOUT_S", "5");
    }
    c
}

fn dstyle(fault: &str, args: &[&str]) -> Output {
    let out = command(fault).args(args).output().expect("run the dstyle-vk binary");
    eprintln!(
        "$ DSTYLE_FAULT={fault} dstyle-vk {}\n{}{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The scene on disk: the demo scene of bin/tests/run.rs with 4 cameras instead of 8 (the
/// same pipelines, shared in the cache; half the content targets to compute at each of
/// this binary's ~20 starts).
fn scene() -> &'static PathBuf {
    static S: OnceLock<PathBuf> = OnceLock::new();
    S.get_or_init(|| {
        let d = tmp("scene");
        let o = dstyle("", &["demo-scene", "--out", p(&d), "--gaussians", "3000", "--cameras", "4", "--size", "96x96"]);
        assert!(o.status.success(), "demo-scene failed ({})", o.status);
        d
    })
}

fn run_args(out: &Path) -> Vec<String> {
    [
        "run",
        "--demo",
        "--model",
        "random",
        "--scene",
        p(scene()),
        "--size",
        "64",
        // Two views per iteration: these tests check the bookkeeping around the
        // iterations (checkpoints, exit codes, resumption), not the method.
        "--views",
        "2",
        "--seed",
        "7",
        "--iters",
        ITERS,
        "--out",
        p(out),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn with<'a>(base: &'a [String], more: &[&'a str]) -> Vec<&'a str> {
    base.iter().map(String::as_str).chain(more.iter().copied()).collect()
}

/// The uninterrupted run every other result is compared with.
fn reference() -> &'static PathBuf {
    static R: OnceLock<PathBuf> = OnceLock::new();
    R.get_or_init(|| {
        let out = tmp("reference");
        let a = run_args(&out);
        let o = dstyle("", &with(&a, &["--checkpoint-every", "0"]));
        assert!(o.status.success(), "the reference run failed ({})", o.status);
        out
    })
}

/// The run in `out` finished exactly as the reference did: the same PLY bytes and loss
/// history, and nothing of the run's bookkeeping left.
fn assert_same_as_reference(out: &Path) {
    let r = reference();
    assert_eq!(
        std::fs::read(r.join("point_cloud.ply")).unwrap(),
        std::fs::read(out.join("point_cloud.ply")).unwrap(),
        "{}: PLY differs",
        out.display()
    );
    let cols = |p: &Path| -> Vec<String> {
        std::fs::read_to_string(p).unwrap().lines().map(|l| l.split(',').take(4).collect::<Vec<_>>().join(",")).collect()
    };
    assert_eq!(cols(&r.join("loss.csv")), cols(&out.join("loss.csv")), "{}: loss history differs", out.display());
    assert!(out.join("run.json").is_file());
    assert_no_temp_files(out);
    assert!(!out.join("run.incomplete").exists(), "{}: a finished run keeps its in-progress marker", out.display());
}

/// No temporary file of the atomic writer anywhere under `dir`.
fn assert_no_temp_files(dir: &Path) {
    for e in walk(dir) {
        let name = e.file_name().unwrap().to_string_lossy().into_owned();
        assert!(!dstyle_vk::io::is_temp_name(&name), "a partial file is left: {}", e.display());
    }
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = vec![];
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            if e.path().is_dir() {
                out.extend(walk(&e.path()));
            } else {
                out.push(e.path());
            }
        }
    }
    out
}

/// The iteration a checkpoint file holds.
fn checkpoint_iteration(file: &Path) -> f32 {
    let bytes = std::fs::read(file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    let t = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    bytemuck::pod_collect_to_vec::<u8, f32>(t.tensor("iteration").unwrap().data())[0]
}

/// The error line (the last stderr line), which must be the only `error:` line.
fn error_line(o: &Output) -> String {
    let e = String::from_utf8_lossy(&o.stderr);
    let errs: Vec<&str> = e.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errs.len(), 1, "one error line expected in: {e}");
    errs[0].to_string()
}

/// Starts `dstyle-vk` and waits until a temporary file of the atomic writer named like
/// `.NAME.tmp*` exists under `dir` (the write hangs there by `write-hang@NAME`), then
/// kills it with SIGKILL.
fn kill_mid_write(fault: &str, args: &[&str], dir: &Path, name: &str) {
    let mut child: Child = command(fault).args(args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().expect("spawn dstyle-vk");
    let t0 = Instant::now();
    let prefix = format!(".{name}.tmp");
    loop {
        if walk(dir).iter().any(|f| f.file_name().unwrap().to_string_lossy().starts_with(&prefix)) {
            break;
        }
        if let Some(st) = child.try_wait().unwrap() {
            panic!("dstyle-vk ended ({st}) before writing {name}");
        }
        assert!(t0.elapsed() < Duration::from_secs(900), "no write of {name} within 15 minutes");
        std::thread::sleep(Duration::from_millis(100));
    }
    child.kill().unwrap();
    let st = child.wait().unwrap();
    assert_eq!(std::os::unix::process::ExitStatusExt::signal(&st), Some(9));
}

#[test]
fn device_and_write_faults_keep_the_checkpoint_and_resume_exactly() {
    let _ = reference();
    let out = tmp("faulted");
    let a = run_args(&out);
    // hang@4: the fourth replay waits on a semaphore nobody signals; the watchdog
    // (DSTYLE_TIMEOUT_S=5) names the graph and the node; exit 4; the checkpoint taken
    // at iteration 2 (with the replay in flight then, 3) is intact and no output was written.
    let o = dstyle("hang@4", &with(&a, &["--checkpoint-every", "2"]));
    assert_eq!(o.status.code(), Some(4), "a hung device exits 4");
    let e = error_line(&o);
    assert!(e.contains("timed out") && e.contains("graph 'iteration'") && e.contains("last node that completed:"), "{e}");
    let ck = out.join("checkpoint/state.safetensors");
    assert_eq!(checkpoint_iteration(&ck), 3.0);
    assert!(!out.join("point_cloud.ply").exists() && !out.join("run.json").exists());
    assert!(out.join("run.incomplete").exists(), "an unfinished folder is marked");
    assert_no_temp_files(&out);
    let saved = std::fs::read(&ck).unwrap();

    // A damaged checkpoint is refused (checksum), a clear exit 2.
    let bad = tmp("corrupt");
    std::fs::create_dir_all(bad.join("checkpoint")).unwrap();
    let mut flipped = saved.clone();
    let n = flipped.len();
    flipped[n - 3] ^= 0x10;
    std::fs::write(bad.join("checkpoint/state.safetensors"), &flipped).unwrap();
    let o = dstyle("", &["run", "--resume", p(&bad), "--out", p(&bad)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(error_line(&o).contains("corrupt"), "the checksum catches a bit flip");
    // A torn one (half of it) too.
    std::fs::write(bad.join("checkpoint/state.safetensors"), &saved[..saved.len() / 2]).unwrap();
    let o = dstyle("", &["run", "--resume", p(&bad), "--out", p(&bad)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(error_line(&o).contains("corrupt"));

    // device-lost@1 on resume: exit 4 naming the graph; the checkpoint is untouched.
    let resume = ["run", "--resume", p(&out), "--out", p(&out)];
    let o = dstyle("device-lost@1", &resume);
    assert_eq!(o.status.code(), Some(4), "a lost device exits 4");
    let e = error_line(&o);
    assert!(e.contains("device lost") && e.contains("graph 'iteration'") && e.contains("last node that completed:"), "{e}");
    assert_eq!(std::fs::read(&ck).unwrap(), saved, "the checkpoint changed");
    assert!(!out.join("point_cloud.ply").exists());

    // write@point_cloud.ply: the resumed run reaches the end, checkpoints the final
    // state, then cannot write its PLY: exit 5, no output, the final checkpoint kept.
    let o = dstyle("write@point_cloud.ply", &resume);
    assert_eq!(o.status.code(), Some(5), "a failed output write exits 5");
    let e = error_line(&o);
    assert!(e.contains("point_cloud.ply") && e.contains("No space left"), "{e}");
    assert_eq!(checkpoint_iteration(&ck), 4.0, "the final state is checkpointed before the outputs");
    for f in ["point_cloud.ply", "cameras.json", "renders", "run.json"] {
        assert!(!out.join(f).exists(), "{f} left behind by a failed run");
    }
    assert_no_temp_files(&out);

    // Killed while writing cameras.json: the PLY is there but the folder is not taken
    // as finished (eval refuses it), and resuming finishes it.
    kill_mid_write("write-hang@cameras.json", &resume, &out, "cameras.json");
    assert!(out.join("point_cloud.ply").is_file() && out.join("run.incomplete").is_file());
    let o = dstyle("", &["eval", "--scene", p(&out), "--out", p(&tmp("eval-unfinished.json"))]);
    assert_eq!(o.status.code(), Some(2));
    assert!(error_line(&o).contains("unfinished"));

    // write@run.json: the completion marker itself fails: exit 5, every output removed.
    let o = dstyle("write@run.json", &resume);
    assert_eq!(o.status.code(), Some(5));
    for f in ["point_cloud.ply", "cameras.json", "renders", "contact_sheet.png", "loss.csv", "loss.png", "run.json"] {
        assert!(!out.join(f).exists(), "{f} left behind by a failed run");
    }

    // Finally without a fault: bit for bit the uninterrupted run; eval takes the folder.
    let o = dstyle("", &resume);
    assert!(o.status.success());
    assert_same_as_reference(&out);
    assert!(!out.join("checkpoint/state.safetensors").exists(), "a finished run removes its checkpoint");
    let o = dstyle("", &["eval", "--scene", p(&out), "--out", p(&tmp("eval-finished.json"))]);
    assert!(o.status.success(), "eval refuses a finished run");
    // Resuming a finished run is a clear error.
    let o = dstyle("", &resume);
    assert_eq!(o.status.code(), Some(2));
    assert!(error_line(&o).contains("finished run"));
}

#[test]
fn alloc_fault_is_a_clean_error() {
    let out = tmp("alloc");
    let o = dstyle("alloc", &run_args(&out).iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(o.status.code(), Some(2), "a build that does not fit exits 2 (a smaller size helps, a retry does not)");
    let e = error_line(&o);
    assert!(e.contains("iteration.arena") && e.contains("device memory") && e.contains("--size"), "{e}");
    assert!(!out.exists(), "output left by a failed build");
}

#[test]
fn killed_mid_checkpoint_leaves_nothing_resume_accepts() {
    let out = tmp("killed-ck");
    let a = run_args(&out);
    kill_mid_write("write-hang@state.safetensors", &with(&a, &["--checkpoint-every", "2"]), &out, "state.safetensors");
    assert!(!out.join("checkpoint/state.safetensors").exists(), "a half-written checkpoint under its name");
    let o = dstyle("", &["run", "--resume", p(&out), "--out", p(&out)]);
    assert_eq!(o.status.code(), Some(2), "no checkpoint: resume refuses");
    assert!(error_line(&o).contains("cannot read the checkpoint"));
    // A new run in the folder cleans the killed writer's temporary file and finishes.
    let o = dstyle("", &with(&a, &["--checkpoint-every", "0"]));
    assert!(o.status.success());
    assert_same_as_reference(&out);
}

#[test]
fn disk_full_fails_with_5_and_keeps_the_checkpoint_elsewhere() {
    let _ = reference();
    let mnt = tmp("tmpfs");
    std::fs::create_dir_all(&mnt).unwrap();
    // 256 KiB: the in-progress marker fits, the 744 KB PLY does not.
    let m = Command::new("mount").args(["-t", "tmpfs", "-o", "size=256k", "tmpfs", p(&mnt)]).output();
    match m {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            println!("SKIPPED disk_full: cannot mount a tmpfs here: {}", String::from_utf8_lossy(&o.stderr).trim());
            return;
        }
        Err(e) => {
            println!("SKIPPED disk_full: cannot run mount: {e}");
            return;
        }
    }
    struct Unmount(PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(&self.0).status();
        }
    }
    let _u = Unmount(mnt.clone());
    let ck = tmp("disk-full-checkpoint");
    let a = run_args(&mnt);
    let o = dstyle("", &with(&a, &["--checkpoint-dir", p(&ck), "--checkpoint-every", "2"]));
    assert_eq!(o.status.code(), Some(5), "a full disk exits 5");
    let e = error_line(&o);
    assert!(e.contains("No space left on device") && e.contains(p(&mnt)), "{e}");
    let left: Vec<_> = walk(&mnt);
    assert!(left.is_empty(), "files left on the full disk: {left:?}");
    assert_eq!(checkpoint_iteration(&ck.join("state.safetensors")), 4.0, "the final state is kept elsewhere");
    // Resumed into a folder with room: the same result, without re-running an iteration.
    let out = tmp("disk-full-resumed");
    let o = dstyle("", &["run", "--resume", p(&ck), "--out", p(&out)]);
    assert!(o.status.success());
    assert_same_as_reference(&out);
}

#[test]
fn every_signal_checkpoint_resumes_bit_for_bit() {
    use std::io::BufRead;
    let _ = reference();
    // Ctrl-C, the scheduler's SIGTERM, a closed terminal's SIGHUP: each checkpoints after
    // the iteration in flight, exits 128 + the signal, and resumes to the same bytes.
    for (sig, code) in [("INT", 130), ("TERM", 143), ("HUP", 129)] {
        let out = tmp(&format!("sig{}", sig.to_lowercase()));
        let a = run_args(&out);
        let mut child = command("").args(with(&a, &["--json-progress", "--checkpoint-every", "0"])).stdout(Stdio::piped()).spawn().unwrap();
        let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
        loop {
            let l = lines.next().expect("progress ended before the first iteration").unwrap();
            if l.contains("\"event\":\"iteration\"") {
                break;
            }
        }
        assert!(Command::new("kill").args([format!("-{sig}"), child.id().to_string()]).status().unwrap().success());
        for _ in lines {}
        assert_eq!(child.wait().unwrap().code(), Some(code), "SIG{sig}");
        let it = checkpoint_iteration(&out.join("checkpoint/state.safetensors"));
        assert!((1.0..4.0).contains(&it), "SIG{sig}: checkpoint at iteration {it}");
        let o = dstyle("", &["run", "--resume", p(&out), "--out", p(&out)]);
        assert!(o.status.success(), "SIG{sig}: {}", String::from_utf8_lossy(&o.stderr));
        assert_same_as_reference(&out);
    }
}

#[test]
fn two_processes_on_one_device_match_the_lone_run() {
    let _ = reference();
    let (o1, o2) = (tmp("twin-1"), tmp("twin-2"));
    let (a1, a2) = (run_args(&o1), run_args(&o2));
    let spawn = |a: &[String]| {
        command("").args(with(a, &["--checkpoint-every", "0"])).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap()
    };
    let (c1, c2) = (spawn(&a1), spawn(&a2));
    for (c, out) in [(c1, &o1), (c2, &o2)] {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "{}: {}", out.display(), String::from_utf8_lossy(&o.stderr));
        assert_same_as_reference(out);
    }
}
