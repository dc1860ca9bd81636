//! The Attention-Aware Loss of docs/method.md §4 (`glsl/method/loss/attention_loss*.comp`):
//! per layer l, L_s = masked_mean(‖n(A_N) − n(A^s)‖²), L_c likewise with the content
//! target, and L = Σ_l (L_s + λ L_c); and its gradient with respect to the taps A_N
//! (the targets are detached).
use crate::core;
use crate::core::reduce::{reduce_all, reduce_axis, ReduceOp};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, EngineError, Graph, Result, Tensor};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RowPush {
    rows: u32,
    heads: u32,
    tokens: u32,
    d: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct FinishPush {
    layer: u32,
    heads: u32,
    d: u32,
    content_weight: f32,
    style_weight: f32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct BackPush {
    rows: u32,
    heads: u32,
    tokens: u32,
    d: u32,
    content_weight: f32,
    upstream: f32,
    style_weight: f32,
}

/// One layer's inputs: taps and targets `[views, heads, tokens, head_dim]` (f32), and
/// the mask `[views, tokens]` at the layer's resolution.
#[derive(Debug, Clone, Copy)]
pub struct LayerInputs<'a> {
    /// A_N, the rendered branch's attention result before `to_out`.
    pub taps: &'a Tensor,
    /// A^s.
    pub style: &'a Tensor,
    /// A^c.
    pub content: &'a Tensor,
    /// M_G (all ones without geometry guidance).
    pub mask: &'a Tensor,
}

impl LayerInputs<'_> {
    fn dims(&self) -> Result<[usize; 4]> {
        let s = self.taps.shape();
        if s.len() != 4 {
            return Err(EngineError::Tensor {
                tensor: self.taps.name().into(),
                reason: format!("taps must be [views, heads, tokens, head_dim], are {s:?}"),
            });
        }
        for t in [self.taps, self.style, self.content] {
            if t.shape() != s || t.dtype() != DType::F32 {
                return Err(EngineError::Tensor {
                    tensor: t.name().into(),
                    reason: format!("expected f32 {s:?}, got {:?} {:?}", t.dtype(), t.shape()),
                });
            }
        }
        if self.mask.shape() != [s[0], s[2]] || self.mask.dtype() != DType::F32 {
            return Err(EngineError::Tensor {
                tensor: self.mask.name().into(),
                reason: format!("mask must be f32 [{}, {}], is {:?}", s[0], s[2], self.mask.shape()),
            });
        }
        Ok([s[0], s[1], s[2], s[3]])
    }
}

/// The loss of a run: per-layer terms and the total, in persistent tensors the host can
/// read, and per-layer denominators the backward reuses.
#[derive(Debug)]
pub struct AttentionLoss {
    /// `[L]` style terms.
    pub loss_style: Tensor,
    /// `[L]` content terms.
    pub loss_content: Tensor,
    /// `[1]` total Σ (L_s + λ L_c).
    pub total: Tensor,
    /// λ.
    pub content_weight: f32,
    /// Weight of the style terms in the total and its gradient (1 in the method; 0
    /// leaves λ·Σ L_c, whose targets are constants — finite-difference tests use it,
    /// since the style target depends on the rendered queries but is detached).
    pub style_weight: f32,
    dens: Vec<Option<Tensor>>,
}

impl AttentionLoss {
    /// Outputs for `layers` layers.
    pub fn new(g: &Graph, name: &str, layers: usize, content_weight: f32) -> Result<AttentionLoss> {
        let d = g.device();
        Ok(AttentionLoss {
            loss_style: Tensor::new(d, &format!("{name}.loss_style"), &[layers], DType::F32)?,
            loss_content: Tensor::new(d, &format!("{name}.loss_content"), &[layers], DType::F32)?,
            total: Tensor::new(d, &format!("{name}.loss"), &[1], DType::F32)?,
            content_weight,
            style_weight: 1.0,
            dens: vec![None; layers],
        })
    }

    /// Zeroes the total; call once before the first layer's [`AttentionLoss::forward`].
    pub fn begin(&self, g: &mut Graph, name: &str) -> Result<()> {
        core::fill(g, &format!("{name}.zero"), &self.total, 0.0)
    }

