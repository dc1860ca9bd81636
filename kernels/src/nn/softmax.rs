//! Row softmax and its gradient (`glsl/nn/softmax*.comp`), f32, for the materialised
//! attention path (head dims beyond the flash kernels').
use crate::core::gemm::GemmLoads;
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, Bound, DType, EngineError, Graph, Result, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SoftmaxPush {
    rows: u32,
    n: u32,
}

fn check(ts: &[&Tensor], n: usize) -> Result<usize> {
    for t in ts {
        if t.dtype() != DType::F32 || n == 0 || t.len() % n != 0 || t.len() != ts[0].len() {
            return Err(EngineError::Tensor {
                tensor: t.name().into(),
                reason: format!("softmax takes f32 tensors of equal size in rows of {n}, this is {:?} {:?}", t.dtype(), t.shape()),
            });
        }
    }
    Ok(ts[0].len() / n)
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RowsPush {
    /// The operands' addresses in order (the forward's two and an unused third: one
    /// layout for both shaders).
    addr: [u64; 3],
    base: SoftmaxPush,
}

/// The subgroup size of the `rows` variants (one subgroup per row, operands as pairs by
/// address) where they apply: an even row length and [`crate::pair_loads`] for `ops`.
fn rows_variant(g: &Graph, ops: &[(&str, Bound)], n: usize) -> Option<u32> {
    let dev = g.device();
    let sg = dev.info().subgroup_size;
    let addressed = GemmLoads::for_dtype(dev, DType::F32) == GemmLoads::Address;
    (n % 2 == 0 && (1..=64).contains(&sg) && crate::pair_loads(addressed, DType::F32, ops.iter().map(|(_, b)| &b.range))).then_some(sg)
}

fn record<const N: usize>(g: &mut Graph, name: &str, shader: &str, ops: [(&str, Bound); N], rows: usize, n: usize) -> Result<()> {
    let push = SoftmaxPush { rows: rows as u32, n: n as u32 };
    let sg = rows_variant(g, &ops, n);
    let (k, groups) = match sg {
        Some(sg) => (g.device().kernel_with(shader, "rows", &[], Some(sg))?, groups_1d((rows as u64).div_ceil(64 / sg as u64))),
        None => (g.device().kernel(shader, "", &[])?, groups_1d(rows as u64)),
    };
    let pp = RowsPush { addr: [0u64; 3], base: push };
    crate::dispatch_ops(g, name, &k, groups, sg.map(|_| &pp), &push, &ops, &[])
}

/// `p = softmax(s)` over consecutive rows of `n` elements.
pub fn softmax(g: &mut Graph, name: &str, s: &Tensor, p: &Tensor, n: usize) -> Result<()> {
    let rows = check(&[s, p], n)?;
    record(g, name, "nn/softmax", [("s", s.read()), ("p_", p.write())], rows, n)
}

/// `ds = p ⊙ (dp − rowsum(dp ⊙ p))`.
pub fn softmax_backward(g: &mut Graph, name: &str, p: &Tensor, dp: &Tensor, ds: &Tensor, n: usize) -> Result<()> {
    let rows = check(&[p, dp, ds], n)?;
    record(g, name, "nn/softmax_bwd", [("p_", p.read()), ("dp", dp.read()), ("ds", ds.write())], rows, n)
}
