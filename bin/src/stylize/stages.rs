//! The stages of one iteration, for timing. Every stage function of [`super::stage`]
//! tags the nodes it records with one of these labels ([`dstyle_engine::Graph::staged`]);
//! `dstyle-vk run --profile`, `run.json`, both probes and `bench/benches/iteration.rs`
//! sum the per-node timestamps by tag ([`split`]). A node recorded outside every stage
//! counts as [`OTHER`].
use dstyle_engine::{Exec, NodeTime, Profile, Result};

/// The text encoder (setup; in the iteration graph only for the single-view probe).
pub const TEXT: &str = "text encoder";
/// The style image's VAE + UNet pass and its keys/values (setup).
pub const STYLE: &str = "style keys/values";
/// The splat forward of the scheduled views.
pub const RENDER: &str = "render (splat forward)";
/// The geometry-guided attention's correspondences.
pub const CORRESPONDENCES: &str = "correspondences (GGA grids)";
/// Content targets computed in the graph (recomputed mode, the single-view probe).
pub const CONTENT: &str = "content targets (recomputed)";
/// Clamp to [0, 1] and resize of the renders.
pub const CLAMP_RESIZE: &str = "clamp + resize";
/// VAE encode, latent clamp and noise.
pub const VAE: &str = "VAE forward";
/// The UNet with geometry-guided self-attention.
pub const UNET: &str = "UNet forward (GGA attn1)";
/// Style targets and the loss forward.
pub const LOSS: &str = "loss + style targets";
/// The loss backward (seeds of the taps' gradients).
pub const LOSS_BACKWARD: &str = "loss backward";
/// The UNet's backward.
pub const UNET_BACKWARD: &str = "UNet backward";
/// The VAE's backward.
pub const VAE_BACKWARD: &str = "VAE backward";
/// The resize and clamp backward.
pub const RESIZE_BACKWARD: &str = "resize/clamp backward";
/// dL/dSH from dL/d(image).
pub const SPLAT_BACKWARD: &str = "splat backward";
/// The Adam step.
pub const ADAM: &str = "Adam";
/// The view schedule, the brightness guard and the loss history.
pub const BOOKKEEPING: &str = "guard + bookkeeping";
/// Nodes recorded outside every stage.
pub const OTHER: &str = "other";

/// Every stage, in iteration order.
pub const STAGES: &[&str] = &[
    TEXT,
    STYLE,
    RENDER,
    CORRESPONDENCES,
    CONTENT,
    CLAMP_RESIZE,
    VAE,
    UNET,
    LOSS,
    LOSS_BACKWARD,
    UNET_BACKWARD,
    VAE_BACKWARD,
    RESIZE_BACKWARD,
    SPLAT_BACKWARD,
    ADAM,
    BOOKKEEPING,
    OTHER,
];

/// The stage of a node: its tag when it is one of [`STAGES`], else [`OTHER`].
pub fn stage_of(node: &NodeTime) -> &'static str {
    node.stage.as_deref().and_then(|t| STAGES.iter().copied().find(|&s| s == t)).unwrap_or(OTHER)
}

/// Milliseconds per stage, in [`STAGES`] order (stages without nodes are 0).
pub fn split(p: &Profile) -> Vec<(&'static str, f64)> {
    let mut out: Vec<(&'static str, f64)> = STAGES.iter().map(|&s| (s, 0.0)).collect();
    for n in &p.nodes {
        let k = stage_of(n);
        out.iter_mut().find(|e| e.0 == k).expect("a listed stage").1 += n.ms;
    }
    out
}

/// The stages that had nodes in the last completed replay of `exec`, with their
/// milliseconds (what `--profile` prints and `run.json` records).
pub fn profile_split(exec: &Exec) -> Result<Vec<(&'static str, f64)>> {
    Ok(split(&exec.profile()?).into_iter().filter(|e| e.1 > 0.0).collect())
}
