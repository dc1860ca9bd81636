//! The attention blocks of the SD models (diffusers' `attention.py`,
//! `transformer_2d.py`, `attention_processor.py`): the UNet's `Transformer2DModel` of
//! `BasicTransformerBlock`s (self-attention, cross-attention to the text, GEGLU
//! feed-forward) and the VAE's single-head spatial self-attention. Structure only: the
//! ops and their gradients are the kernels' [`Net`] methods.
//!
//! Module tree of a transformer: `norm, proj_in, transformer_blocks.<k>.{norm1, attn1,
//! norm2, attn2, norm3, ff.net.0.proj, ff.net.2}, proj_out`; of an attention:
//! `to_q, to_k, to_v, to_out.0`.
use super::config::UNetConfig;
use super::load::LoadLayers;
use super::unet::{Guidance, Tap};
use super::Result;
use crate::weights::VarBuilder;
use dstyle_engine::{DType, Tensor};
use dstyle_kernels::autodiff::{ConvW, GroupNormW, LayerNormW, LinearW, Net};
use dstyle_kernels::core::{copy_strided, Strided4};
use dstyle_kernels::nn::Conv2d;

/// Runs the attention `op` of an f16 net in f32: q, k, v cast to f32, the op with the
/// net's dtype set to f32 (its output is allocated in it), the result cast back; an f32
/// net runs `op` directly. Gradients cross the casts unscaled (the loss scale is in them
/// already). For the ops whose kernels are f32-only (the materialised path of head dims
/// above the flash kernels').
fn in_f32(
    net: &mut Net<'_>,
    name: &str,
    [q, k, v]: [&Tensor; 3],
    op: impl FnOnce(&mut Net<'_>, &str, [&Tensor; 3]) -> dstyle_engine::Result<Tensor>,
) -> Result<Tensor> {
    let act = q.dtype();
    if act == DType::F32 {
        return Ok(op(net, name, [q, k, v])?);
    }
    let mut f32_of = |t: &Tensor, w: &str| net.cast(&format!("{name}.{w}.f32"), t, DType::F32, 1.0);
    let (q32, k32, v32) = (f32_of(q, "q")?, f32_of(k, "k")?, f32_of(v, "v")?);
    let was = std::mem::replace(&mut net.dtype, DType::F32);
    let o = op(net, name, [&q32, &k32, &v32]);
    net.dtype = was;
    Ok(net.cast(&format!("{name}.out"), &o?, act, 1.0)?)
}

/// Multi-head attention projections (`attn1`, `attn2`): queries from the tokens, keys and
/// values from the tokens (self-attention) or the text (cross-attention).
#[derive(Debug, Clone)]
pub struct CrossAttention {
    q: LinearW,
    k: LinearW,
    v: LinearW,
    out: LinearW,
    heads: usize,
}

impl CrossAttention {
    /// Loads `to_{q,k,v}` (with biases when `qkv_bias`) and `to_out.0`; `kv_dim` is the
    /// width keys and values are projected from.
    pub fn load(vb: &VarBuilder<'_>, inner: usize, kv_dim: usize, heads: usize, qkv_bias: bool) -> Result<CrossAttention> {
        Ok(CrossAttention {
            q: vb.pp("to_q").load_linear(inner, inner, qkv_bias)?,
            k: vb.pp("to_k").load_linear(kv_dim, inner, qkv_bias)?,
            v: vb.pp("to_v").load_linear(kv_dim, inner, qkv_bias)?,
            out: vb.pp("to_out").pp(0).load_linear(inner, inner, true)?,
            heads,
        })
    }

    /// Queries, keys and values of `x: [n, T, C]` as `[n, heads, T, d]`.
    fn qkv(&self, net: &mut Net<'_>, name: &str, x: &Tensor) -> Result<[Tensor; 3]> {
        let mut heads = |p: &str, lin: &LinearW| -> Result<Tensor> {
            let flat = net.linear(&format!("{name}.to_{p}"), lin, x)?;
            Ok(net.split_heads(&format!("{name}.{p}"), &flat, self.heads)?)
        };
        Ok([heads("q", &self.q)?, heads("k", &self.k)?, heads("v", &self.v)?])
    }

    /// Merges the heads of an attention result and applies `to_out.0`.
    fn project_out(&self, net: &mut Net<'_>, name: &str, o: &Tensor) -> Result<Tensor> {
        let o = net.merge_heads(&format!("{name}.merge"), o)?;
        Ok(net.linear(&format!("{name}.to_out.0"), &self.out, &o)?)
    }

    /// [`CrossAttention::project_out`] plus the block's residual `t` (in the projection's
    /// epilogue where the GEMM takes it, else the add node `{name}.residual`).
    fn project_out_add(&self, net: &mut Net<'_>, name: &str, o: &Tensor, t: &Tensor) -> Result<Tensor> {
        let o = net.merge_heads(&format!("{name}.merge"), o)?;
        Ok(net.linear_add(&format!("{name}.to_out.0"), &self.out, &o, t, &format!("{name}.residual"))?)
    }

    /// Cross-attention keys and values of the text `[1, 77, kv_dim]` for `n` views,
    /// `[n, heads, 77, d]` (constants of the run: no gradient).
    fn text_kv(&self, net: &mut Net<'_>, name: &str, text: &Tensor, n: usize) -> Result<(Tensor, Tensor)> {
        net.detached(|net| {
            let k = net.linear(&format!("{name}.to_k"), &self.k, text)?;
            let v = net.linear(&format!("{name}.to_v"), &self.v, text)?;
            let k = net.split_heads(&format!("{name}.k"), &k, self.heads)?;
            let v = net.split_heads(&format!("{name}.v"), &v, self.heads)?;
            if n == 1 {
                return Ok((k, v));
            }
            // The same text for every view: broadcast along the batch.
            let s = k.shape().to_vec();
            let rep = |net: &mut Net<'_>, t: &Tensor, nm: &str| -> Result<Tensor> {
                let y = net.tensor(nm, &[n, s[1], s[2], s[3]]);
                let st = Strided4 {
                    shape: [n, s[1], s[2], s[3]],
                    src_stride: [0, s[2] * s[3], s[3], 1],
                    dst_stride: Strided4::contiguous([n, s[1], s[2], s[3]]),
                    src_offset: 0,
                    dst_offset: 0,
                };
                copy_strided(net.g, nm, t, &y, &st)?;
                Ok(y)
            };
            Ok((rep(net, &k, &format!("{name}.k.views"))?, rep(net, &v, &format!("{name}.v.views"))?))
        })
    }
}

