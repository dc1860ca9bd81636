//! Farm operation of the CLI on lavapipe with the validation layer on: SIGTERM / SIGHUP
//! checkpoint (or stop the setup) and exit 143 / 129, `--resume auto` (resume, then exit 0
//! at once on the finished folder), errors as JSON events, Open Job Description progress
//! lines, and `batch` (two demo jobs on one device, a failing one, rerun = skipped).
//!
//! Behind `DSTYLE_FARM_TESTS=1` and `--ignored`: the OpenJD template validated and run
//! through openjd-cli (PyPI), and the Slurm template run on a single-node Slurm cluster
//! that the test brings up on this machine (root; `apt-get install -y slurm-wlm munge`),
//! with a signalled task checkpointing, requeued and resumed.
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

/// A tool of a Slurm or MUNGE install (the daemons live in sbin).
fn slurm_tool(name: &str) -> PathBuf {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin", "/usr/bin", "/usr/local/sbin", "/usr/local/bin"].map(PathBuf::from))
        .map(|d| d.join(name))
        .find(|p| p.is_file())
        .unwrap_or_else(|| panic!("`{name}` not found: install Slurm and MUNGE (Debian/Ubuntu: apt-get install -y slurm-wlm munge)"))
}

/// Waits up to `secs` for `ready`, polling every 200 ms.
fn wait_for(secs: u64, mut ready: impl FnMut() -> bool) -> bool {
    let t = std::time::Instant::now();
    while t.elapsed().as_secs() < secs {
        if ready() {
            return true;
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    ready()
}

/// The last `n` lines of a file (or why there are none).
fn tail(path: &Path, n: usize) -> String {
    match std::fs::read_to_string(path) {
        Ok(t) => {
            let lines: Vec<&str> = t.lines().collect();
            lines[lines.len().saturating_sub(n)..].join("\n")
        }
        Err(e) => format!("({e})"),
    }
}

/// A single-node Slurm cluster for one test: munged, slurmctld and slurmd as children of
/// the test, localhost only, with their key, sockets, free ports, state and logs in a
/// temporary folder and a `slurm.conf` written there (clients find it through
/// `SLURM_CONF`). Dropping it (also when the test fails) cancels the jobs it submitted
/// and stops the daemons; a failing test prints the daemons' and the jobs' logs.
///
/// The configuration runs in a container without systemd or cgroup delegation: every
/// daemon and job as root (`SlurmUser`/`SlurmdUser`), processes tracked through their
/// parent ids (`proctrack/linuxproc`), no task binding (`task/none`), no accounting, and
/// the node's CPUs taken from the file rather than the hardware
/// (`SlurmdParameters=config_overrides`), so the committed template's
/// `--cpus-per-task=4` fits a smaller machine. The template's `--gres=gpu:1` is not
/// overridden: the node declares one GPU GRES backed by `/dev/null` (Slurm keeps only
/// GPUs with a device file), which Slurm schedules like a real one (the two array tasks
/// take turns on it) while the jobs run on whatever Vulkan device the test sees
/// (lavapipe). `cred_expire=5` shortens the wait before a requeued job may start again
/// (120 s by default).
struct Slurm {
    dir: PathBuf,
    conf: PathBuf,
    daemons: Vec<(&'static str, std::process::Child)>,
    jobs: Vec<String>,
}

impl Slurm {
    fn start(dir: &Path) -> Slurm {
        let id = Command::new("id").arg("-u").output().expect("run id -u");
        assert_eq!(String::from_utf8_lossy(&id.stdout).trim(), "0", "the Slurm test runs slurmd, which must be root");
        for t in ["munged", "slurmctld", "slurmd", "sbatch", "squeue", "scontrol", "scancel", "sinfo"] {
            slurm_tool(t);
        }
        std::fs::create_dir_all(dir.join("state")).unwrap();
        std::fs::create_dir_all(dir.join("spool")).unwrap();
        let mut s = Slurm { dir: dir.to_path_buf(), conf: dir.join("slurm.conf"), daemons: vec![], jobs: vec![] };
        use std::io::Read;
        use std::os::unix::fs::PermissionsExt;
        // MUNGE: a fresh key, readable by root alone, and a socket of our own.
        let key = dir.join("munge.key");
        let mut bytes = vec![0u8; 1024];
        std::fs::File::open("/dev/urandom").unwrap().read_exact(&mut bytes).unwrap();
        std::fs::write(&key, &bytes).unwrap();
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
        let sock = dir.join("munge.sock");
        let d = |f: &str| format!("{}", dir.join(f).display());
        s.spawn(
            "munged",
            &[
                "-F",
                "--force",
                &format!("--socket={}", sock.display()),
                &format!("--key-file={}", key.display()),
                &format!("--log-file={}", d("munged.log")),
                &format!("--pid-file={}", d("munged.pid")),
                &format!("--seed-file={}", d("munged.seed")),
            ],
        );
        assert!(wait_for(15, || sock.exists()), "munged did not create its socket");
        let host = Command::new("hostname").arg("-s").output().expect("run hostname -s");
        let host = String::from_utf8_lossy(&host.stdout).trim().to_string();
        assert!(!host.is_empty(), "hostname -s printed nothing");
        let port = || std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let (ctld_port, slurmd_port) = (port(), port());
        let conf = format!(
            "ClusterName=dstyle-test\n\
             SlurmctldHost={host}(127.0.0.1)\n\
             SlurmctldPort={ctld_port}\n\
             SlurmdPort={slurmd_port}\n\
             SlurmUser=root\n\
             SlurmdUser=root\n\
             AuthType=auth/munge\n\
             CredType=cred/munge\n\
             AuthInfo=socket={sock},cred_expire=5\n\
             StateSaveLocation={state}\n\
             SlurmdSpoolDir={spool}\n\
             SlurmctldPidFile={ctld_pid}\n\
             SlurmdPidFile={slurmd_pid}\n\
             SlurmctldLogFile={ctld_log}\n\
             SlurmdLogFile={slurmd_log}\n\
             MailProg=/bin/true\n\
             ProctrackType=proctrack/linuxproc\n\
             TaskPlugin=task/none\n\
             JobAcctGatherType=jobacct_gather/none\n\
             AccountingStorageType=accounting_storage/none\n\
             MpiDefault=none\n\
             SchedulerType=sched/builtin\n\
             SelectType=select/cons_tres\n\
             SelectTypeParameters=CR_Core\n\
             ReturnToService=2\n\
             MinJobAge=3600\n\
             SlurmdParameters=config_overrides\n\
             GresTypes=gpu\n\
             NodeName={host} NodeAddr=127.0.0.1 CPUs=4 Gres=gpu:1 State=UNKNOWN\n\
             PartitionName=dstyle Nodes={host} Default=YES MaxTime=INFINITE State=UP\n",
            sock = sock.display(),
            state = d("state"),
            spool = d("spool"),
            ctld_pid = d("slurmctld.pid"),
            slurmd_pid = d("slurmd.pid"),
            ctld_log = d("slurmctld.log"),
            slurmd_log = d("slurmd.log"),
        );
        std::fs::write(&s.conf, conf).unwrap();
        std::fs::write(dir.join("gres.conf"), format!("NodeName={host} Name=gpu File=/dev/null\n")).unwrap();
        s.spawn("slurmctld", &["-D", "-i"]);
        assert!(
            wait_for(30, || String::from_utf8_lossy(&s.client("scontrol", &["ping"]).stdout).contains("is UP")),
            "slurmctld did not come up"
        );
        s.spawn("slurmd", &["-D"]);
        assert!(
            wait_for(30, || String::from_utf8_lossy(&s.client("sinfo", &["-h", "-o", "%T"]).stdout).trim() == "idle"),
            "the node did not become idle"
        );
        s
    }

    /// Starts a daemon in the foreground (a child of the test), its output into DIR/NAME.out.
    fn spawn(&mut self, name: &'static str, args: &[&str]) {
        let out = std::fs::File::create(self.dir.join(format!("{name}.out"))).unwrap();
        let child = Command::new(slurm_tool(name))
            .args(args)
            .env("SLURM_CONF", &self.conf)
            .stdin(Stdio::null())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        self.daemons.push((name, child));
    }

    /// A client command (sbatch, squeue, ...) against this cluster.
    fn command(&self, tool: &str) -> Command {
        let mut c = Command::new(slurm_tool(tool));
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn client(&self, tool: &str, args: &[&str]) -> Output {
        self.command(tool).args(args).output().unwrap_or_else(|e| panic!("running {tool}: {e}"))
    }

    /// `scontrol -o show job ID` (one line of Key=Value fields).
    fn job(&self, id: &str) -> String {
        String::from_utf8_lossy(&self.client("scontrol", &["-o", "show", "job", id]).stdout).into_owned()
    }

    /// The daemons' logs and every job log in `work`, for a failure message.
    fn logs(&self) -> String {
        let mut s = String::new();
        let mut files: Vec<PathBuf> =
            ["munged.out", "slurmctld.out", "slurmctld.log", "slurmd.out", "slurmd.log"].iter().map(|f| self.dir.join(f)).collect();
        if let Ok(rd) = std::fs::read_dir(self.dir.join("work")) {
            let mut logs: Vec<PathBuf> = rd.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "log")).collect();
            logs.sort();
            files.extend(logs);
        }
        for f in files {
            s += &format!("==== {} ====\n{}\n", f.display(), tail(&f, 60));
        }
        s += &format!("==== squeue ====\n{}", String::from_utf8_lossy(&self.client("squeue", &["-a"]).stdout));
        s
    }
}

impl Drop for Slurm {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("Slurm logs:\n{}", self.logs());
        }
        if !self.jobs.is_empty() {
            let _ = self.command("scancel").args(&self.jobs).output();
            wait_for(30, || self.command("squeue").args(["-h"]).output().is_ok_and(|o| o.stdout.iter().all(u8::is_ascii_whitespace)));
        }
        // Daemons in reverse order: SIGTERM, then SIGKILL after 10 s.
        for (name, child) in self.daemons.iter_mut().rev() {
            let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
            if !wait_for(10, || child.try_wait().is_ok_and(|s| s.is_some())) {
                eprintln!("{name} ignored SIGTERM; killing it");
                let _ = child.kill();
                let _ = child.wait();
            }
        }
    }
}

