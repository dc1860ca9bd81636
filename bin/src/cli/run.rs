//! `dstyle-vk run`: the whole DiffStyle3D optimisation (docs/method.md §3–§7), a thin
//! caller of the library job [`dstyle_vk::stylize::job::stylize`] (one recorded command
//! buffer per iteration, replayed, two in flight): this file reads the inputs named on
//! the command line, loads the model, and shows the job's progress.
use super::Global;
use anyhow::{bail, Context};
use dstyle_vk::scene::{Camera, GaussianScene};
use dstyle_vk::sd::images::{load_rgb, Rgb};
use dstyle_vk::sd::{Sd15, SdError};
use dstyle_vk::stylize::job::{self, CancelToken, Event, JobConfig, JobInputs, Observer, Outcome};
use dstyle_vk::stylize::{checkpoint, content_photos, uniform_render_size, HistoryRow, Precision, StyleConfig, ViewOrder};
use std::path::PathBuf;
use std::time::Instant;

/// Options of `run` (defaults: docs/method.md; `--demo` changes the size/iteration defaults).
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The scene: a 3DGS PLY, or a 3DGS output folder (highest iteration + cameras.json).
    #[arg(long)]
    pub scene: Option<PathBuf>,
    /// Cameras: a cameras.json or a COLMAP sparse model folder (default: the scene folder's cameras.json).
    #[arg(long)]
    pub cameras: Option<PathBuf>,
    /// Content photos (e.g. COLMAP images/), matched to cameras by image name; default: renders of the original scene.
    #[arg(long)]
    pub content_images: Option<PathBuf>,
    /// The style image (PNG / JPEG / EXR).
    #[arg(long)]
    pub style: Option<PathBuf>,
    /// Stable Diffusion 1.5: a diffusers folder or a single-file checkpoint (default: the Hugging Face cache); `random`: the bundled small random-weight model, never searching for weights.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// The bundled procedural scene and style (and a small random model when no SD1.5 weights are found).
    #[arg(long)]
    pub demo: bool,
    /// Iterations (600; demo 40).
    #[arg(long)]
    pub iters: Option<usize>,
    /// Views per iteration N.
    #[arg(long, default_value_t = 4)]
    pub views: usize,
    /// Which views each iteration takes.
    #[arg(long, value_enum, default_value_t = ViewOrder::Sequential)]
    pub view_order: ViewOrder,
    /// Working size S, a multiple of 64 (512; demo 128).
    #[arg(long)]
    pub size: Option<usize>,
    /// Render size relative to each camera's own size.
    #[arg(long, default_value_t = 1.0)]
    pub render_scale: f64,
    /// λ, the weight of the content term.
    #[arg(long, default_value_t = 0.1)]
    pub content_weight: f32,
    /// Self-attention layers used, `a..b` or `i,j,k`.
    #[arg(long, default_value = "0..16")]
    pub layers: String,
    /// Learning rate of the SH DC coefficients.
    #[arg(long, default_value_t = 0.02)]
    pub lr_dc: f32,
    /// Learning rate of the other SH coefficients (0.02 / 120).
    #[arg(long, default_value_t = 0.02 / 120.0)]
    pub lr_rest: f32,
    /// Add √ᾱ₁ z + √(1−ᾱ₁) ε noise to the rendered latent.
    #[arg(long)]
    pub add_noise: bool,
    /// Also require a depth test for cross-view visibility.
    #[arg(long)]
    pub occlusion_test: bool,
    /// Keep the original colours at the start (no grey init).
    #[arg(long)]
    pub no_grey_init: bool,
    /// Turn the brightness guard off.
    #[arg(long)]
    pub no_brightness_guard: bool,
    /// White background.
    #[arg(long)]
    pub white_background: bool,
    /// Seed (schedule shuffle, noise, demo model).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Recompute content targets in every iteration instead of caching them.
    #[arg(long)]
    pub recompute_content: bool,
    /// One JSON line per progress update on stdout instead of a progress bar (the same
    /// as `--progress json`; errors too, as an `error` event).
    #[arg(long)]
    pub json_progress: bool,
    /// Progress output: `auto` (a bar on a terminal, plain lines in a log), `json` (JSON
    /// lines on stdout) or `openjd` (Open Job Description `openjd_progress:` /
    /// `openjd_status:` lines on stdout).
    #[arg(long, value_enum, default_value_t = ProgressMode::Auto)]
    pub progress: ProgressMode,
    /// Save a checkpoint every this many iterations (0: only on Ctrl-C).
    #[arg(long, default_value_t = 100)]
    pub checkpoint_every: usize,
    /// Continue the run whose output folder (with checkpoint/) or checkpoint folder is DIR. `auto`: resume
    /// from `--out`'s checkpoint when there is one, start fresh when there is none, and
    /// exit 0 at once when `--out` already holds a finished run (requeue-safe farm jobs;
    /// a folder named auto is `./auto`).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Keep checkpoints in DIR instead of OUT/checkpoint/ (another disk: a full output disk then loses nothing).
    #[arg(long, value_name = "DIR")]
    pub checkpoint_dir: Option<PathBuf>,
    /// Write per-iteration safetensors traces into DIR.
    #[arg(long)]
    pub trace: Option<PathBuf>,
    /// Iterations traced.
    #[arg(long, default_value_t = 3)]
    pub trace_iters: usize,
    /// Stop after this many iterations of this invocation (the checkpoint lets `--resume` finish).
    #[arg(long, hide = true)]
    pub stop_after: Option<usize>,
    /// Print the per-stage time split of one iteration (timestamp queries) at the end.
    #[arg(long)]
    pub profile: bool,
    /// Activation precision of the VAE and the UNet, f32 or f16 (default: f16 where the
    /// device has 16-bit storage and f16 arithmetic, f32 on CPU devices such as
    /// lavapipe; `info` shows it). A resumed run keeps its checkpoint's.
    #[arg(long, value_name = "f32|f16")]
    pub precision: Option<Precision>,
}

