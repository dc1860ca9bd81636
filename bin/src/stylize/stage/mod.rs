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

use dstyle_engine::Tensor;
use dstyle_kernels::autodiff::Tape;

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