/// diffusers' `FeedForward` with GEGLU: `ff.net.0.proj` (to `8C`, split into value and
/// gate), `ff.net.2` (back from `4C`).
#[derive(Debug, Clone)]
pub struct FeedForward {
    proj: LinearW,
    out: LinearW,
}

impl FeedForward {
    /// Loads `net.0.proj` and `net.2` of a `c`-wide block.
    pub fn load(vb: &VarBuilder<'_>, c: usize) -> Result<FeedForward> {
        let ff = vb.pp("net");
        Ok(FeedForward { proj: ff.pp(0).pp("proj").load_linear(c, 8 * c, true)?, out: ff.pp(2).load_linear(4 * c, c, true)? })
    }

    /// The feed-forward of `x` plus the block's residual `t` (in the last projection's
    /// epilogue where the GEMM takes it, else the add node `{name}.residual`).
    fn forward_add(&self, net: &mut Net<'_>, name: &str, x: &Tensor, t: &Tensor) -> Result<Tensor> {
        let f = net.linear(&format!("{name}.net.0.proj"), &self.proj, x)?;
        let f = net.geglu(&format!("{name}.net.0"), &f)?;
        Ok(net.linear_add(&format!("{name}.net.2"), &self.out, &f, t, &format!("{name}.residual"))?)
    }
}

/// diffusers' `BasicTransformerBlock`: pre-LayerNorm self-attention (the tap), cross-
/// attention to the text and the feed-forward, each with a residual.
#[derive(Debug, Clone)]
pub struct BasicTransformerBlock {
    norm1: LayerNormW,
    attn1: CrossAttention,
    norm2: LayerNormW,
    attn2: CrossAttention,
    norm3: LayerNormW,
    ff: FeedForward,
}

