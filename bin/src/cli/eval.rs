//! `dstyle-vk eval`: the geometric short- and long-range consistency of a scene's renders
//! (docs/method.md §8), printed as a table and written as JSON. The metric itself is
//! `dstyle_vk::eval::consistency`; see its module docs for the warp direction and tests.
use super::Global;
use anyhow::Context;
use dstyle_vk::eval::{consistency, load_inputs, require_visible, ConsistencyReport, EvalError};
use dstyle_vk::kernels::render::splat::SplatConfig;
use dstyle_vk::render::{check_render_fits, render_all, DeviceLimits};
use dstyle_vk::scene::{write_atomic, SceneError};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Options of `eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The scene: a 3DGS PLY, or a 3DGS output folder (highest iteration + cameras.json).
    #[arg(long)]
    pub scene: PathBuf,
    /// Cameras: a cameras.json or a COLMAP sparse model folder (default: the folder's cameras.json).
    #[arg(long)]
    pub cameras: Option<PathBuf>,
    /// Render size WxH for every camera (focal lengths scale with it).
    #[arg(long, conflicts_with = "scale")]
    pub size: Option<String>,
    /// Scale every camera's own resolution by this factor.
    #[arg(long)]
    pub scale: Option<f64>,
    /// Output JSON file.
    #[arg(long)]
    pub out: PathBuf,
    /// White background instead of black.
    #[arg(long)]
    pub white_background: bool,
    /// Mip-Splatting antialiased mode (Inria's 2024 flag).
    #[arg(long)]
    pub antialias: bool,
    /// Views rendered per replay of the recorded graph.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
}

/// What `eval` writes: the inputs, then the report's fields.
#[derive(Serialize)]
struct EvalJson<'a> {
    scene: &'a Path,
    ply_gaussians: usize,
    cameras_file: &'a Path,
    render_sizes: Vec<[u32; 2]>,
    device: String,
    render_seconds: f64,
    metric_seconds: f64,
    #[serde(flatten)]
    report: &'a ConsistencyReport,
}

/// A usage error that exits with code 2 (bad input).
fn usage(what: &str, problem: String) -> anyhow::Error {
    SceneError::Bad { file: what.into(), problem }.into()
}

fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let parsed = s.split_once(['x', 'X']).and_then(|(w, h)| Some((w.trim().parse::<u32>().ok()?, h.trim().parse::<u32>().ok()?)));
    match parsed {
        Some((w, h)) if (1..=16384).contains(&w) && (1..=16384).contains(&h) => Ok((w, h)),
        _ => Err(usage("--size", format!("'{s}': expected WxH with each side 1..16384"))),
    }
}

pub fn eval(g: &Global, a: &EvalArgs) -> anyhow::Result<()> {
    if a.out.is_dir() {
        return Err(usage("--out", format!("{} is a folder; give the JSON file to write", a.out.display())));
    }
    let (scene, mut cams, cam_path) = load_inputs(&a.scene, a.cameras.as_deref())?;
    if let Some(s) = &a.size {
        let (w, h) = parse_size(s)?;
        cams = cams.iter().map(|c| c.resized(w, h)).collect();
    } else if let Some(s) = a.scale {
        if !(s > 0.0 && s <= 16.0) {
            return Err(usage("--scale", format!("{s}: must be in (0, 16]")));
        }
        cams = cams.iter().map(|c| c.scaled(s)).collect();
    }
    let dev = g.open_device()?;
    let cfg = SplatConfig {
        slots: a.batch.max(1),
        background: if a.white_background { [1.0; 3] } else { [0.0; 3] },
        antialias: a.antialias,
        ..SplatConfig::new(1, 1)
    };
    // The renders must fit the device: refused as bad input before any GPU work (as `render`).
    check_render_fits(&DeviceLimits::from(dev.info()), &scene, &cams, &cfg)
        .map_err(|e| super::render::too_large(a.size.is_some(), a.scale, &cam_path, &e))?;
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    eprintln!("{} Gaussians (SH degree {}), {} cameras, on {}", scene.len(), scene.sh_degree, cams.len(), dev.info().name);
    let t0 = Instant::now();
    let views = render_all(&dev, &scene, &cams, &cfg, |_| {})?;
    let render_seconds = t0.elapsed().as_secs_f64();
    require_visible(&views).map_err(|e| usage(&cam_path.display().to_string(), format!("{e} (scene {})", a.scene.display())))?;
    let t1 = Instant::now();
    let report = consistency(&views, &cams).map_err(|e: EvalError| usage("eval", e.to_string()))?;
    let metric_seconds = t1.elapsed().as_secs_f64();
    print!("{}", report.table());
    let json = EvalJson {
        scene: &a.scene,
        ply_gaussians: scene.len(),
        cameras_file: &cam_path,
        render_sizes: views.iter().map(|v| [v.width, v.height]).collect(),
        device: dev.info().name.clone(),
        render_seconds,
        metric_seconds,
        report: &report,
    };
    let text = serde_json::to_string_pretty(&json).context("encoding the report")?;
    write_atomic(&a.out, text.as_bytes())?;
    eprintln!("wrote {}", a.out.display());
    Ok(())
}
