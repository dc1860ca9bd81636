//! Setup stage: the conditioning (empty-prompt text embedding, t = 1) and the style
//! image's keys/values per used layer (docs/method.md §3–§4). The run computes them
//! once in a setup graph; the single-view probe records them in its own graph.
use super::Cond;
use crate::sd::clip::empty_prompt_tokens;
use crate::sd::images::Rgb;
use crate::sd::{Result, Sd15};
use crate::stylize::stages;
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::autodiff::Net;
use dstyle_kernels::autodiff::Tape;
use dstyle_kernels::core;
use dstyle_kernels::nn::sample::{resize, Resize};

/// Records the text encoder on the empty prompt and uploads t = 1. `keep`: the text
/// embedding is a persistent tensor (used by later graphs), else a transient of `g`.
pub fn record_cond(g: &mut Graph, sd: &Sd15, keep: bool) -> Result<Cond> {
    let dev = g.device().clone();
    let mut g = g.staged(stages::TEXT);
    let text = if keep { Some(Tensor::new(&dev, "text_embedding", &[77, sd.clip.config.hidden_size], DType::F32)?) } else { None };
    let ids = Tensor::new(&dev, "text_encoder.ids", &[77], DType::U32)?;
    ids.upload_u32(&dev, &empty_prompt_tokens())?;
    let timestep = Tensor::new(&dev, "unet.timestep", &[1], DType::F32)?;
    timestep.upload_f32(&dev, &[1.0])?;
    let text = sd.clip.forward(&mut g, "text_encoder", &ids, text.as_ref())?;
    Ok(Cond { text, timestep })
}

/// Uploads the style image and records its bicubic resize to `[1, 3, S, S]`.
pub fn record_style_image(g: &mut Graph, style: &Rgb, size: usize) -> Result<Tensor> {
    let dev = g.device().clone();
    let mut g = g.staged(stages::STYLE);
    let src = Tensor::new(&dev, "style.file", &[1, 3, style.height, style.width], DType::F32)?;
    src.upload_f32(&dev, &style.data)?;
    let img = Tensor::transient(&dev, "style.resized", &[1, 3, size, size], DType::F32);
    resize(&mut g, "style.resize", Resize::Bicubic, &src, &img)?;
    Ok(img)
}

/// Inputs of [`record_style`].
#[derive(Debug, Clone, Copy)]
pub struct StyleIn<'a> {
    /// The frozen model.
    pub sd: &'a Sd15,
    /// Text embedding and timestep.
    pub cond: &'a Cond,
    /// The style image `[1, 3, S, S]` in [0, 1].
    pub image: &'a Tensor,
    /// Used tap indices.
    pub layers: &'a [usize],
    /// Copy the keys/values into persistent tensors (for later graphs).
    pub keep: bool,
}

/// The style's self-attention keys and values `[1, heads, tokens, head_dim]`, one pair
/// per used layer (in the order of [`StyleIn::layers`]).
#[derive(Debug, Clone)]
pub struct StyleKv {
    /// Tap indices.
    pub layers: Vec<usize>,
    /// Keys.
    pub k: Vec<Tensor>,
    /// Values.
    pub v: Vec<Tensor>,
}

/// Records the style image's VAE encode and UNet pass (no gradient) and returns the
/// used layers' keys and values.
pub fn record_style(g: &mut Graph, x: StyleIn<'_>) -> Result<StyleKv> {
    let dev = g.device().clone();
    let mut g = g.staged(stages::STYLE);
    let mut tape = Tape::new();
    let taps = {
        let mut net = Net { g: &mut g, tape: &mut tape, dtype: x.sd.dtype(), differentiate: false };
        let z = x.sd.vae.forward(&mut net, "style.vae", x.image)?;
        x.sd.unet.forward(&mut net, "style.unet", &z, &x.cond.timestep, &x.cond.text)?
    };
    // The used layers' keys and values in f32 (the style targets' attention is f32): a
    // copy when kept, a cast from an f16 net's activations.
    let mut f32_of = |what: &str, l: usize, t: &Tensor| -> Result<Tensor> {
        let nm = format!("style.{l}.{what}");
        match (x.keep, t.dtype()) {
            (false, DType::F32) => Ok(t.clone()),
            (keep, dt) => {
                let out =
                    if keep { Tensor::new(&dev, &nm, t.shape(), DType::F32)? } else { Tensor::transient(&dev, &nm, t.shape(), DType::F32) };
                match dt {
                    DType::F32 => core::copy(&mut g, &format!("{nm}.keep"), t, &out)?,
                    _ => core::cast(&mut g, &format!("{nm}.keep"), t, &out, 1.0)?,
                }
                Ok(out)
            }
        }
    };
    let mut out = StyleKv { layers: x.layers.to_vec(), k: vec![], v: vec![] };
    for &l in x.layers {
        out.k.push(f32_of("k", l, &taps[l].k)?);
        out.v.push(f32_of("v", l, &taps[l].v)?);
    }
    Ok(out)
}