/// The committed Slurm template, unmodified, on a single-node cluster that the test
/// brings up on this machine ([`Slurm`]): a two-task array through `sbatch --array=0-1`
/// (one demo job per task, through `batch --task $SLURM_ARRAY_TASK_ID`). Task 0 gets
/// what the template's `--signal=B:TERM@120` sends before a time limit, at once:
/// `scancel --signal=TERM --batch` while it iterates; the template passes SIGTERM on,
/// dstyle-vk checkpoints and exits 143, the template requeues the task and the rerun
/// resumes from the checkpoint to a finished folder. Behind `DSTYLE_FARM_TESTS=1` (it
/// needs root and Slurm + MUNGE installed: `apt-get install -y slurm-wlm munge`).
#[test]
#[ignore = "needs root and slurm-wlm + munge; DSTYLE_FARM_TESTS=1 and --ignored"]
fn slurm_template_runs_an_array_and_requeues_a_signalled_task() {
    if std::env::var("DSTYLE_FARM_TESTS").ok().as_deref() != Some("1") {
        eprintln!("skipped: set DSTYLE_FARM_TESTS=1");
        return;
    }
    let t0 = std::time::Instant::now();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let template = root.join("farm/slurm/dstyle-array.sbatch");
    let dir = tmp("slurm");
    let work = dir.join("work");
    std::fs::create_dir_all(&work).unwrap();
    let scene = scene().clone();
    let mut slurm = Slurm::start(&dir);
    eprintln!("Slurm up after {:.1} s", t0.elapsed().as_secs_f64());
    // Task 0 iterates long enough to be signalled in its iterations (JSON progress in its
    // log tells when); task 1 is the short demo job.
    const ITERS: u64 = 8;
    let manifest = work.join("manifest.json");
    let m = serde_json::json!({"model": "random", "jobs": [
        {"name": "t0", "demo": true, "scene": scene, "out": "out/t0",
         "options": ["--iters", ITERS.to_string(), "--size", "64", "--seed", "1", "--json-progress"]},
        {"name": "t1", "demo": true, "scene": scene, "out": "out/t1", "options": ["--iters", "2", "--size", "64", "--seed", "2"]}
    ]});
    std::fs::write(&manifest, serde_json::to_string(&m).unwrap()).unwrap();
    let o = slurm
        .command("sbatch")
        .args(["--parsable", "--array=0-1", p(&template), p(&manifest)])
        .current_dir(&work)
        .env("DSTYLE_VK", BIN)
        .env("DSTYLE_VALIDATION", "1")
        .output()
        .unwrap();
    assert!(o.status.success(), "sbatch failed: {}", String::from_utf8_lossy(&o.stderr));
    let array = String::from_utf8_lossy(&o.stdout).trim().split(';').next().unwrap().to_string();
    slurm.jobs.push(array.clone());
    let log0 = work.join(format!("dstyle-{array}_0.log"));
    let iterating = |path: &Path| {
        std::fs::read_to_string(path)
            .unwrap_or_default()
            .lines()
            .any(|l| serde_json::from_str::<serde_json::Value>(l).is_ok_and(|v| v["event"] == "iteration"))
    };
    let task0 = format!("{array}_0");
    let queued = |id: &str| {
        let o = slurm.client("squeue", &["-h", "-j", id]);
        !(o.status.success() && o.stdout.iter().all(u8::is_ascii_whitespace))
    };
    // Bounded: a cold lavapipe compiles the pipelines in the setup and the first iteration.
    assert!(wait_for(600, || iterating(&log0) || !queued(&task0)), "task 0 did not reach its first iteration in 10 minutes");
    assert!(iterating(&log0), "task 0 ended before its first iteration");
    let o = slurm.client("scancel", &["--signal=TERM", "--batch", &task0]);
    assert!(o.status.success(), "scancel --signal=TERM --batch: {}", String::from_utf8_lossy(&o.stderr));
    eprintln!("task 0 signalled after {:.1} s", t0.elapsed().as_secs_f64());
    assert!(wait_for(900, || !queued(&array)), "the array did not finish in 15 minutes");
    eprintln!("array done after {:.1} s", t0.elapsed().as_secs_f64());
    // Task 0 checkpointed on SIGTERM and exited 143 (the template then requeued it).
    let log = std::fs::read_to_string(&log0).unwrap();
    let events: Vec<serde_json::Value> = log.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let stopped = events.iter().find(|e| e["event"] == "stopped").unwrap_or_else(|| panic!("no stopped event in {}", log0.display()));
    assert_eq!(stopped["detail"]["signal"], 15);
    let at = stopped["detail"]["iteration"].as_u64().unwrap();
    assert!((1..ITERS).contains(&at), "stopped at {at} of {ITERS}: the signal came too late to test a resume");
    for (task, restarts) in [(0, 1), (1, 0)] {
        let info = slurm.job(&format!("{array}_{task}"));
        assert!(
            info.contains("JobState=COMPLETED") && info.contains(&format!("Restarts={restarts} ")) && info.contains("ExitCode=0:0"),
            "task {task}: {info}"
        );
    }
    for (job, iters, resumed) in [("t0", ITERS, Some(at)), ("t1", 2, None)] {
        let out = work.join("out").join(job);
        let rj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
        assert_eq!(rj["iterations"], iters, "{job}");
        assert_eq!(rj["resumed_from"].as_u64(), resumed, "{job}");
        assert!(out.join("point_cloud.ply").is_file() && out.join("contact_sheet.png").is_file(), "{job}");
        assert!(!out.join("checkpoint").exists() && !out.join("run.incomplete").exists(), "{job}");
    }
    eprintln!("Slurm test done in {:.1} s", t0.elapsed().as_secs_f64());
}
