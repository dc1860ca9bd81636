//! Resampling (`glsl/nn/{grid_sample,grid_sample_bwd,resize_bilinear,resize_bilinear_bwd,resize_bicubic}.comp`):
//! bilinear grid sampling and bilinear resize (align-corners) with input gradients, and
//! the bicubic resize of the style image (forward only). All on NCHW planes.
use super::{bound, chunks, dims4, expect_shape, max_elems};
use crate::autodiff::Net;
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, Access, DType, Device, EngineError, Graph, Result, Tensor};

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

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ResizePush {
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
    sy: f32,
    sx: f32,
}

/// Workgroups of the resize kernels (`resize_bilinear{,_bwd}`, `resize_bicubic`): 64 along
/// the fast axis by 4 rows, in one plane. On lavapipe each workgroup costs about a
/// microsecond besides its work (one row per workgroup timed the same here, 4.3-4.5 ms
/// for the y pass of a 192² render's gradient; 4 rows keep a 64-pixel-wide image from
/// running workgroups of 8 lanes' work).
const GRID_WG: usize = 64;
const GRID_ROWS: usize = 4;

/// The planes of `parts` in runs of at most the device's z workgroup count.
fn plane_runs(dev: &Device, parts: &[super::Chunk]) -> Vec<(usize, usize)> {
    runs_of(parts, dev.info().max_workgroup_count[2].max(1) as usize)
}

/// `(first plane, planes)` of `parts` in runs of at most `zmax`.
fn runs_of(parts: &[super::Chunk], zmax: usize) -> Vec<(usize, usize)> {
    parts.iter().flat_map(|p| (0..p.nb).step_by(zmax).map(move |o| (p.n0 + o, zmax.min(p.nb - o)))).collect()
}

/// Dispatches `k` over a [fast, rows, planes] grid (workgroups of [`GRID_WG`] × [`GRID_ROWS`])
/// for the planes of `parts`, in runs within the device's z count, binding `src` and `dst`
/// (`(binding, tensor, its plane's elements)`) to each run's planes. Too many rows for the
/// device's y count is an error naming `dst`.
#[allow(clippy::too_many_arguments)]
fn grid_dispatch<P: Pod>(
    g: &mut Graph,
    name: &str,
    k: &std::sync::Arc<dstyle_engine::Kernel>,
    [fast, rows]: [usize; 2],
    parts: &[super::Chunk],
    push: &P,
    src: (&str, &Tensor, usize),
    dst: (&str, &Tensor, usize),
) -> Result<()> {
    let dev = g.device().clone();
    if rows > dev.info().max_workgroup_count[1] as usize * GRID_ROWS {
        return Err(EngineError::Tensor {
            tensor: dst.1.name().into(),
            reason: format!("{rows} rows exceed the device's y workgroup count"),
        });
    }
    let runs = plane_runs(&dev, parts);
    for (i, &(p0, pn)) in runs.iter().enumerate() {
        let nm = if runs.len() > 1 { format!("{name}.{i}") } else { name.to_string() };
        g.dispatch(
            &nm,
            k,
            [fast.div_ceil(GRID_WG) as u32, rows.div_ceil(GRID_ROWS) as u32, pn as u32],
            push,
            &[(src.0, bound(src.1, p0 * src.2, pn * src.2, Access::Read)?), (dst.0, bound(dst.1, p0 * dst.2, pn * dst.2, Access::Write)?)],
        )?;
    }
    Ok(())
}

fn resize_dispatch(g: &mut Graph, name: &str, shader: &str, x: &Tensor, y: &Tensor) -> Result<()> {
    let [n, c, h, w] = dims4(x, "resize input")?;
    let [on, oc, ho, wo] = dims4(y, "resize output")?;
    if on != n || oc != c || h == 0 || w == 0 {
        return Err(EngineError::Tensor { tensor: y.name().into(), reason: format!("resize of {:?} into {:?}", x.shape(), y.shape()) });
    }
    same_dtype(&[x, y])?;
    let dev = g.device().clone();
    let k = dev.kernel(shader, variant_for(&dev, x)?, &[])?;
    let parts = chunks(n * c, 1, h * w, 1, ho * wo, max_elems(&dev, x), x.name())?;
    let push = ResizePush { h: h as u32, w: w as u32, ho: ho as u32, wo: wo as u32, sy: ac_scale(h, ho), sx: ac_scale(w, wo) };
    grid_dispatch(g, name, &k, [wo, ho], &parts, &push, ("x", x, h * w), ("y", y, ho * wo))
}

