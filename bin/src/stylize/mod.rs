//! The DiffStyle3D iteration as one engine graph (SPEC.md §3–§6, DESIGN.md): render
//! the N scheduled views → clamp → resize → VAE encode → clamp ±4 (→ noise) → UNet with
//! geometry-guided self-attention → taps → style/content targets → Attention-Aware Loss
//! with the geometry-aware mask → the whole backward → dL/dSH → Adam → brightness guard.
//!
//! Built once and replayed: the view schedule, the iteration index (the Adam step count,
//! u32 on the device), the loss history and the guard's decisions live in GPU buffers.
//! Style keys/values are computed once by a setup graph; content targets are computed
//! once per camera and cached on the device when they fit ([`ContentMode::Cached`]),
//! otherwise recomputed inside the iteration from a frozen copy of the original colours
//! ([`ContentMode::Recomputed`]).
//!
//! The multi-view probe (`dstyle-vk probe --scene`) is the same graph without the Adam
//! step and the guard, replayed once.
pub mod demo;
pub mod schedule;
pub mod stages;

use crate::render::camera_table_row;
use crate::scene::{Camera, GaussianScene};
use crate::sd::clip::empty_prompt_tokens;
use crate::sd::images::Rgb;
use crate::sd::layers::Net;
use crate::sd::probe::Sd15;
use crate::sd::unet::{Guidance, Tap};
use crate::sd::{Result, SdError};
use dstyle_engine::{DType, Device, EngineError, Exec, Graph, Tensor};
use dstyle_kernels::attention::{Attention, AttentionIo, Keys};
use dstyle_kernels::core;
use dstyle_kernels::gga::Correspondences;
use dstyle_kernels::loss::{AttentionLoss, LayerInputs};
use dstyle_kernels::nn::sample::{resize, resize_bilinear_backward, Resize};
use dstyle_kernels::optim::{adam_step, AdamConfig};
use dstyle_kernels::splat::{Splat, SplatConfig, SplatScene};
use dstyle_kernels::style::{brightness_guard, gather_rows, noise, record_row, schedule_views, GuardConfig, BRIGHTNESS_BINS};
use dstyle_kernels::tape::{Grads, Tape};
pub use schedule::{make_schedule, SplitMix, ViewOrder};

/// ᾱ at t = 1 of SD1.5's schedule (SPEC.md §3, `--add-noise`).
pub const ALPHA_BAR_1: f64 = 0.998296;

/// Everything that decides what a run computes (SPEC.md §3–§6); `run.json` stores it.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct StyleConfig {
    /// Views per iteration N.
    pub views: usize,
    /// Working size S (multiple of 64).
    pub size: usize,
    /// Self-attention layers used (tap indices).
    pub layers: Vec<usize>,
    /// λ.
    pub content_weight: f32,
    /// Also require the depth test for visibility.
    pub occlusion_test: bool,
    /// Add √ᾱ₁ z + √(1−ᾱ₁) ε to the rendered latent.
    pub add_noise: bool,
    /// Seed of the schedule and the noise.
    pub seed: u64,
    /// Turn colours grey before the first iteration.
    pub grey_init: bool,
    /// The brightness guard of SPEC.md §6.
    pub brightness_guard: bool,
    /// White instead of black background.
    pub white_background: bool,
    /// Learning rate of the SH DC terms.
    pub lr_dc: f32,
    /// Learning rate of the other SH coefficients.
    pub lr_rest: f32,
    /// Iterations.
    pub iters: usize,
    /// View order.
    pub view_order: ViewOrder,
    /// Force recomputing content targets in the graph instead of caching them.
    pub recompute_content: bool,
    /// Weight of the style terms (1 in the method; tests set 0 to isolate the content
    /// term, whose targets are constants).
    #[serde(default = "one")]
    pub style_weight: f32,
}

fn one() -> f32 {
    1.0
}

impl StyleConfig {
    /// SPEC.md's defaults at a working size and view count.
    pub fn defaults(size: usize, views: usize, layers: Vec<usize>) -> StyleConfig {
        StyleConfig {
            views,
            size,
            layers,
            content_weight: 0.1,
            occlusion_test: false,
            add_noise: false,
            seed: 0,
            grey_init: true,
            brightness_guard: true,
            white_background: false,
            lr_dc: 0.02,
            lr_rest: 0.02 / 120.0,
            iters: 600,
            view_order: ViewOrder::Sequential,
            recompute_content: false,
            style_weight: 1.0,
        }
    }
}

