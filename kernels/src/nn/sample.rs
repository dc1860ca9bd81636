//! Resampling (`glsl/nn/{grid_sample,grid_sample_bwd,resize_bilinear,resize_bilinear_bwd,resize_bicubic}.comp`):
//! bilinear grid sampling and bilinear resize (align-corners) with input gradients, and
//! the bicubic resize of the style image (forward only). All on NCHW planes.
use super::{bound, chunks, dims4, expect_shape, max_elems};
use crate::autodiff::Net;
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, Access, DType, EngineError, Graph, Result, Tensor};

const WG: u64 = 256;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GridPush {
    n: u32,
    c: u32,
    h: u32,
    w: u32,
    npix: u32,
}

fn grid_dims(x: &Tensor, grid: &Tensor, out_shape: &Tensor) -> Result<([usize; 4], usize, usize)> {
    let [n, c, h, w] = dims4(x, "grid sample input")?;
    let [on, oc, ho, wo] = dims4(out_shape, "grid sample output")?;
    if on != n || oc != c {
        return Err(EngineError::Tensor {
            tensor: out_shape.name().into(),
            reason: format!("grid sample output {:?} does not match input {:?}", out_shape.shape(), x.shape()),
        });
    }
    expect_shape(grid, &[n, ho, wo, 2], "sampling grid")?;
    if grid.dtype() != DType::F32 {
        return Err(EngineError::Tensor { tensor: grid.name().into(), reason: "the grid must be f32".into() });
    }
    Ok(([n, c, h, w], ho, wo))
}

/// `out = grid_sample(x, grid)`: bilinear, align_corners = True, zero padding.
/// `x: [n, c, h, w]`, `grid: [n, ho, wo, 2]` (f32, (x, y) in [-1, 1]), `out: [n, c, ho, wo]`.
pub fn grid_sample(g: &mut Graph, name: &str, x: &Tensor, grid: &Tensor, out: &Tensor) -> Result<()> {
    let ([n, c, h, w], ho, wo) = grid_dims(x, grid, out)?;
    same_dtype(&[x, out])?;
    let dev = g.device().clone();
    let k = dev.kernel("nn/grid_sample", variant_for(&dev, x)?, &[])?;
    let parts = chunks(n, c, h * w, c, ho * wo, max_elems(&dev, x), x.name())?;
    for (i, p) in parts.iter().enumerate() {
        if p.ic != c {
            return Err(EngineError::Tensor { tensor: x.name().into(), reason: "one image exceeds one binding's range".into() });
        }
        let push = GridPush { n: p.nb as u32, c: c as u32, h: h as u32, w: w as u32, npix: (ho * wo) as u32 };
        let nm = if parts.len() > 1 { format!("{name}.{i}") } else { name.to_string() };
        g.dispatch(
            &nm,
            &k,
            groups_1d(((p.nb * c * ho * wo) as u64).div_ceil(WG)),
            &push,
            &[
                ("in_", bound(x, p.n0 * c * h * w, p.nb * c * h * w, Access::Read)?),
                ("grid", bound(grid, p.n0 * ho * wo * 2, p.nb * ho * wo * 2, Access::Read)?),
                ("out_", bound(out, p.n0 * c * ho * wo, p.nb * c * ho * wo, Access::Write)?),
            ],
        )?;
    }
    Ok(())
}

/// Gradient of [`grid_sample`] with respect to `x` (the grid is frozen geometry).
/// `dx` is f32 (it is accumulated with atomics); it is zeroed first unless `accumulate`.
/// Uses native float atomics where the device has them, else a compare-and-swap loop.
pub fn grid_sample_backward(g: &mut Graph, name: &str, dout: &Tensor, grid: &Tensor, dx: &Tensor, accumulate: bool) -> Result<()> {
    let native = g.device().features().atomic_float_add;
    grid_sample_backward_with(g, name, dout, grid, dx, accumulate, native)
}