/// Resizes `x: [n, c, h, w]` to `y: [n, c, ho, wo]` (align_corners = True).
pub fn resize(g: &mut Graph, name: &str, mode: Resize, x: &Tensor, y: &Tensor) -> Result<()> {
    let shader = match mode {
        Resize::Bilinear => "nn/resize_bilinear",
        Resize::Bicubic => "nn/resize_bicubic",
    };
    resize_dispatch(g, name, shader, x, y)
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ResizeAxisPush {
    fast: u32,
    rows: u32,
    axis: u32,
    len: u32,
    olen: u32,
    s: f32,
}

/// Gradient of the bilinear [`resize`] with respect to `x` (a deterministic gather): one
/// pass per axis (the interpolation is separable), x first into a transient
/// `{name}.rows` of `[n, c, ho, w]`, then y, each on a [fast, rows, planes] grid. Every
/// element visits the few outputs of one axis that may read it, where the 2-D form
/// visited their product, and no integer division per element is left (lavapipe
/// scalarises vector divisions). 192² renders to 64², N = 4, on the 2-core VM
/// (`bench --bench iteration`, per-node timestamps): 8.0 ms in the 2-D form, 6.0 ms now
/// (x 1.6, y 4.4).
pub fn resize_bilinear_backward(g: &mut Graph, name: &str, dy: &Tensor, dx: &Tensor) -> Result<()> {
    let [n, c, h, w] = dims4(dx, "resize input gradient")?;
    let [on, oc, ho, wo] = dims4(dy, "resize output gradient")?;
    if on != n || oc != c || h == 0 || w == 0 || ho == 0 || wo == 0 {
        return Err(EngineError::Tensor {
            tensor: dy.name().into(),
            reason: format!("resize gradient of {:?} into {:?}", dy.shape(), dx.shape()),
        });
    }
    same_dtype(&[dy, dx])?;
    let dev = g.device().clone();
    let k = dev.kernel("nn/resize_bilinear_bwd", variant_for(&dev, dx)?, &[])?;
    let rows = Tensor::transient(&dev, &format!("{name}.rows"), &[n, c, ho, w], dx.dtype());
    // (source, its plane, destination, its plane, result rows, axis, len, olen, scale, node)
    let passes = [
        (dy, ho * wo, &rows, ho * w, ho, 0, w, wo, ac_scale(w, wo), format!("{name}.x")),
        (&rows, ho * w, dx, h * w, h, 1, h, ho, ac_scale(h, ho), format!("{name}.y")),
    ];
    for (src, sp, dst, dp, nrows, axis, len, olen, s, nm) in passes {
        let parts = chunks(n * c, 1, sp, 1, dp, max_elems(&dev, dx), dx.name())?;
        let push = ResizeAxisPush { fast: w as u32, rows: nrows as u32, axis, len: len as u32, olen: olen as u32, s };
        grid_dispatch(g, &nm, &k, [w, nrows], &parts, &push, ("src", src, sp), ("dst", dst, dp))?;
    }
    Ok(())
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

#[cfg(test)]
mod tests {
    use super::super::Chunk;
    use super::runs_of;

    #[test]
    fn plane_runs_cover_every_plane_once_within_the_z_limit() {
        let part = |n0, nb| Chunk { n0, nb, i0: 0, ic: 1, o0: 0, oc: 1 };
        // Two binding chunks of 7 and 5 planes, at most 3 planes per dispatch.
        let runs = runs_of(&[part(0, 7), part(7, 5)], 3);
        assert_eq!(runs, vec![(0, 3), (3, 3), (6, 1), (7, 3), (10, 2)]);
        // A limit above the chunk sizes keeps the chunks as they are.
        assert_eq!(runs_of(&[part(0, 7), part(7, 5)], 65535), vec![(0, 7), (7, 5)]);
    }
}
