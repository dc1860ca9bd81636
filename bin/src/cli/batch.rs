//! `dstyle-vk batch MANIFEST`: many stylisation jobs on one device, the model loaded once
//! (and the pipelines compiled once), each job in its own output folder with `run
//! --resume auto` semantics: a finished job is skipped, a checkpointed one resumed.
//!
//! The manifest is JSON (relative paths are relative to the manifest's folder):
//!
//! ```json
//! {
//!   "model": "random",
//!   "model_seed": 0,
//!   "jobs": [
//!     {"name": "garden-ukiyoe", "scene": "scenes/garden", "style": "styles/ukiyoe.png", "out": "out/garden-ukiyoe",
//!      "options": ["--iters", "300", "--size", "384"]},
//!     {"name": "demo", "demo": true, "out": "out/demo", "options": ["--iters", "2", "--size", "64"]}
//!   ]
//! }
//! ```
//!
//! `model` (optional, a path or `random`) is shared by every job (default: the model
//! `run` would find); `model_seed` seeds the random model. Per job: `out` (required),
//! `name` (default `job-N`), `scene`, `style`, `cameras`, `content_images`, `demo`, and
//! `options`: any further `dstyle-vk run` options.
use super::run::{self, ProgressMode, RunArgs};
use super::Global;
use anyhow::{bail, Context};
use clap::Parser;
use dstyle_vk::sd::SdError;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Options of `batch`.
#[derive(Debug, Clone, clap::Args)]
pub struct BatchArgs {
    /// The manifest (JSON; see `dstyle-vk batch --help` and the README).
    pub manifest: PathBuf,
    /// Run only the job with this index (0-based; e.g. a Slurm array's SLURM_ARRAY_TASK_ID).
    #[arg(long)]
    pub task: Option<usize>,
    /// Print the number of jobs in the manifest and exit (to size a job array).
    #[arg(long)]
    pub count: bool,
    /// Also write the summary as JSON into this file.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// One JSON line per progress update on stdout (`--progress json`).
    #[arg(long)]
    pub json_progress: bool,
    /// Progress output of each job: auto, json or openjd.
    #[arg(long, value_enum, default_value_t = ProgressMode::Auto)]
    pub progress: ProgressMode,
}

impl BatchArgs {
    /// The progress mode.
    pub fn mode(&self) -> ProgressMode {
        ProgressMode::of(self.json_progress, self.progress)
    }
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Manifest {
    #[serde(default)]
    model: Option<String>,
    #[serde(default)]
    model_seed: u64,
    jobs: Vec<Entry>,
}

#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Entry {
    #[serde(default)]
    name: Option<String>,
    out: PathBuf,
    #[serde(default)]
    scene: Option<PathBuf>,
    #[serde(default)]
    style: Option<PathBuf>,
    #[serde(default)]
    cameras: Option<PathBuf>,
    #[serde(default)]
    content_images: Option<PathBuf>,
    #[serde(default)]
    demo: bool,
    #[serde(default)]
    options: Vec<String>,
}

/// `run`'s options alone, to parse a manifest entry with them.
#[derive(Debug, Parser)]
#[command(name = "dstyle-vk run", no_binary_name = true)]
struct RunOnly {
    #[command(flatten)]
    run: RunArgs,
}

fn bad(file: &Path, reason: impl Into<String>) -> anyhow::Error {
    SdError::Config { file: file.to_path_buf(), reason: reason.into() }.into()
}

/// Reads the manifest; every job's options are checked before any work.
fn read_manifest(path: &Path, mode: ProgressMode) -> anyhow::Result<(Manifest, Vec<(String, RunArgs)>)> {
    let text = std::fs::read_to_string(path).map_err(|e| bad(path, format!("cannot read the manifest: {e}")))?;
    let m: Manifest = serde_json::from_str(&text).map_err(|e| bad(path, format!("not a batch manifest: {e}")))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let at = |p: &Path| if p.is_absolute() { p.to_path_buf() } else { base.join(p) };
    let mut jobs = vec![];
    for (i, e) in m.jobs.iter().enumerate() {
        let name = e.name.clone().unwrap_or_else(|| format!("job-{i}"));
        let mut args: Vec<String> = vec!["--out".into(), at(&e.out).display().to_string(), "--resume".into(), "auto".into()];
        for (flag, v) in [("--scene", &e.scene), ("--style", &e.style), ("--cameras", &e.cameras), ("--content-images", &e.content_images)]
        {
            if let Some(v) = v {
                args.extend([flag.to_string(), at(v).display().to_string()]);
            }
        }
        if let Some(model) = &m.model {
            let model =
                if model == dstyle_vk::sd::locate::RANDOM_MODEL { model.clone() } else { at(Path::new(model)).display().to_string() };
            args.extend(["--model".into(), model]);
        }
        if e.demo {
            args.push("--demo".into());
        }
        for forbidden in ["--out", "--resume", "--model", "--scene", "--style", "--cameras", "--content-images", "--demo"] {
            if e.options.iter().any(|o| o == forbidden || o.starts_with(&format!("{forbidden}="))) {
                bail!(bad(path, format!("job {i} ('{name}'): {forbidden} belongs in the job's fields, not in its options")));
            }
        }
        args.extend(e.options.iter().cloned());
        let mut a = RunOnly::try_parse_from(&args).map_err(|err| bad(path, format!("job {i} ('{name}'): {}", err.render())))?.run;
        if a.mode() == ProgressMode::Auto {
            a.progress = mode;
            a.json_progress = mode == ProgressMode::Json;
        }
        jobs.push((name, a));
    }
    if jobs.is_empty() {
        bail!(bad(path, "the manifest lists no jobs"));
    }
    let mut outs: Vec<&Path> = jobs.iter().map(|(_, a)| a.out.as_path()).collect();
    outs.sort();
    if let Some(w) = outs.windows(2).find(|w| w[0] == w[1]) {
        bail!(bad(path, format!("two jobs write into {}", w[0].display())));
    }
    Ok((m, jobs))
}

