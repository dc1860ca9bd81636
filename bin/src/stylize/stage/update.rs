//! Update stage (docs/method.md §6): the Adam step on the SH coefficients and the
//! brightness guard, with the guard's columns of the history row.
use crate::sd::Result;
use crate::stylize::stages;
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::method::style::{brightness_guard, record_row, GuardConfig, BRIGHTNESS_BINS};
use dstyle_kernels::optim::{adam_step, AdamConfig};

/// Inputs of [`record_update`].
#[derive(Debug, Clone, Copy)]
pub struct UpdateIn<'a> {
    /// The optimised SH `[n, K, 3]`.
    pub sh: &'a Tensor,
    /// dL/dSH.
    pub d_sh: &'a Tensor,
    /// Adam first moments.
    pub adam_m: &'a Tensor,
    /// Adam second moments.
    pub adam_v: &'a Tensor,
    /// The iteration index (Adam's step count).
    pub step: &'a Tensor,
    /// Adam's settings.
    pub adam: &'a AdamConfig,
    /// The images the guard measures `[N, 3, S, S]` (the encode stage's input).
    pub image: &'a Tensor,
    /// The guard's settings.
    pub guard: &'a GuardConfig,
    /// The loss history; the guard writes its statistic and factor at `column`.
    pub history: &'a Tensor,
    /// First guard column of a history row.
    pub column: usize,
}

/// Records the Adam step, the guard and the guard's history columns.
pub fn record_update(g: &mut Graph, x: UpdateIn<'_>) -> Result<()> {
    let dev = g.device().clone();
    adam_step(&mut g.staged(stages::ADAM), "adam", x.sh, x.d_sh, x.adam_m, x.adam_v, x.step, x.adam)?;
    let mut g = g.staged(stages::BOOKKEEPING);
    let hist = Tensor::transient(&dev, "guard.hist", &[x.image.shape()[0], BRIGHTNESS_BINS], DType::U32);
    let out = Tensor::new(&dev, "guard.out", &[2], DType::F32)?;
    brightness_guard(&mut g, "guard", x.image, x.step, &hist, &out, &[x.sh], x.guard)?;
    record_row(&mut g, "history.guard", &out, x.step, x.history, x.column, 1)?;
    Ok(())
}