    /// Adds layer `layer`'s loss nodes.
    pub fn forward(&mut self, g: &mut Graph, name: &str, layer: usize, x: LayerInputs<'_>) -> Result<()> {
        if layer >= self.dens.len() {
            return Err(EngineError::Tensor {
                tensor: self.loss_style.name().into(),
                reason: format!("layer {layer} of {}", self.dens.len()),
            });
        }
        let [v, h, t, dd] = x.dims()?;
        let dev = g.device().clone();
        let rows = v * h * t;
        let part = Tensor::transient(&dev, &format!("{name}.rows"), &[rows, 2], DType::F32);
        let k = dev.kernel("method/loss/attention_loss", "", &[])?;
        let push = RowPush { rows: rows as u32, heads: h as u32, tokens: t as u32, d: dd as u32 };
        g.dispatch(
            &format!("{name}.rows"),
            &k,
            groups_1d((rows as u64).div_ceil(64)),
            &push,
            &[("a", x.taps.read()), ("s", x.style.read()), ("c", x.content.read()), ("mask", x.mask.read()), ("part", part.write())],
        )?;
        let sums = Tensor::transient(&dev, &format!("{name}.sums"), &[2], DType::F32);
        reduce_axis(g, &format!("{name}.sum"), ReduceOp::Sum, &part, [1, rows, 2], &sums)?;
        let msum = Tensor::transient(&dev, &format!("{name}.mask_sum"), &[1], DType::F32);
        reduce_all(g, &format!("{name}.mask_sum"), ReduceOp::Sum, x.mask, &msum)?;
        let den = Tensor::transient(&dev, &format!("{name}.den"), &[1], DType::F32);
        let kf = dev.kernel("method/loss/attention_loss_finish", "", &[])?;
        let fp = FinishPush {
            layer: layer as u32,
            heads: h as u32,
            d: dd as u32,
            content_weight: self.content_weight,
            style_weight: self.style_weight,
        };
        g.dispatch(
            &format!("{name}.finish"),
            &kf,
            [1, 1, 1],
            &fp,
            &[
                ("sums", sums.read()),
                ("msum", msum.read()),
                ("loss_s", self.loss_style.write()),
                ("loss_c", self.loss_content.write()),
                ("total", self.total.write()),
                ("den_out", den.write()),
            ],
        )?;
        self.dens[layer] = Some(den);
        Ok(())
    }

    /// Adds the backward of layer `layer` (after its forward): `d_taps` = dL/dA_N,
    /// scaled by `upstream` (dL_final/dL).
    pub fn backward(&self, g: &mut Graph, name: &str, layer: usize, x: LayerInputs<'_>, d_taps: &Tensor, upstream: f32) -> Result<()> {
        let den = self.dens.get(layer).cloned().flatten().ok_or_else(|| EngineError::Tensor {
            tensor: self.total.name().into(),
            reason: format!("backward of layer {layer} before its forward"),
        })?;
        let [v, h, t, dd] = x.dims()?;
        if d_taps.shape() != x.taps.shape() || d_taps.dtype() != DType::F32 {
            return Err(EngineError::Tensor { tensor: d_taps.name().into(), reason: format!("gradient must be f32 {:?}", x.taps.shape()) });
        }
        let dev = g.device().clone();
        let rows = v * h * t;
        let k = dev.kernel("method/loss/attention_loss_bwd", "", &[])?;
        let push = BackPush {
            rows: rows as u32,
            heads: h as u32,
            tokens: t as u32,
            d: dd as u32,
            content_weight: self.content_weight,
            upstream,
            style_weight: self.style_weight,
        };
        g.dispatch(
            &format!("{name}.backward"),
            &k,
            groups_1d((rows as u64).div_ceil(64)),
            &push,
            &[
                ("a", x.taps.read()),
                ("s", x.style.read()),
                ("c", x.content.read()),
                ("mask", x.mask.read()),
                ("den", den.read()),
                ("da", d_taps.write()),
            ],
        )
    }
}
