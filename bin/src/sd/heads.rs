//! Explicit layout conversions between token-major activations `[B, T, H·D]` (what
//! linear layers produce) and the attention kernels' `[B, H, T, D]`. They are nodes of
//! the graph (strided copies), never hidden copies.
use dstyle_engine::{Graph, Result, Tensor};
use dstyle_kernels::core::{copy_strided, Strided4};

/// `[B, T, H·D]` → `[B, H, T, D]`.
pub fn split_heads(g: &mut Graph, name: &str, x: &Tensor, out: &Tensor, b: usize, t: usize, h: usize, d: usize) -> Result<()> {
    let s = Strided4 {
        shape: [b, h, t, d],
        src_stride: [t * h * d, d, h * d, 1],
        dst_stride: Strided4::contiguous([b, h, t, d]),
        src_offset: 0,
        dst_offset: 0,
    };
    copy_strided(g, name, x, out, &s)
}

/// `[B, H, T, D]` → `[B, T, H·D]`.
pub fn merge_heads(g: &mut Graph, name: &str, x: &Tensor, out: &Tensor, b: usize, t: usize, h: usize, d: usize) -> Result<()> {
    let s = Strided4 {
        shape: [b, h, t, d],
        src_stride: Strided4::contiguous([b, h, t, d]),
        dst_stride: [t * h * d, d, h * d, 1],
        src_offset: 0,
        dst_offset: 0,
    };
    copy_strided(g, name, x, out, &s)
}
