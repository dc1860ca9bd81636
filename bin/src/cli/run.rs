//! `dstyle-vk run`: the whole DiffStyle3D optimisation (docs/method.md §3–§7). One recorded
//! command buffer per iteration, replayed; the host submits, keeps two iterations in
//! flight, and reads the loss history asynchronously for the progress bar.
use super::Global;
use anyhow::{bail, Context};
use dstyle_vk::engine::DType;
use dstyle_vk::kernels::render::splat::SplatConfig;
use dstyle_vk::render::{render_all, to_rgb8, write_png, RenderedView};
use dstyle_vk::report::{write_before_after_sheet, write_loss_csv, write_loss_png, LossRow};
use dstyle_vk::scene::{write_atomic, Camera, GaussianScene};
use dstyle_vk::sd::images::{load_rgb, Rgb};
use dstyle_vk::sd::{Sd15, SdError};
use dstyle_vk::stylize::stages::profile_split;
use dstyle_vk::stylize::trace::write_trace;
use dstyle_vk::stylize::{
    checkpoint, content_photos, history_columns, uniform_render_size, HistoryRow, StyleConfig, StyleInputs, Stylizer, ViewOrder,
};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// Options of `run` (defaults: docs/method.md; `--demo` changes the size/iteration defaults).
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The scene: a 3DGS PLY, or a 3DGS output folder (highest iteration + cameras.json).
    #[arg(long, required_unless_present_any = ["demo", "resume"])]
    pub scene: Option<PathBuf>,
    /// Cameras: a cameras.json or a COLMAP sparse model folder (default: the scene folder's cameras.json).
    #[arg(long)]
    pub cameras: Option<PathBuf>,
    /// Content photos (e.g. COLMAP images/), matched to cameras by image name; default: renders of the original scene.
    #[arg(long)]
    pub content_images: Option<PathBuf>,
    /// The style image (PNG / JPEG / EXR).
    #[arg(long, required_unless_present_any = ["demo", "resume"])]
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
    /// One JSON line per progress update on stdout instead of a progress bar.
    #[arg(long)]
    pub json_progress: bool,
    /// Save a checkpoint every this many iterations (0: only on Ctrl-C).
    #[arg(long, default_value_t = 100)]
    pub checkpoint_every: usize,
    /// Continue the run whose output folder (with checkpoint/) is DIR.
    #[arg(long)]
    pub resume: Option<PathBuf>,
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
    fn new(json: bool, total: usize, start: usize) -> Progress {
        let plain = (!json && !stderr_is_terminal()).then(|| std::sync::Mutex::new(None));
        let bar = (!json && plain.is_none()).then(|| {
            let b = indicatif::ProgressBar::new(total as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template("{bar:32} {pos}/{len} it  {msg}  {elapsed} (eta {eta})").expect("valid template"),
            );
            b.set_position(start as u64);
            b
        });
        Progress { json, bar, plain }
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
            let mut last = last.lock().unwrap();
            let due = it == total || !matches!(*last, Some(t) if t.elapsed().as_secs_f64() < PLAIN_EVERY_S);
            if due {
                *last = Some(Instant::now());
                eprintln!("iteration {it}/{total}  loss {:.5}  {its:.2} it/s  eta {eta:.0} s", row.loss);
            }
        }
    }
    fn event(&self, what: &str, detail: serde_json::Value) {
        if self.json {
            println!("{}", serde_json::json!({"event": what, "detail": detail}));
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

pub fn run(g: &Global, a: &RunArgs) -> anyhow::Result<()> {
    let t_start = Instant::now();
    // Inputs and configuration (from the checkpoint when resuming).
    let resumed = match &a.resume {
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
    let dev = g.open_device()?;
    let progress_json = a.json_progress;
    let sd = match &r.model {
        Some(p) => Sd15::load(&dev, p, DType::F32)?,
        None => {
            let why = if inputs.model.is_some() { "--model random" } else { "no Stable Diffusion 1.5 weights found" };
            let line = format!("{why}: using a small randomly initialised model of the SD1.5 layout — the result shows the machinery, not artistic quality (pass --model or see `dstyle-vk run --help`)");
            if progress_json {
                println!("{}", serde_json::json!({"event": "demo_model", "detail": line}));
            } else {
                eprintln!("{line}");
            }
            dstyle_vk::stylize::demo::demo_model(&dev, config.seed)?
        }
    };
    let setup_plain = !progress_json && !stderr_is_terminal();
    let last_stage = std::cell::RefCell::new((String::new(), Instant::now()));
    let setup_bar = (!progress_json && !setup_plain).then(|| {
        let b = indicatif::ProgressBar::new(1);
        b.set_style(indicatif::ProgressStyle::with_template("setup: {msg} {bar:24} {pos}/{len}").expect("valid template"));
        b
    });
    let t_setup = Instant::now();
    let st = Stylizer::new(
        &dev,
        &StyleInputs {
            sd: &sd,
            scene: &r.scene,
            cameras: &r.cameras,
            style: &r.style,
            content_photos: r.photos.as_deref(),
            probe_views: None,
            keep_geometry: a.trace.is_some(),
        },
        &config,
        |stage, done, total| {
            if let Some(b) = &setup_bar {
                b.set_message(stage.to_string());
                b.set_length(total as u64);
                b.set_position(done as u64);
            } else if setup_plain {
                // A line per phase, and every few seconds within a long one.
                let mut last = last_stage.borrow_mut();
                if last.0 != stage || last.1.elapsed().as_secs_f64() >= PLAIN_EVERY_S || done == total {
                    *last = (stage.to_string(), Instant::now());
                    eprintln!("setup: {stage} {done}/{total}");
                }
            } else {
                println!("{}", serde_json::json!({"event": "setup", "stage": stage, "done": done, "total": total}));
            }
        },
    )?;
    if let Some(b) = setup_bar {
        b.finish_and_clear();
    }
    let setup_s = t_setup.elapsed().as_secs_f64();
    let mem = st.exec().memory();
    // Nothing is written before every input was read and the iteration was built.
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut start = 0usize;
    if let Some(ck) = &resumed {
        start = ck.state.iteration as usize;
        st.restore(&ck.state)?;
    }
    let total = config.iters;
    let prog = Progress::new(progress_json, total, start);
    prog.event(
        "start",
        serde_json::json!({"device": dev.info().name, "cameras": r.cameras.len(), "gaussians": r.scene.len(), "size": config.size,
            "views": config.views, "iterations": total, "from": start, "content_targets": st.content_mode,
            "content_cache_bytes": st.content_cache_bytes, "peak_device_bytes": mem.peak_bytes(), "setup_s": setup_s}),
    );

    // Ctrl-C: finish the iteration in flight, checkpoint, exit 130.
    let stop = Arc::new(AtomicBool::new(false));
    {
        let s = stop.clone();
        let _ = ctrlc::set_handler(move || s.store(true, Ordering::SeqCst));
    }
    let end = a.stop_after.map_or(total, |k| (start + k).min(total));
    let t_loop = Instant::now();
    let mut inflight: std::collections::VecDeque<(usize, u64)> = Default::default();
    let mut next = start;
    let mut done = start;
    let mut interrupted = false;
    let tracing = |it: usize| a.trace.is_some() && it < a.trace_iters;
    while done < end {
        // Keep two iterations queued (one when tracing, which reads each iteration's state).
        while next < end && inflight.len() < if tracing(next) { 1 } else { 2 } && !stop.load(Ordering::SeqCst) {
            inflight.push_back((next, st.submit()?));
            next += 1;
        }
        let Some((it, v)) = inflight.pop_front() else { break };
        st.wait(v)?;
        done = it + 1;
        if tracing(it) {
            write_trace(a.trace.as_ref().expect("tracing"), it, &st)?;
        }
        let row = st.history_row(it)?;
        if !row.loss.is_finite() {
            bail!("iteration {it}: the loss is {} (not finite); stopping before the scene is corrupted", row.loss);
        }
        let el = t_loop.elapsed().as_secs_f64();
        let its = (done - start) as f64 / el.max(1e-9);
        prog.update(done, total, &row, its, (total - done) as f64 / its.max(1e-9));
        let ck = a.checkpoint_every > 0 && done % a.checkpoint_every == 0 && done < total;
        if stop.load(Ordering::SeqCst) || ck {
            for (_, v) in inflight.drain(..) {
                st.wait(v)?;
                done += 1;
            }
            next = done;
            checkpoint::save(&a.out, &st, &r.inputs)?;
            if stop.load(Ordering::SeqCst) {
                interrupted = true;
                break;
            }
        }
    }
    for (_, v) in inflight.drain(..) {
        st.wait(v)?;
    }
    let done = st.step.download_u32(&dev)?[0] as usize;
    prog.finish();
    let loop_s = t_loop.elapsed().as_secs_f64();
    if interrupted || done < total {
        checkpoint::save(&a.out, &st, &r.inputs)?;
        prog.event(
            "stopped",
            serde_json::json!({"iteration": done, "checkpoint": checkpoint::folder(&a.out), "resume": format!("dstyle-vk run --resume {} --out {}", a.out.display(), a.out.display())}),
        );
        if interrupted {
            std::process::exit(130);
        }
        return Ok(());
    }

    // Outputs.
    let nl = config.layers.len();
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
    let mut styl = r.scene.clone();
    styl.sh = st.scene.sh.download_f32(&dev)?;
    if let Some(i) = styl.sh.iter().position(|v| !v.is_finite()) {
        bail!("the optimised colours hold a non-finite value (coefficient {i}); nothing written");
    }
    styl.write_ply(&a.out.join("point_cloud.ply"))?;
    // The cameras next to it: the output folder is a scene other tools (and `eval`) open.
    dstyle_vk::scene::write_cameras_json(&a.out.join("cameras.json"), &r.cameras)?;
    let profile_split = profile_split(st.exec())?;
    let (recordings, barriers, nodes) = (st.exec().recordings(), st.exec().barrier_count(), st.exec().node_names().len());
    let (content_mode, content_cache_bytes) = (st.content_mode, st.content_cache_bytes);
    drop(st);
    let rcfg = SplatConfig {
        slots: config.views,
        background: if config.white_background { [1.0; 3] } else { [0.0; 3] },
        ..SplatConfig::new(1, 1)
    };
    let before = render_all(&dev, &r.scene, &r.cameras, &rcfg, |_| {})?;
    let after = render_all(&dev, &styl, &r.cameras, &rcfg, |_| {})?;
    let save_views = |dir: &Path, views: &[RenderedView]| -> anyhow::Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for (c, v) in r.cameras.iter().zip(views) {
            write_png(&dir.join(format!("{}.png", super::render::sanitize(&c.img_name))), v.width, v.height, &to_rgb8(v))?;
        }
        Ok(())
    };
    save_views(&a.out.join("renders/before"), &before)?;
    save_views(&a.out.join("renders/after"), &after)?;
    let labels: Vec<&str> = r.cameras.iter().map(|c| c.img_name.as_str()).collect();
    write_before_after_sheet(&a.out.join("contact_sheet.png"), &before, &after, &labels)?;
    write_loss_csv(&a.out.join("loss.csv"), &rows)?;
    write_loss_png(&a.out.join("loss.png"), &rows, 800, 480)?;
    let metrics_before = dstyle_vk::eval::consistency(&before, &r.cameras).ok();
    let metrics_after = dstyle_vk::eval::consistency(&after, &r.cameras).ok();
    let run_json = serde_json::json!({
        "dstyle_vk_version": env!("CARGO_PKG_VERSION"),
        "command": std::env::args().collect::<Vec<_>>(),
        "inputs": r.inputs,
        "model": match &r.model { Some(p) => p.display().to_string(), None => "random small SD1.5-layout model (demo)".into() },
        "config": config,
        "device": {"name": dev.info().name, "driver": dev.info().driver, "kernels": dev.kernel_tier().to_string()},
        "scene": {"gaussians": r.scene.len(), "sh_degree": r.scene.sh_degree, "cameras": r.cameras.len(), "render_size": [r.cameras[0].width, r.cameras[0].height]},
        "content_targets": {"mode": content_mode, "cache_bytes": content_cache_bytes},
        "memory": {"peak_device_bytes": mem.peak_bytes(), "persistent_bytes": mem.persistent_bytes, "arena_bytes": mem.arena_bytes, "transient_bytes": mem.transient_bytes},
        "timings": {"setup_s": setup_s, "loop_s": loop_s, "per_iteration_s": per_it, "total_s": t_start.elapsed().as_secs_f64(),
            "iteration_stage_ms": profile_split.iter().map(|(k, v)| serde_json::json!({"stage": k, "ms": v})).collect::<Vec<_>>()},
        "graph": {"nodes": nodes, "barriers": barriers, "command_buffer_recordings": recordings, "replays": done - start},
        "resumed_from": resumed.as_ref().map(|ck| ck.state.iteration as usize),
        "iterations": done,
        "final_loss": rows.last().map(|r| r.loss),
        "first_loss": rows.first().map(|r| r.loss),
        "brightness_guard_fired_at": guard_fired,
        "consistency": {"before": metrics_before, "after": metrics_after},
        "outputs": ["point_cloud.ply", "cameras.json", "renders/before", "renders/after", "contact_sheet.png", "loss.csv", "loss.png", "run.json"],
    });
    write_atomic(&a.out.join("run.json"), serde_json::to_string_pretty(&run_json)?.as_bytes())?;
    let _ = std::fs::remove_dir_all(checkpoint::folder(&a.out));
    if a.profile {
        eprintln!("one iteration, by stage (timestamp queries):");
        for (k, ms) in &profile_split {
            eprintln!("  {k:<34} {ms:>10.1} ms");
        }
    }
    super::check_validation(&dev)?;
    prog.event(
        "done",
        serde_json::json!({"iterations": done, "first_loss": rows.first().map(|r| r.loss), "final_loss": rows.last().map(|r| r.loss),
            "per_iteration_s": per_it, "out": a.out}),
    );
    Ok(())
}
