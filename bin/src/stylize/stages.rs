//! The stages of one iteration, from the per-node timestamps of its recorded graph:
//! node names say where a node belongs (`splat.*`, `render.*`, `vae.*`, `unet.*`,
//! `loss.*`, …), and the position of the first loss-backward node separates forward
//! from backward. `dstyle-vk run --profile`, `run.json` and `bench/benches/iteration.rs`
//! all use this one grouping.
use dstyle_engine::Profile;

/// Every stage, in iteration order.
pub const STAGES: &[&str] = &[
    "render (splat forward)",
    "correspondences (GGA grids)",
    "content targets (recomputed)",
    "clamp + resize",
    "VAE forward",
    "UNet forward (GGA attn1)",
    "loss + style targets",
    "loss backward",
    "UNet backward",
    "VAE backward",
    "resize/clamp backward",
    "splat backward",
    "Adam",
    "guard + bookkeeping",
    "other",
];

/// Index of the first backward node (the first loss backward), or the node count.
pub fn backward_start(p: &Profile) -> usize {
    p.nodes.iter().position(|n| n.name.starts_with("loss.") && n.name.contains("backward")).unwrap_or(p.nodes.len())
}

/// The stage of node `i` named `name` (`bwd`: [`backward_start`]).
pub fn stage_of(name: &str, i: usize, bwd: usize) -> &'static str {
    let back = i >= bwd;
    let pick = |f: &'static str, b: &'static str| if back { b } else { f };
    if name.starts_with("adam") {
        "Adam"
    } else if name.starts_with("guard") || name.starts_with("history") || name.starts_with("schedule") {
        "guard + bookkeeping"
    } else if name.starts_with("splat.") {
        if name.contains("backward") {
            "splat backward"
        } else {
            pick("render (splat forward)", "splat backward")
        }
    } else if name.starts_with("render.") {
        pick("clamp + resize", "resize/clamp backward")
    } else if name.starts_with("gga.") {
        "correspondences (GGA grids)"
    } else if name.starts_with("content.") {
        "content targets (recomputed)"
    } else if name.starts_with("vae") || name.starts_with("latent") {
        pick("VAE forward", "VAE backward")
    } else if name.starts_with("unet") {
        pick("UNet forward (GGA attn1)", "UNet backward")
    } else if name.starts_with("loss") {
        pick("loss + style targets", "loss backward")
    } else {
        "other"
    }
}

/// Milliseconds per stage, in [`STAGES`] order (stages without nodes are 0).
pub fn split(p: &Profile) -> Vec<(&'static str, f64)> {
    let bwd = backward_start(p);
    let mut out: Vec<(&'static str, f64)> = STAGES.iter().map(|&s| (s, 0.0)).collect();
    for (i, n) in p.nodes.iter().enumerate() {
        let k = stage_of(&n.name, i, bwd);
        out.iter_mut().find(|e| e.0 == k).expect("a listed stage").1 += n.ms;
    }
    out
}
