//! Reductions (`glsl/core/reduce.comp`): sum and max, over everything or along an axis.
//! Long axes are reduced in two passes (chunks, then the chunk partials), never by
//! workgroups waiting on each other.
use crate::variant_for;
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, EngineError, Graph, Result, Spec, Tensor};

/// Reduction operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReduceOp {
    /// Sum.
    Sum,
    /// Maximum (NaN propagates).
    Max,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ReducePush {
    outer: u32,
    axis: u32,
    inner: u32,
    chunk: u32,
    chunks: u32,
}

const WG: u32 = 256;
/// Axis elements one workgroup reduces before a second pass is used.
const CHUNK: usize = 16 * WG as usize;

/// Reduces `x`, viewed as `[outer, axis, inner]`, along the middle axis into the f32
/// tensor `out` of `outer * inner` elements.
pub fn reduce_axis(g: &mut Graph, name: &str, op: ReduceOp, x: &Tensor, dims: [usize; 3], out: &Tensor) -> Result<()> {
    let [outer, axis, inner] = dims;
    if outer * axis * inner != x.len() {
        return Err(EngineError::Tensor {
            tensor: x.name().into(),
            reason: format!("dims {dims:?} do not match its {} elements", x.len()),
        });
    }
    if out.dtype() != DType::F32 || out.len() != outer * inner {
        return Err(EngineError::Tensor {
            tensor: out.name().into(),
            reason: format!("reduction output must be f32 with {} elements, is {:?} with {}", outer * inner, out.dtype(), out.len()),
        });
    }
    if axis == 0 {
        return Err(EngineError::Tensor { tensor: x.name().into(), reason: "reduction over an empty axis".into() });
    }
    let dev = g.device().clone();
    let opc = match op {
        ReduceOp::Sum => 0,
        ReduceOp::Max => 1,
    };
    let spec = [("OP", Spec::U32(opc)), ("WG", Spec::U32(WG))];
    let k = dev.kernel("core/reduce", variant_for(&dev, x)?, &spec)?;
    let chunks = if axis > CHUNK && outer * inner < 4096 { axis.div_ceil(CHUNK) } else { 1 };
    if chunks == 1 {
        let push = ReducePush { outer: outer as u32, axis: axis as u32, inner: inner as u32, chunk: axis as u32, chunks: 1 };
        return g.dispatch(name, &k, groups_1d((outer * inner) as u64), &push, &[("x", x.read()), ("out_", out.write())]);
    }
    let chunk = axis.div_ceil(chunks);
    let partial = Tensor::new(&dev, &format!("{name}.partial"), &[outer, chunks, inner], DType::F32)?;
    let push = ReducePush { outer: outer as u32, axis: axis as u32, inner: inner as u32, chunk: chunk as u32, chunks: chunks as u32 };
    g.dispatch(
        &format!("{name}.chunks"),
        &k,
        groups_1d((outer * chunks * inner) as u64),
        &push,
        &[("x", x.read()), ("out_", partial.write())],
    )?;
    let k2 = dev.kernel("core/reduce", "", &spec)?;
    let push = ReducePush { outer: outer as u32, axis: chunks as u32, inner: inner as u32, chunk: chunks as u32, chunks: 1 };
    g.dispatch(&format!("{name}.final"), &k2, groups_1d((outer * inner) as u64), &push, &[("x", partial.read()), ("out_", out.write())])
}

/// Reduces all of `x` into the one-element f32 tensor `out`.
pub fn reduce_all(g: &mut Graph, name: &str, op: ReduceOp, x: &Tensor, out: &Tensor) -> Result<()> {
    reduce_axis(g, name, op, x, [1, x.len(), 1], out)
}
