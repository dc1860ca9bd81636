//! Flash attention, forward and backward (`glsl/nn/attention_fwd.comp`,
//! `attention_bwd_{delta,dq,dkdv}.comp`, key/value side in
//! `glsl/include/attention_kv.glsl`).
//!
//! ## Layout and semantics
//! - Q, O, dQ, dO: `(batch, heads, queries, head_dim)`; K, V, dK, dV:
//!   `(batch, heads, keys, head_dim)`, all contiguous, one dtype (f32, or f16 storage with
//!   f32 arithmetic).
//! - `S = scale · Q Kᵀ + bias` with `scale` = 1/√head_dim by default; the optional bias is
//!   f32 of shape `(batch, keys)` or `(1, keys)` (broadcast), added per key for every
//!   head and query. A bias ≤ −1e30 (−∞ included) masks the key; −1e4 is an ordinary
//!   large negative logit (so a row "masked" with −1e4 everywhere is plain softmax, as in
//!   PyTorch).
//! - Causal mode masks key j for query i when j > i (top-left aligned, PyTorch's
//!   `is_causal=True`).
//! - LSE: f32 `(batch, heads, queries)`, natural-log logsumexp of each row of S, saved by
//!   the forward for the backward. A row whose every key is masked has O = 0,
//!   LSE = −∞, and zero gradients (PyTorch gives NaN there).
//!
//! ## Backward (FlashAttention-2)
//! `D = rowsum(dO ∘ O)` (`delta`, f32 `(batch, heads, queries)`, scratch supplied by
//! the caller), then one kernel over query blocks for dQ and one over key blocks for dK and
//! dV, both recomputing `P = exp(S − LSE)` tile by tile. The attention matrix is never
//! stored.
//!
//! ## Tiles
//! One query (forward, dQ) or key (dK/dV) per lane; keys (resp. queries) come in tiles of
//! one subgroup, read by `subgroupBroadcast` (the register-tiling style of `core/gemm`).
//! Subgroup size and subgroups per workgroup are specialization constants
//! ([`AttentionPath`]), head_dim too (it sizes the per-lane register rows); the bias
//! and causal flags are push constants, so one pipeline serves every mask.
//!
//! ## Limits
//! Each tensor is bound whole, so it must fit one binding (`maxStorageBufferRange`,
//! 128 MiB on lavapipe: e.g. 4 views × 8 heads × 16,384 tokens × 40 × f32 = 84 MiB);
//! the engine's error names the tensor otherwise. Splitting along batch·heads is the
//! way to lift that if a caller needs it. batch·heads ≤ 65,535 (one y workgroup each).
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{DType, Device, EngineError, Graph, Result, Spec, Tensor};

/// Largest head dimension of the portable path: every lane keeps four head_dim-long
/// rows in registers (forward: Q, O accumulator, K and V tile rows).
pub const MAX_HEAD_DIM: usize = 256;

/// Shape and options of one multi-head attention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attention {
    /// Batch size.
    pub batch: usize,
    /// Heads.
    pub heads: usize,
    /// Query tokens.
    pub nq: usize,
    /// Key / value tokens.
    pub nk: usize,
    /// Head dimension.
    pub head_dim: usize,
    /// Causal masking (key j hidden from query i when j > i).
    pub causal: bool,
    /// Logit scale (default 1/√head_dim).
    pub scale: f32,
}

/// How the attention kernels run on a device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttentionPath {
    /// Subgroup size: queries per subgroup and keys per tile.
    pub sg: u32,
    /// Independent subgroups per workgroup.
    pub nsub: u32,
    /// Forward: queries per lane at head_dim ≤ 64 (each K/V broadcast feeds this many
    /// FMAs; halved at head_dim ≤ 128 and 1 above, to bound registers and JIT time).
    pub tq: u32,
}

