//! What decides a run ([`StyleConfig`], docs/method.md §3–§6), its checks before any
//! work (settings in range, the memory estimate), and the loss history's layout.
use crate::scene::{Camera, GaussianScene};
use crate::sd::{Result, Sd15, SdError};
use crate::stylize::schedule::ViewOrder;

/// ᾱ at t = 1 of SD1.5's schedule (docs/method.md §3, [`StyleConfig::add_noise`]).
pub const ALPHA_BAR_1: f64 = 0.998296;

/// Everything that decides what a run computes (docs/method.md §3–§6); `run.json` stores it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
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
    /// The brightness guard of docs/method.md §6.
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
    /// Activation precision of the VAE encoder and the UNet (docs/precision.md); the
    /// model must be loaded with the same weight dtype ([`Precision::dtype`]). Runs
    /// recorded before the field existed were f32.
    #[serde(default = "precision_f32")]
    pub precision: Precision,
}

fn one() -> f32 {
    1.0
}

fn precision_f32() -> Precision {
    Precision::F32
}

/// Activation (and weight) precision of the VAE encoder and the UNet: f32 throughout, or
/// f16 storage with f32 arithmetic inside every kernel (accumulations, GroupNorm and
/// LayerNorm statistics, softmax, the loss and the gradient scatters stay f32; see
/// docs/precision.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 activations and weights.
    F32,
    /// f16 activations and weights.
    F16,
}

/// A string that names no precision.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown precision '{0}': expected f32 or f16")]
pub struct ParsePrecisionError(pub String);

impl Precision {
    /// The name `--precision` takes.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
        }
    }

    /// The weight and activation dtype.
    pub fn dtype(self) -> dstyle_engine::DType {
        match self {
            Precision::F32 => dstyle_engine::DType::F32,
            Precision::F16 => dstyle_engine::DType::F16,
        }
    }

    /// The precision of a loaded model's dtype (None for a non-float dtype).
    pub fn of(dtype: dstyle_engine::DType) -> Option<Precision> {
        match dtype {
            dstyle_engine::DType::F32 => Some(Precision::F32),
            dstyle_engine::DType::F16 => Some(Precision::F16),
            _ => None,
        }
    }

    /// Whether the device runs f16 activations: 16-bit storage buffers and f16 shader
    /// arithmetic.
    pub fn f16_supported(dev: &dstyle_engine::Device) -> bool {
        dev.features().storage_f16 && dev.features().shader_f16
    }

    /// The default on `dev`: f16 where the device has 16-bit storage and f16 arithmetic,
    /// except on CPU devices (lavapipe), where f16 storage only adds conversions to the
    /// f32 arithmetic and f32 stays the default.
    pub fn default_for(dev: &dstyle_engine::Device) -> Precision {
        Precision::default_for_adapter(dev.info(), dev.features())
    }

    /// [`Precision::default_for`] of an adapter before it is opened (`info`).
    pub fn default_for_adapter(info: &dstyle_engine::DeviceInfo, f: &dstyle_engine::Features) -> Precision {
        let cpu = info.device_type == dstyle_engine::vk::PhysicalDeviceType::CPU;
        if !cpu && f.storage_f16 && f.shader_f16 {
            Precision::F16
        } else {
            Precision::F32
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Precision {
    type Err = ParsePrecisionError;
    fn from_str(s: &str) -> std::result::Result<Precision, ParsePrecisionError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" | "fp32" | "float32" => Ok(Precision::F32),
            "f16" | "fp16" | "float16" | "half" => Ok(Precision::F16),
            _ => Err(ParsePrecisionError(s.to_string())),
        }
    }
}

/// Checks `cfg.precision` against the device and the loaded model's weights.
pub fn check_precision(cfg: &StyleConfig, sd: &Sd15, dev: &dstyle_engine::Device) -> Result<()> {
    if cfg.precision == Precision::F16 && !Precision::f16_supported(dev) {
        return Err(setting(
            "precision",
            format!("f16 needs 16-bit storage buffers and f16 shader arithmetic, which '{}' lacks; use f32", dev.info().name),
        ));
    }
    let (unet, vae) = (sd.unet.dtype(), sd.vae.dtype());
    if unet != vae || Precision::of(unet) != Some(cfg.precision) {
        return Err(setting(
            "precision",
            format!(
                "{} activations, but the model's weights were loaded as {unet:?} (UNet) / {vae:?} (VAE): load it with dtype {:?}",
                cfg.precision,
                cfg.precision.dtype()
            ),
        ));
    }
    Ok(())
}

