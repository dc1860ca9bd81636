//! Rendering scenes with the GPU splatter: uploads a [`GaussianScene`] and its
//! [`Camera`]s, replays one recorded graph per batch of views (the camera indices are
//! written to the graph's view tensor between replays, never re-recorded), and writes
//! colour PNGs, depth EXRs and a contact sheet.
use crate::engine::{DType, Device, Exec, Graph, Tensor};
use crate::kernels::splat::{camera_row, Splat, SplatConfig, SplatScene};
use crate::scene::{write_atomic, Camera, GaussianScene, SceneError};
use std::path::Path;

/// Uploads a scene's parameters.
pub fn upload_scene(dev: &Device, name: &str, s: &GaussianScene) -> crate::engine::Result<SplatScene> {
    let flat3: Vec<f32> = s.positions.iter().flatten().copied().collect();
    let scales: Vec<f32> = s.scales.iter().flatten().copied().collect();
    let rots: Vec<f32> = s.rotations.iter().flatten().copied().collect();
    SplatScene::upload(dev, name, s.sh_degree, &flat3, &s.opacity, &scales, &rots, &s.sh)
}

/// The camera-table row of `cam` rendered at `width`×`height`.
pub fn camera_table_row(cam: &Camera, width: u32, height: u32) -> [f32; 32] {
    let c = cam.resized(width, height);
    let (r, t) = c.world_to_camera();
    let r32 = r.map(|row| row.map(|v| v as f32));
    camera_row(r32, t.map(|v| v as f32), c.position.map(|v| v as f32), c.fx as f32, c.fy as f32, width, height)
}

/// One rendered view, on the host.
#[derive(Debug, Clone)]
pub struct RenderedView {
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// Planar colour `[3, H, W]`.
    pub colour: Vec<f32>,
    /// Expected z-depth `[H, W]`, NaN where invalid.
    pub depth: Vec<f32>,
}

/// A recorded forward renderer for a batch of `slots` views of one size.
pub struct BatchRenderer {
    dev: Device,
    /// The splatter's state (exposes the output tensors).
    pub splat: Splat,
    exec: Exec,
    num_cameras: usize,
}

impl BatchRenderer {
    /// Records the forward graph once for `cameras` (all rendered at `cfg`'s size).
    pub fn new(dev: &Device, scene: &SplatScene, cameras: &[Camera], cfg: SplatConfig) -> crate::engine::Result<BatchRenderer> {
        let splat = Splat::new(dev, "render", scene, cameras.len(), cfg.clone())?;
        let table: Vec<f32> = cameras.iter().flat_map(|c| camera_table_row(c, cfg.width, cfg.height)).collect();
        splat.cameras.upload_f32(dev, &table)?;
        splat.views.upload_u32(dev, &vec![0; cfg.slots])?;
        let mut g = Graph::new(dev, "render");
        splat.record_forward(&mut g)?;
        let exec = g.build()?;
        Ok(BatchRenderer { dev: dev.clone(), splat, exec, num_cameras: cameras.len() })
    }

    /// Renders up to `slots` camera indices (fewer: the last slots repeat the last one).
    pub fn render(&self, indices: &[usize]) -> crate::engine::Result<Vec<RenderedView>> {
        let slots = self.splat.config().slots;
        let mut v: Vec<u32> = indices.iter().map(|&i| i.min(self.num_cameras - 1) as u32).collect();
        let last = *v.last().unwrap_or(&0);
        v.resize(slots, last);
        self.splat.views.upload_u32(&self.dev, &v)?;
        self.exec.run()?;
        self.splat.check_overflow(&self.dev)?;
        let img = self.splat.image.download_f32(&self.dev)?;
        // The device marks invalid depth with 0; on the host (EXR files) it is NaN.
        let dep: Vec<f32> = self.splat.depth_map.download_f32(&self.dev)?.into_iter().map(|z| if z > 0.0 { z } else { f32::NAN }).collect();
        let (w, h) = (self.splat.config().width, self.splat.config().height);
        let hw = (w * h) as usize;
        Ok((0..indices.len())
            .map(|s| RenderedView {
                width: w,
                height: h,
                colour: img[s * 3 * hw..(s + 1) * 3 * hw].to_vec(),
                depth: dep[s * hw..(s + 1) * hw].to_vec(),
            })
            .collect())
    }
}

