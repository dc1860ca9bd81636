//! Encode stage, the differentiated branch (docs/method.md §3): clamp the renders to
//! [0, 1] and resize them to S × S, VAE encode, clamp the latent to ±4, optionally add
//! the t = 1 noise, and run the UNet (with geometry-guided self-attention when given),
//! keeping every self-attention tap.
use super::{loss_scale, taps_f32, Cond, Tapes};
use crate::sd::unet::{Guidance, Tap};
use crate::sd::{Result, Sd15};
use crate::stylize::config::ALPHA_BAR_1;
use crate::stylize::stages;
use dstyle_engine::{DType, Tensor};
use dstyle_kernels::autodiff::Net;
use dstyle_kernels::core;
use dstyle_kernels::method::style::noise;

/// The noise of `add_noise`: √ᾱ₁ z + √(1−ᾱ₁) ε with ε drawn per iteration.
#[derive(Debug, Clone, Copy)]
pub struct Noise<'a> {
    /// The iteration index (u32 `[1]`): seeds ε per iteration.
    pub step: &'a Tensor,
    /// The run's seed.
    pub seed: u32,
}

/// Inputs of [`record_encode`].
#[derive(Debug, Clone, Copy)]
pub struct EncodeIn<'a> {
    /// The frozen model.
    pub sd: &'a Sd15,
    /// Text embedding and timestep.
    pub cond: &'a Cond,
    /// The images `[N, 3, H, W]` whose gradient is wanted.
    pub image: &'a Tensor,
    /// Working size S.
    pub size: usize,
    /// Clamp to [0, 1] and resize to S first (renders); false: `image` already is
    /// `[N, 3, S, S]` in [0, 1] (the single-view probe's file).
    pub prepare: bool,
    /// Add noise to the latent.
    pub noise: Option<Noise<'a>>,
    /// Geometry guidance of the self-attention (None: plain self-attention).
    pub guidance: Option<&'a Guidance>,
}

/// The differentiated branch's tensors.
#[derive(Debug)]
pub struct Encoded {
    /// What the VAE encoded: `[N, 3, S, S]` in [0, 1] (the guard's input).
    pub image: Tensor,
    /// The clamped latent, before noise (in the model's dtype).
    pub latent: Tensor,
    /// Every self-attention tap of the UNet, `q` and `out` in f32 ([`taps_f32`]).
    pub taps: Vec<Tap>,
}

/// Records the branch; each part pushes its backward builders on its own tape.
pub fn record_encode(g: &mut dstyle_engine::Graph, tapes: &mut Tapes, x: EncodeIn<'_>) -> Result<Encoded> {
    let image = if x.prepare {
        let mut g = g.staged(stages::CLAMP_RESIZE);
        let mut net = Net { g: &mut g, tape: &mut tapes.image, dtype: DType::F32, differentiate: true };
        let img = net.clamp("render.clamp", x.image, 0.0, 1.0)?;
        net.resize_bilinear("render.resize", &img, x.size, x.size)?
    } else {
        x.image.clone()
    };
    // f16 activations from here to the taps (the model's dtype); the casts at both ends
    // carry the loss scale.
    let dtype = x.sd.dtype();
    let scale = loss_scale(dtype, image.shape()[0], x.size);
    let (latent, z) = {
        let mut g = g.staged(stages::VAE);
        let mut net = Net { g: &mut g, tape: &mut tapes.vae, dtype, differentiate: true };
        let image_act = net.cast("vae.cast", &image, dtype, 1.0 / scale)?;
        let z = x.sd.vae.forward(&mut net, "vae", &image_act)?;
        let latent = net.clamp("latent.clamp", &z, -4.0, 4.0)?;
        let z = match x.noise {
            Some(nz) => {
                let a = ALPHA_BAR_1.sqrt() as f32;
                let sigma = (1.0 - ALPHA_BAR_1).sqrt() as f32;
                let eps = net.tensor_f32("latent.noise", latent.shape());
                noise(net.g, "latent.noise", nz.step, &eps, nz.seed, sigma)?;
                // ε is a constant: a cast without a rule.
                let eps = match dtype {
                    DType::F32 => eps,
                    _ => {
                        let e = net.tensor("latent.noise.cast", latent.shape());
                        core::cast(net.g, "latent.noise.cast", &eps, &e, 1.0)?;
                        e
                    }
                };
                let zs = net.affine("latent.scale", &latent, a, 0.0)?;
                net.add("latent.add_noise", &zs, &eps)?
            }
            None => latent.clone(),
        };
        (latent, z)
    };
    let mut g = g.staged(stages::UNET);
    let mut net = Net { g: &mut g, tape: &mut tapes.unet, dtype, differentiate: true };
    let taps = x.sd.unet.forward_guided(&mut net, "unet", &z, &x.cond.timestep, &x.cond.text, x.guidance)?;
    let taps = taps_f32(&mut net, taps, scale)?;
    Ok(Encoded { image, latent, taps })
}
