//! Token + position embedding lookup (`glsl/nn/embedding.comp`), the CLIP text encoder's
//! input.
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, EngineError, Graph, Result, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct EmbedPush {
    tokens: u32,
    channels: u32,
    vocab: u32,
    split: u32,
}

/// `out[t] = table[ids[t]] + pos[t]` for `ids: [T] u32`, `table: [vocab, C]`,
/// `pos: [≥T, C]`, `out: [T, C]`.
pub fn embedding(g: &mut Graph, name: &str, ids: &Tensor, table: &Tensor, pos: &Tensor, out: &Tensor) -> Result<()> {
    let t = ids.len();
    let (vocab, c) = match table.shape() {
        [v, c] => (*v, *c),
        s => {
            return Err(EngineError::Tensor {
                tensor: table.name().into(),
                reason: format!("embedding table must be [vocab, channels], is {s:?}"),
            })
        }
    };
    if ids.dtype() != DType::U32 {
        return Err(EngineError::Tensor { tensor: ids.name().into(), reason: "token ids must be u32".into() });
    }
    if pos.shape().len() != 2 || pos.shape()[1] != c || pos.shape()[0] < t {
        return Err(EngineError::Tensor {
            tensor: pos.name().into(),
            reason: format!("positions must be [≥{t}, {c}], are {:?}", pos.shape()),
        });
    }
    if out.shape() != [t, c] {
        return Err(EngineError::Tensor { tensor: out.name().into(), reason: format!("output must be [{t}, {c}], is {:?}", out.shape()) });
    }
    same_dtype(&[table, pos, out])?;
    let dev = g.device().clone();
    let k = dev.kernel("nn/embedding", variant_for(&dev, table)?, &[])?;
    let posv = pos.view(pos.name(), 0, &[t, c])?;
    // Rows per binding, rounded to keep the second range's offset aligned.
    let max_rows = crate::max_binding_elems(&dev, table.dtype(), c) / c.max(1);
    let split = vocab.min(max_rows);
    if vocab - split > max_rows {
        return Err(EngineError::Tensor {
            tensor: table.name().into(),
            reason: format!("embedding table of {vocab} rows exceeds two binding ranges"),
        });
    }
    let lo = table.view(table.name(), 0, &[split, c])?;
    let hi = if split < vocab { table.view(table.name(), split * c, &[vocab - split, c])? } else { lo.clone() };
    let push = EmbedPush { tokens: t as u32, channels: c as u32, vocab: vocab as u32, split: split as u32 };
    g.dispatch(
        name,
        &k,
        groups_1d(((t * c) as u64).div_ceil(64)),
        &push,
        &[("ids", ids.read()), ("table_lo", lo.read()), ("table_hi", hi.read()), ("pos", posv.read()), ("out_", out.write())],
    )
}
