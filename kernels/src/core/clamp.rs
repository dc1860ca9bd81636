//! Clamping with its gradient (`glsl/core/clamp*.comp`): renders to [0, 1] before the
//! VAE and latents to [−4, 4] (docs/method.md §3, §6).
use crate::autodiff::Net;
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, EngineError, Graph, Result, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ClampPush {
    n: u32,
    lo: f32,
    hi: f32,
}

/// `y = clamp(x, lo, hi)`.
pub fn clamp(g: &mut Graph, name: &str, x: &Tensor, y: &Tensor, lo: f32, hi: f32) -> Result<()> {
    clamp_like(g, name, "core/clamp", &[("x", x.read()), ("y", y.write())], x, y, lo, hi)
}

/// `dx = dy · [lo ≤ x ≤ hi]`: torch.clamp's backward exactly, the bounds included
/// (`x == lo` and `x == hi` pass `dy`, the subgradient 1 where the derivative does not
/// exist; checked on torch 2.8 by `tests/golden/gen_sd.py`'s `check_clamp_rule`, see
/// docs/method.md §6). `hardtanh`, unlike torch.clamp, passes nothing at the bounds.
pub fn clamp_backward(g: &mut Graph, name: &str, x: &Tensor, dy: &Tensor, dx: &Tensor, lo: f32, hi: f32) -> Result<()> {
    same_dtype(&[x, dy])?;
    clamp_like(g, name, "core/clamp_bwd", &[("x", x.read()), ("dy", dy.read()), ("dx", dx.write())], x, dx, lo, hi)
}

fn clamp_like(
    g: &mut Graph,
    name: &str,
    shader: &str,
    b: &[(&str, dstyle_engine::Bound)],
    x: &Tensor,
    out: &Tensor,
    lo: f32,
    hi: f32,
) -> Result<()> {
    same_dtype(&[x, out])?;
    if x.len() != out.len() {
        return Err(EngineError::Tensor {
            tensor: out.name().into(),
            reason: format!("{} elements, '{}' has {}", out.len(), x.name(), x.len()),
        });
    }
    let dev = g.device().clone();
    let k = dev.kernel(shader, variant_for(&dev, x)?, &[])?;
    g.dispatch(name, &k, groups_1d((x.len() as u64).div_ceil(256)), &ClampPush { n: x.len() as u32, lo, hi }, b)
}

impl Net<'_> {
    /// `y = clamp(x, lo, hi)` (zero gradient where clamped). Input gradient:
    /// [`clamp_backward`].
    pub fn clamp(&mut self, name: &str, x: &Tensor, lo: f32, hi: f32) -> Result<Tensor> {
        self.unary(
            name,
            x,
            x.shape(),
            |g, y| clamp(g, name, x, y, lo, hi),
            move |g, name, x, dy, dx| clamp_backward(g, name, x, dy, dx, lo, hi),
        )
    }
}