/// Where the content targets come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ContentMode {
    /// Computed once per camera before the first iteration and kept on the device.
    Cached,
    /// Recomputed in every iteration (the cache would not fit).
    Recomputed,
}

/// Columns of one history row: loss, style terms [L], content terms [L], the guard's
/// brightness statistic and its factor.
pub fn history_columns(layers: usize) -> usize {
    1 + 2 * layers + 2
}

/// One history row, parsed.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct HistoryRow {
    /// Total loss.
    pub loss: f32,
    /// Σ_l L_s.
    pub style: f32,
    /// Σ_l L_c (unweighted).
    pub content: f32,
    /// The brightness statistic (85th percentile over views of the per-view 85th).
    pub brightness: f32,
    /// The guard's factor (1 or 0.8).
    pub guard: f32,
}

impl HistoryRow {
    /// Parses a row of [`history_columns`] values.
    pub fn parse(row: &[f32], layers: usize) -> HistoryRow {
        HistoryRow {
            loss: row[0],
            style: row[1..1 + layers].iter().sum(),
            content: row[1 + layers..1 + 2 * layers].iter().sum(),
            brightness: row[1 + 2 * layers],
            guard: row[2 + 2 * layers],
        }
    }
}

/// Colours turned grey (SPEC.md §6): Y = 0.299 R + 0.587 G + 0.114 B applied to every SH
/// coefficient (`sh: [n, K, 3]`).
pub fn grey_sh(sh: &mut [f32]) {
    for c in sh.chunks_exact_mut(3) {
        let y = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
        c.fill(y);
    }
}

/// Bilinear (align-corners) resize of a `[3, h, w]` image on the host (content photos).
pub fn resize_rgb(img: &Rgb, size: usize) -> Vec<f32> {
    let (h, w) = (img.height, img.width);
    let mut out = vec![0.0; 3 * size * size];
    let sc = |n: usize| if size > 1 { (n as f64 - 1.0) / (size as f64 - 1.0) } else { 0.0 };
    let (sy, sx) = (sc(h), sc(w));
    for y in 0..size {
        let fy = y as f64 * sy;
        let (y0, ty) = ((fy.floor() as usize).min(h - 1), fy - fy.floor());
        let y1 = (y0 + 1).min(h - 1);
        for x in 0..size {
            let fx = x as f64 * sx;
            let (x0, tx) = ((fx.floor() as usize).min(w - 1), fx - fx.floor());
            let x1 = (x0 + 1).min(w - 1);
            for c in 0..3 {
                let p = |yy: usize, xx: usize| img.data[(c * h + yy) * w + xx] as f64;
                let v = (p(y0, x0) * (1.0 - tx) + p(y0, x1) * tx) * (1.0 - ty) + (p(y1, x0) * (1.0 - tx) + p(y1, x1) * tx) * ty;
                out[(c * size + y) * size + x] = v as f32;
            }
        }
    }
    out
}

/// The content photo of every camera from a folder (COLMAP `images/`): matched by the
/// camera's image name, with or without its extension.
pub fn content_photos(dir: &std::path::Path, cameras: &[Camera]) -> Result<Vec<Rgb>> {
    if !dir.is_dir() {
        return Err(SdError::Config { file: dir.into(), reason: "not a folder of content images".into() });
    }
    cameras
        .iter()
        .map(|c| {
            let stem = std::path::Path::new(&c.img_name).file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
            let found = ["png", "jpg", "jpeg", "JPG", "JPEG", "PNG", "exr"]
                .iter()
                .map(|e| dir.join(format!("{stem}.{e}")))
                .chain(std::iter::once(dir.join(&c.img_name)))
                .find(|p| p.is_file())
                .ok_or_else(|| SdError::Config { file: dir.into(), reason: format!("no content image for camera '{}'", c.img_name) })?;
            crate::sd::images::load_rgb(&found)
        })
        .collect()
}

