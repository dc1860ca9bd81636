//! `dstyle-vk render`: colour PNGs, depth EXRs and a contact sheet of a scene's cameras.
use super::Global;
use anyhow::{bail, Context};
use dstyle_vk::kernels::render::splat::SplatConfig;
use dstyle_vk::render::{check_render_fits, contact_sheet, render_all, to_rgb8, write_depth_exr, write_png, DeviceLimits, RenderTooLarge};
use dstyle_vk::scene::{load_cameras, read_ply, resolve_scene, select_cameras, SceneError};
use std::path::{Path, PathBuf};

/// Options of `render`.
#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// The scene: a 3DGS PLY, or a 3DGS output folder (highest iteration + cameras.json).
    #[arg(long)]
    pub scene: PathBuf,
    /// Cameras: a cameras.json or a COLMAP sparse model folder (default: the folder's cameras.json).
    #[arg(long)]
    pub cameras: Option<PathBuf>,
    /// Camera subset: indices, a..b ranges or image names, comma separated.
    #[arg(long)]
    pub select: Option<String>,
    /// Render size WxH for every camera (focal lengths scale with it).
    #[arg(long, conflicts_with = "scale")]
    pub size: Option<String>,
    /// Scale every camera's own resolution by this factor.
    #[arg(long)]
    pub scale: Option<f64>,
    /// Output folder.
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
    /// Tile-key capacity per view (default: 16 per Gaussian, at least 2^20).
    #[arg(long)]
    pub max_keys: Option<usize>,
}

fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s.split_once(['x', 'X']).with_context(|| format!("--size '{s}': expected WxH"))?;
    let (w, h): (u32, u32) = (w.parse()?, h.parse()?);
    if w == 0 || h == 0 || w > 16384 || h > 16384 {
        bail!("--size {s}: each side must be 1..16384");
    }
    Ok((w, h))
}

pub fn render(g: &Global, a: &RenderArgs) -> anyhow::Result<()> {
    let paths = resolve_scene(&a.scene)?;
    let cam_path = a
        .cameras
        .clone()
        .or(paths.cameras.clone())
        .with_context(|| format!("{}: no cameras.json next to the scene; pass --cameras", a.scene.display()))?;
    let scene = read_ply(&paths.ply)?;
    let mut cams = load_cameras(&cam_path)?;
    if let Some(sel) = &a.select {
        cams = select_cameras(&cams, sel).map_err(|e| anyhow::anyhow!("--select: {e}"))?;
    }
    if let Some(s) = &a.size {
        let (w, h) = parse_size(s)?;
        cams = cams.iter().map(|c| c.resized(w, h)).collect();
    } else if let Some(s) = a.scale {
        if !(s > 0.0 && s <= 16.0) {
            bail!("--scale {s}: must be in (0, 16]");
        }
        cams = cams.iter().map(|c| c.scaled(s)).collect();
    }
    let dev = g.open_device()?;
    let cfg = SplatConfig {
        slots: a.batch.max(1),
        capacity: a.max_keys,
        background: if a.white_background { [1.0; 3] } else { [0.0; 3] },
        antialias: a.antialias,
        ..SplatConfig::new(1, 1)
    };
    // Like `run`: a size that cannot fit is bad input (exit 2), refused before any GPU
    // work and before the output folder exists, with a size that does fit.
    check_render_fits(&DeviceLimits::from(dev.info()), &scene, &cams, &cfg)
        .map_err(|e| too_large(a.size.is_some(), a.scale, &cam_path, &e))?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    eprintln!("{} Gaussians (SH degree {}), {} cameras, on {}", scene.len(), scene.sh_degree, cams.len(), dev.info().name);
    let bar = indicatif::ProgressBar::new(cams.len() as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} views {elapsed} (eta {eta})").unwrap());
    let views = render_all(&dev, &scene, &cams, &cfg, |done| bar.set_position(done as u64))?;
    bar.finish();
    for (c, v) in cams.iter().zip(&views) {
        let stem = dstyle_vk::render::file_stem(&c.img_name);
        write_png(&a.out.join(format!("{stem}.png")), v.width, v.height, &to_rgb8(v))?;
        write_depth_exr(&a.out.join(format!("{stem}.depth.exr")), v.width, v.height, &v.depth)?;
    }
    let (w, h, sheet) = contact_sheet(&views, 256);
    write_png(&a.out.join("contact_sheet.png"), w, h, &sheet)?;
    eprintln!("wrote {} views to {}", views.len(), a.out.display());
    Ok(())
}

/// [`RenderTooLarge`] as bad input (exit 2) naming the cameras' file, with the option
/// that fixes it in the terms the size was given in (`--size` given, or `--scale`);
/// `render` and `eval` share it.
pub(crate) fn too_large(size_given: bool, scale: Option<f64>, cameras: &Path, e: &RenderTooLarge) -> SceneError {
    let mut problem = e.to_string();
    if let Some(k) = e.fitting_scale {
        let (w, h) = e.fitting_size;
        problem += &match (size_given, scale) {
            (true, _) => format!("; try --size {w}x{h}"),
            (false, Some(s)) => format!("; try --scale {}", (s * k * 1e4).floor() / 1e4),
            (false, None) => format!("; try --scale {k}"),
        };
        if e.slots > 1 {
            problem += " or a smaller --batch";
        }
    }
    SceneError::Bad { file: cameras.to_path_buf(), problem }
}
