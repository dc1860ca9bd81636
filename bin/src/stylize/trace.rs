//! What one iteration computed, as named f32 tensors for safetensors files
//! ([`crate::io::write_safetensors`]): `dstyle-vk run --trace` and the multi-view probe.
use super::Stylizer;
use crate::io::{create_dir, write_safetensors, NamedTensor};
use crate::sd::Result;
use dstyle_engine::{Device, Tensor};
use std::path::Path;

/// `loss` `[1]`, `loss_style` / `loss_content` `[L]` of the last replay.
pub fn loss_tensors(st: &Stylizer) -> Result<Vec<NamedTensor>> {
    let dev = st.device();
    let nl = st.config.layers.len();
    Ok(vec![
        ("loss".into(), vec![1], st.loss.total.download_f32(dev)?),
        ("loss_style".into(), vec![nl], st.loss.loss_style.download_f32(dev)?),
        ("loss_content".into(), vec![nl], st.loss.loss_content.download_f32(dev)?),
    ])
}

/// `mask_g.<res>`, `grid.<res>`, `visible.<res>` (per attention resolution, when the
/// Stylizer keeps its geometry), `render` `[N, 3, H, W]` and `depth` `[N, H, W]` (NaN
/// where invalid) of the last replay.
pub fn geometry_tensors(st: &Stylizer) -> Result<Vec<NamedTensor>> {
    let dev = st.device();
    let mut out = vec![];
    if let Some(p) = &st.probe {
        for c in &p.corr {
            out.push((format!("mask_g.{}", c.res), c.mask.shape().to_vec(), c.mask.download_f32(dev)?));
            out.push((format!("grid.{}", c.res), c.grid.shape().to_vec(), c.grid.download_f32(dev)?));
            out.push((format!("visible.{}", c.res), c.visible.shape().to_vec(), c.visible.download_f32(dev)?));
        }
    }
    out.push(("render".into(), st.splat.image.shape().to_vec(), st.splat.image.download_f32(dev)?));
    let depth: Vec<f32> = st.splat.depth_map.download_f32(dev)?.into_iter().map(|z| if z > 0.0 { z } else { f32::NAN }).collect();
    out.push(("depth".into(), st.splat.depth_map.shape().to_vec(), depth));
    Ok(out)
}

/// `{prefix}_dc` `[G, 3]` and `{prefix}_rest` `[G, K, 3]` (K = (D+1)²−1,
/// coefficient-major like the Inria tensors) of an SH-shaped tensor `[G, K+1, 3]`.
pub fn sh_tensors(prefix: &str, t: &Tensor, dev: &Device) -> Result<Vec<NamedTensor>> {
    let v = t.download_f32(dev)?;
    let (g, k1) = (t.shape()[0], t.shape()[1]);
    let mut dc = Vec::with_capacity(3 * g);
    let mut rest = Vec::with_capacity(3 * g * (k1 - 1));
    for i in 0..g {
        let row = &v[i * k1 * 3..(i + 1) * k1 * 3];
        dc.extend_from_slice(&row[..3]);
        rest.extend_from_slice(&row[3..]);
    }
    Ok(vec![(format!("{prefix}_dc"), vec![g, 3], dc), (format!("{prefix}_rest"), vec![g, k1 - 1, 3], rest)])
}

/// Writes `dir/iter_NNNNN.safetensors` for iteration `it` (call after waiting for it):
/// the loss terms, the views, the geometry ([`geometry_tensors`]), dL/dSH and the SH
/// after the update.
pub fn write_trace(dir: &Path, it: usize, st: &Stylizer) -> Result<()> {
    let dev = st.device();
    create_dir(dir)?;
    let mut t = loss_tensors(st)?;
    t.push(("views".into(), vec![st.config.views], st.splat.views.download_u32(dev)?.iter().map(|&v| v as f32).collect()));
    t.extend(geometry_tensors(st)?);
    t.extend(sh_tensors("grad_sh", &st.d_sh, dev)?);
    t.extend(sh_tensors("sh", &st.scene.sh, dev)?);
    write_safetensors(&dir.join(format!("iter_{it:05}.safetensors")), &t)?;
    Ok(())
}