/// Renders every camera at its own size or at a common one; returns views in camera
/// order. `progress` is called after each batch with the number done.
pub fn render_all(
    dev: &Device,
    scene: &GaussianScene,
    cameras: &[Camera],
    base: &SplatConfig,
    mut progress: impl FnMut(usize),
) -> crate::engine::Result<Vec<RenderedView>> {
    let sc = upload_scene(dev, "scene", scene)?;
    let mut out: Vec<Option<RenderedView>> = vec![None; cameras.len()];
    // One recorded graph per distinct size.
    let mut sizes: Vec<(u32, u32)> = cameras.iter().map(|c| (c.width, c.height)).collect();
    sizes.sort_unstable();
    sizes.dedup();
    let mut done = 0;
    for (w, h) in sizes {
        let idx: Vec<usize> = (0..cameras.len()).filter(|&i| (cameras[i].width, cameras[i].height) == (w, h)).collect();
        let cfg = SplatConfig { width: w, height: h, slots: base.slots.min(idx.len()).max(1), ..base.clone() };
        let r = BatchRenderer::new(dev, &sc, cameras, cfg.clone())?;
        for batch in idx.chunks(cfg.slots) {
            for (i, v) in batch.iter().zip(r.render(batch)?) {
                out[*i] = Some(v);
            }
            done += batch.len();
            progress(done);
        }
    }
    Ok(out.into_iter().map(|v| v.expect("every camera rendered")).collect())
}

/// 8-bit sRGB-as-stored (no transfer curve, like the Inria viewer) RGB bytes of a view.
pub fn to_rgb8(v: &RenderedView) -> Vec<u8> {
    let hw = (v.width * v.height) as usize;
    let mut out = vec![0u8; hw * 3];
    for p in 0..hw {
        for c in 0..3 {
            out[p * 3 + c] = (v.colour[c * hw + p].clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
        }
    }
    out
}

/// Writes a PNG (through a temporary file).
pub fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), SceneError> {
    let mut buf = std::io::Cursor::new(Vec::new());
    image::write_buffer_with_format(&mut buf, rgb, width, height, image::ExtendedColorType::Rgb8, image::ImageFormat::Png)
        .map_err(|e| SceneError::Bad { file: path.into(), problem: format!("PNG encoding: {e}") })?;
    write_atomic(path, buf.get_ref())
}

/// Writes a single-channel f32 EXR (channel `Z`, NaN kept), through a temporary file.
pub fn write_depth_exr(path: &Path, width: u32, height: u32, depth: &[f32]) -> Result<(), SceneError> {
    use exr::prelude::*;
    let (w, h) = (width as usize, height as usize);
    let ch = AnyChannel::new("Z", FlatSamples::F32(depth.to_vec()));
    let img = Image::from_layer(Layer::new(
        (w, h),
        LayerAttributes::named("depth"),
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(vec![ch].into()),
    ));
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write().to_buffered(&mut buf).map_err(|e| SceneError::Bad { file: path.into(), problem: format!("EXR encoding: {e}") })?;
    write_atomic(path, buf.get_ref())
}

/// A grid of all views, each scaled to `cell` pixels wide (nearest neighbour).
pub fn contact_sheet(views: &[RenderedView], cell: u32) -> (u32, u32, Vec<u8>) {
    let cols = (views.len() as f64).sqrt().ceil().max(1.0) as u32;
    let rows = (views.len() as u32).div_ceil(cols).max(1);
    let cell_h = views.iter().map(|v| (cell as u64 * v.height as u64 / v.width as u64) as u32).max().unwrap_or(cell).max(1);
    let (w, h) = (cols * cell, rows * cell_h);
    let mut out = vec![0u8; (w * h * 3) as usize];
    for (i, v) in views.iter().enumerate() {
        let rgb = to_rgb8(v);
        let (cx, cy) = ((i as u32 % cols) * cell, (i as u32 / cols) * cell_h);
        let vh = (cell as u64 * v.height as u64 / v.width as u64) as u32;
        for y in 0..vh {
            for x in 0..cell {
                let sx = (x as u64 * v.width as u64 / cell as u64) as usize;
                let sy = (y as u64 * v.height as u64 / vh.max(1) as u64) as usize;
                let s = (sy * v.width as usize + sx) * 3;
                let d = (((cy + y) * w + cx + x) * 3) as usize;
                out[d..d + 3].copy_from_slice(&rgb[s..s + 3]);
            }
        }
    }
    (w, h, out)
}

/// Downloads a tensor's f32 contents (convenience for tests and tools).
pub fn download(dev: &Device, t: &Tensor) -> crate::engine::Result<Vec<f32>> {
    match t.dtype() {
        DType::U32 => Ok(t.download_u32(dev)?.into_iter().map(|v| v as f32).collect()),
        _ => t.download_f32(dev),
    }
}