/// One row of the summary.
#[derive(Debug, serde::Serialize)]
struct Row {
    index: usize,
    name: String,
    out: PathBuf,
    /// finished, skipped (already finished), stopped, failed or cancelled.
    status: &'static str,
    iterations: Option<usize>,
    final_loss: Option<f64>,
    seconds: f64,
    exit_code: u8,
    error: Option<String>,
}

pub fn batch(g: &Global, b: &BatchArgs) -> anyhow::Result<()> {
    let (m, jobs) = read_manifest(&b.manifest, b.mode())?;
    if b.count {
        println!("{}", jobs.len());
        return Ok(());
    }
    let selected: Vec<usize> = match b.task {
        Some(t) if t >= jobs.len() => {
            bail!(bad(&b.manifest, format!("--task {t}: the manifest has {} jobs (0..{})", jobs.len(), jobs.len())))
        }
        Some(t) => vec![t],
        None => (0..jobs.len()).collect(),
    };
    let cancel = run::signal_token()?;
    let t0 = Instant::now();
    // The device and the model, once for every job (opened at the first job that needs them).
    let mut shared: Option<(dstyle_vk::engine::Device, dstyle_vk::sd::Sd15, dstyle_vk::stylize::Precision)> = None;
    let mut rows: Vec<Row> = vec![];
    let mut stop_code = None;
    for &i in &selected {
        let (name, a) = &jobs[i];
        let t = Instant::now();
        let say = |what: &str| match b.mode() {
            ProgressMode::Json => println!("{}", serde_json::json!({"event": "job", "index": i, "name": name, "status": what})),
            ProgressMode::Openjd => println!("openjd_status: job {i} ({name}): {what}"),
            ProgressMode::Auto => eprintln!("== job {i} ({name}): {what}"),
        };
        say("start");
        let res = (|| -> anyhow::Result<Option<run::Ended>> {
            let Some(mut p) = run::prepare(a)? else { return Ok(None) };
            if shared.is_none() {
                let dev = g.open_device()?;
                run::settle_precision(&dev, &mut p, a)?;
                let sd = if p.model().is_none() {
                    dstyle_vk::stylize::demo::demo_model_as(&dev, m.model_seed, p.precision().dtype())?
                } else {
                    run::load_model(&dev, &p, b.mode())?
                };
                shared = Some((dev, sd, p.precision()));
            }
            let (dev, sd, precision) = shared.as_ref().expect("opened above");
            run::settle_precision(dev, &mut p, a)?;
            if p.precision() != *precision {
                bail!(bad(
                    &b.manifest,
                    format!(
                        "job {i} ('{name}') runs at {} precision, the batch's shared model at {precision}: one precision per batch",
                        p.precision()
                    )
                ));
            }
            Ok(Some(run::execute(dev, sd, p, a, &cancel)?))
        })();
        let mut row = Row {
            index: i,
            name: name.clone(),
            out: a.out.clone(),
            status: "finished",
            iterations: None,
            final_loss: None,
            seconds: t.elapsed().as_secs_f64(),
            exit_code: 0,
            error: None,
        };
        match res {
            Ok(None) => row.status = "skipped",
            Ok(Some(e)) => {
                row.status = if e.finished { "finished" } else { "stopped" };
                row.iterations = Some(e.iterations);
                row.final_loss = e.final_loss;
            }
            Err(e) => {
                row.exit_code = super::exit_code(&e);
                if e.downcast_ref::<super::Exit>().is_some() {
                    row.status = "cancelled";
                    stop_code = Some(row.exit_code);
                } else {
                    row.status = "failed";
                    let msg = super::error_line(&e);
                    eprintln!("error: job {i} ({name}): {msg}");
                    row.error = Some(msg);
                }
            }
        }
        say(row.status);
        rows.push(row);
        if stop_code.is_some() {
            break;
        }
    }
    // The summary: a table on stderr, JSON on stdout (and into --summary).
    eprintln!("{:<4} {:<24} {:<10} {:>6} {:>12} {:>9}  out", "#", "job", "status", "iters", "final loss", "seconds");
    for r in &rows {
        eprintln!(
            "{:<4} {:<24} {:<10} {:>6} {:>12} {:>9.1}  {}",
            r.index,
            r.name,
            r.status,
            r.iterations.map_or("-".into(), |v| v.to_string()),
            r.final_loss.map_or("-".into(), |v| format!("{v:.5}")),
            r.seconds,
            r.out.display()
        );
    }
    let failed = rows.iter().filter(|r| r.status == "failed").count();
    let summary = serde_json::json!({"manifest": b.manifest, "jobs": rows, "failed": failed, "seconds": t0.elapsed().as_secs_f64()});
    match b.mode() {
        ProgressMode::Json => println!("{}", serde_json::json!({"event": "batch", "detail": summary})),
        _ => println!("{}", serde_json::to_string(&summary)?),
    }
    if let Some(path) = &b.summary {
        dstyle_vk::scene::write_atomic(path, serde_json::to_string_pretty(&summary)?.as_bytes())
            .map_err(|e| SdError::Output(dstyle_vk::io::IoError::new(path, e)))
            .with_context(|| "writing the batch summary")?;
    }
    if let Some(code) = stop_code {
        return Err(super::Exit(code).into());
    }
    if failed > 0 {
        // The first failure's code (4 when it was a device fault: the array task may be retried).
        let code = rows.iter().find(|r| r.status == "failed").map_or(1, |r| r.exit_code);
        return Err(super::Exit(code).into());
    }
    Ok(())
}
