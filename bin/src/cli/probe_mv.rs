//! `dstyle-vk probe --scene …`: the multi-view form (docs/method.md §5): renders the views,
//! builds content targets, runs the rendered branch with geometry-guided attention and
//! writes the loss, the correspondences, the renders and dL/dSH. No update is applied.
use super::Global;
use anyhow::Context;
use dstyle_vk::engine::Device;
use dstyle_vk::io::write_safetensors;
use dstyle_vk::sd::images::load_rgb;
use dstyle_vk::sd::Sd15;
use dstyle_vk::stylize::stages::profile_split;
use dstyle_vk::stylize::trace::{geometry_tensors, loss_tensors, sh_tensors};
use dstyle_vk::stylize::{content_photos, uniform_render_size, Precision, StyleConfig, StyleInputs, Stylizer};
use std::path::PathBuf;
use std::time::Instant;

/// Options of the multi-view probe.
#[derive(Debug, Clone, clap::Args)]
pub struct MultiViewArgs {
    /// The scene: a 3DGS PLY or output folder (selects the multi-view form).
    #[arg(long)]
    pub scene: Option<PathBuf>,
    /// Cameras (cameras.json or COLMAP sparse model; default: the scene folder's).
    #[arg(long)]
    pub cameras: Option<PathBuf>,
    /// Camera indices of the views, e.g. `0,1,2,3`.
    #[arg(long)]
    pub views: Option<String>,
    /// Content photos folder (default: renders of the original scene).
    #[arg(long)]
    pub content_images: Option<PathBuf>,
    /// Turn the colours grey first (as the first iteration of a run sees them).
    #[arg(long)]
    pub grey_init: bool,
    /// Also require the depth test for cross-view visibility.
    #[arg(long)]
    pub occlusion_test: bool,
    /// Render size relative to each camera's own size.
    #[arg(long, default_value_t = 1.0)]
    pub render_scale: f64,
}

fn parse_views(s: &str) -> anyhow::Result<Vec<usize>> {
    let v = s
        .split(',')
        .map(|x| x.trim().parse::<usize>().with_context(|| format!("--views: '{x}' is not a camera index")))
        .collect::<anyhow::Result<Vec<_>>>()?;
    anyhow::ensure!(!v.is_empty(), "--views is empty");
    Ok(v)
}

/// Runs the multi-view probe. `model`, `style`, `size`, `layers`, `content_weight` and
/// `out` come from the shared probe options.
pub fn probe_multiview(
    g: &Global,
    mv: &MultiViewArgs,
    sd: impl FnOnce(&Device) -> anyhow::Result<Sd15>,
    style: &std::path::Path,
    size: usize,
    layers: Vec<usize>,
    content_weight: f32,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let bad = |what: &str, reason: String| -> anyhow::Error { dstyle_vk::sd::SdError::Config { file: what.into(), reason }.into() };
    let scene_path = mv.scene.as_ref().context("--scene")?;
    let (scene, cams, cam_path) = dstyle_vk::eval::load_inputs(scene_path, mv.cameras.as_deref())?;
    let views = parse_views(mv.views.as_deref().unwrap_or("0,1,2,3")).map_err(|e| bad("--views", format!("{e:#}")))?;
    if let Some(&v) = views.iter().find(|&&v| v >= cams.len()) {
        return Err(bad("--views", format!("camera {v} does not exist ({} cameras in {})", cams.len(), cam_path.display())));
    }
    let cams = uniform_render_size(&cams, mv.render_scale)?;
    let style_img = load_rgb(style)?;
    let photos = match &mv.content_images {
        Some(dir) => Some(content_photos(dir, &cams)?),
        None => None,
    };
    let dev = g.open_device()?;
    let sd = sd(&dev)?;
    let mut cfg = StyleConfig::defaults(size, views.len(), layers);
    cfg.content_weight = content_weight;
    cfg.precision = Precision::of(sd.dtype()).context("the model's weights are not f32 or f16")?;
    cfg.occlusion_test = mv.occlusion_test;
    cfg.grey_init = mv.grey_init;
    cfg.iters = 1;
    let t0 = Instant::now();
    let st = Stylizer::new(
        &dev,
        &StyleInputs {
            sd: &sd,
            scene: &scene,
            cameras: &cams,
            style: &style_img,
            content_photos: photos.as_deref(),
            probe_views: Some(&views),
            keep_geometry: true,
        },
        &cfg,
        |_, _, _| {},
    )?;
    let t_setup = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    st.wait(st.submit()?)?;
    st.splat.check_overflow(&dev)?;
    let t_run = t1.elapsed().as_secs_f64();
    let mut t = loss_tensors(&st)?;
    let loss = t[0].2.clone();
    t.extend(geometry_tensors(&st)?);
    t.extend(sh_tensors("grad_sh", &st.d_sh, &dev)?);
    write_safetensors(out, &t)?;
    println!("loss {:.6}  ({} views {:?}, layers {:?}, content weight {content_weight})", loss[0], views.len(), views, cfg.layers);
    println!(
        "setup (style, content targets) {t_setup:.2} s; graph run {t_run:.2} s; content targets {:?}; {}",
        st.content_mode,
        st.exec().memory()
    );
    for (k, ms) in profile_split(st.exec())? {
        println!("  {k:<34} {ms:>10.1} ms");
    }
    super::check_validation(&dev)?;
    println!("wrote {}", out.display());
    Ok(())
}
