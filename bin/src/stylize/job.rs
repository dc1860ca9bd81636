//! A whole stylisation as one library call: [`stylize`] does what `dstyle-vk run` does
//! (the CLI is a thin caller of it) — builds the [`Stylizer`], keeps two iterations in
//! flight, stops on a non-finite loss, checkpoints, resumes, traces, renders the
//! before/after views and writes the outputs and `run.json` — for a host that keeps
//! everything in memory:
//!
//! - the inputs are borrowed: a scene, its cameras, a style image and a model loaded
//!   once ([`Sd15`]) that several jobs share, one after another, on one device;
//! - progress goes to an [`Observer`] (any `FnMut(&Event)`): the setup phases, the
//!   start, every iteration, every checkpoint;
//! - a [`CancelToken`] stops the job: it is looked at between the setup phases and
//!   between iterations. A job cancelled during its iterations finishes the one in
//!   flight, checkpoints (into `out/checkpoint/` when there is an output folder, and
//!   always in memory: [`Stopped::state`], which [`JobConfig::resume`] takes back) and
//!   returns [`Outcome::Cancelled`]; cancelled during the setup, it returns at once;
//! - the results come back as values ([`Finished`]: the stylised scene, the loss
//!   history, the renders, the `run.json` record) and are also written to
//!   [`JobConfig::out`] when it is set (each file atomically, `run.json` last; a
//!   finished folder is recognised by [`finished`]).
//!
//! ```no_run
//! # use dstyle_vk::stylize::{job, StyleConfig};
//! # fn f(dev: &dstyle_vk::engine::Device, sd: &dstyle_vk::sd::Sd15, scene: &dstyle_vk::scene::GaussianScene,
//! #      cameras: &[dstyle_vk::scene::Camera], style: &dstyle_vk::sd::images::Rgb) -> dstyle_vk::sd::Result<()> {
//! let inputs = job::JobInputs { sd, scene, cameras, style, content_photos: None };
//! let mut config = job::JobConfig::new(StyleConfig::defaults(512, 4, (0..16).collect()));
//! let cancel = config.cancel.clone(); // cancel.cancel() from another thread stops the job
//! let outcome = job::stylize(dev, &inputs, &config, &mut |e: &job::Event<'_>| {
//!     if let job::Event::Iteration(p) = e {
//!         println!("{}/{}: loss {}", p.iteration, p.total, p.row.loss);
//!     }
//! })?;
//! match outcome {
//!     job::Outcome::Finished(f) => println!("{} Gaussians restyled", f.scene.len()),
//!     job::Outcome::Cancelled(s) | job::Outcome::Paused(s) => config.resume = s.state,
//! }
//! # Ok(()) }
//! ```
use super::stages::profile_split;
use super::trace::write_trace;
use super::{checkpoint, history_columns, ContentMode, HistoryRow, StyleConfig, StyleInputs, Stylizer};
use crate::io::run_folder::RunFolder;
use crate::io::IoError;
use crate::render::{file_stem, render_all, to_rgb8, write_png, RenderedView};
use crate::report::{write_before_after_sheet, write_loss_csv, write_loss_png, LossRow};
use crate::scene::{write_cameras_json, Camera, GaussianScene, SceneError};
use crate::sd::images::Rgb;
use crate::sd::{Result, Sd15, SdError};
use dstyle_engine::Device;
use dstyle_kernels::render::splat::SplatConfig;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// Asks a running job to stop. Clones share one flag; any thread (or a signal handler
/// through [`CancelToken::flag`]) may set it. The flag holds a reason, 0 meaning "not
/// cancelled" (the CLI stores the signal number).
#[derive(Debug, Clone, Default)]
pub struct CancelToken(Arc<AtomicUsize>);

impl CancelToken {
    /// A token nobody has cancelled yet.
    pub fn new() -> CancelToken {
        CancelToken::default()
    }
    /// Cancels with reason 1.
    pub fn cancel(&self) {
        self.cancel_with(1);
    }
    /// Cancels with a reason (0 counts as 1); the first reason stays.
    pub fn cancel_with(&self, reason: usize) {
        let _ = self.0.compare_exchange(0, reason.max(1), Ordering::SeqCst, Ordering::SeqCst);
    }
    /// Whether it was cancelled.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::SeqCst) != 0
    }
    /// The reason it was cancelled with, if it was.
    pub fn reason(&self) -> Option<usize> {
        Some(self.0.load(Ordering::SeqCst)).filter(|&r| r != 0)
    }
    /// The shared flag itself, for code that can only store into an atomic (a signal
    /// handler: `signal_hook::flag::register_usize(SIGTERM, token.flag(), 15)`).
    pub fn flag(&self) -> Arc<AtomicUsize> {
        self.0.clone()
    }
}

