//! Loss stage: the Attention-Aware Loss of docs/method.md §4 over the used layers
//! (style and content terms, masked), and its row of the loss history.
use super::targets::LayerTargets;
use crate::sd::unet::Tap;
use crate::sd::Result;
use crate::stylize::stages;
use dstyle_engine::{Graph, Tensor};
use dstyle_kernels::method::loss::{AttentionLoss, LayerInputs};
use dstyle_kernels::method::style::record_row;

/// Inputs of [`record_loss`].
#[derive(Debug, Clone, Copy)]
pub struct LossIn<'a> {
    /// The differentiated branch's taps (every layer).
    pub taps: &'a [Tap],
    /// The used layers' targets.
    pub targets: &'a [LayerTargets],
    /// λ.
    pub content_weight: f32,
    /// Weight of the style terms (1 in the method).
    pub style_weight: f32,
}

/// The loss inputs of one used layer.
pub fn layer_inputs<'a>(taps: &'a [Tap], t: &'a LayerTargets) -> LayerInputs<'a> {
    LayerInputs { taps: &taps[t.layer].out, style: &t.style, content: &t.content, mask: &t.mask }
}

/// Records the loss forward; the returned loss holds the total and per-layer terms.
pub fn record_loss(g: &mut Graph, x: LossIn<'_>) -> Result<AttentionLoss> {
    let mut g = g.staged(stages::LOSS);
    let mut loss = AttentionLoss::new(&g, "loss", x.targets.len(), x.content_weight)?;
    loss.style_weight = x.style_weight;
    loss.begin(&mut g, "loss")?;
    for (li, t) in x.targets.iter().enumerate() {
        loss.forward(&mut g, &format!("loss.{}", t.layer), li, layer_inputs(x.taps, t))?;
    }
    Ok(loss)
}

/// Records the loss columns of the history row of the current iteration: total, style
/// terms [L], content terms [L] (the layout of [`crate::stylize::history_columns`]).
pub fn record_loss_history(g: &mut Graph, loss: &AttentionLoss, step: &Tensor, history: &Tensor) -> Result<()> {
    let nl = loss.loss_style.len();
    let mut g = g.staged(stages::BOOKKEEPING);
    record_row(&mut g, "history.loss", &loss.total, step, history, 0, 0)?;
    record_row(&mut g, "history.style", &loss.loss_style, step, history, 1, 0)?;
    record_row(&mut g, "history.content", &loss.loss_content, step, history, 1 + nl, 0)?;
    Ok(())
}
