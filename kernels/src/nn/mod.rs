//! Neural-network layers of SD1.5 (VAE encoder, UNet, CLIP text encoder) with input
//! gradients. Weights are frozen, so every backward computes the gradient with respect
//! to the layer's INPUT only; no weight gradient exists anywhere.
//!
//! Layouts: images and feature maps are NCHW (as in diffusers, so weights need no
//! permutation); token sequences are `[tokens, channels]` row-major. Conversions between
//! them are explicit nodes (`core::copy_strided`).
//!
//! Every op has a portable path (register tiling with subgroup broadcasts, which is also
//! the fast path on lavapipe) and an f16-storage variant (f32 arithmetic) where the device
//! has 16-bit storage. Work whose tensors exceed `maxStorageBufferRange` is split over
//! images and channels ([`chunks`]).
//!
//! | op | forward | input gradient |
//! |---|---|---|
//! | [`Conv2d`] (3×3 s1/s2, VAE (0,1,0,1) pad, 1×1, bias) | `forward` (implicit GEMM) | `backward_input` (per pixel phase for stride 2) |
//! | [`GroupNorm`] (+ fused SiLU), [`LayerNorm`] | `forward` (saves mean, rstd) | `backward_input` |
//! | [`Linear`] (`[rows, in]`, PyTorch `[out, in]` weights) | `forward` (`core/gemm` + bias) | `backward_input` |
//! | [`act`]: SiLU, exact GELU, quick GELU, GEGLU, nearest 2× upsample | `activation`, `geglu`, `upsample2x` | `*_backward` |
//! | [`sample`]: grid sample, bilinear resize (align corners), bicubic resize | `grid_sample`, `resize` | `grid_sample_backward` (atomics), `resize_bilinear_backward` (gather) |
//! | [`ChannelConcat`] | views (1 image) or strided copies | `split_grad` |
//! | [`TimestepEmbedding`] | `record` | — (timesteps are not differentiated) |
//!
//! Each op's differentiable [`Net`](crate::autodiff::Net) method (forward plus its
//! input-gradient rule) and its weight struct ([`ConvW`], [`GroupNormW`], …) sit in the
//! op's module.
//!
//! Most backward ops take `accumulate` so that gradients of a tensor used twice (residual
//! branches) are summed in place rather than by extra add nodes.
pub mod act;
pub mod attention;
pub mod concat;
pub mod conv;
pub mod embed;
pub mod linear;
pub mod norm;
pub mod sample;
pub mod softmax;
pub mod timestep;

pub use act::Activation;
pub use concat::ChannelConcat;
pub use conv::{Conv2d, ConvPlan, ConvW};
pub use linear::{Linear, LinearW};
pub use norm::{GroupNorm, GroupNormW, LayerNorm, LayerNormW};
pub use sample::Resize;
pub use timestep::TimestepEmbedding;

use dstyle_engine::{Access, Bound, Device, EngineError, Result, Tensor};

/// Fails unless `t` has exactly `shape`.
pub(crate) fn expect_shape(t: &Tensor, shape: &[usize], what: &str) -> Result<()> {
    if t.shape() != shape {
        return Err(EngineError::Tensor {
            tensor: t.name().into(),
            reason: format!("{what}: expected shape {shape:?}, got {:?}", t.shape()),
        });
    }
    Ok(())
}

/// Fails unless `t` is 4-D, returning its dimensions.
pub(crate) fn dims4(t: &Tensor, what: &str) -> Result<[usize; 4]> {
    match t.shape() {
        &[a, b, c, d] => Ok([a, b, c, d]),
        s => Err(EngineError::Tensor { tensor: t.name().into(), reason: format!("{what}: expected a 4-D NCHW tensor, got shape {s:?}") }),
    }
}

pub(crate) fn bound(t: &Tensor, start: usize, len: usize, access: Access) -> Result<Bound> {
    Ok(Bound { range: t.elem_range(start, len)?, access })
}

/// One piece of a layer's work whose bindings each fit one descriptor range.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Chunk {
    /// First image.
    pub n0: usize,
    /// Images.
    pub nb: usize,
    /// First channel of the reduced-over ("input-side") tensor.
    pub i0: usize,
    /// Its channels.
    pub ic: usize,
    /// First channel of the written ("output-side") tensor.
    pub o0: usize,
    /// Its channels.
    pub oc: usize,
}

/// Splits `n` images with `ci` input-side channels of `in_plane` elements and `co`
/// output-side channels of `out_plane` elements so that every binding covers at most
/// `max_elems` elements: whole images while they fit, else channel ranges of one image
/// (input-side ranges are accumulated into the output by the op).
pub fn chunks(n: usize, ci: usize, in_plane: usize, co: usize, out_plane: usize, max_elems: usize, what: &str) -> Result<Vec<Chunk>> {
    let in_img = (ci * in_plane).max(1);
    let out_img = (co * out_plane).max(1);
    let nb = (max_elems / in_img).min(max_elems / out_img);
    if nb >= 1 {
        return Ok((0..n.max(1)).step_by(nb).map(|n0| Chunk { n0, nb: nb.min(n - n0.min(n)), i0: 0, ic: ci, o0: 0, oc: co }).collect());
    }
    let ic = max_elems / in_plane.max(1);
    let oc = max_elems / out_plane.max(1);
    if ic == 0 || oc == 0 {
        return Err(EngineError::Tensor {
            tensor: what.into(),
            reason: format!("one channel plane ({in_plane} or {out_plane} elements) exceeds one binding's {max_elems} elements"),
        });
    }
    let mut out = vec![];
    for n0 in 0..n {
        for o0 in (0..co).step_by(oc) {
            for i0 in (0..ci).step_by(ic) {
                out.push(Chunk { n0, nb: 1, i0, ic: ic.min(ci - i0), o0, oc: oc.min(co - o0) });
            }
        }
    }
    Ok(out)
}

/// Largest element count one binding may cover (the device's `maxStorageBufferRange`).
pub(crate) fn max_elems(device: &Device, t: &Tensor) -> usize {
    crate::max_binding_elems(device, t.dtype(), 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_everything_once() {
        // Whole images fit: 3 images of 2x5 in / 4x5 out, 45 elements per binding.
        let c = chunks(5, 2, 5, 4, 5, 45, "t").unwrap();
        assert_eq!(c.len(), 3);
        assert_eq!(c.iter().map(|c| c.nb).sum::<usize>(), 5);
        // Channel split: 1 image of 10 in-channels, 3 out-channels of 10 elements, max 40.
        let c = chunks(1, 10, 10, 3, 10, 40, "t").unwrap();
        let cover: usize = c.iter().map(|c| c.ic * c.oc).sum();
        assert_eq!(cover, 30, "{c:?}");
        assert!(chunks(1, 1, 100, 1, 100, 40, "t").is_err());
    }
}