impl AttentionPath {
    /// The portable path for this device: one subgroup-wide tile, 4 subgroups per
    /// workgroup (on llvmpipe each subgroup is one 8-wide SIMD register; on 32-wide GPUs
    /// this gives 128-invocation workgroups).
    pub fn for_device(device: &Device) -> AttentionPath {
        let sg = device.info().subgroup_size.clamp(4, 64);
        let nsub = (128 / sg).clamp(1, 8).min(device.info().max_workgroup_invocations / sg).max(1);
        // Measured on llvmpipe (1×8×1024×1024×40 forward): 4 queries per lane is 4× faster
        // than 1. 32-wide GPUs keep 1 (register pressure) until a dedicated variant exists.
        let tq = if sg <= 16 { 4 } else { 1 };
        AttentionPath { sg, nsub, tq }
    }

    /// Queries per lane of the forward for a head dimension.
    pub fn tq_for(&self, head_dim: usize) -> u32 {
        match head_dim {
            0..=64 => self.tq,
            65..=128 => self.tq.div_ceil(2),
            _ => 1,
        }
        .max(1)
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct AttnPush {
    heads: u32,
    nq: u32,
    scale: f32,
    causal: u32,
    nk: u32,
    bias_batch_stride: u32,
    has_bias: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct DeltaPush {
    rows: u32,
}

/// The input/output tensors of a backward pass.
#[derive(Debug, Clone, Copy)]
pub struct AttentionGrads<'a> {
    /// Gradient of the loss with respect to O (input).
    pub dout: &'a Tensor,
    /// Scratch for D = rowsum(dO ∘ O): f32 `(batch, heads, queries)`.
    pub delta: &'a Tensor,
    /// Output dQ.
    pub dq: &'a Tensor,
    /// Output dK.
    pub dk: &'a Tensor,
    /// Output dV.
    pub dv: &'a Tensor,
}

fn shape_err(t: &Tensor, what: &str, want: &[usize]) -> EngineError {
    EngineError::Tensor { tensor: t.name().into(), reason: format!("attention {what} must have shape {want:?}, it has {:?}", t.shape()) }
}

impl Attention {
    /// Non-causal attention with scale 1/√head_dim.
    pub fn new(batch: usize, heads: usize, nq: usize, nk: usize, head_dim: usize) -> Attention {
        Attention { batch, heads, nq, nk, head_dim, causal: false, scale: 1.0 / (head_dim as f32).sqrt() }
    }
    /// The same attention with causal masking on or off.
    pub fn causal(mut self, causal: bool) -> Attention {
        self.causal = causal;
        self
    }
    /// Forward floating-point operations (QKᵀ and PV, not counting the causal saving).
    pub fn flops_forward(&self) -> f64 {
        4.0 * (self.batch * self.heads) as f64 * self.nq as f64 * self.nk as f64 * self.head_dim as f64
    }
    /// Backward floating-point operations as counted by FlashAttention-2 (2.5× the
    /// forward: recomputed QKᵀ, dP, dV, dQ, dK).
    pub fn flops_backward(&self) -> f64 {
        2.5 * self.flops_forward()
    }

    fn qshape(&self) -> [usize; 4] {
        [self.batch, self.heads, self.nq, self.head_dim]
    }
    fn kshape(&self) -> [usize; 4] {
        [self.batch, self.heads, self.nk, self.head_dim]
    }
    /// Shape of the LSE and delta tensors.
    pub fn row_shape(&self) -> [usize; 3] {
        [self.batch, self.heads, self.nq]
    }

    fn check(&self, dev: &Device, q: &Tensor, k: &Tensor, v: &Tensor, bias: Option<&Tensor>) -> Result<u32> {
        if self.head_dim == 0 || self.head_dim > MAX_HEAD_DIM {
            return Err(EngineError::Tensor {
                tensor: q.name().into(),
                reason: format!("head_dim {} outside 1..={MAX_HEAD_DIM}", self.head_dim),
            });
        }
        if self.batch * self.heads > dev.info().max_workgroup_count[1] as usize {
            return Err(EngineError::Tensor {
                tensor: q.name().into(),
                reason: format!("batch·heads = {} exceeds the device's y workgroup limit", self.batch * self.heads),
            });
        }
        same_dtype(&[q, k, v])?;
        for (t, what, want) in [(q, "Q", self.qshape()), (k, "K", self.kshape()), (v, "V", self.kshape())] {
            if t.shape() != want {
                return Err(shape_err(t, what, &want));
            }
        }
        match bias {
            None => Ok(0),
            Some(b) => {
                if b.dtype() != DType::F32 {
                    return Err(EngineError::Tensor {
                        tensor: b.name().into(),
                        reason: format!("attention bias must be f32, it is {:?}", b.dtype()),
                    });
                }
                if b.shape() == [self.batch, self.nk] {
                    Ok(self.nk as u32)
                } else if b.shape() == [1, self.nk] {
                    Ok(0)
                } else {
                    Err(shape_err(b, "bias", &[self.batch, self.nk]))
                }
            }
        }
    }

    fn rows_check(&self, t: &Tensor, what: &str) -> Result<()> {
        if t.dtype() != DType::F32 {
            return Err(EngineError::Tensor {
                tensor: t.name().into(),
                reason: format!("attention {what} must be f32, it is {:?}", t.dtype()),
            });
        }
        if t.shape() != self.row_shape() {
            return Err(shape_err(t, what, &self.row_shape()));
        }
        Ok(())
    }

    fn like(&self, t: &Tensor, what: &str, want: [usize; 4], dtype: DType) -> Result<()> {
        if t.dtype() != dtype {
            return Err(EngineError::Tensor {
                tensor: t.name().into(),
                reason: format!("attention {what} must be {dtype:?} like Q, it is {:?}", t.dtype()),
            });
        }
        if t.shape() != want {
            return Err(shape_err(t, what, &want));
        }
        Ok(())
    }

    /// Masking options (bias, causal) are push constants, so one pipeline serves every
    /// mask of a head_dim and dtype (llvmpipe spends seconds compiling each).
    fn spec(&self, path: AttentionPath) -> [(&'static str, Spec); 4] {
        [
            ("SG", Spec::U32(path.sg)),
            ("NSUB", Spec::U32(path.nsub)),
            ("HEAD_DIM", Spec::U32(self.head_dim as u32)),
            ("local_size_x", Spec::U32(path.sg * path.nsub)),
        ]
    }

    fn push(&self, bias_stride: u32, has_bias: bool) -> AttnPush {
        AttnPush {
            heads: self.heads as u32,
            nq: self.nq as u32,
            scale: self.scale,
            causal: u32::from(self.causal),
            nk: self.nk as u32,
            bias_batch_stride: bias_stride,
            has_bias: u32::from(has_bias),
        }
    }

    /// Adds the forward: `o = softmax(scale·q kᵀ + bias) v` and the row logsumexp `lse`.
    pub fn forward(
        &self,
        g: &mut Graph,
        name: &str,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        bias: Option<&Tensor>,
        o: &Tensor,
        lse: &Tensor,
    ) -> Result<()> {
        let path = AttentionPath::for_device(g.device());
        self.forward_with(g, name, q, k, v, bias, o, lse, path)
    }

    /// [`Attention::forward`] with an explicit path (benchmarks and variant tests).
    pub fn forward_with(
        &self,
        g: &mut Graph,
        name: &str,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        bias: Option<&Tensor>,
        o: &Tensor,
        lse: &Tensor,
        path: AttentionPath,
    ) -> Result<()> {
        let dev = g.device().clone();
        let stride = self.check(&dev, q, k, v, bias)?;
        self.like(o, "O", self.qshape(), q.dtype())?;
        self.rows_check(lse, "LSE")?;
        if self.batch * self.heads * self.nq == 0 {
            return Ok(());
        }
        let tq = path.tq_for(self.head_dim);
        let mut spec = self.spec(path).to_vec();
        spec.push(("TQ", Spec::U32(tq)));
        let kern = dev.kernel_with("nn/attention_fwd", variant_for(&dev, q)?, &spec, Some(path.sg))?;
        let groups = [self.nq.div_ceil((path.sg * path.nsub * tq) as usize) as u32, (self.batch * self.heads) as u32, 1];
        // Without a bias tensor the binding is never read; K stands in for it.
        let bias_b = bias.unwrap_or(k).read();
        g.dispatch(
            name,
            &kern,
            groups,
            &self.push(stride, bias.is_some()),
            &[("q", q.read()), ("k", k.read()), ("v", v.read()), ("bias", bias_b), ("o", o.write()), ("lse", lse.write())],
        )
    }

    /// Adds the backward: given the forward's `o`, `lse` and `dout`, writes dQ, dK and dV
    /// (nodes `{name}.delta`, `{name}.dq`, `{name}.dkdv`).
    pub fn backward(
        &self,
        g: &mut Graph,
        name: &str,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        bias: Option<&Tensor>,
        o: &Tensor,
        lse: &Tensor,
        grads: AttentionGrads<'_>,
    ) -> Result<()> {
        let path = AttentionPath::for_device(g.device());
        self.backward_with(g, name, q, k, v, bias, o, lse, grads, path)
    }

    /// [`Attention::backward`] with an explicit path.
    pub fn backward_with(
        &self,
        g: &mut Graph,
        name: &str,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        bias: Option<&Tensor>,
        o: &Tensor,
        lse: &Tensor,
        grads: AttentionGrads<'_>,
        path: AttentionPath,
    ) -> Result<()> {
        let dev = g.device().clone();
        let stride = self.check(&dev, q, k, v, bias)?;
        let dt = q.dtype();
        self.like(o, "O", self.qshape(), dt)?;
        self.like(grads.dout, "dO", self.qshape(), dt)?;
        self.like(grads.dq, "dQ", self.qshape(), dt)?;
        self.like(grads.dk, "dK", self.kshape(), dt)?;
        self.like(grads.dv, "dV", self.kshape(), dt)?;
        self.rows_check(lse, "LSE")?;
        self.rows_check(grads.delta, "delta")?;
        let variant = variant_for(&dev, q)?;
        let spec = self.spec(path);
        let push = self.push(stride, bias.is_some());
        let bh = (self.batch * self.heads) as u32;
        let lanes = (path.sg * path.nsub) as usize;
        let rows = self.batch * self.heads * self.nq;
        if rows > 0 {
            let kd = dev.kernel("nn/attention_bwd_delta", variant, &[("HEAD_DIM", Spec::U32(self.head_dim as u32))])?;
            g.dispatch(
                &format!("{name}.delta"),
                &kd,
                dstyle_engine::groups_1d(rows.div_ceil(64) as u64),
                &DeltaPush { rows: rows as u32 },
                &[("o", o.read()), ("dout", grads.dout.read()), ("delta", grads.delta.write())],
            )?;
            let kq = dev.kernel_with("nn/attention_bwd_dq", variant, &spec, Some(path.sg))?;
            g.dispatch(
                &format!("{name}.dq"),
                &kq,
                [self.nq.div_ceil(lanes) as u32, bh, 1],
                &push,
                &[
                    ("q", q.read()),
                    ("k", k.read()),
                    ("v", v.read()),
                    ("bias", bias.unwrap_or(k).read()),
                    ("dout", grads.dout.read()),
                    ("lse", lse.read()),
                    ("delta", grads.delta.read()),
                    ("dq", grads.dq.write()),
                ],
            )?;
        }
        if self.nq == 0 {
            // No query sees any key: the key gradients are zero.
            crate::core::fill(g, &format!("{name}.dk.zero"), grads.dk, 0.0)?;
            crate::core::fill(g, &format!("{name}.dv.zero"), grads.dv, 0.0)?;
        } else if self.batch * self.heads * self.nk > 0 {
            let kk = dev.kernel_with("nn/attention_bwd_dkdv", variant, &spec, Some(path.sg))?;
            g.dispatch(
                &format!("{name}.dkdv"),
                &kk,
                [self.nk.div_ceil(lanes) as u32, bh, 1],
                &push,
                &[
                    ("q", q.read()),
                    ("k", k.read()),
                    ("v", v.read()),
                    ("bias", bias.unwrap_or(k).read()),
                    ("dout", grads.dout.read()),
                    ("lse", lse.read()),
                    ("delta", grads.delta.read()),
                    ("dk", grads.dk.write()),
                    ("dv", grads.dv.write()),
                ],
            )?;
        }
        Ok(())
    }
}