/// The cameras at one render size: each scaled by `scale`, then every camera resized to
/// the first one's size (one size per batch of views).
pub fn uniform_render_size(cameras: &[Camera], scale: f64) -> Result<Vec<Camera>> {
    if !(scale > 0.0 && scale <= 4.0) {
        return Err(cfg_err("--render-scale", format!("{scale} must be in (0, 4]")));
    }
    let cams: Vec<Camera> = cameras.iter().map(|c| c.scaled(scale)).collect();
    let Some(first) = cams.first() else { return Err(cfg_err("--cameras", "no cameras".into())) };
    let (w0, h0) = (first.width, first.height);
    Ok(cams.iter().map(|c| if (c.width, c.height) == (w0, h0) { c.clone() } else { c.resized(w0, h0) }).collect())
}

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
}

fn cfg_err(what: &str, reason: String) -> SdError {
    SdError::Config { file: what.into(), reason }
}

/// A differentiable bilinear resize (align-corners) on the tape.
fn resize_net(net: &mut Net<'_>, name: &str, x: &Tensor, size: usize) -> Result<Tensor> {
    let s = x.shape().to_vec();
    if s[2] == size && s[3] == size {
        return Ok(x.clone());
    }
    let y = net.tensor_f32(name, &[s[0], s[1], size, size]);
    resize(net.g, name, Resize::Bilinear, x, &y)?;
    if net.differentiate {
        let (x2, y2, nm) = (x.clone(), y.clone(), name.to_string());
        net.tape.push(name, move |g, grads| {
            let Some(dy) = grads.get(&y2) else { return Ok(()) };
            let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x2.shape(), DType::F32);
            resize_bilinear_backward(g, &format!("{nm}.backward"), &dy, &dx)?;
            grads.accumulate(g, &format!("{nm}.dx.sum"), &x2, dx)
        });
    }
    Ok(y)
}

/// Content images of the views as `[N, 3, S, S]` in [0, 1]: renders of `splat` (the
/// original colours) or gathered photos.
fn content_images(net: &mut Net<'_>, name: &str, src: &ContentSource, views: &Tensor, size: usize, n: usize) -> Result<Tensor> {
    match src {
        ContentSource::Render(splat) => {
            splat.record_forward(net.g)?;
            let img = net.clamp(&format!("{name}.clamp"), &splat.image, 0.0, 1.0)?;
            resize_net(net, &format!("{name}.resize"), &img, size)
        }
        ContentSource::Photos(chunks) => {
            let out = net.tensor_f32(&format!("{name}.photos"), &[n, 3, size, size]);
            gather_rows(net.g, &format!("{name}.photos.gather"), chunks, views, &out)?;
            Ok(out)
        }
    }
}

enum ContentSource {
    Render(Box<Splat>),
    Photos(Vec<(usize, Tensor)>),
}

/// Splits `rows` rows of `len` floats into persistent chunk tensors that each fit one
/// binding.
fn chunked_table(dev: &Device, name: &str, rows: usize, len: usize) -> Result<Vec<(usize, Tensor)>> {
    let max_rows = ((dev.info().max_storage_buffer_range as usize / 4) / len.max(1)).max(1);
    let mut out = vec![];
    let mut first = 0;
    while first < rows {
        let r = max_rows.min(rows - first);
        out.push((first, Tensor::new(dev, &format!("{name}.{}", out.len()), &[r, len], DType::F32)?));
        first += r;
    }
    Ok(out)
}

fn upload_row(dev: &Device, chunks: &[(usize, Tensor)], row: usize, data: &[f32]) -> Result<()> {
    let (first, t) = chunks.iter().rev().find(|(f, _)| *f <= row).expect("row within the table");
    let len = data.len();
    t.view(t.name(), (row - first) * len, &[len])?.upload_f32(dev, data)?;
    Ok(())
}