impl BasicTransformerBlock {
    /// Loads a `c`-wide block with `heads` heads; cross-attention reads `cross_dim`-wide text.
    pub fn load(vb: &VarBuilder<'_>, c: usize, heads: usize, cross_dim: usize) -> Result<BasicTransformerBlock> {
        // Checkpoints differ in whether the attention projections have biases.
        let (a1, a2) = (vb.pp("attn1"), vb.pp("attn2"));
        Ok(BasicTransformerBlock {
            norm1: vb.pp("norm1").load_layer_norm(c, 1e-5)?,
            attn1: CrossAttention::load(&a1, c, c, heads, a1.contains("to_q.bias"))?,
            norm2: vb.pp("norm2").load_layer_norm(c, 1e-5)?,
            attn2: CrossAttention::load(&a2, c, cross_dim, heads, a2.contains("to_q.bias"))?,
            norm3: vb.pp("norm3").load_layer_norm(c, 1e-5)?,
            ff: FeedForward::load(&vb.pp("ff"), c)?,
        })
    }

    /// The block on tokens `t: [n, res², C]`; attn1 becomes geometry-guided attention
    /// where `guidance` has maps at `res` (docs/method.md §5), and is pushed on `taps`.
    fn forward(
        &self,
        net: &mut Net<'_>,
        p: &str,
        t: &Tensor,
        res: usize,
        text: &Tensor,
        guidance: Option<&Guidance>,
        taps: &mut Vec<Tap>,
    ) -> Result<Tensor> {
        // attn1: the tap.
        let a = net.layer_norm(&format!("{p}.norm1"), &self.norm1, t)?;
        let [q, k, v] = self.attn1.qkv(net, &format!("{p}.attn1"), &a)?;
        let o = match guidance.and_then(|g| g.at(res)) {
            // Geometry-guided: keys/values of every view of the batch, in the net's dtype.
            Some((grid, vis)) => net.gga_attention(&format!("{p}.attn1.gga"), &q, &k, &v, grid, vis)?,
            None => net.attention(&format!("{p}.attn1"), &q, &k, &v)?,
        };
        taps.push(Tap { name: format!("{p}.attn1"), q, k, v, out: o.clone(), res });
        let t = self.attn1.project_out_add(net, &format!("{p}.attn1"), &o, t)?;
        // attn2: cross-attention to the (constant) text embedding.
        let a = net.layer_norm(&format!("{p}.norm2"), &self.norm2, &t)?;
        let q = net.linear(&format!("{p}.attn2.to_q"), &self.attn2.q, &a)?;
        let q = net.split_heads(&format!("{p}.attn2.q"), &q, self.attn2.heads)?;
        let (kc, vc) = self.attn2.text_kv(net, &format!("{p}.attn2"), text, t.shape()[0])?;
        let o = net.attention(&format!("{p}.attn2"), &q, &kc, &vc)?;
        let t = self.attn2.project_out_add(net, &format!("{p}.attn2"), &o, &t)?;
        // Feed-forward with GEGLU.
        let a = net.layer_norm(&format!("{p}.norm3"), &self.norm3, &t)?;
        self.ff.forward_add(net, &format!("{p}.ff"), &a, &t)
    }
}

/// diffusers' `Transformer2DModel` (candle's `SpatialTransformer`): GroupNorm, `proj_in`
/// (1×1 conv, or linear with `use_linear_projection`), to tokens, the blocks, back to
/// NCHW, `proj_out`, plus the input.
#[derive(Debug, Clone)]
pub struct SpatialTransformer {
    norm: GroupNormW,
    proj_in: Projection,
    blocks: Vec<BasicTransformerBlock>,
    proj_out: Projection,
}

/// `proj_in` / `proj_out`: a 1×1 conv on the map or a linear layer on the tokens.
#[derive(Debug, Clone)]
enum Projection {
    Conv(ConvW),
    Linear(LinearW),
}

impl Projection {
    fn load(vb: &VarBuilder<'_>, c: usize, linear: bool) -> Result<Projection> {
        Ok(if linear { Projection::Linear(vb.load_linear(c, c, true)?) } else { Projection::Conv(vb.load_conv(Conv2d::k1(c, c))?) })
    }
}

