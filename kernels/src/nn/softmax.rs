//! Row softmax and its gradient (`glsl/nn/softmax*.comp`), f32, for the materialised
//! attention path (head dims beyond the flash kernels').
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, EngineError, Graph, Result, Tensor};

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

/// `p = softmax(s)` over consecutive rows of `n` elements.
pub fn softmax(g: &mut Graph, name: &str, s: &Tensor, p: &Tensor, n: usize) -> Result<()> {
    let rows = check(&[s, p], n)?;
    let k = g.device().kernel("nn/softmax", "", &[])?;
    g.dispatch(name, &k, groups_1d(rows as u64), &SoftmaxPush { rows: rows as u32, n: n as u32 }, &[("s", s.read()), ("p_", p.write())])
}

/// `ds = p ⊙ (dp − rowsum(dp ⊙ p))`.
pub fn softmax_backward(g: &mut Graph, name: &str, p: &Tensor, dp: &Tensor, ds: &Tensor, n: usize) -> Result<()> {
    let rows = check(&[p, dp, ds], n)?;
    let k = g.device().kernel("nn/softmax_bwd", "", &[])?;
    g.dispatch(
        name,
        &k,
        groups_1d(rows as u64),
        &SoftmaxPush { rows: rows as u32, n: n as u32 },
        &[("p_", p.read()), ("dp", dp.read()), ("ds", ds.write())],
    )
}