/// How progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ProgressMode {
    /// A bar on a terminal, plain lines when stderr is a log.
    Auto,
    /// JSON lines on stdout.
    Json,
    /// Open Job Description progress and status lines on stdout.
    Openjd,
}

impl ProgressMode {
    /// The mode of `--json-progress` (which is `--progress json`) and `--progress`.
    pub fn of(json_progress: bool, progress: ProgressMode) -> ProgressMode {
        if json_progress {
            ProgressMode::Json
        } else {
            progress
        }
    }
}

impl RunArgs {
    /// The progress mode.
    pub fn mode(&self) -> ProgressMode {
        ProgressMode::of(self.json_progress, self.progress)
    }
}

/// What `run.json` records of the inputs.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct RunInputs {
    scene: Option<PathBuf>,
    cameras: Option<PathBuf>,
    content_images: Option<PathBuf>,
    style: Option<PathBuf>,
    model: Option<PathBuf>,
    demo: bool,
    render_scale: f64,
}

fn bad(what: impl Into<PathBuf>, reason: impl Into<String>) -> anyhow::Error {
    SdError::Config { file: what.into(), reason: reason.into() }.into()
}

struct Resolved {
    scene: GaussianScene,
    cameras: Vec<Camera>,
    style: Rgb,
    photos: Option<Vec<Rgb>>,
    model: Option<PathBuf>,
    inputs: RunInputs,
}

/// Reads and checks every input before anything is written.
fn resolve(inputs: &RunInputs) -> anyhow::Result<Resolved> {
    let (scene, cameras) = if inputs.demo && inputs.scene.is_none() {
        (dstyle_vk::scene::demo::demo_scene(6000), dstyle_vk::scene::demo::demo_cameras(8, 192, 192))
    } else {
        let sp = inputs.scene.as_ref().context("--scene is required (or --demo)")?;
        let (s, c, _) = dstyle_vk::eval::load_inputs(sp, inputs.cameras.as_deref())?;
        (s, c)
    };
    let cameras = uniform_render_size(&cameras, inputs.render_scale)?;
    let style = match &inputs.style {
        Some(p) => load_rgb(p)?,
        None if inputs.demo => dstyle_vk::stylize::demo::demo_style(),
        None => bail!(bad("--style", "a style image is required")),
    };
    let photos = match &inputs.content_images {
        Some(dir) => Some(content_photos(dir, &cameras)?),
        None => None,
    };
    // None: the small random model (`--model random`, or --demo without weights; announced by the caller).
    let model = dstyle_vk::sd::locate::locate_run_model(inputs.model.as_deref(), inputs.demo)?;
    Ok(Resolved { scene, cameras, style, photos, model, inputs: inputs.clone() })
}

