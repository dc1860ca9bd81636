//! One whole DiffStyle3D iteration on the device, split by stage: the [`Stylizer`]'s
//! recorded graph replayed, per-node timestamps grouped by [`crate::stylize::stages`].
//! [`build`] is the one adapter to the stylisation API.
use super::flops::{unet, vae_encoder};
use super::peaks::{percent, Peaks};
use crate::scene::demo::{demo_cameras, demo_scene};
use crate::sd::config::{ClipConfig, UNetConfig, VaeConfig};
use crate::sd::Result;
use crate::sd::Sd15;
use crate::stylize::demo::{demo_model_as, demo_style};
use crate::stylize::{stages, Precision, StyleConfig, StyleInputs, Stylizer};
use dstyle_engine::{DType, Device, Profile};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// Iterations of a whole scene, for the projection (docs/method.md §6's schedule).
pub const SCENE_ITERATIONS: usize = 600;

/// Which model the iteration runs.
#[derive(Debug, Clone, PartialEq)]
pub enum Model {
    /// The small random-weight model of the SD1.5 layout (`stylize::demo`), for CPU devices.
    Demo,
    /// The full-size SD1.5 layout (diffusers defaults) with random weights.
    Sd15Random,
    /// SD1.5 weights from a diffusers folder or a single file.
    Weights(PathBuf),
}

/// What to time.
#[derive(Debug, Clone)]
pub struct Spec {
    /// Working size (the renders are resized to this square).
    pub size: usize,
    /// Views per iteration N.
    pub views: usize,
    /// Gaussians of the demo scene.
    pub gaussians: usize,
    /// The model.
    pub model: Model,
    /// f16 storage for the VAE and UNet (f32 arithmetic).
    pub f16: bool,
    /// Untimed replays first (pipeline JIT, caches).
    pub warmup: usize,
    /// Timed replays.
    pub iters: usize,
    /// Write the PyTorch peer's inputs here (`bench::peer`).
    pub peer_dir: Option<PathBuf>,
}

/// One stage of the iteration.
#[derive(Debug, Clone, Serialize)]
pub struct StageRow {
    /// Stage name ([`stages::STAGES`]).
    pub stage: String,
    /// Mean device milliseconds per iteration.
    pub ms: f64,
    /// Counted FLOPs (model stages only, see `bench::flops`).
    pub gflop: Option<f64>,
    /// Achieved TFLOPS.
    pub tflops: Option<f64>,
    /// Percent of the f32 SIMT peak.
    pub pct_f32_peak: Option<f64>,
    /// Percent of the f16 matrix peak (f16 runs).
    pub pct_f16_matrix_peak: Option<f64>,
    /// Percent of the f32 multiply-add rate measured on the device.
    pub pct_f32_attained: Option<f64>,
}

/// The iteration's timings.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Model description.
    pub model: String,
    /// Storage dtype of the model.
    pub dtype: String,
    /// Working size.
    pub size: usize,
    /// Views N.
    pub views: usize,
    /// Gaussians.
    pub gaussians: usize,
    /// Seconds to build the stylizer (weights, targets, recording).
    pub setup_s: f64,
    /// Mean wall-clock seconds per iteration (submit to completion).
    pub s_per_iteration: f64,
    /// Mean device seconds per iteration (timestamps).
    pub device_s_per_iteration: f64,
    /// Projected seconds for a scene of [`SCENE_ITERATIONS`] iterations (wall).
    pub projected_s_per_scene: f64,
    /// Peak device memory of the iteration graph (persistent tensors + planned arenas).
    pub peak_device_bytes: u64,
    /// Per-stage split.
    pub stages: Vec<StageRow>,
}

