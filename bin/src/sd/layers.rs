//! Differentiable building blocks of the SD models: each adds its forward nodes and, when
//! the branch is being differentiated, pushes the builder of its input gradient on the
//! tape (weights are frozen: no weight gradients). Activations are transient tensors
//! named after their place in the model.
use super::Result;
use crate::weights::VarBuilder;
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::attention::{Attention, AttentionGrads, AttentionIo, Keys};
use dstyle_kernels::core::{self, copy_strided, Strided4};
use dstyle_kernels::core::{binary, BinaryOp, Broadcast};
use dstyle_kernels::embed::{clamp, clamp_backward};
use dstyle_kernels::gemm::Gemm;
use dstyle_kernels::nn::act::{activation, activation_backward, geglu, geglu_backward, upsample2x, upsample2x_backward, Activation};
use dstyle_kernels::nn::conv::Conv2d;
use dstyle_kernels::nn::linear::Linear;
use dstyle_kernels::nn::norm::{GroupNorm, LayerNorm};
use dstyle_kernels::softmax::{softmax, softmax_backward};
use dstyle_kernels::tape::Tape;

/// A convolution with its weights.
#[derive(Debug, Clone)]
pub struct ConvW {
    /// Shape.
    pub conv: Conv2d,
    /// `[cout, cin, kh, kw]`.
    pub w: Tensor,
    /// `[cout]`.
    pub b: Option<Tensor>,
}

impl ConvW {
    /// Loads `weight` and `bias` below `vb`.
    pub fn load(vb: &VarBuilder<'_>, conv: Conv2d) -> Result<ConvW> {
        let w = vb.get("weight", &[conv.cout, conv.cin, conv.k[0], conv.k[1]])?;
        Ok(ConvW { conv, w, b: Some(vb.get("bias", &[conv.cout])?) })
    }
}

/// A GroupNorm (optionally with a fused SiLU) with its affine weights.
#[derive(Debug, Clone)]
pub struct GroupNormW {
    /// Shape and epsilon.
    pub gn: GroupNorm,
    /// γ.
    pub w: Tensor,
    /// β.
    pub b: Tensor,
}

impl GroupNormW {
    /// Loads `weight` and `bias` below `vb`.
    pub fn load(vb: &VarBuilder<'_>, groups: usize, channels: usize, eps: f32, silu: bool) -> Result<GroupNormW> {
        Ok(GroupNormW { gn: GroupNorm { groups, channels, eps, silu }, w: vb.get("weight", &[channels])?, b: vb.get("bias", &[channels])? })
    }
}

/// A linear layer with its weights.
#[derive(Debug, Clone)]
pub struct LinearW {
    /// Shape.
    pub lin: Linear,
    /// `[out, in]`.
    pub w: Tensor,
    /// `[out]`.
    pub b: Option<Tensor>,
}

impl LinearW {
    /// Loads `weight` and, when `bias`, `bias` below `vb`.
    pub fn load(vb: &VarBuilder<'_>, inp: usize, out: usize, bias: bool) -> Result<LinearW> {
        let w = vb.get("weight", &[out, inp])?;
        let b = if bias { Some(vb.get("bias", &[out])?) } else { None };
        Ok(LinearW { lin: Linear::new(inp, out), w, b })
    }
}

/// A LayerNorm with its affine weights.
#[derive(Debug, Clone)]
pub struct LayerNormW {
    /// Width and epsilon.
    pub ln: LayerNorm,
    /// γ.
    pub w: Tensor,
    /// β.
    pub b: Tensor,
}

impl LayerNormW {
    /// Loads `weight` and `bias` below `vb`.
    pub fn load(vb: &VarBuilder<'_>, c: usize, eps: f32) -> Result<LayerNormW> {
        Ok(LayerNormW { ln: LayerNorm { channels: c, eps }, w: vb.get("weight", &[c])?, b: vb.get("bias", &[c])? })
    }
}

/// diffusers' `ResnetBlock2D`: GroupNorm+SiLU, conv, [+ time projection], GroupNorm+SiLU,
/// conv, plus the (1×1-projected when the width changes) input. The VAE's has no time
/// projection; the UNet's adds `time_emb_proj(silu(temb))` per channel.
#[derive(Debug, Clone)]
pub struct Resnet {
    norm1: GroupNormW,
    conv1: ConvW,
    temb: Option<LinearW>,
    norm2: GroupNormW,
    conv2: ConvW,
    shortcut: Option<ConvW>,
}