/// What a job works on, borrowed from the host.
#[derive(Clone, Copy)]
pub struct JobInputs<'a> {
    /// The frozen model (loaded once, shared by jobs on its device).
    pub sd: &'a Sd15,
    /// The scene as loaded (original colours).
    pub scene: &'a GaussianScene,
    /// Every camera, at the render size (one size for all:
    /// [`super::uniform_render_size`]).
    pub cameras: &'a [Camera],
    /// The style image.
    pub style: &'a Rgb,
    /// Content photos, one per camera (None: renders of the original scene).
    pub content_photos: Option<&'a [Rgb]>,
}

/// How a job runs besides what it computes ([`JobConfig::style`]).
#[derive(Debug, Clone)]
pub struct JobConfig {
    /// What is computed (stored in checkpoints and `run.json`).
    pub style: StyleConfig,
    /// Where outputs and checkpoints are written; None: nothing is written, everything
    /// comes back in the [`Outcome`].
    pub out: Option<PathBuf>,
    /// Checkpoint every this many iterations (0: only when cancelled or paused), and
    /// once more before the outputs are written (unless 0 without
    /// [`JobConfig::checkpoint_dir`]), so a failed output write loses no iteration.
    /// Without [`JobConfig::out`] checkpoints are only taken in memory when stopping.
    pub checkpoint_every: usize,
    /// The checkpoint folder (None: `out/checkpoint/`); another disk than the outputs'
    /// keeps the state when the output disk fills.
    pub checkpoint_dir: Option<PathBuf>,
    /// Continue from this state (a [`checkpoint::load`]ed one, or a [`Stopped::state`]).
    pub resume: Option<checkpoint::State>,
    /// Write per-iteration safetensors traces into this folder.
    pub trace: Option<PathBuf>,
    /// Iterations traced (the first ones).
    pub trace_iters: usize,
    /// Stop after this many iterations of this call ([`Outcome::Paused`]).
    pub stop_after: Option<usize>,
    /// Render every camera before and after (the renders, the contact sheet and the
    /// consistency metrics); off, only the scene and the loss history are produced.
    pub renders: bool,
    /// Stops the job ([`Outcome::Cancelled`]). Clones of a `JobConfig` share it: give
    /// each job its own ([`CancelToken::new`]) unless one cancel should stop them all.
    pub cancel: CancelToken,
    /// What `run.json` and the checkpoint record as the inputs (the CLI: paths and flags).
    pub inputs: serde_json::Value,
    /// What `run.json` records as the model.
    pub model: String,
    /// What `run.json` records as the command line (empty for a library host).
    pub command: Vec<String>,
    /// When the job started, for `run.json`'s total time (the CLI: before reading inputs).
    pub started: Instant,
}

impl JobConfig {
    /// A job computing `style`, writing nothing, checkpointing every 100 iterations
    /// (when given an output folder), with renders.
    pub fn new(style: StyleConfig) -> JobConfig {
        JobConfig {
            style,
            out: None,
            checkpoint_every: 100,
            checkpoint_dir: None,
            resume: None,
            trace: None,
            trace_iters: 3,
            stop_after: None,
            renders: true,
            cancel: CancelToken::new(),
            inputs: serde_json::Value::Null,
            model: String::new(),
            command: vec![],
            started: Instant::now(),
        }
    }
}

/// The start of the iterations (after the setup).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Started {
    /// The device's name.
    pub device: String,
    /// Cameras.
    pub cameras: usize,
    /// Gaussians.
    pub gaussians: usize,
    /// Working size.
    pub size: usize,
    /// Views per iteration.
    pub views: usize,
    /// Iterations of the whole run.
    pub iterations: usize,
    /// Iterations already done (resumed).
    pub from: usize,
    /// Where the content targets come from.
    pub content_targets: ContentMode,
    /// Bytes of the content cache.
    pub content_cache_bytes: u64,
    /// Peak device memory of the iteration.
    pub peak_device_bytes: u64,
    /// Seconds of setup.
    pub setup_s: f64,
}

