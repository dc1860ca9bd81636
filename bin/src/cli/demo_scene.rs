//! `dstyle-vk demo-scene`: writes the procedural demo scene as a 3DGS output folder.
use super::Global;
use anyhow::Context;
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};
use dstyle_vk::scene::write_cameras_json;
use std::path::PathBuf;

/// Options of `demo-scene`.
#[derive(Debug, clap::Args)]
pub struct DemoSceneArgs {
    /// Output folder (gets point_cloud/iteration_0/point_cloud.ply and cameras.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of Gaussians.
    #[arg(long, default_value_t = 30_000)]
    pub gaussians: usize,
    /// Number of cameras on the ring.
    #[arg(long, default_value_t = 24)]
    pub cameras: usize,
    /// Camera resolution WxH.
    #[arg(long, default_value = "320x240")]
    pub size: String,
}

pub fn demo_scene_cmd(_g: &Global, a: &DemoSceneArgs) -> anyhow::Result<()> {
    let (w, h) = a.size.split_once('x').context("--size: expected WxH")?;
    let (w, h): (u32, u32) = (w.parse()?, h.parse()?);
    if a.gaussians < 16 || a.gaussians > 5_000_000 || a.cameras == 0 || w == 0 || h == 0 {
        anyhow::bail!("--gaussians must be 16..5,000,000, --cameras and --size positive");
    }
    let dir = a.out.join("point_cloud/iteration_0");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let scene = demo_scene(a.gaussians);
    scene.write_ply(&dir.join("point_cloud.ply"))?;
    write_cameras_json(&a.out.join("cameras.json"), &demo_cameras(a.cameras, w, h))?;
    eprintln!("wrote {} Gaussians and {} cameras to {}", scene.len(), a.cameras, a.out.display());
    Ok(())
}