/// [`grid_sample_backward`] with the accumulation path chosen by the caller: native float
/// atomics (`native_atomics`, needs the device feature) or the portable compare-and-swap
/// loop (tests run both against each other).
pub fn grid_sample_backward_with(
    g: &mut Graph,
    name: &str,
    dout: &Tensor,
    grid: &Tensor,
    dx: &Tensor,
    accumulate: bool,
    native_atomics: bool,
) -> Result<()> {
    let ([n, c, h, w], ho, wo) = grid_dims(dx, grid, dout)?;
    for t in [dout, dx] {
        if t.dtype() != DType::F32 {
            return Err(EngineError::Tensor {
                tensor: t.name().into(),
                reason: "grid sample backward takes f32 gradients (atomic accumulation)".into(),
            });
        }
    }
    let dev = g.device().clone();
    if native_atomics && !dev.features().atomic_float_add {
        return Err(EngineError::MissingFeature {
            device: dev.info().name.clone(),
            what: "shaderBufferFloat32AtomicAdd (native float atomics for grid sample backward)".into(),
        });
    }
    let variant = if native_atomics { "atomic_float" } else { "" };
    let k = dev.kernel("nn/grid_sample_bwd", variant, &[])?;
    let parts = chunks(n, c, ho * wo, c, h * w, max_elems(&dev, dx), dx.name())?;
    for (i, p) in parts.iter().enumerate() {
        if p.ic != c {
            return Err(EngineError::Tensor { tensor: dx.name().into(), reason: "one image exceeds one binding's range".into() });
        }
        let nm = if parts.len() > 1 { format!("{name}.{i}") } else { name.to_string() };
        let dxr = dx.elem_range(p.n0 * c * h * w, p.nb * c * h * w)?;
        if !accumulate {
            g.fill(&format!("{nm}.zero"), dxr.clone(), 0)?;
        }
        let push = GridPush { n: p.nb as u32, c: c as u32, h: h as u32, w: w as u32, npix: (ho * wo) as u32 };
        g.dispatch(
            &nm,
            &k,
            groups_1d(((p.nb * c * ho * wo) as u64).div_ceil(WG)),
            &push,
            &[
                ("dout", bound(dout, p.n0 * c * ho * wo, p.nb * c * ho * wo, Access::Read)?),
                ("grid", bound(grid, p.n0 * ho * wo * 2, p.nb * ho * wo * 2, Access::Read)?),
                ("din", dstyle_engine::Bound { range: dxr, access: Access::Write }),
            ],
        )?;
    }
    Ok(())
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ResizePush {
    n: u32,
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
    sy: f32,
    sx: f32,
}

/// Align-corners scale `(in − 1) / (out − 1)` as PyTorch computes it (0 for `out = 1`).
fn ac_scale(i: usize, o: usize) -> f32 {
    if o > 1 {
        (i as f32 - 1.0) / (o as f32 - 1.0)
    } else {
        0.0
    }
}

/// Interpolation kernel of a resize.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resize {
    /// Bilinear, align_corners = True (renders and content images, differentiable).
    Bilinear,
    /// Bicubic (A = −0.75), align_corners = True (the style image, forward only).
    Bicubic,
}

fn resize_dispatch(
    g: &mut Graph,
    name: &str,
    shader: &str,
    src: (&str, &Tensor, Access),
    dst: (&str, &Tensor, Access),
    per_src: bool,
) -> Result<()> {
    // `src` is read and `dst` written; `per_src` (the backward) runs one invocation per
    // pixel of the forward's input, which is then `dst`.
    let (xin, yout) = if per_src { (dst.1, src.1) } else { (src.1, dst.1) };
    let [n, c, h, w] = dims4(xin, "resize input")?;
    let [on, oc, ho, wo] = dims4(yout, "resize output")?;
    if on != n || oc != c || h == 0 || w == 0 {
        return Err(EngineError::Tensor {
            tensor: yout.name().into(),
            reason: format!("resize of {:?} into {:?}", xin.shape(), yout.shape()),
        });
    }
    same_dtype(&[xin, yout])?;
    let dev = g.device().clone();
    let k = dev.kernel(shader, variant_for(&dev, xin)?, &[])?;
    let parts = chunks(n * c, 1, h * w, 1, ho * wo, max_elems(&dev, xin), xin.name())?;
    for (i, p) in parts.iter().enumerate() {
        let cnt = if per_src { p.nb * h * w } else { p.nb * ho * wo };
        let push =
            ResizePush { n: cnt as u32, h: h as u32, w: w as u32, ho: ho as u32, wo: wo as u32, sy: ac_scale(h, ho), sx: ac_scale(w, wo) };
        let (in_plane, out_plane) = (h * w, ho * wo);
        let (sp, dp) = if per_src { (out_plane, in_plane) } else { (in_plane, out_plane) };
        let nm = if parts.len() > 1 { format!("{name}.{i}") } else { name.to_string() };
        g.dispatch(
            &nm,
            &k,
            groups_1d((cnt as u64).div_ceil(WG)),
            &push,
            &[(src.0, bound(src.1, p.n0 * sp, p.nb * sp, src.2)?), (dst.0, bound(dst.1, p.n0 * dp, p.nb * dp, dst.2)?)],
        )?;
    }
    Ok(())
}

/// Resizes `x: [n, c, h, w]` to `y: [n, c, ho, wo]` (align_corners = True).
pub fn resize(g: &mut Graph, name: &str, mode: Resize, x: &Tensor, y: &Tensor) -> Result<()> {
    let shader = match mode {
        Resize::Bilinear => "nn/resize_bilinear",
        Resize::Bicubic => "nn/resize_bicubic",
    };
    resize_dispatch(g, name, shader, ("x", x, Access::Read), ("y", y, Access::Write), false)
}

/// Gradient of the bilinear [`resize`] with respect to `x` (a deterministic gather).
pub fn resize_bilinear_backward(g: &mut Graph, name: &str, dy: &Tensor, dx: &Tensor) -> Result<()> {
    resize_dispatch(g, name, "nn/resize_bilinear_bwd", ("dy", dy, Access::Read), ("dx", dx, Access::Write), true)
}

impl Net<'_> {
    /// Bilinear resize (align_corners = True) of `x: [n, c, h, w]` to `[n, c, ho, wo]`.
    /// Input gradient: [`resize_bilinear_backward`]. A resize to the size `x` already has
    /// is `x` itself (no node): the identity needs no interpolation.
    pub fn resize_bilinear(&mut self, name: &str, x: &Tensor, ho: usize, wo: usize) -> Result<Tensor> {
        let [n, c, h, w] = dims4(x, "resize input")?;
        if (h, w) == (ho, wo) {
            return Ok(x.clone());
        }
        self.unary(
            name,
            x,
            &[n, c, ho, wo],
            |g, y| resize(g, name, Resize::Bilinear, x, y),
            |g, name, _x, dy, dx| resize_bilinear_backward(g, name, dy, dx),
        )
    }
}