fn config_from(a: &RunArgs) -> anyhow::Result<StyleConfig> {
    let layers = super::parse_layers(&a.layers).map_err(|e| bad("--layers", format!("{e:#}")))?;
    let size = a.size.unwrap_or(if a.demo { 128 } else { 512 });
    let mut c = StyleConfig::defaults(size, a.views, layers);
    c.content_weight = a.content_weight;
    c.occlusion_test = a.occlusion_test;
    c.add_noise = a.add_noise;
    c.seed = a.seed;
    c.grey_init = !a.no_grey_init;
    c.brightness_guard = !a.no_brightness_guard;
    c.white_background = a.white_background;
    c.lr_dc = a.lr_dc;
    c.lr_rest = a.lr_rest;
    c.iters = a.iters.unwrap_or(if a.demo { 40 } else { 600 });
    c.view_order = a.view_order;
    c.recompute_content = a.recompute_content;
    if c.iters == 0 {
        bail!(bad("--iters", "must be at least 1"));
    }
    Ok(c)
}

/// Seconds between plain progress lines when stderr is not a terminal.
const PLAIN_EVERY_S: f64 = 5.0;

/// Progress output: a bar on a terminal, plain lines every few seconds when stderr is a
/// log (CI, a farm's job log, `> log`), where a bar would print nothing; or JSON lines.
struct Progress {
    json: bool,
    openjd: bool,
    bar: Option<indicatif::ProgressBar>,
    /// When the last plain line was printed (`None` on a terminal or with JSON).
    plain: Option<std::sync::Mutex<Option<Instant>>>,
}

/// Whether stderr is a terminal (a progress bar can draw there).
fn stderr_is_terminal() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal()
}

impl Progress {
    fn new(mode: ProgressMode, total: usize, start: usize) -> Progress {
        let (json, openjd) = (mode == ProgressMode::Json, mode == ProgressMode::Openjd);
        let plain = (!json && (openjd || !stderr_is_terminal())).then(|| std::sync::Mutex::new(None));
        let bar = (!json && plain.is_none()).then(|| {
            let b = indicatif::ProgressBar::new(total as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template("{bar:32} {pos}/{len} it  {msg}  {elapsed} (eta {eta})").expect("valid template"),
            );
            b.set_position(start as u64);
            b
        });
        Progress { json, openjd, bar, plain }
    }
    fn update(&self, it: usize, total: usize, row: &HistoryRow, its: f64, eta: f64) {
        if self.json {
            println!(
                "{}",
                serde_json::json!({"event": "iteration", "iteration": it, "total": total, "loss": row.loss, "loss_style": row.style,
                    "loss_content": row.content, "it_per_s": its, "eta_s": eta, "brightness_guard": row.guard < 1.0})
            );
        } else if let Some(b) = &self.bar {
            b.set_position(it as u64);
            b.set_message(format!("loss {:.5}  {:.2} it/s", row.loss, its));
        } else if let Some(last) = &self.plain {
            if self.openjd {
                println!("openjd_progress: {:.1}", 100.0 * it as f64 / total.max(1) as f64);
            }
            let mut last = last.lock().unwrap();
            let due = it == total || !matches!(*last, Some(t) if t.elapsed().as_secs_f64() < PLAIN_EVERY_S);
            if due {
                *last = Some(Instant::now());
                let line = format!("iteration {it}/{total}  loss {:.5}  {its:.2} it/s  eta {eta:.0} s", row.loss);
                if self.openjd {
                    println!("openjd_status: {line}");
                } else {
                    eprintln!("{line}");
                }
            }
        }
    }
    fn event(&self, what: &str, detail: serde_json::Value) {
        if self.json {
            println!("{}", serde_json::json!({"event": what, "detail": detail}));
        } else if self.openjd {
            println!("openjd_status: {what}: {detail}");
        } else if let Some(b) = &self.bar {
            b.println(format!("{what}: {detail}"));
        } else {
            eprintln!("{what}: {detail}");
        }
    }
    fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}