impl SpatialTransformer {
    /// Loads a `c`-wide transformer with `heads` heads.
    pub fn load(vb: &VarBuilder<'_>, c: usize, heads: usize, cfg: &UNetConfig) -> Result<SpatialTransformer> {
        let lin = cfg.use_linear_projection;
        let blocks = (0..cfg.transformer_layers_per_block)
            .map(|k| BasicTransformerBlock::load(&vb.pp("transformer_blocks").pp(k), c, heads, cfg.cross_attention_dim))
            .collect::<Result<Vec<_>>>()?;
        Ok(SpatialTransformer {
            norm: vb.pp("norm").load_group_norm(cfg.norm_num_groups, c, 1e-6, false)?,
            proj_in: Projection::load(&vb.pp("proj_in"), c, lin)?,
            blocks,
            proj_out: Projection::load(&vb.pp("proj_out"), c, lin)?,
        })
    }

    /// The transformer on `x: [n, C, h, w]` with the text `[1, 77, cross_dim]`; every
    /// block's attn1 is pushed on `taps`.
    pub fn forward(
        &self,
        net: &mut Net<'_>,
        name: &str,
        x: &Tensor,
        text: &Tensor,
        guidance: Option<&Guidance>,
        taps: &mut Vec<Tap>,
    ) -> Result<Tensor> {
        let (h, w) = (x.shape()[2], x.shape()[3]);
        let mut t = net.group_norm(&format!("{name}.norm"), &self.norm, x)?;
        if let Projection::Conv(p) = &self.proj_in {
            t = net.conv(&format!("{name}.proj_in"), p, &t)?;
        }
        let mut t = net.to_tokens(&format!("{name}.tokens"), &t)?;
        if let Projection::Linear(p) = &self.proj_in {
            t = net.linear(&format!("{name}.proj_in"), p, &t)?;
        }
        for (k, b) in self.blocks.iter().enumerate() {
            t = b.forward(net, &format!("{name}.transformer_blocks.{k}"), &t, h, text, guidance, taps)?;
        }
        if let Projection::Linear(p) = &self.proj_out {
            t = net.linear(&format!("{name}.proj_out"), p, &t)?;
        }
        let mut y = net.to_nchw(&format!("{name}.nchw"), &t, h, w)?;
        if let Projection::Conv(p) = &self.proj_out {
            y = net.conv(&format!("{name}.proj_out"), p, &y)?;
        }
        Ok(net.add(&format!("{name}.residual"), &y, x)?)
    }
}

/// The VAE's single-head spatial self-attention with a residual connection (diffusers'
/// `Attention` in the VAE's mid block; candle's `AttentionBlock`): `group_norm, to_q,
/// to_k, to_v, to_out.0`.
#[derive(Debug, Clone)]
pub struct AttentionBlock {
    norm: GroupNormW,
    attn: CrossAttention,
}

impl AttentionBlock {
    /// Loads a `c`-wide block whose GroupNorm has `groups` groups.
    pub fn load(vb: &VarBuilder<'_>, c: usize, groups: usize, eps: f32) -> Result<AttentionBlock> {
        Ok(AttentionBlock {
            norm: vb.pp("group_norm").load_group_norm(groups, c, eps, false)?,
            attn: CrossAttention::load(vb, c, c, 1, true)?,
        })
    }

    /// The block on `x: [n, C, h, w]`.
    pub fn forward(&self, net: &mut Net<'_>, name: &str, x: &Tensor) -> Result<Tensor> {
        let (h, w) = (x.shape()[2], x.shape()[3]);
        let n = net.group_norm(&format!("{name}.group_norm"), &self.norm, x)?;
        let t = net.to_tokens(&format!("{name}.tokens"), &n)?;
        let [q, k, v] = self.attn.qkv(net, name, &t)?;
        // The materialised path (GEMMs and a row softmax, in f32) for every VAE: SD's
        // single 512-wide head exceeds the flash kernels' head dims, and a narrower one
        // (the demo and test VAEs' 32) would cost a flash pipeline family of its own
        // for one small attention per image: on lavapipe its first-use JIT was 32 s of
        // the tiny multi-view probe's 60 s of compiles, where the GEMMs' pipelines are
        // shared with the rest of the model.
        let o = in_f32(net, &format!("{name}.attention"), [&q, &k, &v], |net, nm, [q, k, v]| net.attention_materialised(nm, q, k, v))?;
        let o = self.attn.project_out(net, name, &o)?;
        let o = net.to_nchw(&format!("{name}.nchw"), &o, h, w)?;
        Ok(net.add(&format!("{name}.residual"), &o, x)?)
    }
}
