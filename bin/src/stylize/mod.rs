//! The DiffStyle3D iteration as one engine graph (docs/method.md §3–§6), built from the
//! stages of [`stage`]: render the N scheduled views and their correspondences → clamp →
//! resize → VAE encode → clamp ±4 (→ noise) → UNet with geometry-guided self-attention →
//! style/content targets → Attention-Aware Loss with the geometry-aware mask → the whole
//! backward → dL/dSH → Adam → brightness guard.
//!
//! Built once and replayed: the view schedule, the iteration index (the Adam step count,
//! u32 on the device), the loss history and the guard's decisions live in GPU buffers.
//! Style keys/values are computed once by a setup graph; content targets are computed
//! once per camera and cached on the device when they fit ([`ContentMode::Cached`]),
//! otherwise recomputed inside the iteration from a frozen copy of the original colours
//! ([`ContentMode::Recomputed`]).
//!
//! The multi-view probe is the same graph without the Adam step and the guard, replayed
//! once. A run is saved and resumed with [`checkpoint`]; [`trace`] writes what one
//! iteration computed.
pub mod checkpoint;
pub mod config;
pub mod content;
pub mod demo;
pub mod job;
pub mod schedule;
pub mod stage;
pub mod stages;
pub mod trace;

use crate::render::camera_table_row;
use crate::scene::{Camera, GaussianScene};
use crate::sd::images::Rgb;
use crate::sd::{Result, Sd15, SdError};
pub use config::{estimate_bytes, history_columns, ContentMode, HistoryRow, Precision, StyleConfig, ALPHA_BAR_1};
pub use content::{content_photos, grey_sh, resize_rgb, uniform_render_size};
use dstyle_engine::{DType, Device, EngineError, Exec, Graph, Tensor};
use dstyle_kernels::method::gga::Correspondences;
use dstyle_kernels::method::loss::AttentionLoss;
use dstyle_kernels::method::style::GuardConfig;
use dstyle_kernels::optim::AdamConfig;
use dstyle_kernels::render::splat::{Splat, SplatConfig, SplatScene};
pub use schedule::{make_schedule, SplitMix, ViewOrder};
use stage::encode::{EncodeIn, Noise};
use stage::render::RenderIn;
use stage::setup::StyleIn;
use stage::targets::{ContentSource, ContentTargets, Masks, RecomputedIn, TargetsIn};
use stage::{backward, encode, loss, render, setup, targets, update, Tapes};

/// What the host gives a [`Stylizer`].
pub struct StyleInputs<'a> {
    /// The frozen model.
    pub sd: &'a Sd15,
    /// The scene as loaded (original colours).
    pub scene: &'a GaussianScene,
    /// Every camera, already at the render size (one size for all).
    pub cameras: &'a [Camera],
    /// The style image.
    pub style: &'a Rgb,
    /// Content photos, one per camera (None: renders of the original scene).
    pub content_photos: Option<&'a [Rgb]>,
    /// Fixed views for a probe (one schedule row); None: the run's schedule.
    pub probe_views: Option<&'a [usize]>,
    /// Keep the correspondences in persistent tensors the host can read (traces; the
    /// probe always keeps them).
    pub keep_geometry: bool,
}

/// Host-visible outputs of the probe form (persistent tensors).
#[derive(Debug)]
pub struct ProbeTensors {
    /// Correspondences per attention resolution.
    pub corr: Vec<Correspondences>,
}

/// The stylisation state on the device and its recorded iteration.
pub struct Stylizer {
    dev: Device,
    /// The configuration.
    pub config: StyleConfig,
    /// Scene parameters; `scene.sh` is the optimised tensor `[n, K, 3]`.
    pub scene: SplatScene,
    /// The renderer (its `views`, `image`, `depth_map` are the iteration's).
    pub splat: Splat,
    /// dL/dSH of the last iteration `[n, K, 3]`.
    pub d_sh: Tensor,
    /// Adam first moments.
    pub adam_m: Tensor,
    /// Adam second moments.
    pub adam_v: Tensor,
    /// Iterations done (u32 `[1]`): the device's iteration index.
    pub step: Tensor,
    /// `[rows, N]` u32 schedule.
    pub schedule: Tensor,
    /// `[iters, history_columns]` f32 history.
    pub history: Tensor,
    /// The loss of the last iteration.
    pub loss: AttentionLoss,
    /// Correspondences (persistent when probing or tracing).
    pub probe: Option<ProbeTensors>,
    /// Where the content targets come from.
    pub content_mode: ContentMode,
    /// Bytes of the content cache (0 when recomputed).
    pub content_cache_bytes: u64,
    /// Number of cameras.
    pub cameras: usize,
    exec: Exec,
    /// Seconds spent in the setup graphs (style, content).
    pub setup_seconds: f64,
    /// A digest of the inputs it was built from ([`inputs_digest`]); checkpoints carry
    /// it, and [`Stylizer::restore`] refuses a state of other inputs.
    pub inputs_digest: u64,
}