/// The CLI's [`Observer`]: the setup bar or lines, then [`Progress`].
struct Report {
    mode: ProgressMode,
    setup_bar: Option<indicatif::ProgressBar>,
    setup_plain: bool,
    last_stage: (String, Instant),
    progress: Option<Progress>,
}

impl Report {
    fn new(mode: ProgressMode) -> Report {
        let json = mode == ProgressMode::Json;
        let setup_plain = !json && (mode == ProgressMode::Openjd || !stderr_is_terminal());
        let setup_bar = (!json && !setup_plain).then(|| {
            let b = indicatif::ProgressBar::new(1);
            b.set_style(indicatif::ProgressStyle::with_template("setup: {msg} {bar:24} {pos}/{len}").expect("valid template"));
            b
        });
        Report { mode, setup_bar, setup_plain, last_stage: (String::new(), Instant::now()), progress: None }
    }
    /// Ends the bars (the iterations are over or never started).
    fn finish(&mut self) {
        if let Some(b) = self.setup_bar.take() {
            b.finish_and_clear();
        }
        if let Some(p) = &self.progress {
            p.finish();
        }
    }
    /// A line (or JSON event) after the bars.
    fn event(&self, what: &str, detail: serde_json::Value) {
        match &self.progress {
            Some(p) => p.event(what, detail),
            None => Progress { json: self.mode == ProgressMode::Json, openjd: self.mode == ProgressMode::Openjd, bar: None, plain: None }
                .event(what, detail),
        }
    }
}

impl Observer for Report {
    fn event(&mut self, e: &Event<'_>) {
        match e {
            &Event::Setup { phase, done, total } => {
                if let Some(b) = &self.setup_bar {
                    b.set_message(phase.to_string());
                    b.set_length(total as u64);
                    b.set_position(done as u64);
                } else if self.setup_plain {
                    // A line per phase, and every few seconds within a long one.
                    let last = &mut self.last_stage;
                    if last.0 != phase || last.1.elapsed().as_secs_f64() >= PLAIN_EVERY_S || done == total {
                        *last = (phase.to_string(), Instant::now());
                        if self.mode == ProgressMode::Openjd {
                            println!("openjd_status: setup: {phase} {done}/{total}");
                        } else {
                            eprintln!("setup: {phase} {done}/{total}");
                        }
                    }
                } else {
                    println!("{}", serde_json::json!({"event": "setup", "stage": phase, "done": done, "total": total}));
                }
            }
            Event::Started(s) => {
                if let Some(b) = self.setup_bar.take() {
                    b.finish_and_clear();
                }
                let p = Progress::new(self.mode, s.iterations, s.from);
                p.event("start", serde_json::to_value(s).unwrap_or_default());
                self.progress = Some(p);
            }
            Event::Iteration(i) => {
                if let Some(p) = &self.progress {
                    p.update(i.iteration, i.total, &i.row, i.it_per_s, i.eta_s);
                }
            }
            &Event::Checkpoint { iteration, folder } => {
                if let Some(p) = &self.progress {
                    if p.json {
                        p.event("checkpoint", serde_json::json!({"iteration": iteration, "folder": folder}));
                    }
                }
            }
            Event::Outputs { .. } => {
                if let Some(p) = &self.progress {
                    p.finish();
                }
            }
        }
    }
}

/// A run read and checked, ready for a device: its inputs, configuration and the
/// checkpoint it resumes from.
pub struct Prepared {
    started: Instant,
    inputs: RunInputs,
    config: StyleConfig,
    resumed: Option<checkpoint::Checkpoint<RunInputs>>,
    r: Resolved,
}

impl Prepared {
    /// The model file (None: the small random model).
    pub fn model(&self) -> Option<&std::path::Path> {
        self.r.model.as_deref()
    }
}