/// One finished iteration.
#[derive(Debug, Clone)]
pub struct Iteration {
    /// Iterations done (1-based: the iteration just finished).
    pub iteration: usize,
    /// Iterations of the whole run.
    pub total: usize,
    /// Its history row (loss terms, the guard).
    pub row: HistoryRow,
    /// Iterations per second in this call.
    pub it_per_s: f64,
    /// Estimated seconds left.
    pub eta_s: f64,
}

/// What an [`Observer`] hears, in order: setup phases, `Started`, iterations (with
/// checkpoints between them), `Outputs` phases.
#[derive(Debug)]
pub enum Event<'a> {
    /// A setup phase's progress (`style`, `content`, `record`).
    Setup {
        /// The phase.
        phase: &'a str,
        /// Units done.
        done: usize,
        /// Units in the phase.
        total: usize,
    },
    /// The iterations start.
    Started(&'a Started),
    /// An iteration finished.
    Iteration(&'a Iteration),
    /// A checkpoint of `iteration` iterations was written into `folder`.
    Checkpoint {
        /// Iterations done.
        iteration: usize,
        /// The checkpoint folder.
        folder: &'a Path,
    },
    /// The outputs are being made (`renders`, `files`).
    Outputs {
        /// The phase.
        phase: &'a str,
    },
}

/// Receives a job's [`Event`]s on the thread that runs the job.
pub trait Observer {
    /// One event.
    fn event(&mut self, e: &Event<'_>);
}

impl<F: FnMut(&Event<'_>)> Observer for F {
    fn event(&mut self, e: &Event<'_>) {
        self(e)
    }
}

/// An observer that ignores everything.
impl Observer for () {
    fn event(&mut self, _: &Event<'_>) {}
}

/// A finished job's results.
#[derive(Debug)]
pub struct Finished {
    /// The stylised scene (the input's geometry, optimised colours).
    pub scene: GaussianScene,
    /// The loss history, one row per iteration of the whole run.
    pub history: Vec<LossRow>,
    /// Renders of the original scene, one per camera (empty without [`JobConfig::renders`]).
    pub before: Vec<RenderedView>,
    /// Renders of the stylised scene.
    pub after: Vec<RenderedView>,
    /// What `run.json` holds.
    pub record: serde_json::Value,
}

/// A job that stopped before its last iteration.
#[derive(Debug)]
pub struct Stopped {
    /// Iterations done.
    pub iteration: usize,
    /// The optimisation state to resume from (None: cancelled in the setup of a fresh
    /// run, nothing to resume).
    pub state: Option<checkpoint::State>,
    /// The checkpoint folder this call wrote, if any.
    pub checkpoint: Option<PathBuf>,
    /// The token's reason (0 when paused).
    pub reason: usize,
}

/// How a job ended (errors are the `Err` of [`stylize`]).
#[derive(Debug)]
pub enum Outcome {
    /// Every iteration ran; outputs made (and written when there is an output folder).
    Finished(Box<Finished>),
    /// The [`CancelToken`] stopped it (after a checkpoint when iterations had started).
    Cancelled(Stopped),
    /// [`JobConfig::stop_after`] iterations ran (after a checkpoint).
    Paused(Stopped),
}

/// The completion marker of an output folder: `run.json`, written last and atomically
/// by a finished job (a checkpoint's own `run.json` lives in `checkpoint/`).
pub fn completion_marker(out: &Path) -> PathBuf {
    out.join("run.json")
}

/// Whether `out` holds a finished run (its completion marker is a `run.json` with the
/// iterations it was asked for, no `run.incomplete`, every output as `run.json` records:
/// [`crate::io::run_folder::status`]). What `--resume auto` and `batch` skip.
pub fn finished(out: &Path) -> bool {
    use crate::io::run_folder::{status, Status};
    if matches!(status(out), Status::Unfinished | Status::Damaged(_)) {
        return false;
    }
    let Ok(text) = std::fs::read_to_string(completion_marker(out)) else { return false };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else { return false };
    matches!((v["iterations"].as_u64(), v["config"]["iters"].as_u64()), (Some(a), Some(b)) if a == b && a > 0)
}

/// Where a run writing into an output folder stands (`--resume auto`, `batch`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResumePoint {
    /// The folder holds a finished run ([`finished`]): nothing to do.
    Finished,
    /// The folder holds a checkpoint: resume from it.
    Checkpoint,
    /// Neither: start fresh.
    Fresh,
}

/// Where the run writing into `out` stands.
pub fn resume_point(out: &Path) -> ResumePoint {
    if finished(out) {
        ResumePoint::Finished
    } else if checkpoint::folder(out).join("state.safetensors").is_file() {
        ResumePoint::Checkpoint
    } else {
        ResumePoint::Fresh
    }
}

/// An output write's failure as [`SdError::Output`] (exit 5 in the CLI).
fn written(e: SceneError) -> SdError {
    match e {
        SceneError::Write(w) => SdError::Write(w),
        SceneError::Io { file, source } => SdError::Output(IoError::new(&file, source)),
        SceneError::Bad { file, problem } => SdError::Output(IoError::new(&file, problem)),
    }
}

/// A checkpoint's or trace's write failure as [`SdError::Output`].
fn written_sd(e: SdError) -> SdError {
    match e {
        SdError::Io(e) => SdError::Output(e),
        e => e,
    }
}

/// What a job writes into its output folder (run.json, the completion marker, last).
const OUTPUTS: &[&str] =
    &["point_cloud.ply", "cameras.json", "renders/before", "renders/after", "contact_sheet.png", "loss.csv", "loss.png"];

/// Runs one stylisation job on `dev` (the device `inputs.sd` was loaded on). See the
/// module documentation.
pub fn stylize(dev: &Device, inputs: &JobInputs<'_>, config: &JobConfig, observer: &mut dyn Observer) -> Result<Outcome> {
    let cfg = &config.style;
    let cancel = &config.cancel;
    let setup_cancelled = |iteration: usize| {
        Outcome::Cancelled(Stopped { iteration, state: config.resume.clone(), checkpoint: None, reason: cancel.reason().unwrap_or(1) })
    };
    let from = config.resume.as_ref().map_or(0, |s| s.iteration as usize);
    if cancel.is_cancelled() {
        return Ok(setup_cancelled(from));
    }
    let t_setup = Instant::now();
    let built = Stylizer::build(
        dev,
        &StyleInputs {
            sd: inputs.sd,
            scene: inputs.scene,
            cameras: inputs.cameras,
            style: inputs.style,
            content_photos: inputs.content_photos,
            probe_views: None,
            keep_geometry: config.trace.is_some(),
        },
        cfg,
        &mut |phase, done, total| {
            observer.event(&Event::Setup { phase, done, total });
            if cancel.is_cancelled() {
                return Err(SdError::Cancelled);
            }
            Ok(())
        },
    );
    let st = match built {
        Ok(st) => st,
        Err(SdError::Cancelled) => return Ok(setup_cancelled(from)),
        Err(e) => return Err(e),
    };
    let setup_s = t_setup.elapsed().as_secs_f64();
    let mem = st.exec().memory();
    // Nothing is written before every input was read and the iteration was built; the
    // folder is marked unfinished until run.json is written last, and a job that fails
    // removes the outputs it wrote (see crate::io::run_folder).
    let folder = match &config.out {
        Some(out) => Some(RunFolder::begin(out, OUTPUTS)?),
        None => None,
    };
    let ck_dir = config.checkpoint_dir.clone().or_else(|| config.out.as_ref().map(|o| checkpoint::folder(o)));
    let mut start = 0usize;
    if let Some(state) = &config.resume {
        start = state.iteration as usize;
        st.restore(state)?;
    }
    let total = cfg.iters;
    observer.event(&Event::Started(&Started {
        device: dev.info().name.clone(),
        cameras: inputs.cameras.len(),
        gaussians: inputs.scene.len(),
        size: cfg.size,
        views: cfg.views,
        iterations: total,
        from: start,
        content_targets: st.content_mode,
        content_cache_bytes: st.content_cache_bytes,
        peak_device_bytes: mem.peak_bytes(),
        setup_s,
    }));

    // A checkpoint: into the output folder when there is one.
    let save = |observer: &mut dyn Observer, st: &Stylizer, iteration: usize| -> Result<Option<PathBuf>> {
        let Some(folder) = &ck_dir else { return Ok(None) };
        checkpoint::save_in(folder, st, &config.inputs).map_err(written_sd)?;
        observer.event(&Event::Checkpoint { iteration, folder });
        Ok(Some(folder.clone()))
    };

    let end = config.stop_after.map_or(total, |k| (start + k).min(total));
    let t_loop = Instant::now();
    let mut inflight: VecDeque<(usize, u64)> = VecDeque::new();
    let mut next = start;
    let mut done = start;
    let mut cancelled = false;
    let mut saved: Option<Option<PathBuf>> = None;
    let tracing = |it: usize| config.trace.is_some() && it < config.trace_iters;
    while done < end {
        // Keep two iterations queued (one when tracing, which reads each iteration's state).
        while next < end && inflight.len() < if tracing(next) { 1 } else { 2 } && !cancel.is_cancelled() {
            inflight.push_back((next, st.submit()?));
            next += 1;
        }
        let Some((it, v)) = inflight.pop_front() else { break };
        st.wait(v)?;
        done = it + 1;
        if tracing(it) {
            write_trace(config.trace.as_ref().expect("tracing"), it, &st).map_err(written_sd)?;
        }
        let row = st.history_row(it)?;
        if !row.loss.is_finite() {
            return Err(SdError::NonFinite(format!(
                "iteration {it}: the loss is {} (not finite); stopping before the scene is corrupted",
                row.loss
            )));
        }
        let el = t_loop.elapsed().as_secs_f64();
        let its = (done - start) as f64 / el.max(1e-9);
        observer.event(&Event::Iteration(&Iteration {
            iteration: done,
            total,
            row,
            it_per_s: its,
            eta_s: (total - done) as f64 / its.max(1e-9),
        }));
        let periodic = config.checkpoint_every > 0 && done % config.checkpoint_every == 0 && done < total;
        let stop = cancel.is_cancelled();
        if stop || periodic {
            for (_, v) in inflight.drain(..) {
                st.wait(v)?;
                done += 1;
            }
            next = done;
            let folder = save(observer, &st, done)?;
            if stop {
                cancelled = true;
                saved = Some(folder);
                break;
            }
        }
    }
    for (_, v) in inflight.drain(..) {
        st.wait(v)?;
    }
    let done = st.step.download_u32(dev)?[0] as usize;
    let loop_s = t_loop.elapsed().as_secs_f64();
    // A cancel before the loop submitted anything (from the `Started` event) ends it at
    // once, with nothing saved yet: still a cancel, not a pause.
    let cancelled = cancelled || (done < total && cancel.is_cancelled());
    if cancelled || done < total {
        let checkpoint = match saved {
            Some(folder) => folder,
            None => save(observer, &st, done)?,
        };
        let stopped = Stopped { iteration: done, state: Some(st.state()?), checkpoint, reason: cancel.reason().unwrap_or(0) };
        return Ok(if cancelled { Outcome::Cancelled(stopped) } else { Outcome::Paused(stopped) });
    }

    // Outputs. The final state is checkpointed first, so a failed output write (a full
    // disk) loses no iteration: a resumed job writes the outputs again.
    if (config.checkpoint_every > 0 || config.checkpoint_dir.is_some()) && done > start {
        save(observer, &st, done)?;
    }
    let nl = cfg.layers.len();
    let hist = st.history_raw()?;
    let cols = history_columns(nl);
    let per_it = loop_s / (done - start).max(1) as f64;
    let rows: Vec<LossRow> = (0..done)
        .map(|i| {
            let h = HistoryRow::parse(&hist[i * cols..(i + 1) * cols], nl);
            LossRow {
                iteration: i as u64 + 1,
                loss: h.loss as f64,
                loss_style: h.style as f64,
                loss_content: h.content as f64,
                seconds: per_it * (i + 1) as f64,
            }
        })
        .collect();
    let guard_fired: Vec<usize> = (0..done).filter(|&i| hist[i * cols + 2 + 2 * nl] < 1.0).map(|i| i + 1).collect();
    let mut styl = inputs.scene.clone();
    styl.sh = st.scene.sh.download_f32(dev)?;
    if let Some(i) = styl.sh.iter().position(|v| !v.is_finite()) {
        return Err(SdError::NonFinite(format!("the optimised colours hold a non-finite value (coefficient {i}); nothing written")));
    }
    // A resumed job whose checkpoint was already final replayed nothing: no timestamps.
    let profile_split = if done > start { profile_split(st.exec())? } else { vec![] };
    let (recordings, barriers, nodes) = (st.exec().recordings(), st.exec().barrier_count(), st.exec().node_names().len());
    let (content_mode, content_cache_bytes) = (st.content_mode, st.content_cache_bytes);
    drop(st);
    let (before, after) = if config.renders {
        observer.event(&Event::Outputs { phase: "renders" });
        let rcfg =
            SplatConfig { slots: cfg.views, background: if cfg.white_background { [1.0; 3] } else { [0.0; 3] }, ..SplatConfig::new(1, 1) };
        (render_all(dev, inputs.scene, inputs.cameras, &rcfg, |_| {})?, render_all(dev, &styl, inputs.cameras, &rcfg, |_| {})?)
    } else {
        (vec![], vec![])
    };
    let consistency = |views: &[RenderedView]| (!views.is_empty()).then(|| crate::eval::consistency(views, inputs.cameras).ok()).flatten();
    let mut outputs = vec!["point_cloud.ply", "cameras.json"];
    if config.renders {
        outputs.extend(["renders/before", "renders/after", "contact_sheet.png"]);
    }
    outputs.extend(["loss.csv", "loss.png", "run.json"]);
    let cam0 = &inputs.cameras[0];
    let record = serde_json::json!({
        "dstyle_vk_version": env!("CARGO_PKG_VERSION"),
        "command": config.command,
        "inputs": config.inputs,
        "model": config.model,
        "config": cfg,
        "device": {"name": dev.info().name, "driver": dev.info().driver, "kernels": dev.kernel_tier().to_string(), "precision": cfg.precision.name()},
        "scene": {"gaussians": inputs.scene.len(), "sh_degree": inputs.scene.sh_degree, "cameras": inputs.cameras.len(), "render_size": [cam0.width, cam0.height]},
        "content_targets": {"mode": content_mode, "cache_bytes": content_cache_bytes},
        "memory": {"peak_device_bytes": mem.peak_bytes(), "persistent_bytes": mem.persistent_bytes, "arena_bytes": mem.arena_bytes, "transient_bytes": mem.transient_bytes},
        "timings": {"setup_s": setup_s, "loop_s": loop_s, "per_iteration_s": per_it, "total_s": config.started.elapsed().as_secs_f64(),
            "iteration_stage_ms": profile_split.iter().map(|(k, v)| serde_json::json!({"stage": k, "ms": v})).collect::<Vec<_>>()},
        "graph": {"nodes": nodes, "barriers": barriers, "command_buffer_recordings": recordings, "replays": done - start},
        "resumed_from": config.resume.as_ref().map(|s| s.iteration as usize),
        "iterations": done,
        "final_loss": rows.last().map(|r| r.loss),
        "first_loss": rows.first().map(|r| r.loss),
        "brightness_guard_fired_at": guard_fired,
        "consistency": {"before": consistency(&before), "after": consistency(&after)},
        "outputs": outputs,
    });
    if let Some(folder) = folder {
        observer.event(&Event::Outputs { phase: "files" });
        write_outputs(folder, inputs.cameras, &styl, &before, &after, &rows, &record)?;
        if let Some(ck) = &ck_dir {
            let _ = std::fs::remove_file(ck.join("state.safetensors"));
            let _ = std::fs::remove_dir(ck);
        }
    }
    Ok(Outcome::Finished(Box::new(Finished { scene: styl, history: rows, before, after, record })))
}

/// Writes a finished job's files into `out`, `run.json` (the completion marker) last,
/// then removes the checkpoint.
fn write_outputs(
    folder: RunFolder,
    cameras: &[Camera],
    scene: &GaussianScene,
    before: &[RenderedView],
    after: &[RenderedView],
    rows: &[LossRow],
    record: &serde_json::Value,
) -> Result<()> {
    let out = folder.dir().to_path_buf();
    scene.write_ply(&out.join("point_cloud.ply")).map_err(written)?;
    // The cameras next to it: the output folder is a scene other tools (and `eval`) open.
    write_cameras_json(&out.join("cameras.json"), cameras).map_err(written)?;
    if !before.is_empty() {
        let save_views = |dir: &Path, views: &[RenderedView]| -> Result<()> {
            crate::io::create_dir(dir)?;
            for (c, v) in cameras.iter().zip(views) {
                write_png(&dir.join(format!("{}.png", file_stem(&c.img_name))), v.width, v.height, &to_rgb8(v)).map_err(written)?;
            }
            Ok(())
        };
        save_views(&out.join("renders/before"), before)?;
        save_views(&out.join("renders/after"), after)?;
        let labels: Vec<&str> = cameras.iter().map(|c| c.img_name.as_str()).collect();
        write_before_after_sheet(&out.join("contact_sheet.png"), before, after, &labels).map_err(written)?;
    }
    write_loss_csv(&out.join("loss.csv"), rows).map_err(written)?;
    write_loss_png(&out.join("loss.png"), rows, 800, 480).map_err(written)?;
    folder.finish(record.clone())?;
    Ok(())
}