/// A digest (FNV-1a 64) of what a stylisation reads: the scene as loaded (positions,
/// opacities, scales, rotations, colours), the cameras (at the render size), the style
/// image and the content photos.
pub fn inputs_digest(inp: &StyleInputs<'_>) -> u64 {
    let f = |v: &[f32]| bytemuck::cast_slice::<f32, u8>(v).to_vec();
    let flat3 = |v: &[[f32; 3]]| f(&v.iter().flatten().copied().collect::<Vec<f32>>());
    let sc = inp.scene;
    let (rw, rh) = inp.cameras.first().map_or((0, 0), |c| (c.width, c.height));
    let table: Vec<f32> = inp.cameras.iter().flat_map(|cam| camera_table_row(cam, rw, rh)).collect();
    let mut parts = vec![
        flat3(&sc.positions),
        f(&sc.opacity),
        flat3(&sc.scales),
        f(&sc.rotations.iter().flatten().copied().collect::<Vec<f32>>()),
        f(&sc.sh),
        f(&table),
        [inp.style.width as u64, inp.style.height as u64].iter().flat_map(|d| d.to_le_bytes()).collect(),
        f(&inp.style.data),
    ];
    for p in inp.content_photos.unwrap_or(&[]) {
        parts.push(f(&p.data));
    }
    let refs: Vec<&[u8]> = parts.iter().map(|p| p.as_slice()).collect();
    crate::io::fnv1a64(&refs)
}

/// The setup stage name under which [`Stylizer::new`] reports the kernel warm-up of
/// each graph it builds (`dstyle_engine::warmup`: on CPU drivers every new kernel is
/// compiled at graph build), as kernels done of kernels to compile.
pub const COMPILING: &str = "compiling kernels";

impl Stylizer {
    /// Checks the inputs, uploads the scene, computes the style keys/values and the
    /// content targets, and records the iteration graph from the stages.
    /// `progress(stage, done, total)` reports setup work (stages `style`, `content` and
    /// [`COMPILING`]).
    pub fn new(
        dev: &Device,
        inp: &StyleInputs<'_>,
        config: &StyleConfig,
        mut progress: impl FnMut(&str, usize, usize),
    ) -> Result<Stylizer> {
        Self::build(dev, inp, config, &mut |stage, done, total| {
            progress(stage, done, total);
            Ok(())
        })
    }