impl Resnet {
    /// Loads a block of `cin → cout` channels; `temb` is the time-embedding width when
    /// the block has a time projection.
    pub fn load(vb: &VarBuilder<'_>, cin: usize, cout: usize, groups: usize, eps: f32, temb: Option<usize>) -> Result<Resnet> {
        Ok(Resnet {
            norm1: GroupNormW::load(&vb.pp("norm1"), groups, cin, eps, true)?,
            conv1: ConvW::load(&vb.pp("conv1"), Conv2d::k3(cin, cout))?,
            temb: temb.map(|t| LinearW::load(&vb.pp("time_emb_proj"), t, cout, true)).transpose()?,
            norm2: GroupNormW::load(&vb.pp("norm2"), groups, cout, eps, true)?,
            conv2: ConvW::load(&vb.pp("conv2"), Conv2d::k3(cout, cout))?,
            shortcut: if cin != cout { Some(ConvW::load(&vb.pp("conv_shortcut"), Conv2d::k1(cin, cout))?) } else { None },
        })
    }

    /// The block on `x`; `temb_silu` is `silu(temb)` (`[1, temb]`) for blocks with a time
    /// projection (a constant of the run: no gradient flows into it).
    pub fn forward(&self, net: &mut Net<'_>, name: &str, x: &Tensor, temb_silu: Option<&Tensor>) -> Result<Tensor> {
        let h = net.group_norm(&format!("{name}.norm1"), &self.norm1, x)?;
        let mut h = net.conv(&format!("{name}.conv1"), &self.conv1, &h)?;
        if let (Some(proj), Some(t)) = (&self.temb, temb_silu) {
            let was = std::mem::replace(&mut net.differentiate, false);
            let t = net.linear(&format!("{name}.time_emb_proj"), proj, t)?;
            net.differentiate = was;
            let t = t.reshape(&[proj.lin.out])?;
            h = net.add_channel_bias(&format!("{name}.temb"), &h, &t)?;
        }
        let h = net.group_norm(&format!("{name}.norm2"), &self.norm2, &h)?;
        let h = net.conv(&format!("{name}.conv2"), &self.conv2, &h)?;
        let s = match &self.shortcut {
            Some(c) => net.conv(&format!("{name}.conv_shortcut"), c, x)?,
            None => x.clone(),
        };
        net.add(&format!("{name}.residual"), &s, &h)
    }
}

/// The graph being built, the tape, and whether this branch is differentiated.
pub struct Net<'a> {
    /// The graph.
    pub g: &'a mut Graph,
    /// Backward builders of the differentiated branch.
    pub tape: &'a mut Tape,
    /// Activation dtype.
    pub dtype: DType,
    /// Push backward builders (false for the style and content branches, whose outputs
    /// are detached targets).
    pub differentiate: bool,
}