/// A rough upper estimate of the device memory a run needs, made before any work:
/// weights and scene state, the content cache, and the activations the backward keeps
/// (dominated by the VAE's full-resolution levels: measured ≈ 9 tensors of
/// `N·C₀·S²` floats on the demo model; 12 are budgeted).
pub fn estimate_bytes(sd: &Sd15, scene: &GaussianScene, cameras: usize, cfg: &StyleConfig) -> u64 {
    let (n, s) = (cfg.views as u64, cfg.size as u64);
    let c0 = sd.vae.config.block_out_channels.first().copied().unwrap_or(128) as u64;
    let activations = 12 * n * c0 * s * s * 4;
    let unet_c0 = sd.unet.config.block_out_channels.first().copied().unwrap_or(320) as u64;
    let lat = (s / 8) * (s / 8);
    // GGA adds N× keys at each level; the taps and targets per used layer.
    let taps = cfg.layers.len() as u64 * 4 * n * unet_c0 * lat * 4;
    let cache = if cfg.recompute_content { 0 } else { cameras as u64 * cfg.layers.len() as u64 * unet_c0 * lat * 4 };
    let scene_b = scene.len() as u64 * (4 * 3 * scene.sh_coeffs() as u64 + 64 * n + 64);
    let render = n * 64 * s * s;
    activations + taps + cache + scene_b + render
}

impl Stylizer {
    /// Uploads the scene, computes the style keys/values and the content targets, and
    /// records the iteration graph. `progress(stage, done, total)` reports setup work.
    pub fn new(
        dev: &Device,
        inp: &StyleInputs<'_>,
        config: &StyleConfig,
        mut progress: impl FnMut(&str, usize, usize),
    ) -> Result<Stylizer> {
        let cfg = config.clone();
        let t_setup = std::time::Instant::now();
        let n = cfg.views;
        let c = inp.cameras.len();
        let s = cfg.size;
        let sd = inp.sd;
        if s == 0 || s % 64 != 0 {
            return Err(cfg_err("--size", format!("{s} is not a positive multiple of 64")));
        }
        if n == 0 || n > c {
            return Err(cfg_err("--views", format!("{n} views per iteration, but the scene has {c} cameras")));
        }
        if n > 64 {
            return Err(cfg_err("--views", format!("{n}: at most 64 views per iteration")));
        }
        let taps_total = sd.unet.tap_count();
        if cfg.layers.is_empty() {
            return Err(cfg_err("--layers", "no layers selected".into()));
        }
        if let Some(&bad) = cfg.layers.iter().find(|&&l| l >= taps_total) {
            return Err(cfg_err("--layers", format!("layer {bad} does not exist: the UNet has {taps_total} self-attention layers")));
        }
        let (rw, rh) = (inp.cameras[0].width, inp.cameras[0].height);
        if let Some(bad) = inp.cameras.iter().find(|cam| (cam.width, cam.height) != (rw, rh)) {
            return Err(cfg_err(
                "cameras",
                format!(
                    "camera '{}' renders at {}×{}, camera 0 at {rw}×{rh}: one render size for all views",
                    bad.img_name, bad.width, bad.height
                ),
            ));
        }
        if let Some(p) = inp.content_photos {
            if p.len() != c {
                return Err(cfg_err("--content-images", format!("{} photos for {c} cameras", p.len())));
            }
        }
        let layers = cfg.layers.clone();
        let nl = layers.len();
        let need = estimate_bytes(sd, inp.scene, c, &cfg);
        let have = dev.info().device_local_heap;
        if need > have / 10 * 9 {
            let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
            return Err(cfg_err(
                "memory",
                format!(
                    "this run needs about {:.1} GiB of device memory (size {s}, {n} views, {c} cameras) and the device has {:.1} GiB; try --size {}, --views {}{}",
                    gib(need),
                    gib(have),
                    (s / 2).max(64) / 64 * 64,
                    (n / 2).max(1),
                    if cfg.recompute_content { "" } else { " or --recompute-content" }
                ),
            ));
        }

        // Scene (original colours first: content targets are renders of the original).
        let scene = crate::render::upload_scene(dev, "scene", inp.scene)?;
        let splat_cfg =
            SplatConfig { slots: n, background: if cfg.white_background { [1.0; 3] } else { [0.0; 3] }, ..SplatConfig::new(rw, rh) };
        let splat = Splat::new(dev, "splat", &scene, c, splat_cfg.clone())?;
        let table: Vec<f32> = inp.cameras.iter().flat_map(|cam| camera_table_row(cam, rw, rh)).collect();
        splat.cameras.upload_f32(dev, &table)?;

        let timestep = Tensor::new(dev, "unet.timestep", &[1], DType::F32)?;
        timestep.upload_f32(dev, &[1.0])?;

        // Setup 1: the text embedding and the style keys/values.
        progress("style", 0, 1);
        let text_dim = sd.clip.config.hidden_size;
        let text = Tensor::new(dev, "text_embedding", &[77, text_dim], DType::F32)?;
        let mut style_kv: Vec<(Tensor, Tensor)> = vec![];
        {
            let mut g = Graph::new(dev, "setup.style");
            let ids = Tensor::new(dev, "text_encoder.ids", &[77], DType::U32)?;
            ids.upload_u32(dev, &empty_prompt_tokens())?;
            sd.clip.forward(&mut g, "text_encoder", &ids, Some(&text))?;
            let src = Tensor::new(dev, "style.file", &[1, 3, inp.style.height, inp.style.width], DType::F32)?;
            src.upload_f32(dev, &inp.style.data)?;
            let img = Tensor::transient(dev, "style.resized", &[1, 3, s, s], DType::F32);
            resize(&mut g, "style.resize", Resize::Bicubic, &src, &img)?;
            let mut tape = Tape::new();
            let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: false };
            let z = sd.vae.forward(&mut net, "style.vae", &img)?;
            let taps = sd.unet.forward(&mut net, "style.unet", &z, &timestep, &text)?;
            for &l in &layers {
                let k = Tensor::new(dev, &format!("style.{l}.k"), taps[l].k.shape(), DType::F32)?;
                let v = Tensor::new(dev, &format!("style.{l}.v"), taps[l].v.shape(), DType::F32)?;
                core::copy(&mut g, &format!("style.{l}.k.keep"), &taps[l].k, &k)?;
                core::copy(&mut g, &format!("style.{l}.v.keep"), &taps[l].v, &v)?;
                style_kv.push((k, v));
            }
            g.build()?.run()?;
        }
        progress("style", 1, 1);

