//! The single-view Attention-Aware Loss probe: one graph that encodes the rendered,
//! content and style images, runs the UNet on each, builds the style and content
//! targets, the loss of docs/method.md §4 with an all-ones mask, and its gradient back
//! to the rendered image — from the same stage functions as the run
//! ([`crate::stylize::stage`]).
use super::{Result, Sd15, SdError};
use crate::stylize::stage::encode::{record_encode, EncodeIn};
use crate::stylize::stage::loss::{record_loss, LossIn};
use crate::stylize::stage::setup::{record_cond, record_style, StyleIn};
use crate::stylize::stage::targets::{record_content_taps, record_targets, ContentTargets, Masks, TargetsIn};
use crate::stylize::stage::{backward, Tapes};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::core;
use dstyle_kernels::method::loss::AttentionLoss;

/// What the probe writes: persistent tensors the host reads after a replay.
#[derive(Debug)]
pub struct ProbeOutputs {
    /// `[1]` total loss, and the per-layer terms.
    pub loss: AttentionLoss,
    /// The used layers' taps of the rendered branch, `[1, heads, tokens, head_dim]`.
    pub taps: Vec<(usize, Tensor)>,
    /// `[4, h, w]` clamped latent of the rendered image.
    pub latent: Tensor,
    /// `[3, S, S]` dL/d(rendered image).
    pub grad_image: Tensor,
}

/// Adds the whole probe to `g`. Images are `[3, S, S]` in [0, 1]; `layers` are tap
/// indices in execution order.
pub fn build_probe(
    g: &mut Graph,
    sd: &Sd15,
    render: &Tensor,
    content: &Tensor,
    style: &Tensor,
    layers: &[usize],
    content_weight: f32,
) -> Result<ProbeOutputs> {
    let dev = g.device().clone();
    let s = render.shape().to_vec();
    let img = |t: &Tensor| t.reshape(&[1, s[0], s[1], s[2]]);
    let n_taps = sd.unet.tap_count();
    if let Some(&bad) = layers.iter().find(|&&l| l >= n_taps) {
        return Err(SdError::Setting {
            field: "layers",
            reason: format!("layer {bad} does not exist: the UNet has {n_taps} self-attention layers (0..{n_taps})"),
        });
    }
    let cond = record_cond(g, sd, false)?;
    // Detached branches: style keys/values and content targets.
    let style_kv = record_style(g, StyleIn { sd, cond: &cond, image: &img(style)?, layers, keep: false })?;
    let content_taps = record_content_taps(g, sd, &cond, &img(content)?)?;
    // The optimised branch: the file is already at the working size, in [0, 1].
    let render4 = img(render)?;
    let mut tapes = Tapes::default();
    let x = EncodeIn { sd, cond: &cond, image: &render4, size: s[1], prepare: false, noise: None, guidance: None };
    let enc = record_encode(g, &mut tapes, x)?;
    let latent_out = Tensor::new(&dev, "probe.latent", &enc.latent.shape()[1..], DType::F32)?;
    core::cast(g, "probe.latent.copy", &enc.latent, &latent_out, 1.0)?;

    let x = TargetsIn { taps: &enc.taps, style: &style_kv, content: ContentTargets::Taps(&content_taps), masks: Masks::Ones };
    let targets = record_targets(g, x)?;
    let loss = record_loss(g, LossIn { taps: &enc.taps, targets: &targets, content_weight, style_weight: 1.0 })?;
    let mut tap_out = vec![];
    for &l in layers {
        let t = &enc.taps[l].out;
        let keep = Tensor::new(&dev, &format!("probe.tap.{l}"), t.shape(), DType::F32)?;
        core::copy(g, &format!("probe.tap.{l}.copy"), t, &keep)?;
        tap_out.push((l, keep));
    }
    let x = backward::BackwardIn { loss: &loss, taps: &enc.taps, targets: &targets, tapes, image: &render4 };
    let grad = backward::record_backward(g, x)?;
    let grad_image = Tensor::new(&dev, "probe.grad_image", &s, DType::F32)?;
    match grad {
        Some(gi) => core::copy(g, "probe.grad_image.copy", &gi, &grad_image)?,
        None => core::fill(g, "probe.grad_image.zero", &grad_image, 0.0)?,
    }
    Ok(ProbeOutputs { loss, taps: tap_out, latent: latent_out, grad_image })
}
