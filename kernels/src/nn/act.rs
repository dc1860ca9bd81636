//! Elementwise layers (`glsl/nn/{act,act_bwd,geglu,geglu_bwd,upsample2x,upsample2x_bwd}.comp`):
//! SiLU, exact GELU, quick GELU, GEGLU and nearest 2× upsampling, each with its input
//! gradient. Work is split so that every binding fits `maxStorageBufferRange`.
use super::{bound, chunks, dims4, expect_shape, max_elems};
use crate::autodiff::Net;
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, Access, EngineError, Graph, Result, Spec, Tensor};

const WG: u64 = 256;

/// An elementwise activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// `x · sigmoid(x)`.
    Silu,
    /// `x · Φ(x)` with the exact erf (diffusers' `GELU`, `approximate="none"`).
    Gelu,
    /// `x · sigmoid(1.702 x)` (CLIP's `quick_gelu`).
    QuickGelu,
}

impl Activation {
    /// The shaders' `ACT` specialization value (see `glsl/nn/nn_common.glsl`).
    pub(crate) fn code(self) -> u32 {
        match self {
            Activation::Silu => 0,
            Activation::Gelu => 1,
            Activation::QuickGelu => 2,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct NPush {
    n: u32,
}

fn same_len(a: &Tensor, b: &Tensor) -> Result<()> {
    if a.len() != b.len() {
        return Err(EngineError::Tensor {
            tensor: b.name().into(),
            reason: format!("{} elements, '{}' has {}", b.len(), a.name(), a.len()),
        });
    }
    Ok(())
}

fn chunk_name(name: &str, i: usize, n: usize) -> String {
    if n > 1 {
        format!("{name}.{i}")
    } else {
        name.to_string()
    }
}

/// `y = act(x)` elementwise (`y` may be `x`'s own memory only if nothing needs `x` later).
pub fn activation(g: &mut Graph, name: &str, act: Activation, x: &Tensor, y: &Tensor) -> Result<()> {
    same_dtype(&[x, y])?;
    same_len(x, y)?;
    let dev = g.device().clone();
    let k = dev.kernel("nn/act", variant_for(&dev, x)?, &[("ACT", Spec::U32(act.code()))])?;
    let n = x.len();
    let max = max_elems(&dev, x);
    let parts: Vec<usize> = (0..n.max(1)).step_by(max).collect();
    for (i, &s) in parts.iter().enumerate() {
        let len = max.min(n - s.min(n));
        g.dispatch(
            &chunk_name(name, i, parts.len()),
            &k,
            groups_1d((len as u64).div_ceil(WG)),
            &NPush { n: len as u32 },
            &[("x", bound(x, s, len, Access::Read)?), ("y", bound(y, s, len, Access::Write)?)],
        )?;
    }
    Ok(())
}

/// `dx = dy · act'(x)` where `x` is the forward's input.
pub fn activation_backward(g: &mut Graph, name: &str, act: Activation, x: &Tensor, dy: &Tensor, dx: &Tensor) -> Result<()> {
    same_dtype(&[x, dy, dx])?;
    same_len(x, dy)?;
    same_len(x, dx)?;
    let dev = g.device().clone();
    let k = dev.kernel("nn/act_bwd", variant_for(&dev, x)?, &[("ACT", Spec::U32(act.code()))])?;
    let n = x.len();
    let max = max_elems(&dev, x);
    let parts: Vec<usize> = (0..n.max(1)).step_by(max).collect();
    for (i, &s) in parts.iter().enumerate() {
        let len = max.min(n - s.min(n));
        g.dispatch(
            &chunk_name(name, i, parts.len()),
            &k,
            groups_1d((len as u64).div_ceil(WG)),
            &NPush { n: len as u32 },
            &[("x", bound(x, s, len, Access::Read)?), ("dy", bound(dy, s, len, Access::Read)?), ("dx", bound(dx, s, len, Access::Write)?)],
        )?;
    }
    Ok(())
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GegluPush {
    n: u32,
    d: u32,
    magic: u32,
    shifts: u32,
}

fn geglu_dims(h: &Tensor, y: &Tensor) -> Result<(usize, usize)> {
    let d2 = *h.shape().last().unwrap_or(&0);
    if d2 == 0 || d2 % 2 == 1 {
        return Err(EngineError::Tensor {
            tensor: h.name().into(),
            reason: format!("GEGLU input's last dimension must be even, shape {:?}", h.shape()),
        });
    }
    let rows = h.len() / d2;
    let mut ys = h.shape().to_vec();
    *ys.last_mut().unwrap() = d2 / 2;
    expect_shape(y, &ys, "GEGLU output")?;
    Ok((rows, d2 / 2))
}

fn geglu_dispatch(g: &mut Graph, name: &str, shader: &str, h: &Tensor, others: &[(&str, &Tensor, bool, Access)]) -> Result<()> {
    // `others`: (binding, tensor, is_full_width (2d), access)
    let d2 = *h.shape().last().unwrap();
    let (rows, d) = (h.len() / d2, d2 / 2);
    let dev = g.device().clone();
    let k = dev.kernel(shader, variant_for(&dev, h)?, &[])?;
    let max_rows = (max_elems(&dev, h) / d2).max(1);
    let dm = crate::core::DivMagic::new(d as u32);
    let parts: Vec<usize> = (0..rows.max(1)).step_by(max_rows).collect();
    for (i, &r0) in parts.iter().enumerate() {
        let nr = max_rows.min(rows - r0.min(rows));
        let mut binds = vec![];
        for (bn, t, full, acc) in others {
            let w = if *full { d2 } else { d };
            binds.push((*bn, bound(t, r0 * w, nr * w, *acc)?));
        }
        g.dispatch(
            &chunk_name(name, i, parts.len()),
            &k,
            groups_1d(((nr * d) as u64).div_ceil(WG)),
            &GegluPush { n: (nr * d) as u32, d: d as u32, magic: dm.magic, shifts: dm.shifts },
            &binds,
        )?;
    }
    Ok(())
}

/// GEGLU: `h = [a | gate]` (last dimension `2d`), `y = a · gelu(gate)` with the exact erf GELU.
pub fn geglu(g: &mut Graph, name: &str, h: &Tensor, y: &Tensor) -> Result<()> {
    same_dtype(&[h, y])?;
    geglu_dims(h, y)?;
    geglu_dispatch(g, name, "nn/geglu", h, &[("h", h, true, Access::Read), ("y", y, false, Access::Write)])
}

/// Gradient of [`geglu`] with respect to `h`.
pub fn geglu_backward(g: &mut Graph, name: &str, h: &Tensor, dy: &Tensor, dh: &Tensor) -> Result<()> {
    same_dtype(&[h, dy, dh])?;
    geglu_dims(h, dy)?;
    expect_shape(dh, h.shape(), "GEGLU input gradient")?;
    geglu_dispatch(
        g,
        name,
        "nn/geglu_bwd",
        h,
        &[("h", h, true, Access::Read), ("dy", dy, false, Access::Read), ("dh", dh, true, Access::Write)],
    )
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct UpPush {
    n: u32,
    h: u32,
    w: u32,
}

fn upsample_dispatch(
    g: &mut Graph,
    name: &str,
    shader: &str,
    small: (&str, &Tensor, Access),
    big: (&str, &Tensor, Access),
    per_small: bool,
) -> Result<()> {
    let [n, c, h, w] = dims4(small.1, "upsample")?;
    expect_shape(big.1, &[n, c, 2 * h, 2 * w], "upsample 2x")?;
    same_dtype(&[small.1, big.1])?;
    let dev = g.device().clone();
    let k = dev.kernel(shader, variant_for(&dev, small.1)?, &[])?;
    let parts = chunks(n * c, 1, h * w, 1, 4 * h * w, max_elems(&dev, small.1), small.1.name())?;
    for (i, p) in parts.iter().enumerate() {
        let cnt = if per_small { p.nb * h * w } else { p.nb * 4 * h * w };
        g.dispatch(
            &chunk_name(name, i, parts.len()),
            &k,
            groups_1d((cnt as u64).div_ceil(WG)),
            &UpPush { n: cnt as u32, h: h as u32, w: w as u32 },
            &[
                (small.0, bound(small.1, p.n0 * h * w, p.nb * h * w, small.2)?),
                (big.0, bound(big.1, p.n0 * 4 * h * w, p.nb * 4 * h * w, big.2)?),
            ],
        )?;
    }
    Ok(())
}

/// Nearest-neighbour 2× upsampling `[n, c, h, w] → [n, c, 2h, 2w]`.
pub fn upsample2x(g: &mut Graph, name: &str, x: &Tensor, y: &Tensor) -> Result<()> {
    upsample_dispatch(g, name, "nn/upsample2x", ("x", x, Access::Read), ("y", y, Access::Write), false)
}

/// Gradient of [`upsample2x`]: each input pixel sums its 2×2 block of `dy`.
pub fn upsample2x_backward(g: &mut Graph, name: &str, dy: &Tensor, dx: &Tensor) -> Result<()> {
    upsample_dispatch(g, name, "nn/upsample2x_bwd", ("dx", dx, Access::Write), ("dy", dy, Access::Read), true)
}

impl Net<'_> {
    /// `y = act(x)`. Input gradient: [`activation_backward`].
    pub fn act(&mut self, name: &str, act: Activation, x: &Tensor) -> Result<Tensor> {
        self.unary(
            name,
            x,
            x.shape(),
            |g, y| activation(g, name, act, x, y),
            move |g, name, x, dy, dx| activation_backward(g, name, act, x, dy, dx),
        )
    }

    /// GEGLU: `[rows, 2F]` → `[rows, F]`, value · gelu_erf(gate). Input gradient:
    /// [`geglu_backward`].
    pub fn geglu(&mut self, name: &str, h: &Tensor) -> Result<Tensor> {
        let mut shape = h.shape().to_vec();
        // An odd or missing last dimension is refused by the op's shape check.
        if let Some(last) = shape.last_mut() {
            *last /= 2;
        }
        self.unary(name, h, &shape, |g, y| geglu(g, name, h, y), geglu_backward)
    }

    /// Nearest 2× upsampling of `[n, c, h, w]`. Input gradient: [`upsample2x_backward`].
    pub fn upsample2x(&mut self, name: &str, x: &Tensor) -> Result<Tensor> {
        let [n, c, h, w] = dims4(x, "upsample")?;
        self.unary(
            name,
            x,
            &[n, c, 2 * h, 2 * w],
            |g, y| upsample2x(g, name, x, y),
            |g, name, _x, dy, dx| upsample2x_backward(g, name, dy, dx),
        )
    }
}