        // Content targets: per camera and used layer, the plain self-attention output.
        let tap_shapes: Vec<Vec<usize>> = {
            // Shapes from the style taps: [1, heads, tokens, head_dim] at size S.
            style_kv.iter().map(|(k, _)| k.shape().to_vec()).collect()
        };
        let lens: Vec<usize> = tap_shapes.iter().map(|sh| sh.iter().product()).collect();
        let per_camera: u64 = lens.iter().map(|&l| l as u64 * 4).sum();
        let cache_bytes = per_camera * c as u64;
        let budget = (dev.info().device_local_heap / 4).min(16 << 30);
        let content_mode = if cfg.recompute_content || cache_bytes > budget { ContentMode::Recomputed } else { ContentMode::Cached };
        let photo_table = match inp.content_photos {
            Some(photos) => {
                let t = chunked_table(dev, "content.photos", c, 3 * s * s)?;
                for (i, p) in photos.iter().enumerate() {
                    upload_row(dev, &t, i, &resize_rgb(p, s))?;
                }
                Some(t)
            }
            None => None,
        };
        let mut cache: Vec<Vec<(usize, Tensor)>> = vec![];
        if content_mode == ContentMode::Cached {
            for (li, &l) in layers.iter().enumerate() {
                cache.push(chunked_table(dev, &format!("content.cache.{l}"), c, lens[li])?);
            }
            let staging: Vec<Tensor> = layers
                .iter()
                .zip(&lens)
                .map(|(l, &len)| Tensor::new(dev, &format!("content.staging.{l}"), &[n, len], DType::F32))
                .collect::<std::result::Result<_, _>>()?;
            let mut g = Graph::new(dev, "setup.content");
            let source = match &photo_table {
                Some(t) => ContentSource::Photos(t.clone()),
                None => ContentSource::Render(Box::new(Splat::new(dev, "content.splat", &scene, c, splat_cfg.clone())?)),
            };
            if let ContentSource::Render(sp) = &source {
                sp.cameras.upload_f32(dev, &table)?;
            }
            let views = match &source {
                ContentSource::Render(sp) => sp.views.clone(),
                ContentSource::Photos(_) => Tensor::new(dev, "content.views", &[n], DType::U32)?,
            };
            {
                let mut tape = Tape::new();
                let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: false };
                let img = content_images(&mut net, "content", &source, &views, s, n)?;
                let z = sd.vae.forward(&mut net, "content.vae", &img)?;
                let taps = sd.unet.forward(&mut net, "content.unet", &z, &timestep, &text)?;
                for (li, &l) in layers.iter().enumerate() {
                    core::copy(net.g, &format!("content.{l}.keep"), &taps[l].out.reshape(&[n, lens[li]])?, &staging[li])?;
                }
            }
            let exec = g.build()?;
            let mut done = 0;
            while done < c {
                let batch: Vec<u32> = (0..n).map(|i| (done + i).min(c - 1) as u32).collect();
                views.upload_u32(dev, &batch)?;
                exec.run()?;
                if let ContentSource::Render(sp) = &source {
                    sp.check_overflow(dev)?;
                    // A camera that sees none of the scene (cameras of another scene, or
                    // a wrong coordinate convention) would optimise nothing: refuse.
                    let depth = sp.depth_map.download_f32(dev)?;
                    let hw = (rw * rh) as usize;
                    for (slot, &cam) in batch.iter().enumerate() {
                        if depth[slot * hw..(slot + 1) * hw].iter().all(|&z| z <= 0.0) {
                            let cam = &inp.cameras[cam as usize];
                            return Err(cfg_err(
                                "cameras",
                                format!(
                                    "camera '{}' (id {}) sees none of the scene: do the cameras belong to this scene?",
                                    cam.img_name, cam.id
                                ),
                            ));
                        }
                    }
                }
                for (li, st) in staging.iter().enumerate() {
                    let data = st.download_f32(dev)?;
                    for (slot, &cam) in batch.iter().enumerate() {
                        if (cam as usize) >= done {
                            upload_row(dev, &cache[li], cam as usize, &data[slot * lens[li]..(slot + 1) * lens[li]])?;
                        }
                    }
                }
                done = (done + n).min(c);
                progress("content", done, c);
            }
        }

        // Grey init of the optimised colours.
        if cfg.grey_init {
            let mut sh = inp.scene.sh.clone();
            grey_sh(&mut sh);
            scene.sh.upload_f32(dev, &sh)?;
        }

        let k = inp.scene.sh_coeffs();
        let zeros = vec![0f32; scene.sh.len()];
        let mk = |name: &str| -> Result<Tensor> {
            let t = Tensor::new(dev, name, scene.sh.shape(), DType::F32)?;
            t.upload_f32(dev, &zeros)?;
            Ok(t)
        };
        let d_sh = mk("scene.sh.grad")?;
        let adam_m = mk("adam.m")?;
        let adam_v = mk("adam.v")?;
        let step = Tensor::new(dev, "iteration", &[1], DType::U32)?;
        step.upload_u32(dev, &[0])?;
        let rows: Vec<u32> = match inp.probe_views {
            Some(v) => {
                if v.len() != n {
                    return Err(cfg_err("--views", format!("{} views given, the graph has {n} slots", v.len())));
                }
                if let Some(&bad) = v.iter().find(|&&i| i >= c) {
                    return Err(cfg_err("--views", format!("camera {bad} does not exist ({c} cameras)")));
                }
                v.iter().map(|&i| i as u32).collect()
            }
            None => make_schedule(inp.cameras, n, cfg.iters.max(1), cfg.view_order, cfg.seed),
        };
        let schedule = Tensor::new(dev, "schedule", &[rows.len() / n, n], DType::U32)?;
        schedule.upload_u32(dev, &rows)?;
        let hist_rows = cfg.iters.max(1);
        let cols = history_columns(nl);
        let history = Tensor::new_readback(dev, "history", &[hist_rows, cols], DType::F32)?;
        history.upload_f32(dev, &vec![f32::NAN; hist_rows * cols])?;

        // The iteration graph.
        let optimise = inp.probe_views.is_none();
        let mut g = Graph::new(dev, if optimise { "iteration" } else { "probe" });
        schedule_views(&mut g, "schedule", &schedule, &step, &splat.views)?;
        let content_source = if content_mode == ContentMode::Recomputed {
            Some(match &photo_table {
                Some(t) => ContentSource::Photos(t.clone()),
                None => {
                    // A frozen copy of the original colours for the content renders.
                    let mut orig = scene.clone();
                    orig.sh = Tensor::new(dev, "scene.sh.original", scene.sh.shape(), DType::F32)?;
                    orig.sh.upload_f32(dev, &inp.scene.sh)?;
                    let sp = Splat::new(dev, "content.splat", &orig, c, splat_cfg.clone())?;
                    sp.cameras.upload_f32(dev, &table)?;
                    schedule_views(&mut g, "content.schedule", &schedule, &step, &sp.views)?;
                    ContentSource::Render(Box::new(sp))
                }
            })
        } else {
            None
        };
        splat.record_forward(&mut g)?;
        let res_list = sd.unet.attention_resolutions(s / 8);
        let persistent = !optimise || inp.keep_geometry;
        let mut corr = vec![];
        for &r in &res_list {
            let name = format!("gga.{r}");
            let cr = if persistent { Correspondences::persistent(&g, &name, n, r)? } else { Correspondences::transient(&g, &name, n, r) };
            cr.record(&mut g, &name, &splat.cameras, &splat.views, &splat.depth_map, cfg.occlusion_test)?;
            corr.push(cr);
        }
        let guidance = Guidance { maps: corr.iter().map(|cr| (cr.res, cr.grid.clone(), cr.visible.clone())).collect() };

        let mut tape = Tape::new();
        // Content targets recomputed in the graph (no gradient).
        let content_taps: Option<Vec<Tap>> = match &content_source {
            Some(src) => {
                let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: false };
                let img = content_images(&mut net, "content", src, &splat.views, s, n)?;
                let z = sd.vae.forward(&mut net, "content.vae", &img)?;
                Some(sd.unet.forward(&mut net, "content.unet", &z, &timestep, &text)?)
            }
            None => None,
        };
        // The optimised branch.
        let (work_image, taps) = {
            let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: true };
            let img = net.clamp("render.clamp", &splat.image, 0.0, 1.0)?;
            let img = resize_net(&mut net, "render.resize", &img, s)?;
            let z = sd.vae.forward(&mut net, "vae", &img)?;
            let mut z = net.clamp("latent.clamp", &z, -4.0, 4.0)?;
            if cfg.add_noise {
                let a = ALPHA_BAR_1.sqrt() as f32;
                let sigma = (1.0 - ALPHA_BAR_1).sqrt() as f32;
                let eps = net.tensor_f32("latent.noise", z.shape());
                noise(net.g, "latent.noise", &step, &eps, cfg.seed as u32, sigma)?;
                let zs = net.affine("latent.scale", &z, a, 0.0)?;
                z = net.add("latent.add_noise", &zs, &eps)?;
            }
            let taps = sd.unet.forward_guided(&mut net, "unet", &z, &timestep, &text, Some(&guidance))?;
            (img, taps)
        };

        let mut loss = AttentionLoss::new(&g, "loss", nl, cfg.content_weight)?;
        loss.style_weight = cfg.style_weight;
        loss.begin(&mut g, "loss")?;
        let mut inputs = vec![];
        for (li, &l) in layers.iter().enumerate() {
            let t = &taps[l];
            let (sk, sv) = &style_kv[li];
            let [_, h, nq, d] = [t.q.shape()[0], t.q.shape()[1], t.q.shape()[2], t.q.shape()[3]];
            let per = h * nq * d;
            // A^s = softmax(Q_N K_sᵀ/√d) V_s per view: the rendered queries on the style's keys.
            let target = Tensor::transient(dev, &format!("loss.{l}.style_target"), t.q.shape(), DType::F32);
            let lse = Tensor::transient(dev, &format!("loss.{l}.style_target.lse"), &[n, h, nq], DType::F32);
            let att = Attention::new(1, h, nq, sk.shape()[2], d);
            for b in 0..n {
                let qb = t.q.view(&format!("{}.view{b}", t.q.name()), b * per, &[1, h, nq, d])?;
                let ob = target.view(&format!("loss.{l}.style_target.view{b}"), b * per, &[1, h, nq, d])?;
                let lb = lse.view(&format!("loss.{l}.style_target.lse.view{b}"), b * h * nq, &[1, h, nq])?;
                let io = AttentionIo { q: &qb, k: sk, v: sv, keys: Keys::Plain { bias: None }, o: &ob, lse: &lb };
                att.forward(&mut g, &format!("loss.{l}.style_target.{b}"), &io)?;
            }
            let content = match &content_taps {
                Some(ct) => ct[l].out.clone(),
                None => {
                    let out = Tensor::transient(dev, &format!("loss.{l}.content_target"), &[n, per], DType::F32);
                    gather_rows(&mut g, &format!("loss.{l}.content_target"), &cache[li], &splat.views, &out)?;
                    out.reshape(t.out.shape())?
                }
            };
            let cr = corr.iter().find(|cr| cr.res * cr.res == nq).ok_or_else(|| EngineError::Tensor {
                tensor: t.out.name().into(),
                reason: format!("no correspondences for {nq} tokens"),
            })?;
            let mask = cr.mask.reshape(&[n, nq])?;
            loss.forward(&mut g, &format!("loss.{l}"), li, LayerInputs { taps: &t.out, style: &target, content: &content, mask: &mask })?;
            inputs.push((target, content, mask));
        }
        record_row(&mut g, "history.loss", &loss.total, &step, &history, 0, 0)?;
        record_row(&mut g, "history.style", &loss.loss_style, &step, &history, 1, 0)?;
        record_row(&mut g, "history.content", &loss.loss_content, &step, &history, 1 + nl, 0)?;

        let mut grads = Grads::new();
        for (li, &l) in layers.iter().enumerate() {
            let t = &taps[l];
            let (target, content, mask) = &inputs[li];
            let d_tap = Tensor::transient(dev, &format!("loss.{l}.d_tap"), t.out.shape(), DType::F32);
            loss.backward(&mut g, &format!("loss.{l}"), li, LayerInputs { taps: &t.out, style: target, content, mask }, &d_tap, 1.0)?;
            grads.seed(&t.out, d_tap);
        }
        tape.backward(&mut g, &mut grads)?;
        let d_image = match grads.get(&splat.image) {
            Some(d) => d,
            None => {
                let z = Tensor::transient(dev, "splat.d_image.zero", splat.image.shape(), DType::F32);
                core::fill(&mut g, "splat.d_image.zero", &z, 0.0)?;
                z
            }
        };
        splat.record_backward(&mut g, &d_image, &d_sh)?;
        if optimise {
            let adam = AdamConfig { lr0: cfg.lr_dc, lr1: cfg.lr_rest, ..AdamConfig::sh(k) };
            adam_step(&mut g, "adam", &scene.sh, &d_sh, &adam_m, &adam_v, &step, &adam)?;
            let guard_hist = Tensor::transient(dev, "guard.hist", &[n, BRIGHTNESS_BINS], DType::U32);
            let guard_out = Tensor::new(dev, "guard.out", &[2], DType::F32)?;
            let gcfg = GuardConfig { enabled: cfg.brightness_guard, ..GuardConfig::default() };
            brightness_guard(&mut g, "guard", &work_image, &step, &guard_hist, &guard_out, &[&scene.sh], &gcfg)?;
            record_row(&mut g, "history.guard", &guard_out, &step, &history, 1 + 2 * nl, 1)?;
        }
        let exec = g.build().map_err(|e| match e {
            EngineError::Alloc { name, bytes, reason } => cfg_err(
                "memory",
                format!(
                    "the iteration needs more device memory than is free ({name}: {bytes} bytes, {reason}); try a smaller --size, fewer --views, or --recompute-content"
                ),
            ),
            e => e.into(),
        })?;
        let probe = if persistent { Some(ProbeTensors { corr }) } else { None };
        Ok(Stylizer {
            dev: dev.clone(),
            config: cfg,
            scene,
            splat,
            d_sh,
            adam_m,
            adam_v,
            step,
            schedule,
            history,
            loss,
            probe,
            content_mode,
            content_cache_bytes: if content_mode == ContentMode::Cached { cache_bytes } else { 0 },
            cameras: c,
            exec,
            setup_seconds: t_setup.elapsed().as_secs_f64(),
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

    /// Restores SH, Adam moments, the iteration counter and the history (resume).
    pub fn restore(&self, sh: &[f32], m: &[f32], v: &[f32], step: u32, history: &[f32]) -> Result<()> {
        self.scene.sh.upload_f32(&self.dev, sh)?;
        self.adam_m.upload_f32(&self.dev, m)?;
        self.adam_v.upload_f32(&self.dev, v)?;
        self.step.upload_u32(&self.dev, &[step])?;
        let mut h = self.history.read_mapped_f32()?;
        let n = history.len().min(h.len());
        h[..n].copy_from_slice(&history[..n]);
        self.history.upload_f32(&self.dev, &h)?;
        Ok(())
    }
}
