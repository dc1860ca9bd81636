//! Rendering scenes with the GPU splatter: uploads a [`GaussianScene`] and its
//! [`Camera`]s, replays one recorded graph per batch of views (the camera indices are
//! written to the graph's view tensor between replays, never re-recorded), and writes
//! colour PNGs, depth EXRs and a contact sheet.
use crate::engine::{DType, Device, DeviceInfo, Exec, Graph, Tensor};
use crate::kernels::render::splat::{CameraRow, Splat, SplatConfig, SplatScene, CAMERA_STRIDE};
use crate::scene::{write_atomic, Camera, GaussianScene, SceneError};
use std::path::Path;

/// Uploads a scene's parameters.
pub fn upload_scene(dev: &Device, name: &str, s: &GaussianScene) -> crate::engine::Result<SplatScene> {
    let flat3: Vec<f32> = s.positions.iter().flatten().copied().collect();
    let scales: Vec<f32> = s.scales.iter().flatten().copied().collect();
    let rots: Vec<f32> = s.rotations.iter().flatten().copied().collect();
    SplatScene::upload(dev, name, s.sh_degree, &flat3, &s.opacity, &scales, &rots, &s.sh)
}

/// The camera-table row of `cam` rendered at `width`×`height` (the pose is computed in
/// f64 and rounded to f32 once).
pub fn camera_row(cam: &Camera, width: u32, height: u32) -> CameraRow {
    let c = cam.resized(width, height);
    let (r, t) = c.world_to_camera();
    // to_cols_array_2d of Rᵀ gives R's rows, the order CameraRow takes.
    let rows = r.transpose().as_mat3().to_cols_array_2d();
    CameraRow::new(rows, t.as_vec3().to_array(), c.centre().as_vec3().to_array(), c.fx as f32, c.fy as f32, width, height)
}

/// [`camera_row`] as the floats of the table.
pub fn camera_table_row(cam: &Camera, width: u32, height: u32) -> [f32; CAMERA_STRIDE] {
    camera_row(cam, width, height).to_floats()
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

/// The device limits a render must fit (from [`DeviceInfo`]; separate so that the check
/// can be reasoned about, and tested, without a device).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceLimits {
    /// Device-local heap in bytes.
    pub heap: u64,
    /// Largest storage-buffer binding (`maxStorageBufferRange`).
    pub max_binding: u64,
    /// Largest single allocation (`maxMemoryAllocationSize`; 0: not reported).
    pub max_allocation: u64,
}

impl From<&DeviceInfo> for DeviceLimits {
    fn from(i: &DeviceInfo) -> DeviceLimits {
        DeviceLimits { heap: i.device_local_heap, max_binding: i.max_storage_buffer_range, max_allocation: i.max_allocation_size }
    }
}

/// Whether `need` bytes fit a device-local heap of `heap` bytes: at most nine tenths of
/// it, the margin `run`'s pre-check leaves for the driver, the pipeline cache and
/// fragmentation.
pub fn fits_heap(need: u64, heap: u64) -> bool {
    need <= heap / 10 * 9
}

/// What one recorded renderer of `width`×`height` with `slots` views needs: total bytes
/// (its tensors plus the uploaded scene), the image binding (all slots' colour, bound
/// whole by the rasteriser) and the largest single tensor. Counts the tensors
/// `Splat::new` and `upload_scene` allocate (rounded up: the sort's scratch is counted per
/// view), so that a size that cannot work is refused before any of them exists.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Need {
    total: u64,
    image_binding: u64,
    largest: u64,
}

fn splat_need(
    scene: &GaussianScene,
    num_cameras: usize,
    slots: usize,
    width: u32,
    height: u32,
    base: &SplatConfig,
    lim: &DeviceLimits,
) -> Need {
    let (n, s) = (scene.len() as u64, slots.max(1) as u64);
    let np = n.next_multiple_of(64);
    let px = width as u64 * height as u64;
    let tiles = (width as u64).div_ceil(16) * (height as u64).div_ceil(16);
    let max_keys = lim.max_binding / 4 / s;
    let capacity = (base.capacity.map_or((16 * n).max(1 << 20), |c| c as u64)).min(max_keys).next_multiple_of(64).max(64);
    let sh = 12 * n * scene.sh_coeffs() as u64;
    // Scene: means, opacity, scales, rotations, SH.
    let scene_b = n * (12 + 4 + 12 + 16) + sh;
    // Per view and Gaussian: xy, conic, rgb, depth, radii, clamped, d_rgb (≤ 24).
    let state = s * np * (8 + 16 + 12 + 4 + 4 + 4 + 24) + 8 * n;
    // Keys, values and the sort's scratch of the same size.
    let keys = 2 * 12 * s * capacity;
    // Colour, transmittance, last contributor, depth per pixel; tile ranges.
    let image = 12 * s * px;
    let pixels = image + 12 * s * px + 8 * s * tiles;
    let cams = 128 * num_cameras as u64;
    Need { total: scene_b + state + keys + pixels + cams, image_binding: image, largest: image.max(sh).max(4 * s * capacity) }
}