    /// [`Stylizer::new`] whose `progress` may stop the setup: it is called between the
    /// setup phases (`style`, each `content` batch, `record` before and after the
    /// iteration graph is recorded), and an error it returns (a cancelled job returns
    /// [`SdError::Cancelled`]) ends the setup there, freeing what was built.
    pub fn build(
        dev: &Device,
        inp: &StyleInputs<'_>,
        config: &StyleConfig,
        progress: &mut dyn FnMut(&str, usize, usize) -> Result<()>,
    ) -> Result<Stylizer> {
        let cfg = config.clone();
        let t_setup = std::time::Instant::now();
        let (n, c, s, sd) = (cfg.views, inp.cameras.len(), cfg.size, inp.sd);
        let checked = config::Checked {
            taps: sd.unet.tap_count(),
            cameras: inp.cameras,
            photos: inp.content_photos.map(|p| p.len()),
            probe_views: inp.probe_views,
        };
        config::validate(&cfg, &checked)?;
        config::check_precision(&cfg, sd, dev)?;
        // What is free now (VK_EXT_memory_budget) where the device reports it: a farm node's
        // GPU may be shared; the model is already loaded and not part of the estimate.
        config::check_memory(sd, inp.scene, c, &cfg, dev.memory_available())?;
        let nl = cfg.layers.len();

        // Scene (original colours first: content targets are renders of the original).
        let (rw, rh) = (inp.cameras[0].width, inp.cameras[0].height);
        let scene = crate::render::upload_scene(dev, "scene", inp.scene)?;
        let splat_cfg =
            SplatConfig { slots: n, background: if cfg.white_background { [1.0; 3] } else { [0.0; 3] }, ..SplatConfig::new(rw, rh) };
        let splat = Splat::new(dev, "splat", &scene, c, splat_cfg.clone())?;
        let table: Vec<f32> = inp.cameras.iter().flat_map(|cam| camera_table_row(cam, rw, rh)).collect();
        splat.cameras.upload_f32(dev, &table)?;

        // Setup: the text embedding and the style keys/values, once.
        progress("style", 0, 1)?;
        let (cond, style) = {
            let mut g = Graph::new(dev, "setup.style");
            let cond = setup::record_cond(&mut g, sd, true)?;
            let image = setup::record_style_image(&mut g, inp.style, s)?;
            let style = setup::record_style(&mut g, StyleIn { sd, cond: &cond, image: &image, layers: &cfg.layers, keep: true })?;
            g.build_with(&mut |d, n| {
                // A cancel is seen at the next phase boundary.
                let _ = progress(COMPILING, d, n);
            })?
            .run()?;
            (cond, style)
        };
        progress("style", 1, 1)?;
        let content = content::setup_content(
            dev,
            content::ContentSetupIn {
                sd,
                cond: &cond,
                scene: &scene,
                cameras: inp.cameras,
                camera_table: &table,
                splat_cfg: &splat_cfg,
                photos: inp.content_photos,
                style: &style,
                size: s,
                recompute: cfg.recompute_content,
            },
            progress,
        )?;

        if cfg.grey_init {
            let mut sh = inp.scene.sh.clone();
            grey_sh(&mut sh);
            scene.sh.upload_f32(dev, &sh)?;
        }
        let state = State::new(dev, &scene, inp, &cfg)?;

        // The iteration graph, stage by stage.
        progress("record", 0, 1)?;
        let optimise = inp.probe_views.is_none();
        let persistent = !optimise || inp.keep_geometry;
        let mut g = Graph::new(dev, if optimise { "iteration" } else { "probe" });
        let resolutions = sd.unet.attention_resolutions(s / 8);
        let rendered = render::record_render(
            &mut g,
            RenderIn {
                splat: &splat,
                schedule: &state.schedule,
                step: &state.step,
                resolutions: &resolutions,
                occlusion_test: cfg.occlusion_test,
                persistent,
            },
        )?;
        // Content targets recomputed in the graph, before the differentiated branch so
        // that their transients are free again when its activations are allocated.
        let content_taps = match content.mode {
            ContentMode::Cached => None,
            ContentMode::Recomputed => {
                let source = match &content.photos {
                    Some(t) => ContentSource::Photos(t.clone()),
                    None => {
                        let x = RecomputedIn {
                            cameras: c,
                            splat_cfg: &splat_cfg,
                            camera_table: &table,
                            schedule: &state.schedule,
                            step: &state.step,
                        };
                        ContentSource::recomputed(&mut g, &scene, &inp.scene.sh, x)?
                    }
                };
                let img = targets::record_content_images(&mut g, &source, &splat.views, s)?;
                Some(targets::record_content_taps(&mut g, sd, &cond, &img)?)
            }
        };
        let mut tapes = Tapes::default();
        let guidance = rendered.guidance();
        let enc = encode::record_encode(
            &mut g,
            &mut tapes,
            EncodeIn {
                sd,
                cond: &cond,
                image: &splat.image,
                size: s,
                prepare: true,
                noise: cfg.add_noise.then_some(Noise { step: &state.step, seed: cfg.seed as u32 }),
                guidance: Some(&guidance),
            },
        )?;
        let content_targets = match &content_taps {
            Some(t) => ContentTargets::Taps(t),
            None => ContentTargets::Cached { tables: &content.cache, views: &splat.views },
        };
        let tg = targets::record_targets(
            &mut g,
            TargetsIn { taps: &enc.taps, style: &style, content: content_targets, masks: Masks::Geometry(&rendered.corr) },
        )?;
        let loss = loss::record_loss(
            &mut g,
            loss::LossIn { taps: &enc.taps, targets: &tg, content_weight: cfg.content_weight, style_weight: cfg.style_weight },
        )?;
        loss::record_loss_history(&mut g, &loss, &state.step, &state.history)?;
        let d_image = backward::record_backward(
            &mut g,
            backward::BackwardIn { loss: &loss, taps: &enc.taps, targets: &tg, tapes, image: &splat.image },
        )?;
        backward::record_splat_backward(&mut g, &splat, d_image, &state.d_sh)?;
        if optimise {
            let adam = AdamConfig { lr0: cfg.lr_dc, lr1: cfg.lr_rest, ..AdamConfig::sh(inp.scene.sh_coeffs()) };
            let guard = GuardConfig { enabled: cfg.brightness_guard, ..GuardConfig::default() };
            update::record_update(
                &mut g,
                update::UpdateIn {
                    sh: &scene.sh,
                    d_sh: &state.d_sh,
                    adam_m: &state.adam_m,
                    adam_v: &state.adam_v,
                    step: &state.step,
                    adam: &adam,
                    image: &enc.image,
                    guard: &guard,
                    history: &state.history,
                    column: 1 + 2 * nl,
                },
            )?;
        }
        let exec = g
            .build_with(&mut |d, n| {
                // A cancel is seen at the next phase boundary.
                let _ = progress(COMPILING, d, n);
            })
            .map_err(|e| match e {
                EngineError::Alloc { name, bytes, reason } => SdError::Memory {
                    reason: format!("the iteration needs more device memory than is free ({name}: {bytes} bytes, {reason})"),
                    try_instead: config::smaller(&cfg),
                },
                e => e.into(),
            })?;
        progress("record", 1, 1)?;
        let probe = if persistent { Some(ProbeTensors { corr: rendered.corr }) } else { None };
        Ok(Stylizer {
            dev: dev.clone(),
            config: cfg,
            scene,
            splat,
            d_sh: state.d_sh,
            adam_m: state.adam_m,
            adam_v: state.adam_v,
            step: state.step,
            schedule: state.schedule,
            history: state.history,
            loss,
            probe,
            content_mode: content.mode,
            content_cache_bytes: if content.mode == ContentMode::Cached { content.cache_bytes } else { 0 },
            cameras: c,
            exec,
            setup_seconds: t_setup.elapsed().as_secs_f64(),
            inputs_digest: inputs_digest(inp),
        })
    }

