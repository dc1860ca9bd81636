//! One iteration as stages (docs/method.md §3–§6): [`setup`] (text embedding, style
//! keys/values), [`render`] (splat forward, correspondences), [`encode`] (clamp, resize,
//! VAE, noise, UNet), [`targets`] (content and style targets, masks), [`loss`],
//! [`backward`] (loss → taps → image → SH) and [`update`] (Adam, brightness guard).
//!
//! Each stage is a `record_*` function that adds its nodes to a graph, takes a small
//! struct naming its input tensors and returns one naming its outputs, and tags its
//! nodes with a label of [`crate::stylize::stages`] for the per-stage timings. The run
//! ([`crate::stylize::Stylizer`]), the multi-view probe (the same Stylizer with fixed
//! views) and the single-view probe ([`crate::sd::probe::build_probe`]) build their
//! graphs from these functions alone.
pub mod backward;
pub mod encode;
pub mod loss;
pub mod render;
pub mod setup;
pub mod targets;
pub mod update;

use crate::sd::unet::Tap;
use crate::sd::Result;
use dstyle_engine::{DType, Tensor};
use dstyle_kernels::autodiff::{Net, Tape};

/// Test hook: overrides [`loss_scale`] of f16 runs (a positive number).
pub const LOSS_SCALE_ENV: &str = "DSTYLE_LOSS_SCALE";

/// The f16 path's static loss scale S (docs/precision.md): the loss's gradient enters the
/// f16 UNet multiplied by S (at the taps' casts) and leaves the f16 VAE divided by S (at
/// the image's cast), so the f16 gradients in between sit where f16 resolves them. The
/// loss is a mean over the masked tokens of N views (docs/method.md §4), so dL/dA is of
/// order 1 / (N · tokens): S is the power of two at or below N · (S_work / 8)², the
/// token count of the first attention level, at most 2¹⁶. 1 for f32 activations.
pub fn loss_scale(dtype: DType, views: usize, size: usize) -> f32 {
    if dtype != DType::F16 {
        return 1.0;
    }
    if let Some(s) = std::env::var(LOSS_SCALE_ENV).ok().and_then(|v| v.trim().parse::<f32>().ok()).filter(|s| s.is_finite() && *s > 0.0) {
        return s;
    }
    let tokens = (views * (size / 8) * (size / 8)).clamp(1, 1 << 16);
    (1usize << (usize::BITS - 1 - tokens.leading_zeros())) as f32
}

/// The taps as the loss and the targets take them: `q` and `out` in f32 (cast from an
/// f16 net's activations; unchanged at f32). `out`'s cast is differentiable, its
/// gradient entering the net multiplied by `grad_scale` ([`loss_scale`]); `q` (the
/// style targets' queries, detached) is cast without a rule; `k` and `v` stay in the
/// net's dtype (the style branch casts the used layers' own, [`setup::record_style`]).
pub fn taps_f32(net: &mut Net<'_>, taps: Vec<Tap>, grad_scale: f32) -> Result<Vec<Tap>> {
    let mut out = Vec::with_capacity(taps.len());
    for t in taps {
        let o = net.cast(&format!("{}.out.f32", t.name), &t.out, DType::F32, grad_scale)?;
        let q = net.detached(|net| net.cast(&format!("{}.q.f32", t.name), &t.q, DType::F32, 1.0))?;
        out.push(Tap { q, out: o, ..t });
    }
    Ok(out)
}

/// What every UNet pass is conditioned on: the empty prompt's text embedding
/// `[77, D]` and the timestep t = 1 (`[1]`).
#[derive(Debug, Clone)]
pub struct Cond {
    /// Text embedding.
    pub text: Tensor,
    /// Timestep.
    pub timestep: Tensor,
}

/// The backward builders of the differentiated branch, one tape per forward stage, so
/// that [`backward::record_backward`] can tag each part's backward nodes with its own
/// stage. Replayed in reverse stage order (UNet, VAE, image) they add the same nodes in
/// the same order as one tape of the whole branch would.
#[derive(Debug, Default)]
pub struct Tapes {
    /// Clamp and resize of the rendered image.
    pub image: Tape,
    /// VAE encode, latent clamp and noise.
    pub vae: Tape,
    /// UNet.
    pub unet: Tape,
}