/// A render that cannot fit the device, found before any GPU work.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}", self.message())]
pub struct RenderTooLarge {
    /// Image name of the camera whose size does not fit.
    pub camera: String,
    /// Its render size.
    pub width: u32,
    /// Its render height.
    pub height: u32,
    /// Views per batch at that size.
    pub slots: usize,
    /// What does not fit, in words (the need and the limit).
    pub what: String,
    /// The largest scale of every camera that fits (`None`: not even a 1-pixel render).
    pub fitting_scale: Option<f64>,
    /// That camera's size at [`RenderTooLarge::fitting_scale`].
    pub fitting_size: (u32, u32),
}

impl RenderTooLarge {
    fn message(&self) -> String {
        let batch = if self.slots == 1 { "one view per batch".to_string() } else { format!("{} views per batch", self.slots) };
        let mut m = format!("camera '{}' renders at {}×{} ({batch}): {}", self.camera, self.width, self.height, self.what);
        match self.fitting_scale {
            Some(k) => {
                let (w, h) = self.fitting_size;
                m += &format!("; every camera scaled by {k} fits (this one at {w}×{h})");
            }
            None => m += "; not even a 1-pixel render fits: the scene and its tile-key buffers alone are too large (the key capacity sets most of it)",
        }
        m
    }
}

fn gib(b: u64) -> String {
    format!("{:.1} GiB", b as f64 / (1u64 << 30) as f64)
}

/// Checks, before any GPU work, that [`render_all`] of `cameras` with `base` fits the
/// device: the device-local heap ([`fits_heap`], the rule `run` uses), one storage
/// binding for the colour image, one allocation for the largest tensor. The error names
/// the camera, its size, the need and the limit, and the largest `--scale` that fits.
pub fn check_render_fits(lim: &DeviceLimits, scene: &GaussianScene, cameras: &[Camera], base: &SplatConfig) -> Result<(), RenderTooLarge> {
    // The first size (in render_all's order) that does not fit, with its problem.
    let problem = |cams: &[Camera]| -> Option<(usize, usize, String)> {
        for (w, h) in sizes(cams) {
            let count = cams.iter().filter(|c| (c.width, c.height) == (w, h)).count();
            let slots = base.slots.min(count).max(1);
            let need = splat_need(scene, cams.len(), slots, w, h, base, lim);
            let at = cams.iter().position(|c| (c.width, c.height) == (w, h)).unwrap_or(0);
            let what = if !fits_heap(need.total, lim.heap) {
                format!("rendering needs about {} of device memory and the device has {}", gib(need.total), gib(lim.heap))
            } else if need.image_binding > lim.max_binding {
                format!("the colour image is {} and one storage binding holds {}", gib(need.image_binding), gib(lim.max_binding))
            } else if lim.max_allocation > 0 && need.largest > lim.max_allocation {
                format!("its largest buffer is {} and one allocation holds {}", gib(need.largest), gib(lim.max_allocation))
            } else {
                continue;
            };
            return Some((at, slots, what));
        }
        None
    };
    let Some((at, slots, what)) = problem(cameras) else { return Ok(()) };
    let scaled = |k: f64| -> Vec<Camera> { cameras.iter().map(|c| c.scaled(k)).collect() };
    // The largest scale that fits, by bisection (the need grows with the scale), rounded
    // down to two significant digits so that the suggestion is one to type.
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if problem(&scaled(mid)).is_none() {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let fitting_scale = (lo > 0.0).then(|| {
        let digits = 10f64.powi(1 - lo.log10().floor() as i32);
        (lo * digits).floor() / digits
    });
    let fitting_scale = fitting_scale.filter(|&k| k > 0.0 && problem(&scaled(k)).is_none());
    let c = &cameras[at];
    let fitting_size = fitting_scale.map_or((0, 0), |k| {
        let f = c.scaled(k);
        (f.width, f.height)
    });
    Err(RenderTooLarge { camera: c.img_name.clone(), width: c.width, height: c.height, slots, what, fitting_scale, fitting_size })
}

/// The distinct render sizes of `cameras`, in the order [`render_all`] renders them.
fn sizes(cameras: &[Camera]) -> Vec<(u32, u32)> {
    let mut sizes: Vec<(u32, u32)> = cameras.iter().map(|c| (c.width, c.height)).collect();
    sizes.sort_unstable();
    sizes.dedup();
    sizes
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
    let mut done = 0;
    for (w, h) in sizes(cameras) {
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

/// A file stem from a camera's image name (path separators and odd characters replaced).
pub fn file_stem(name: &str) -> String {
    let s: String = name.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
    if s.is_empty() {
        "view".into()
    } else {
        s
    }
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
    Ok(write_atomic(path, buf.get_ref())?)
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
    Ok(write_atomic(path, buf.get_ref())?)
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