    /// The recorded iteration.
    pub fn exec(&self) -> &Exec {
        &self.exec
    }

    /// The device.
    pub fn device(&self) -> &Device {
        &self.dev
    }

    /// Submits one iteration; returns its timeline value.
    pub fn submit(&self) -> Result<u64> {
        Ok(self.exec.submit()?)
    }

    /// Waits for the iteration with timeline value `v`.
    pub fn wait(&self, v: u64) -> Result<()> {
        Ok(self.exec.wait(v, self.dev.default_timeout())?)
    }

    /// History row `i` (NaN until that iteration finished).
    pub fn history_row(&self, i: usize) -> Result<HistoryRow> {
        let cols = history_columns(self.config.layers.len());
        let row = self.history.view("history.row", i * cols, &[cols])?.read_mapped_f32()?;
        Ok(HistoryRow::parse(&row, self.config.layers.len()))
    }

    /// The whole history (rows of [`history_columns`] values).
    pub fn history_raw(&self) -> Result<Vec<f32>> {
        Ok(self.history.read_mapped_f32()?)
    }
}

/// The optimisation state on the device, zeroed, and the schedule and history.
struct State {
    d_sh: Tensor,
    adam_m: Tensor,
    adam_v: Tensor,
    step: Tensor,
    schedule: Tensor,
    history: Tensor,
}

impl State {
    fn new(dev: &Device, scene: &SplatScene, inp: &StyleInputs<'_>, cfg: &StyleConfig) -> Result<State> {
        let n = cfg.views;
        let zeros = vec![0f32; scene.sh.len()];
        let mk = |name: &str| -> Result<Tensor> {
            let t = Tensor::new(dev, name, scene.sh.shape(), DType::F32)?;
            t.upload_f32(dev, &zeros)?;
            Ok(t)
        };
        let step = Tensor::new(dev, "iteration", &[1], DType::U32)?;
        step.upload_u32(dev, &[0])?;
        let rows: Vec<u32> = match inp.probe_views {
            Some(v) => v.iter().map(|&i| i as u32).collect(),
            None => make_schedule(inp.cameras, n, cfg.iters.max(1), cfg.view_order, cfg.seed),
        };
        let schedule = Tensor::new(dev, "schedule", &[rows.len() / n, n], DType::U32)?;
        schedule.upload_u32(dev, &rows)?;
        let hist_rows = cfg.iters.max(1);
        let cols = history_columns(cfg.layers.len());
        let history = Tensor::new_readback(dev, "history", &[hist_rows, cols], DType::F32)?;
        history.upload_f32(dev, &vec![f32::NAN; hist_rows * cols])?;
        Ok(State { d_sh: mk("scene.sh.grad")?, adam_m: mk("adam.m")?, adam_v: mk("adam.v")?, step, schedule, history })
    }
}