/// Reads the inputs (from the checkpoint when resuming; `--resume auto` decides from
/// `--out`). None: `--out` already holds a finished run (`--resume auto`).
pub fn prepare(a: &RunArgs) -> anyhow::Result<Option<Prepared>> {
    let started = Instant::now();
    let auto = a.resume.as_deref().is_some_and(|p| p.as_os_str() == "auto");
    let resume_dir = if auto {
        match job::resume_point(&a.out) {
            job::ResumePoint::Finished => return Ok(None),
            job::ResumePoint::Checkpoint => Some(a.out.clone()),
            job::ResumePoint::Fresh => None,
        }
    } else {
        a.resume.clone()
    };
    if resume_dir.is_none() && !a.demo && (a.scene.is_none() || a.style.is_none()) {
        bail!(bad(
            if a.scene.is_none() { "--scene" } else { "--style" },
            "is required (or --demo; with --resume auto when OUT holds no checkpoint)"
        ));
    }
    // Inputs and configuration (from the checkpoint when resuming).
    let resumed = match &resume_dir {
        Some(dir) => Some(checkpoint::load::<RunInputs>(dir)?),
        None => None,
    };
    let (inputs, config) = match &resumed {
        Some(ck) => (ck.inputs.clone(), ck.config.clone()),
        None => (
            RunInputs {
                scene: a.scene.clone(),
                cameras: a.cameras.clone(),
                content_images: a.content_images.clone(),
                style: a.style.clone(),
                model: a.model.clone(),
                demo: a.demo,
                render_scale: a.render_scale,
            },
            config_from(a)?,
        ),
    };
    let r = resolve(&inputs)?;
    if config.views > r.cameras.len() {
        bail!(bad("--views", format!("{} views per iteration, but the scene has {} cameras", config.views, r.cameras.len())));
    }
    Ok(Some(Prepared { started, inputs, config, resumed, r }))
}

/// Settles the activation precision on the device: `--precision`, else the device's
/// default; a resumed run keeps its checkpoint's (a different `--precision` is an error).
pub fn settle_precision(dev: &dstyle_vk::engine::Device, p: &mut Prepared, a: &RunArgs) -> anyhow::Result<()> {
    match (&p.resumed, a.precision) {
        (Some(_), Some(x)) if x != p.config.precision => {
            bail!(bad("--precision", format!("{x}: the checkpoint's run is {}, and a resumed run keeps it", p.config.precision)))
        }
        (Some(_), _) => {}
        (None, x) => p.config.precision = x.unwrap_or_else(|| Precision::default_for(dev)),
    }
    Ok(())
}

impl Prepared {
    /// The activation precision the run uses (after [`settle_precision`]).
    pub fn precision(&self) -> Precision {
        self.config.precision
    }
}

/// Loads the model a prepared run names (the small random model, announced, when none).
pub fn load_model(dev: &dstyle_vk::engine::Device, p: &Prepared, mode: ProgressMode) -> anyhow::Result<Sd15> {
    Ok(match &p.r.model {
        Some(m) => Sd15::load(dev, m, p.config.precision.dtype())?,
        None => {
            let why = if p.inputs.model.is_some() { "--model random" } else { "no Stable Diffusion 1.5 weights found" };
            let line = format!("{why}: using a small randomly initialised model of the SD1.5 layout — the result shows the machinery, not artistic quality (pass --model or see `dstyle-vk run --help`)");
            match mode {
                ProgressMode::Json => println!("{}", serde_json::json!({"event": "demo_model", "detail": line})),
                ProgressMode::Openjd => println!("openjd_status: {line}"),
                ProgressMode::Auto => eprintln!("{line}"),
            }
            dstyle_vk::stylize::demo::demo_model_as(dev, p.config.seed, p.config.precision.dtype())?
        }
    })
}

/// A token that SIGINT, SIGTERM and SIGHUP cancel, with the signal number as reason:
/// the job finishes the iteration in flight, checkpoints, and the command exits 128 + it.
pub fn signal_token() -> anyhow::Result<CancelToken> {
    let cancel = CancelToken::new();
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM, signal_hook::consts::SIGHUP] {
        signal_hook::flag::register_usize(sig, cancel.flag(), sig as usize).context("installing the signal handlers")?;
    }
    Ok(cancel)
}

/// How a run ended, for `batch`'s summary.
#[derive(Debug, Clone)]
pub struct Ended {
    /// Iterations done.
    pub iterations: usize,
    /// The last loss (None when it did not finish).
    pub final_loss: Option<f64>,
    /// Whether every iteration ran.
    pub finished: bool,
}

