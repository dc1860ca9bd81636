//! Rules of the [`crate::core`] ops the models use: sums, affine scales, the per-channel
//! bias add, and the strided copies that change layouts (NCHW ↔ tokens, head split and
//! merge). They live here rather than in `core` because `core` is the untyped
//! elementwise layer that the autodiff layer sits on.
use super::Net;
use crate::core::{self, binary, copy_strided, BinaryOp, Broadcast, Strided4};
use crate::nn::dims4;
use dstyle_engine::{DType, EngineError, Result, Tensor};

/// Fails unless `t` is 3-D, returning its dimensions.
fn dims3(t: &Tensor, what: &str) -> Result<[usize; 3]> {
    match t.shape() {
        &[a, b, c] => Ok([a, b, c]),
        s => Err(EngineError::Tensor { tensor: t.name().into(), reason: format!("{what}: expected a 3-D tensor, got shape {s:?}") }),
    }
}

impl Net<'_> {
    /// `y = a + b` (same shapes).
    pub fn add(&mut self, name: &str, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        let y = self.tensor(name, a.shape());
        core::add(self.g, name, a, b, &y)?;
        self.pass_through(name, &[a, b], &y);
        Ok(y)
    }

    /// `y = x + bias[c]` broadcast over `[n, c, h, w]`; `bias` is a constant (no gradient).
    pub fn add_channel_bias(&mut self, name: &str, x: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let [_, c, h, w] = dims4(x, "channel bias input")?;
        let y = self.tensor(name, x.shape());
        binary(self.g, name, BinaryOp::AddScaled, x, bias, &y, 1.0, 1.0, Some(Broadcast { len: c, div: h * w }))?;
        self.pass_through(name, &[x], &y);
        Ok(y)
    }

    /// `y = x` in `dtype` (f32 <-> f16; the same dtype returns `x` itself, no node): the
    /// precision boundary of an f16 network. Its rule casts the gradient back to `x`'s
    /// dtype multiplied by `grad_scale`: the f16 path's loss scale goes on where f32
    /// gradients enter f16 (`grad_scale = S`) and comes off where they leave it
    /// (`1/S`), see docs/precision.md.
    pub fn cast(&mut self, name: &str, x: &Tensor, dtype: DType, grad_scale: f32) -> Result<Tensor> {
        if x.dtype() == dtype {
            return Ok(x.clone());
        }
        let y = Tensor::transient(self.g.device(), name, x.shape(), dtype);
        core::cast(self.g, name, x, &y, 1.0)?;
        if self.differentiate {
            let (x, y, nm) = (x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y) else { return Ok(()) };
                let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x.shape(), x.dtype());
                core::cast(g, &format!("{nm}.backward"), &dy, &dx, grad_scale)?;
                grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dx)
            });
        }
        Ok(y)
    }

    /// `y = alpha·x + beta`.
    pub fn affine(&mut self, name: &str, x: &Tensor, alpha: f32, beta: f32) -> Result<Tensor> {
        self.unary(
            name,
            x,
            x.shape(),
            |g, y| core::scale(g, name, x, y, alpha, beta),
            move |g, name, _x, dy, dx| core::scale(g, name, dy, dx, alpha, 0.0),
        )
    }

    /// A differentiable strided copy `out = permute(x)` described by `s` (its backward is
    /// the inverse copy). `out_shape` must hold every element.
    pub fn permute(&mut self, name: &str, x: &Tensor, out_shape: &[usize], s: Strided4) -> Result<Tensor> {
        let out_len: usize = out_shape.iter().product();
        self.unary(
            name,
            x,
            out_shape,
            |g, y| copy_strided(g, name, x, y, &s),
            move |g, name, x, dy, dx| {
                if out_len < x.len() {
                    // A selection (e.g. the latent mean out of the moments): the rest of
                    // x gets no gradient.
                    core::fill(g, &format!("{name}.zero"), dx, 0.0)?;
                }
                let inv = Strided4 {
                    shape: s.shape,
                    src_stride: s.dst_stride,
                    dst_stride: s.src_stride,
                    src_offset: s.dst_offset,
                    dst_offset: s.src_offset,
                };
                copy_strided(g, name, dy, dx, &inv)
            },
        )
    }

    /// `[B, C, H, W]` → `[B, H·W, C]` (tokens-major).
    pub fn to_tokens(&mut self, name: &str, x: &Tensor) -> Result<Tensor> {
        let [b, c, h, w] = dims4(x, "to tokens")?;
        let s = Strided4 {
            shape: [1, b, c, h * w],
            src_stride: [0, c * h * w, h * w, 1],
            dst_stride: [0, h * w * c, 1, c],
            src_offset: 0,
            dst_offset: 0,
        };
        self.permute(name, x, &[b, h * w, c], s)
    }

    /// `[B, H·W, C]` → `[B, C, H, W]`.
    pub fn to_nchw(&mut self, name: &str, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let [b, t, c] = dims3(x, "to NCHW")?;
        if t != h * w {
            return Err(EngineError::Tensor { tensor: x.name().into(), reason: format!("{t} tokens do not form a {h}x{w} map") });
        }
        let s = Strided4 {
            shape: [1, b, c, h * w],
            src_stride: [0, h * w * c, 1, c],
            dst_stride: [0, c * h * w, h * w, 1],
            src_offset: 0,
            dst_offset: 0,
        };
        self.permute(name, x, &[b, c, h, w], s)
    }

    /// `[B, T, H·D]` → `[B, H, T, D]`.
    pub fn split_heads(&mut self, name: &str, x: &Tensor, heads: usize) -> Result<Tensor> {
        let [b, t, hd] = dims3(x, "head split")?;
        if heads == 0 || hd % heads != 0 {
            return Err(EngineError::Tensor { tensor: x.name().into(), reason: format!("{hd} channels do not split into {heads} heads") });
        }
        let d = hd / heads;
        let s = Strided4 {
            shape: [b, heads, t, d],
            src_stride: [t * hd, d, hd, 1],
            dst_stride: Strided4::contiguous([b, heads, t, d]),
            src_offset: 0,
            dst_offset: 0,
        };
        self.permute(name, x, &[b, heads, t, d], s)
    }

    /// `[B, H, T, D]` → `[B, T, H·D]`.
    pub fn merge_heads(&mut self, name: &str, x: &Tensor) -> Result<Tensor> {
        let [b, h, t, d] = dims4(x, "head merge")?;
        let s = Strided4 {
            shape: [b, h, t, d],
            src_stride: Strided4::contiguous([b, h, t, d]),
            dst_stride: [t * h * d, d, h * d, 1],
            src_offset: 0,
            dst_offset: 0,
        };
        self.permute(name, x, &[b, t, h * d], s)
    }
}