impl StyleConfig {
    /// The method's defaults (docs/method.md) at a working size and view count.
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
            precision: Precision::F32,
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

/// A rough upper estimate of the device memory a run needs, made before any work:
/// weights and scene state, the content cache, and the activations the backward keeps
/// (dominated by the VAE's full-resolution levels: measured ≈ 9 tensors of
/// `N·C₀·S²` floats on the demo model; 12 are budgeted, of 2 bytes each at f16).
pub fn estimate_bytes(sd: &Sd15, scene: &GaussianScene, cameras: usize, cfg: &StyleConfig) -> u64 {
    let (n, s) = (cfg.views as u64, cfg.size as u64);
    let c0 = sd.vae.config.block_out_channels.first().copied().unwrap_or(128) as u64;
    let activations = 12 * n * c0 * s * s * cfg.precision.dtype().size();
    let unet_c0 = sd.unet.config.block_out_channels.first().copied().unwrap_or(320) as u64;
    let lat = (s / 8) * (s / 8);
    // GGA adds N× keys at each level; the taps and targets per used layer.
    let taps = cfg.layers.len() as u64 * 4 * n * unet_c0 * lat * 4;
    let cache = if cfg.recompute_content { 0 } else { cameras as u64 * cfg.layers.len() as u64 * unet_c0 * lat * 4 };
    let scene_b = scene.len() as u64 * (4 * 3 * scene.sh_coeffs() as u64 + 64 * n + 64);
    let render = n * 64 * s * s;
    activations + taps + cache + scene_b + render
}

/// An out-of-range setting, naming the config field (or [`super::StyleInputs`] member).
pub fn setting(field: &'static str, reason: impl Into<String>) -> SdError {
    SdError::Setting { field, reason: reason.into() }
}

/// Settings that would make a run at `cfg` smaller: half the size (a multiple of 64),
/// half the views, and recomputing content targets when they are cached.
pub fn smaller(cfg: &StyleConfig) -> Vec<(&'static str, String)> {
    let mut out = vec![("size", ((cfg.size / 2).max(64) / 64 * 64).to_string()), ("views", (cfg.views / 2).max(1).to_string())];
    if !cfg.recompute_content {
        out.push(("recompute_content", "true".into()));
    }
    out
}

/// What the checks look at besides the configuration.
#[derive(Debug, Clone, Copy)]
pub struct Checked<'a> {
    /// Self-attention layers of the UNet.
    pub taps: usize,
    /// Every camera (one render size for all).
    pub cameras: &'a [Camera],
    /// Number of content photos, if given.
    pub photos: Option<usize>,
    /// Fixed views of a probe.
    pub probe_views: Option<&'a [usize]>,
}

/// Checks every setting before any work; the errors name the field.
pub fn validate(cfg: &StyleConfig, x: &Checked<'_>) -> Result<()> {
    let (n, c, s) = (cfg.views, x.cameras.len(), cfg.size);
    if s == 0 || s % 64 != 0 {
        return Err(setting("size", format!("{s} is not a positive multiple of 64")));
    }
    if n == 0 || n > c {
        return Err(setting("views", format!("{n} views per iteration, but the scene has {c} cameras")));
    }
    if n > 64 {
        return Err(setting("views", format!("{n}: at most 64 views per iteration")));
    }
    if cfg.layers.is_empty() {
        return Err(setting("layers", "no layers selected"));
    }
    if let Some(&bad) = cfg.layers.iter().find(|&&l| l >= x.taps) {
        return Err(setting("layers", format!("layer {bad} does not exist: the UNet has {} self-attention layers", x.taps)));
    }
    let (rw, rh) = (x.cameras[0].width, x.cameras[0].height);
    if let Some(bad) = x.cameras.iter().find(|cam| (cam.width, cam.height) != (rw, rh)) {
        return Err(setting(
            "cameras",
            format!(
                "camera '{}' renders at {}×{}, camera 0 at {rw}×{rh}: one render size for all views",
                bad.img_name, bad.width, bad.height
            ),
        ));
    }
    if let Some(p) = x.photos {
        if p != c {
            return Err(setting("content_photos", format!("{p} photos for {c} cameras")));
        }
    }
    if let Some(v) = x.probe_views {
        if v.len() != n {
            return Err(setting("probe_views", format!("{} views given, the graph has {n} slots", v.len())));
        }
        if let Some(&bad) = v.iter().find(|&&i| i >= c) {
            return Err(setting("probe_views", format!("camera {bad} does not exist ({c} cameras)")));
        }
    }
    Ok(())
}

/// Refuses a run whose [`estimate_bytes`] exceeds 90 % of `heap`: the device memory available
/// ([`dstyle_engine::Device::memory_available`]: free now with `VK_EXT_memory_budget`, else the
/// device-local heap).
pub fn check_memory(sd: &Sd15, scene: &GaussianScene, cameras: usize, cfg: &StyleConfig, heap: u64) -> Result<()> {
    let need = estimate_bytes(sd, scene, cameras, cfg);
    if need > heap / 10 * 9 {
        let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
        return Err(SdError::Memory {
            reason: format!(
                "this run needs about {:.1} GiB of device memory (size {}, {} views, {cameras} cameras) and the device has {:.1} GiB available",
                gib(need),
                cfg.size,
                cfg.views,
                gib(heap)
            ),
            try_instead: smaller(cfg),
        });
    }
    Ok(())
}
