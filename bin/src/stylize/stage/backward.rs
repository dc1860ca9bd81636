//! Backward stage: the loss seeds dL/dA of every used tap, the tapes carry it back
//! through the UNet, the VAE and the clamp/resize to the rendered image, and the
//! splat backward turns dL/d(image) into dL/dSH (docs/method.md §6: colours only).
use super::loss::layer_inputs;
use super::targets::LayerTargets;
use super::Tapes;
use crate::sd::unet::Tap;
use crate::sd::Result;
use crate::stylize::stages;
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::autodiff::Grads;
use dstyle_kernels::core;
use dstyle_kernels::method::loss::AttentionLoss;
use dstyle_kernels::render::splat::Splat;

/// Inputs of [`record_backward`].
#[derive(Debug)]
pub struct BackwardIn<'a> {
    /// The loss recorded by [`super::loss::record_loss`].
    pub loss: &'a AttentionLoss,
    /// The differentiated branch's taps.
    pub taps: &'a [Tap],
    /// The used layers' targets.
    pub targets: &'a [LayerTargets],
    /// The branch's tapes ([`super::encode::record_encode`]).
    pub tapes: Tapes,
    /// The tensor whose gradient is wanted (the encode stage's input image).
    pub image: &'a Tensor,
}

/// Records the backward to the image; returns dL/d(image), or None when no gradient
/// reaches it (no used layer depends on it).
pub fn record_backward(g: &mut Graph, x: BackwardIn<'_>) -> Result<Option<Tensor>> {
    let dev = g.device().clone();
    let mut grads = Grads::new();
    {
        let mut g = g.staged(stages::LOSS_BACKWARD);
        for (li, t) in x.targets.iter().enumerate() {
            let tap = &x.taps[t.layer].out;
            let d_tap = Tensor::transient(&dev, &format!("loss.{}.d_tap", t.layer), tap.shape(), DType::F32);
            x.loss.backward(&mut g, &format!("loss.{}", t.layer), li, layer_inputs(x.taps, t), &d_tap, 1.0)?;
            grads.seed(&mut g, tap, d_tap)?;
        }
    }
    let Tapes { image, vae, unet } = x.tapes;
    unet.backward(&mut g.staged(stages::UNET_BACKWARD), &mut grads)?;
    vae.backward(&mut g.staged(stages::VAE_BACKWARD), &mut grads)?;
    image.backward(&mut g.staged(stages::RESIZE_BACKWARD), &mut grads)?;
    Ok(grads.get(x.image))
}

/// Records dL/dSH `d_sh` from dL/d(image) (zeros when no gradient reached the image).
pub fn record_splat_backward(g: &mut Graph, splat: &Splat, d_image: Option<Tensor>, d_sh: &Tensor) -> Result<()> {
    let mut g = g.staged(stages::SPLAT_BACKWARD);
    let d_image = match d_image {
        Some(d) => d,
        None => {
            let z = Tensor::transient(g.device(), "splat.d_image.zero", splat.image.shape(), DType::F32);
            core::fill(&mut g, "splat.d_image.zero", &z, 0.0)?;
            z
        }
    };
    splat.record_backward(&mut g, &d_image, d_sh)?;
    Ok(())
}
