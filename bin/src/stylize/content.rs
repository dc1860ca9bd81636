//! Host-side preparation of a run's inputs: render sizes, content photos, grey init, and
//! the content-target cache (computed once per camera before the first iteration,
//! docs/method.md §4) with its host loop over batches of N cameras.
use crate::scene::Camera;
use crate::sd::images::Rgb;
use crate::sd::{Result, Sd15, SdError};
use crate::stylize::config::{setting, ContentMode};
use crate::stylize::stage::setup::StyleKv;
use crate::stylize::stage::targets::{record_content_images, record_content_taps, ContentSource};
use crate::stylize::stage::Cond;
use dstyle_engine::{DType, Device, Graph, Tensor};
use dstyle_kernels::core;
use dstyle_kernels::render::splat::{Splat, SplatConfig, SplatScene};

/// Colours turned grey (docs/method.md §6): Y = 0.299 R + 0.587 G + 0.114 B applied to every SH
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
        return Err(setting("render_scale", format!("{scale} must be in (0, 4]")));
    }
    let cams: Vec<Camera> = cameras.iter().map(|c| c.scaled(scale)).collect();
    let Some(first) = cams.first() else { return Err(setting("cameras", "no cameras")) };
    let (w0, h0) = (first.width, first.height);
    Ok(cams.iter().map(|c| if (c.width, c.height) == (w0, h0) { c.clone() } else { c.resized(w0, h0) }).collect())
}

/// Splits `rows` rows of `len` floats into persistent chunk tensors that each fit one
/// binding.
pub fn chunked_table(dev: &Device, name: &str, rows: usize, len: usize) -> Result<Vec<(usize, Tensor)>> {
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

/// Uploads row `row` of a [`chunked_table`].
pub fn upload_row(dev: &Device, chunks: &[(usize, Tensor)], row: usize, data: &[f32]) -> Result<()> {
    let (first, t) = chunks.iter().rev().find(|(f, _)| *f <= row).expect("row within the table");
    let len = data.len();
    t.view(t.name(), (row - first) * len, &[len])?.upload_f32(dev, data)?;
    Ok(())
}

/// Inputs of [`setup_content`].
#[derive(Debug, Clone, Copy)]
pub struct ContentSetupIn<'a> {
    /// The frozen model.
    pub sd: &'a Sd15,
    /// Text embedding and timestep.
    pub cond: &'a Cond,
    /// The uploaded scene, still with its original colours.
    pub scene: &'a SplatScene,
    /// Every camera.
    pub cameras: &'a [Camera],
    /// Their camera table rows.
    pub camera_table: &'a [f32],
    /// The renderer's configuration (N slots at the render size).
    pub splat_cfg: &'a SplatConfig,
    /// Content photos, one per camera (None: renders of the original scene).
    pub photos: Option<&'a [Rgb]>,
    /// The style's keys/values: the used layers and their tap shapes.
    pub style: &'a StyleKv,
    /// Working size S.
    pub size: usize,
    /// Recompute the targets in every iteration even when the cache would fit.
    pub recompute: bool,
}

/// Where the iteration finds its content targets.
pub struct ContentSetup {
    /// Cached or recomputed.
    pub mode: ContentMode,
    /// Per used layer, `[cameras, len]` chunk tables (empty when recomputed).
    pub cache: Vec<Vec<(usize, Tensor)>>,
    /// The photos resized to S × S (`[cameras, 3·S·S]`), if given.
    pub photos: Option<Vec<(usize, Tensor)>>,
    /// Bytes of the cache (what it takes or would take).
    pub cache_bytes: u64,
}

/// Uploads the photos and, when the cache fits (a quarter of the device-local heap, at
/// most 16 GiB) and is not refused, computes every camera's content targets in batches
/// of N. `progress("content", done, total)` reports the batches (an error from it stops
/// the setup there: cancellation). A camera that sees
/// none of the scene is an error (it would optimise nothing).
pub fn setup_content(
    dev: &Device,
    x: ContentSetupIn<'_>,
    progress: &mut dyn FnMut(&str, usize, usize) -> Result<()>,
) -> Result<ContentSetup> {
    let (c, s, n) = (x.cameras.len(), x.size, x.splat_cfg.slots);
    let layers = &x.style.layers;
    // Per used layer: [1, heads, tokens, head_dim] values per camera (the style's shapes).
    let lens: Vec<usize> = x.style.k.iter().map(|k| k.shape().iter().product()).collect();
    let per_camera: u64 = lens.iter().map(|&l| l as u64 * 4).sum();
    let cache_bytes = per_camera * c as u64;
    let budget = (dev.info().device_local_heap / 4).min(16 << 30);
    let mode = if x.recompute || cache_bytes > budget { ContentMode::Recomputed } else { ContentMode::Cached };
    let photos = match x.photos {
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
    if mode == ContentMode::Cached {
        for (li, &l) in layers.iter().enumerate() {
            cache.push(chunked_table(dev, &format!("content.cache.{l}"), c, lens[li])?);
        }
        let staging: Vec<Tensor> = layers
            .iter()
            .zip(&lens)
            .map(|(l, &len)| Tensor::new(dev, &format!("content.staging.{l}"), &[n, len], DType::F32))
            .collect::<std::result::Result<_, _>>()?;
        let mut g = Graph::new(dev, "setup.content");
        let source = match &photos {
            Some(t) => ContentSource::Photos(t.clone()),
            None => ContentSource::Render(Box::new(Splat::new(dev, "content.splat", x.scene, c, x.splat_cfg.clone())?)),
        };
        let views = match &source {
            ContentSource::Render(sp) => {
                sp.cameras.upload_f32(dev, x.camera_table)?;
                sp.views.clone()
            }
            ContentSource::Photos(_) => Tensor::new(dev, "content.views", &[n], DType::U32)?,
        };
        let img = record_content_images(&mut g, &source, &views, s)?;
        let taps = record_content_taps(&mut g, x.sd, x.cond, &img)?;
        for (li, &l) in layers.iter().enumerate() {
            core::copy(&mut g, &format!("content.{l}.keep"), &taps[l].out.reshape(&[n, lens[li]])?, &staging[li])?;
        }
        let exec = g.build_with(&mut |d, n| {
            let _ = progress(super::COMPILING, d, n);
        })?;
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
                let hw = x.splat_cfg.width as usize * x.splat_cfg.height as usize;
                for (slot, &cam) in batch.iter().enumerate() {
                    if depth[slot * hw..(slot + 1) * hw].iter().all(|&z| z <= 0.0) {
                        let cam = &x.cameras[cam as usize];
                        return Err(setting(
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
            progress("content", done, c)?;
        }
    }
    Ok(ContentSetup { mode, cache, photos, cache_bytes })
}