/// Runs a prepared run on `dev` with the model `sd`. A run the token cancelled returns
/// the [`super::Exit`] error 128 + the signal number after its checkpoint.
pub fn execute(dev: &dstyle_vk::engine::Device, sd: &Sd15, p: Prepared, a: &RunArgs, cancel: &CancelToken) -> anyhow::Result<Ended> {
    let mut report = Report::new(a.mode());
    let Prepared { started, config, resumed, r, .. } = p;
    let job = JobConfig {
        out: Some(a.out.clone()),
        checkpoint_every: a.checkpoint_every,
        checkpoint_dir: a.checkpoint_dir.clone(),
        resume: resumed.as_ref().map(|ck| ck.state.clone()),
        trace: a.trace.clone(),
        trace_iters: a.trace_iters,
        stop_after: a.stop_after,
        renders: true,
        cancel: cancel.clone(),
        inputs: serde_json::to_value(&r.inputs)?,
        model: match &r.model {
            Some(p) => p.display().to_string(),
            None => "random small SD1.5-layout model (demo)".into(),
        },
        command: std::env::args().collect(),
        started,
        ..JobConfig::new(config)
    };
    let job_inputs = JobInputs { sd, scene: &r.scene, cameras: &r.cameras, style: &r.style, content_photos: r.photos.as_deref() };
    let outcome = job::stylize(dev, &job_inputs, &job, &mut report);
    report.finish();
    let finished = match outcome? {
        Outcome::Finished(f) => f,
        Outcome::Cancelled(s) | Outcome::Paused(s) => {
            let ck = a.checkpoint_dir.clone().unwrap_or_else(|| checkpoint::folder(&a.out));
            let mut detail = serde_json::json!({"iteration": s.iteration});
            if ck.join("state.safetensors").is_file() {
                detail["checkpoint"] = serde_json::json!(ck);
                let from = if a.checkpoint_dir.is_some() { &ck } else { &a.out };
                detail["resume"] = serde_json::json!(format!("dstyle-vk run --resume {} --out {}", from.display(), a.out.display()));
            }
            if s.reason != 0 {
                detail["signal"] = serde_json::json!(s.reason);
            }
            report.event("stopped", detail);
            if s.reason != 0 {
                return Err(super::Exit((128 + s.reason.min(127)) as u8).into());
            }
            return Ok(Ended { iterations: s.iteration, final_loss: None, finished: false });
        }
    };
    if a.profile {
        eprintln!("one iteration, by stage (timestamp queries):");
        for st in finished.record["timings"]["iteration_stage_ms"].as_array().into_iter().flatten() {
            eprintln!("  {:<34} {:>10.1} ms", st["stage"].as_str().unwrap_or(""), st["ms"].as_f64().unwrap_or(0.0));
        }
    }
    super::check_validation(dev)?;
    let rows = &finished.history;
    report.event(
        "done",
        serde_json::json!({"iterations": rows.len(), "first_loss": rows.first().map(|r| r.loss), "final_loss": rows.last().map(|r| r.loss),
            "per_iteration_s": finished.record["timings"]["per_iteration_s"], "out": a.out}),
    );
    Ok(Ended { iterations: rows.len(), final_loss: rows.last().map(|r| r.loss), finished: true })
}

/// Prints that `--out` holds a finished run (`--resume auto`).
pub fn report_already_finished(a: &RunArgs) {
    Report::new(a.mode()).event("finished", serde_json::json!({"out": a.out, "detail": "already holds a finished run; nothing to do"}));
}

pub fn run(g: &Global, a: &RunArgs) -> anyhow::Result<()> {
    // The handlers first: a signal during the setup stops it too (exit 128 + signal).
    let cancel = signal_token()?;
    let Some(mut p) = prepare(a)? else {
        report_already_finished(a);
        return Ok(());
    };
    let dev = g.open_device()?;
    settle_precision(&dev, &mut p, a)?;
    let sd = load_model(&dev, &p, a.mode())?;
    execute(&dev, &sd, p, a, &cancel).map(|_| ())
}