impl Net<'_> {
    /// A transient activation.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Tensor {
        Tensor::transient(self.g.device(), name, shape, self.dtype)
    }

    /// A transient f32 tensor.
    pub fn tensor_f32(&self, name: &str, shape: &[usize]) -> Tensor {
        Tensor::transient(self.g.device(), name, shape, DType::F32)
    }

    /// `y = conv(x)`; `x: [n, cin, h, w]`.
    pub fn conv(&mut self, name: &str, c: &ConvW, x: &Tensor) -> Result<Tensor> {
        let s = x.shape().to_vec();
        let (ho, wo) = c.conv.out_hw(s[2], s[3]);
        let y = self.tensor(name, &[s[0], c.conv.cout, ho, wo]);
        c.conv.forward(self.g, name, x, &c.w, c.b.as_ref(), &y, false)?;
        if self.differentiate {
            let (c, x, y2, n) = (c.clone(), x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                let dx = Tensor::transient(g.device(), &format!("{n}.dx"), x.shape(), dy.dtype());
                c.conv.backward_input(g, &format!("{n}.backward"), &dy, &c.w, &dx, false)?;
                grads.accumulate(g, &format!("{n}.dx.sum"), &x, dx)
            });
        }
        Ok(y)
    }

    /// `y = [silu](groupnorm(x))`.
    pub fn group_norm(&mut self, name: &str, n: &GroupNormW, x: &Tensor) -> Result<Tensor> {
        let y = self.tensor(name, x.shape());
        let stats = self.tensor_f32(&format!("{name}.stats"), &[x.shape()[0], n.gn.groups, 2]);
        n.gn.forward(self.g, name, x, &n.w, &n.b, &y, &stats)?;
        if self.differentiate {
            let (n, x, y2, nm) = (n.clone(), x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x.shape(), dy.dtype());
                n.gn.backward_input(g, &format!("{nm}.backward"), &x, &dy, &n.w, &n.b, &stats, &dx, false)?;
                grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dx)
            });
        }
        Ok(y)
    }

    /// `y = layernorm(x)` over the last dimension.
    pub fn layer_norm(&mut self, name: &str, n: &LayerNormW, x: &Tensor) -> Result<Tensor> {
        let y = self.tensor(name, x.shape());
        let rows = x.len() / n.ln.channels;
        let stats = self.tensor_f32(&format!("{name}.stats"), &[rows, 2]);
        n.ln.forward(self.g, name, x, &n.w, &n.b, &y, &stats)?;
        if self.differentiate {
            let (n, x, y2, nm) = (n.clone(), x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x.shape(), dy.dtype());
                n.ln.backward_input(g, &format!("{nm}.backward"), &x, &dy, &n.w, &stats, &dx, false)?;
                grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dx)
            });
        }
        Ok(y)
    }

    /// `y = x Wᵀ + b` on `[rows, in]` (any leading shape).
    pub fn linear(&mut self, name: &str, l: &LinearW, x: &Tensor) -> Result<Tensor> {
        let mut shape = x.shape().to_vec();
        *shape.last_mut().unwrap() = l.lin.out;
        let y = self.tensor(name, &shape);
        l.lin.forward(self.g, name, x, &l.w, l.b.as_ref(), &y, false)?;
        if self.differentiate {
            let (l, x, y2, nm) = (l.clone(), x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x.shape(), dy.dtype());
                l.lin.backward_input(g, &format!("{nm}.backward"), &dy, &l.w, &dx, false)?;
                grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dx)
            });
        }
        Ok(y)
    }

    /// `y = act(x)`.
    pub fn act(&mut self, name: &str, act: Activation, x: &Tensor) -> Result<Tensor> {
        let y = self.tensor(name, x.shape());
        activation(self.g, name, act, x, &y)?;
        if self.differentiate {
            let (x, y2, nm) = (x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x.shape(), dy.dtype());
                activation_backward(g, &format!("{nm}.backward"), act, &x, &dy, &dx)?;
                grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dx)
            });
        }
        Ok(y)
    }

    /// `y = a + b` (same shapes).
    pub fn add(&mut self, name: &str, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        let y = self.tensor(name, a.shape());
        core::add(self.g, name, a, b, &y)?;
        if self.differentiate {
            let (a, b, y2, nm) = (a.clone(), b.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                grads.accumulate(g, &format!("{nm}.da.sum"), &a, dy.clone())?;
                grads.accumulate(g, &format!("{nm}.db.sum"), &b, dy)
            });
        }
        Ok(y)
    }

    /// `y = alpha·x + beta`.
    pub fn affine(&mut self, name: &str, x: &Tensor, alpha: f32, beta: f32) -> Result<Tensor> {
        let y = self.tensor(name, x.shape());
        core::scale(self.g, name, x, &y, alpha, beta)?;
        if self.differentiate {
            let (x, y2, nm) = (x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x.shape(), dy.dtype());
                core::scale(g, &format!("{nm}.backward"), &dy, &dx, alpha, 0.0)?;
                grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dx)
            });
        }
        Ok(y)
    }

    /// A differentiable strided copy `out = permute(x)` described by `s` (its backward is
    /// the inverse copy). `out_shape` must hold every element.
    pub fn permute(&mut self, name: &str, x: &Tensor, out_shape: &[usize], s: Strided4) -> Result<Tensor> {
        let y = self.tensor(name, out_shape);
        copy_strided(self.g, name, x, &y, &s)?;
        if self.differentiate {
            let (x, y2, nm) = (x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x.shape(), dy.dtype());
                if y2.len() < x.len() {
                    // A selection (e.g. the latent mean out of the moments): the rest of
                    // x gets no gradient.
                    core::fill(g, &format!("{nm}.backward.zero"), &dx, 0.0)?;
                }
                let inv = Strided4 {
                    shape: s.shape,
                    src_stride: s.dst_stride,
                    dst_stride: s.src_stride,
                    src_offset: s.dst_offset,
                    dst_offset: s.src_offset,
                };
                copy_strided(g, &format!("{nm}.backward"), &dy, &dx, &inv)?;
                grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dx)
            });
        }
        Ok(y)
    }

    /// `[B, C, H, W]` → `[B, H·W, C]` (tokens-major).
    pub fn to_tokens(&mut self, name: &str, x: &Tensor) -> Result<Tensor> {
        let [b, c, h, w] = [x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]];
        let s = Strided4 {
            shape: [1, b, c, h * w],
            src_stride: [0, c * h * w, h * w, 1],
            dst_stride: [0, h * w * c, 1, c],
            src_offset: 0,
            dst_offset: 0,
        };
        self.permute(name, x, &[b, h * w, c], s)
    }

    /// `[B, H·W, C]` → `[B, C, H, W]`.
    pub fn to_nchw(&mut self, name: &str, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let [b, _, c] = [x.shape()[0], x.shape()[1], x.shape()[2]];
        let s = Strided4 {
            shape: [1, b, c, h * w],
            src_stride: [0, h * w * c, 1, c],
            dst_stride: [0, c * h * w, h * w, 1],
            src_offset: 0,
            dst_offset: 0,
        };
        self.permute(name, x, &[b, c, h, w], s)
    }

    /// `[B, T, H·D]` → `[B, H, T, D]`.
    pub fn split_heads(&mut self, name: &str, x: &Tensor, heads: usize) -> Result<Tensor> {
        let [b, t, hd] = [x.shape()[0], x.shape()[1], x.shape()[2]];
        let d = hd / heads;
        let s = Strided4 {
            shape: [b, heads, t, d],
            src_stride: [t * hd, d, hd, 1],
            dst_stride: Strided4::contiguous([b, heads, t, d]),
            src_offset: 0,
            dst_offset: 0,
        };
        self.permute(name, x, &[b, heads, t, d], s)
    }

    /// `[B, H, T, D]` → `[B, T, H·D]`.
    pub fn merge_heads(&mut self, name: &str, x: &Tensor) -> Result<Tensor> {
        let [b, h, t, d] = [x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]];
        let s = Strided4 {
            shape: [b, h, t, d],
            src_stride: Strided4::contiguous([b, h, t, d]),
            dst_stride: [t * h * d, d, h * d, 1],
            src_offset: 0,
            dst_offset: 0,
        };
        self.permute(name, x, &[b, t, h * d], s)
    }

    /// Softmax attention `o = softmax(q kᵀ/√d) v` on `[B, H, T, D]` tensors (flash
    /// kernels; the backward recomputes probabilities from the saved logsumexp).
    pub fn attention(&mut self, name: &str, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        if q.shape()[3] > dstyle_kernels::attention::MAX_HEAD_DIM {
            return self.attention_materialised(name, q, k, v);
        }
        let [b, h, nq, d] = [q.shape()[0], q.shape()[1], q.shape()[2], q.shape()[3]];
        let att = Attention::new(b, h, nq, k.shape()[2], d);
        let o = self.tensor(name, q.shape());
        let lse = self.tensor_f32(&format!("{name}.lse"), &att.row_shape());
        att.forward(self.g, name, &AttentionIo { q, k, v, keys: Keys::Plain { bias: None }, o: &o, lse: &lse })?;
        if self.differentiate {
            let (q, k, v, o2, nm) = (q.clone(), k.clone(), v.clone(), o.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dout) = grads.get(&o2) else { return Ok(()) };
                let dev = g.device().clone();
                let dt = dout.dtype();
                let delta = Tensor::transient(&dev, &format!("{nm}.delta"), &att.row_shape(), DType::F32);
                let dq = Tensor::transient(&dev, &format!("{nm}.dq"), q.shape(), dt);
                let dk = Tensor::transient(&dev, &format!("{nm}.dk"), k.shape(), dt);
                let dv = Tensor::transient(&dev, &format!("{nm}.dv"), v.shape(), dt);
                let gr = AttentionGrads { dout: &dout, delta: &delta, dq: &dq, dk: &dk, dv: &dv };
                let io = AttentionIo { q: &q, k: &k, v: &v, keys: Keys::Plain { bias: None }, o: &o2, lse: &lse };
                att.backward(g, &format!("{nm}.backward"), &io, gr)?;
                grads.accumulate(g, &format!("{nm}.dq.sum"), &q, dq)?;
                grads.accumulate(g, &format!("{nm}.dk.sum"), &k, dk)?;
                grads.accumulate(g, &format!("{nm}.dv.sum"), &v, dv)
            });
        }
        Ok(o)
    }

    /// Geometry-guided attention (SPEC.md §5) of N views on `[N, H, res², D]` f32
    /// tensors: view b attends to every view's K/V bilinearly sampled at `grid`
    /// (`[N, N, res, res, 2]`), keys masked where `visible` (`[N, N, res, res]`) is 0; see
    /// [`Keys::Guided`]. Fused flash kernels (warped K/V never stored); the backward
    /// recomputes probabilities from the saved logsumexp and scatters dK/dV through the
    /// bilinear weights. The grid and visibility get no gradient (frozen geometry). f32
    /// activations only (the dK/dV scatter accumulates with f32 atomics).
    pub fn gga_attention(&mut self, name: &str, q: &Tensor, k: &Tensor, v: &Tensor, grid: &Tensor, visible: &Tensor) -> Result<Tensor> {
        let [n, h, d] = [q.shape()[0], q.shape()[1], q.shape()[3]];
        // res from the grid; a Q of another token count is then a shape error naming Q.
        let res = grid.shape().get(2).copied().unwrap_or(0);
        let att = Attention::guided(n, h, res, d);
        let o = self.tensor(name, q.shape());
        let lse = self.tensor_f32(&format!("{name}.lse"), &att.row_shape());
        att.forward(self.g, name, &AttentionIo { q, k, v, keys: Keys::Guided { grid, visible }, o: &o, lse: &lse })?;
        if self.differentiate {
            let (q, k, v, grid, vis, o2, nm) =
                (q.clone(), k.clone(), v.clone(), grid.clone(), visible.clone(), o.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dout) = grads.get(&o2) else { return Ok(()) };
                let dev = g.device().clone();
                let dt = dout.dtype();
                let delta = Tensor::transient(&dev, &format!("{nm}.delta"), &att.row_shape(), DType::F32);
                let dq = Tensor::transient(&dev, &format!("{nm}.dq"), q.shape(), dt);
                let dk = Tensor::transient(&dev, &format!("{nm}.dk"), k.shape(), dt);
                let dv = Tensor::transient(&dev, &format!("{nm}.dv"), v.shape(), dt);
                let gr = AttentionGrads { dout: &dout, delta: &delta, dq: &dq, dk: &dk, dv: &dv };
                let keys = Keys::Guided { grid: &grid, visible: &vis };
                let io = AttentionIo { q: &q, k: &k, v: &v, keys, o: &o2, lse: &lse };
                att.backward(g, &format!("{nm}.backward"), &io, gr)?;
                grads.accumulate(g, &format!("{nm}.dq.sum"), &q, dq)?;
                grads.accumulate(g, &format!("{nm}.dk.sum"), &k, dk)?;
                grads.accumulate(g, &format!("{nm}.dv.sum"), &v, dv)
            });
        }
        Ok(o)
    }

    /// `y = clamp(x, lo, hi)` (zero gradient where clamped).
    pub fn clamp(&mut self, name: &str, x: &Tensor, lo: f32, hi: f32) -> Result<Tensor> {
        let y = self.tensor(name, x.shape());
        clamp(self.g, name, x, &y, lo, hi)?;
        if self.differentiate {
            let (x, y2, nm) = (x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x.shape(), dy.dtype());
                clamp_backward(g, &format!("{nm}.backward"), &x, &dy, &dx, lo, hi)?;
                grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dx)
            });
        }
        Ok(y)
    }

    /// GEGLU: `[rows, 2F]` → `[rows, F]`, value · gelu_erf(gate).
    pub fn geglu(&mut self, name: &str, h: &Tensor) -> Result<Tensor> {
        let mut shape = h.shape().to_vec();
        *shape.last_mut().unwrap() /= 2;
        let y = self.tensor(name, &shape);
        geglu(self.g, name, h, &y)?;
        if self.differentiate {
            let (h, y2, nm) = (h.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                let dh = Tensor::transient(g.device(), &format!("{nm}.dh"), h.shape(), dy.dtype());
                geglu_backward(g, &format!("{nm}.backward"), &h, &dy, &dh)?;
                grads.accumulate(g, &format!("{nm}.dh.sum"), &h, dh)
            });
        }
        Ok(y)
    }

    /// Nearest 2× upsampling of `[n, c, h, w]`.
    pub fn upsample2x(&mut self, name: &str, x: &Tensor) -> Result<Tensor> {
        let s = x.shape();
        let y = self.tensor(name, &[s[0], s[1], 2 * s[2], 2 * s[3]]);
        upsample2x(self.g, name, x, &y)?;
        if self.differentiate {
            let (x, y2, nm) = (x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x.shape(), dy.dtype());
                upsample2x_backward(g, &format!("{nm}.backward"), &dy, &dx)?;
                grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dx)
            });
        }
        Ok(y)
    }

    /// `y = x + bias[c]` broadcast over `[n, c, h, w]`; `bias` is a constant (no gradient).
    pub fn add_channel_bias(&mut self, name: &str, x: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let s = x.shape();
        let y = self.tensor(name, s);
        binary(self.g, name, BinaryOp::AddScaled, x, bias, &y, 1.0, 1.0, Some(Broadcast { len: s[1], div: s[2] * s[3] }))?;
        if self.differentiate {
            let (x, y2, nm) = (x.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dy)
            });
        }
        Ok(y)
    }

    /// Channel concatenation `[n, ca, h, w] ‖ [n, cb, h, w]` → `[n, ca+cb, h, w]` (two
    /// explicit strided copies; the backward slices the gradient back).
    pub fn concat_channels(&mut self, name: &str, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        let (sa, sb) = (a.shape().to_vec(), b.shape().to_vec());
        let (n, ca, cb, hw) = (sa[0], sa[1], sb[1], sa[2] * sa[3]);
        let c = ca + cb;
        let y = self.tensor(name, &[n, c, sa[2], sa[3]]);
        let part = |ch: usize, off: usize| Strided4 {
            shape: [1, n, ch, hw],
            src_stride: [0, ch * hw, hw, 1],
            dst_stride: [0, c * hw, hw, 1],
            src_offset: 0,
            dst_offset: off,
        };
        copy_strided(self.g, &format!("{name}.a"), a, &y, &part(ca, 0))?;
        copy_strided(self.g, &format!("{name}.b"), b, &y, &part(cb, ca * hw))?;
        if self.differentiate {
            let (a, b, y2, nm) = (a.clone(), b.clone(), y.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&y2) else { return Ok(()) };
                for (t, ch, off, which) in [(&a, ca, 0, "a"), (&b, cb, ca * hw, "b")] {
                    let dx = Tensor::transient(g.device(), &format!("{nm}.d{which}"), t.shape(), dy.dtype());
                    let s = Strided4 {
                        shape: [1, n, ch, hw],
                        src_stride: [0, c * hw, hw, 1],
                        dst_stride: [0, ch * hw, hw, 1],
                        src_offset: off,
                        dst_offset: 0,
                    };
                    copy_strided(g, &format!("{nm}.backward.{which}"), &dy, &dx, &s)?;
                    grads.accumulate(g, &format!("{nm}.d{which}.sum"), t, dx)?;
                }
                Ok(())
            });
        }
        Ok(y)
    }

    /// Softmax attention with the probabilities materialised (`[B·H, Tq, Tk]` f32, kept
    /// for the backward): the path for head dims the flash kernels do not take (the
    /// VAE's single 512-wide head). GEMMs and a row softmax, split over batch·heads so
    /// that each binding fits one descriptor range.
    pub fn attention_materialised(&mut self, name: &str, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        let [b, h, nq, d] = [q.shape()[0], q.shape()[1], q.shape()[2], q.shape()[3]];
        let nk = k.shape()[2];
        let bh = b * h;
        let scale = 1.0 / (d as f32).sqrt();
        let o = self.tensor(name, q.shape());
        let p = self.tensor_f32(&format!("{name}.probs"), &[bh, nq, nk]);
        let per = ((self.g.device().info().max_storage_buffer_range as usize / (4 * nq * nk).max(1)).max(1)).min(bh);
        let chunks: Vec<(usize, usize)> = (0..bh).step_by(per).map(|s0| (s0, per.min(bh - s0))).collect();
        let view = |t: &Tensor, s0: usize, n: usize, r: usize, c: usize| t.view(t.name(), s0 * r * c, &[n, r, c]);
        for (ci, &(s0, n)) in chunks.iter().enumerate() {
            let nm = |what: &str| if chunks.len() > 1 { format!("{name}.{what}.{ci}") } else { format!("{name}.{what}") };
            let (qv, kv, vv, ov, pv) =
                (view(q, s0, n, nq, d)?, view(k, s0, n, nk, d)?, view(v, s0, n, nk, d)?, view(&o, s0, n, nq, d)?, view(&p, s0, n, nq, nk)?);
            let sc = self.tensor_f32(&nm("scores"), &[n, nq, nk]);
            let mut g1 = Gemm::new(nq, nk, d).transposed(false, true).batched(n);
            g1.alpha = scale;
            g1.record(self.g, &nm("scores"), &qv, &kv, &sc)?;
            softmax(self.g, &nm("softmax"), &sc, &pv, nk)?;
            Gemm::new(nq, d, nk).batched(n).record(self.g, &nm("pv"), &pv, &vv, &ov)?;
        }
        if self.differentiate {
            let (q, k, v, o2, nm0) = (q.clone(), k.clone(), v.clone(), o.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dout) = grads.get(&o2) else { return Ok(()) };
                let dev = g.device().clone();
                let tr = |n: &str, s: &[usize]| Tensor::transient(&dev, n, s, DType::F32);
                let (dq, dk, dv) =
                    (tr(&format!("{nm0}.dq"), q.shape()), tr(&format!("{nm0}.dk"), k.shape()), tr(&format!("{nm0}.dv"), v.shape()));
                for (ci, &(s0, n)) in chunks.iter().enumerate() {
                    let nm = |what: &str| {
                        if chunks.len() > 1 {
                            format!("{nm0}.backward.{what}.{ci}")
                        } else {
                            format!("{nm0}.backward.{what}")
                        }
                    };
                    let (qv, kv, vv, pv, dov) = (
                        view(&q, s0, n, nq, d)?,
                        view(&k, s0, n, nk, d)?,
                        view(&v, s0, n, nk, d)?,
                        view(&p, s0, n, nq, nk)?,
                        view(&dout, s0, n, nq, d)?,
                    );
                    let (dqv, dkv, dvv) = (view(&dq, s0, n, nq, d)?, view(&dk, s0, n, nk, d)?, view(&dv, s0, n, nk, d)?);
                    let dp = tr(&nm("dp"), &[n, nq, nk]);
                    Gemm::new(nq, nk, d).transposed(false, true).batched(n).record(g, &nm("dp"), &dov, &vv, &dp)?;
                    Gemm::new(nk, d, nq).transposed(true, false).batched(n).record(g, &nm("dv"), &pv, &dov, &dvv)?;
                    let ds = tr(&nm("ds"), &[n, nq, nk]);
                    softmax_backward(g, &nm("softmax"), &pv, &dp, &ds, nk)?;
                    let mut gq = Gemm::new(nq, d, nk).batched(n);
                    gq.alpha = scale;
                    gq.record(g, &nm("dq"), &ds, &kv, &dqv)?;
                    let mut gk = Gemm::new(nk, d, nq).transposed(true, false).batched(n);
                    gk.alpha = scale;
                    gk.record(g, &nm("dk"), &ds, &qv, &dkv)?;
                }
                grads.accumulate(g, &format!("{nm0}.dq.sum"), &q, dq)?;
                grads.accumulate(g, &format!("{nm0}.dk.sum"), &k, dk)?;
                grads.accumulate(g, &format!("{nm0}.dv.sum"), &v, dv)
            });
        }
        Ok(o)
    }
}