/// Builds the stylizer for `spec`: the one place that knows the stylisation API.
pub fn build(dev: &Device, spec: &Spec) -> Result<(Stylizer, String, Sd15)> {
    let dtype = if spec.f16 { DType::F16 } else { DType::F32 };
    let (sd, name) = match &spec.model {
        Model::Demo => (demo_model_as(dev, 0, dtype)?, "demo (SD1.5 layout, small widths, random weights)".to_string()),
        Model::Sd15Random => (
            Sd15::random(dev, dtype, 0, ClipConfig::default(), VaeConfig::default(), UNetConfig::default())?,
            "SD1.5 layout, full size, random weights".to_string(),
        ),
        Model::Weights(p) => (Sd15::load(dev, p, dtype)?, format!("SD1.5 weights {}", p.display())),
    };
    let scene = demo_scene(spec.gaussians);
    let cams = demo_cameras(8, spec.size as u32, spec.size as u32);
    let style = demo_style();
    let mut cfg = StyleConfig::defaults(spec.size, spec.views, (0..sd.unet.tap_count()).collect());
    cfg.iters = spec.warmup + spec.iters;
    cfg.precision = if spec.f16 { Precision::F16 } else { Precision::F32 };
    let inputs = StyleInputs {
        sd: &sd,
        scene: &scene,
        cameras: &cams,
        style: &style,
        content_photos: None,
        probe_views: None,
        keep_geometry: false,
    };
    let st = Stylizer::new(dev, &inputs, &cfg, |_, _, _| {})?;
    Ok((st, name, sd))
}

/// Builds, warms up and times the iteration.
pub fn run(dev: &Device, spec: &Spec, peaks: Peaks) -> Result<Report> {
    let peak = peaks.table;
    let t0 = Instant::now();
    let (st, model, sd) = build(dev, spec)?;
    let setup_s = t0.elapsed().as_secs_f64();
    for _ in 0..spec.warmup {
        st.wait(st.submit()?)?;
    }
    let k = spec.iters.max(1);
    let (mut wall, mut device) = (0.0, 0.0);
    let mut sums: Vec<(&'static str, f64)> = stages::STAGES.iter().map(|&s| (s, 0.0)).collect();
    for _ in 0..k {
        let t = Instant::now();
        st.wait(st.submit()?)?;
        wall += t.elapsed().as_secs_f64();
        let p: Profile = st.exec().profile()?;
        device += p.total_ms() * 1e-3;
        for (acc, (_, ms)) in sums.iter_mut().zip(stages::split(&p)) {
            acc.1 += ms;
        }
    }
    st.splat.check_overflow(dev)?;
    if let Some(dir) = &spec.peer_dir {
        super::peer::write_inputs(dev, &st, &sd.clip.config, &sd.vae.config, &sd.unet.config, st.scene.sh.shape()[1], dir)?;
    }
    let kf = k as f64;
    let vae = vae_encoder(&sd.vae.config, spec.views, spec.size);
    let un = unet(&sd.unet.config, spec.views, spec.size / 8);
    let stages = sums
        .into_iter()
        .map(|(stage, total)| {
            let ms = total / kf;
            let flops = match stage {
                "VAE forward" => Some(vae.forward),
                "VAE backward" => Some(vae.backward),
                "UNet forward (GGA attn1)" => Some(un.forward),
                "UNet backward" => Some(un.backward),
                _ => None,
            };
            let ok = |f: f64| ms > 0.0 && f > 0.0;
            StageRow {
                stage: stage.to_string(),
                ms,
                gflop: flops.map(|f| f * 1e-9),
                tflops: flops.filter(|&f| ok(f)).map(|f| f / (ms * 1e-3) * 1e-12),
                pct_f32_peak: flops.filter(|&f| ok(f)).zip(peak).map(|(f, p)| percent(f, ms, p.f32_tflops)),
                pct_f16_matrix_peak: flops.filter(|&f| ok(f) && spec.f16).zip(peak).map(|(f, p)| percent(f, ms, p.f16_matrix_tflops)),
                pct_f32_attained: flops.filter(|&f| ok(f)).zip(peaks.attained_f32_tflops).map(|(f, t)| percent(f, ms, t)),
            }
        })
        .collect();
    Ok(Report {
        model,
        dtype: if spec.f16 { "f16" } else { "f32" }.into(),
        size: spec.size,
        views: spec.views,
        gaussians: spec.gaussians,
        setup_s,
        s_per_iteration: wall / kf,
        device_s_per_iteration: device / kf,
        projected_s_per_scene: wall / kf * SCENE_ITERATIONS as f64,
        peak_device_bytes: st.exec().memory().peak_bytes(),
        stages,
    })
}
