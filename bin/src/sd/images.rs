//! Loading user images (PNG, JPEG, EXR) as `[3, H, W]` f32 in [0, 1] (writing tensors
//! is [`crate::io`]).
use super::{Result, SdError};
use std::path::Path;

/// An RGB image, channel-major.
#[derive(Debug, Clone)]
pub struct Rgb {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// `[3, height, width]` in [0, 1].
    pub data: Vec<f32>,
}

fn bad(path: &Path, reason: impl std::fmt::Display) -> SdError {
    SdError::Config { file: path.into(), reason: reason.to_string() }
}

/// Reads a PNG / JPEG (8 or 16 bit) or an EXR (linear values clamped to [0, 1]).
pub fn load_rgb(path: &Path) -> Result<Rgb> {
    if !path.is_file() {
        return Err(bad(path, "no such image file"));
    }
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    if ext == "exr" {
        let img = exr::prelude::read_first_rgba_layer_from_file(
            path,
            |res, _| (res.width(), res.height(), vec![0f32; 3 * res.width() * res.height()]),
            |(w, h, px), pos, (r, g, b, _a): (f32, f32, f32, f32)| {
                let i = pos.y() * *w + pos.x();
                let n = *w * *h;
                px[i] = r;
                px[n + i] = g;
                px[2 * n + i] = b;
            },
        )
        .map_err(|e| bad(path, format!("cannot read EXR: {e}")))?;
        let (w, h, mut data) = img.layer_data.channel_data.pixels;
        if data.iter().any(|v| !v.is_finite()) {
            return Err(bad(path, "the EXR holds NaN or infinite values"));
        }
        data.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
        return Ok(Rgb { width: w, height: h, data });
    }
    let img = image::open(path).map_err(|e| bad(path, format!("cannot read image: {e}")))?.into_rgb32f();
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return Err(bad(path, "the image is empty"));
    }
    let n = w * h;
    let mut data = vec![0f32; 3 * n];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            data[c * n + i] = p.0[c].clamp(0.0, 1.0);
        }
    }
    Ok(Rgb { width: w, height: h, data })
}
