//! The UNet (diffusers' `UNet2DConditionModel`, SD1.5 family) as far as the self-attention
//! taps reach: every `attn1` of every `BasicTransformerBlock` is a tap (its result before
//! `to_out`, with its queries, keys and values); the layers after the last tap
//! (`conv_norm_out`, `conv_out`) never run, since the loss only reads taps.
//!
//! Module tree: `time_embedding.linear_{1,2}`, `conv_in`, `down_blocks.<i>.{resnets,
//! attentions, downsamplers.0.conv}`, `mid_block.{resnets, attentions}`,
//! `up_blocks.<i>.{resnets, attentions, upsamplers.0.conv}`; a transformer is
//! `norm, proj_in, transformer_blocks.<k>.{norm1, attn1, norm2, attn2, norm3, ff.net.0.proj,
//! ff.net.2}, proj_out`.
use super::config::UNetConfig;
use super::layers::{ConvW, GroupNormW, LayerNormW, LinearW, Net, Resnet};
use super::Result;
use crate::weights::VarBuilder;
use dstyle_engine::{DType, Tensor};
use dstyle_kernels::core::{copy_strided, Strided4};
use dstyle_kernels::nn::act::Activation;
use dstyle_kernels::nn::conv::Conv2d;
use dstyle_kernels::nn::timestep::TimestepEmbedding;

/// One self-attention tap: `[views, heads, tokens, head_dim]` tensors.
#[derive(Debug, Clone)]
pub struct Tap {
    /// Node path of the attention (`unet.down_blocks.0.attentions.1.transformer_blocks.0.attn1`).
    pub name: String,
    /// Queries.
    pub q: Tensor,
    /// Keys.
    pub k: Tensor,
    /// Values.
    pub v: Tensor,
    /// The attention result before `to_out`.
    pub out: Tensor,
    /// Tokens per side.
    pub res: usize,
}

fn resnet(vb: &VarBuilder<'_>, cin: usize, cout: usize, temb: usize, c: &UNetConfig) -> Result<Resnet> {
    Resnet::load(vb, cin, cout, c.norm_num_groups, c.norm_eps, Some(temb))
}

#[derive(Debug, Clone)]
struct AttnW {
    q: LinearW,
    k: LinearW,
    v: LinearW,
    out: LinearW,
    heads: usize,
}

impl AttnW {
    fn load(vb: &VarBuilder<'_>, inner: usize, kv_dim: usize, heads: usize) -> Result<AttnW> {
        let bias = vb.contains("to_q.bias");
        Ok(AttnW {
            q: LinearW::load(&vb.pp("to_q"), inner, inner, bias)?,
            k: LinearW::load(&vb.pp("to_k"), kv_dim, inner, bias)?,
            v: LinearW::load(&vb.pp("to_v"), kv_dim, inner, bias)?,
            out: LinearW::load(&vb.pp("to_out").pp(0), inner, inner, true)?,
            heads,
        })
    }
}

#[derive(Debug, Clone)]
struct Block {
    norm1: LayerNormW,
    attn1: AttnW,
    norm2: LayerNormW,
    attn2: AttnW,
    norm3: LayerNormW,
    ff_in: LinearW,
    ff_out: LinearW,
}

#[derive(Debug, Clone)]
struct Transformer {
    norm: GroupNormW,
    proj_in_conv: Option<ConvW>,
    proj_in_lin: Option<LinearW>,
    blocks: Vec<Block>,
    proj_out_conv: Option<ConvW>,
    proj_out_lin: Option<LinearW>,
}

impl Transformer {
    fn load(vb: &VarBuilder<'_>, c: usize, heads: usize, cfg: &UNetConfig) -> Result<Transformer> {
        let lin = cfg.use_linear_projection;
        let blocks = (0..cfg.transformer_layers_per_block)
            .map(|k| {
                let b = vb.pp("transformer_blocks").pp(k);
                Ok(Block {
                    norm1: LayerNormW::load(&b.pp("norm1"), c, 1e-5)?,
                    attn1: AttnW::load(&b.pp("attn1"), c, c, heads)?,
                    norm2: LayerNormW::load(&b.pp("norm2"), c, 1e-5)?,
                    attn2: AttnW::load(&b.pp("attn2"), c, cfg.cross_attention_dim, heads)?,
                    norm3: LayerNormW::load(&b.pp("norm3"), c, 1e-5)?,
                    ff_in: LinearW::load(&b.pp("ff").pp("net").pp(0).pp("proj"), c, 8 * c, true)?,
                    ff_out: LinearW::load(&b.pp("ff").pp("net").pp(2), 4 * c, c, true)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Transformer {
            norm: GroupNormW::load(&vb.pp("norm"), cfg.norm_num_groups, c, 1e-6, false)?,
            proj_in_conv: if lin { None } else { Some(ConvW::load(&vb.pp("proj_in"), Conv2d::k1(c, c))?) },
            proj_in_lin: if lin { Some(LinearW::load(&vb.pp("proj_in"), c, c, true)?) } else { None },
            blocks,
            proj_out_conv: if lin { None } else { Some(ConvW::load(&vb.pp("proj_out"), Conv2d::k1(c, c))?) },
            proj_out_lin: if lin { Some(LinearW::load(&vb.pp("proj_out"), c, c, true)?) } else { None },
        })
    }

    fn forward(&self, net: &mut Net<'_>, name: &str, x: &Tensor, ctx: &Context, taps: &mut Vec<Tap>) -> Result<Tensor> {
        let (n, h, w) = (x.shape()[0], x.shape()[2], x.shape()[3]);
        let mut t = net.group_norm(&format!("{name}.norm"), &self.norm, x)?;
        if let Some(p) = &self.proj_in_conv {
            t = net.conv(&format!("{name}.proj_in"), p, &t)?;
        }
        let mut t = net.to_tokens(&format!("{name}.tokens"), &t)?;
        if let Some(p) = &self.proj_in_lin {
            t = net.linear(&format!("{name}.proj_in"), p, &t)?;
        }
        for (k, b) in self.blocks.iter().enumerate() {
            let p = format!("{name}.transformer_blocks.{k}");
            // attn1: the tap.
            let a = net.layer_norm(&format!("{p}.norm1"), &b.norm1, &t)?;
            let heads = b.attn1.heads;
            let q = net.linear(&format!("{p}.attn1.to_q"), &b.attn1.q, &a)?;
            let kk = net.linear(&format!("{p}.attn1.to_k"), &b.attn1.k, &a)?;
            let v = net.linear(&format!("{p}.attn1.to_v"), &b.attn1.v, &a)?;
            let q = net.split_heads(&format!("{p}.attn1.q"), &q, heads)?;
            let kk = net.split_heads(&format!("{p}.attn1.k"), &kk, heads)?;
            let v = net.split_heads(&format!("{p}.attn1.v"), &v, heads)?;
            let o = match ctx.guidance.as_ref().and_then(|g| g.at(h)) {
                // Geometry-guided: keys/values of every view of the batch (SPEC.md §5).
                Some((grid, vis)) => net.gga_attention(&format!("{p}.attn1.gga"), &q, &kk, &v, grid, vis)?,
                None => net.attention(&format!("{p}.attn1"), &q, &kk, &v)?,
            };
            taps.push(Tap { name: format!("{p}.attn1"), q, k: kk, v, out: o.clone(), res: h });
            let o = net.merge_heads(&format!("{p}.attn1.merge"), &o)?;
            let o = net.linear(&format!("{p}.attn1.to_out.0"), &b.attn1.out, &o)?;
            t = net.add(&format!("{p}.attn1.residual"), &o, &t)?;
            // attn2: cross-attention to the (constant) text embedding.
            let a = net.layer_norm(&format!("{p}.norm2"), &b.norm2, &t)?;
            let q = net.linear(&format!("{p}.attn2.to_q"), &b.attn2.q, &a)?;
            let q = net.split_heads(&format!("{p}.attn2.q"), &q, heads)?;
            let (kc, vc) = ctx.cross_kv(net, &format!("{p}.attn2"), &b.attn2, n)?;
            let o = net.attention(&format!("{p}.attn2"), &q, &kc, &vc)?;
            let o = net.merge_heads(&format!("{p}.attn2.merge"), &o)?;
            let o = net.linear(&format!("{p}.attn2.to_out.0"), &b.attn2.out, &o)?;
            t = net.add(&format!("{p}.attn2.residual"), &o, &t)?;
            // Feed-forward with GEGLU.
            let a = net.layer_norm(&format!("{p}.norm3"), &b.norm3, &t)?;
            let f = net.linear(&format!("{p}.ff.net.0.proj"), &b.ff_in, &a)?;
            let f = net.geglu(&format!("{p}.ff.net.0"), &f)?;
            let f = net.linear(&format!("{p}.ff.net.2"), &b.ff_out, &f)?;
            t = net.add(&format!("{p}.ff.residual"), &f, &t)?;
        }
        if let Some(p) = &self.proj_out_lin {
            t = net.linear(&format!("{name}.proj_out"), p, &t)?;
        }
        let mut y = net.to_nchw(&format!("{name}.nchw"), &t, h, w)?;
        if let Some(p) = &self.proj_out_conv {
            y = net.conv(&format!("{name}.proj_out"), p, &y)?;
        }
        net.add(&format!("{name}.residual"), &y, x)
    }
}

/// Run constants shared by every block: the text embedding, the time embedding and
/// the optional geometry guidance.
struct Context {
    text: Tensor,
    temb_silu: Tensor,
    guidance: Option<Guidance>,
}

/// Geometry guidance of a multi-view batch (SPEC.md §5): per attention resolution
/// (tokens per side), the sampling grids `[N, N, r, r, 2]` and visibility
/// `[N, N, r, r]` (`kernels::gga::Correspondences`). Every attn1 at a resolution listed
/// here becomes geometry-guided attention; the others stay plain self-attention.
#[derive(Debug, Clone, Default)]
pub struct Guidance {
    /// `(res, grid, visible)`.
    pub maps: Vec<(usize, Tensor, Tensor)>,
}

impl Guidance {
    /// The grid and visibility at `res` tokens per side.
    pub fn at(&self, res: usize) -> Option<(&Tensor, &Tensor)> {
        self.maps.iter().find(|m| m.0 == res).map(|m| (&m.1, &m.2))
    }
}

impl Context {
    /// Cross-attention keys and values `[n, heads, 77, d]` (constants: no gradient).
    fn cross_kv(&self, net: &mut Net<'_>, name: &str, a: &AttnW, n: usize) -> Result<(Tensor, Tensor)> {
        let was = std::mem::replace(&mut net.differentiate, false);
        let k = net.linear(&format!("{name}.to_k"), &a.k, &self.text)?;
        let v = net.linear(&format!("{name}.to_v"), &a.v, &self.text)?;
        let k = net.split_heads(&format!("{name}.k"), &k, a.heads)?;
        let v = net.split_heads(&format!("{name}.v"), &v, a.heads)?;
        let out = if n == 1 {
            (k, v)
        } else {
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
            (rep(net, &k, &format!("{name}.k.views"))?, rep(net, &v, &format!("{name}.v.views"))?)
        };
        net.differentiate = was;
        Ok(out)
    }
}

#[derive(Debug, Clone)]
struct Level {
    resnets: Vec<Resnet>,
    attentions: Vec<Transformer>,
    sampler: Option<ConvW>,
}

/// A loaded UNet.
#[derive(Debug)]
pub struct UNet {
    /// Configuration.
    pub config: UNetConfig,
    time_1: LinearW,
    time_2: LinearW,
    conv_in: ConvW,
    down: Vec<Level>,
    mid: (Resnet, Transformer, Resnet),
    up: Vec<Level>,
}

impl UNet {
    /// Loads the weights (names from the file root).
    pub fn load(vb: &VarBuilder<'_>, config: UNetConfig) -> Result<UNet> {
        let c = &config;
        let ch = &c.block_out_channels;
        let c0 = ch[0];
        let temb = 4 * c0;
        let mut down = vec![];
        let mut prev = c0;
        for (i, &out) in ch.iter().enumerate() {
            let b = vb.pp("down_blocks").pp(i);
            let cross = c.down_block_types[i] == "CrossAttnDownBlock2D";
            let resnets = (0..c.layers_per_block)
                .map(|j| resnet(&b.pp("resnets").pp(j), if j == 0 { prev } else { out }, out, temb, c))
                .collect::<Result<Vec<_>>>()?;
            let attentions = if cross {
                (0..c.layers_per_block)
                    .map(|j| Transformer::load(&b.pp("attentions").pp(j), out, c.heads(i, out), c))
                    .collect::<Result<Vec<_>>>()?
            } else {
                vec![]
            };
            let sampler = if i + 1 < ch.len() {
                Some(ConvW::load(&b.pp("downsamplers").pp(0).pp("conv"), Conv2d::new(out, out, 3, 2, 1))?)
            } else {
                None
            };
            down.push(Level { resnets, attentions, sampler });
            prev = out;
        }
        let last = *ch.last().unwrap();
        let m = vb.pp("mid_block");
        let mid = (
            resnet(&m.pp("resnets").pp(0), last, last, temb, c)?,
            Transformer::load(&m.pp("attentions").pp(0), last, c.heads(ch.len() - 1, last), c)?,
            resnet(&m.pp("resnets").pp(1), last, last, temb, c)?,
        );
        let rev: Vec<usize> = ch.iter().rev().copied().collect();
        let mut up = vec![];
        let mut out_ch = rev[0];
        for i in 0..rev.len() {
            let b = vb.pp("up_blocks").pp(i);
            let prev_out = out_ch;
            out_ch = rev[i];
            let input = rev[(i + 1).min(rev.len() - 1)];
            let cross = c.up_block_types[i] == "CrossAttnUpBlock2D";
            let layers = c.layers_per_block + 1;
            let resnets = (0..layers)
                .map(|j| {
                    let skip = if j == layers - 1 { input } else { out_ch };
                    let rin = if j == 0 { prev_out } else { out_ch };
                    resnet(&b.pp("resnets").pp(j), rin + skip, out_ch, temb, c)
                })
                .collect::<Result<Vec<_>>>()?;
            let heads_level = ch.len() - 1 - i;
            let attentions = if cross {
                (0..layers)
                    .map(|j| Transformer::load(&b.pp("attentions").pp(j), out_ch, c.heads(heads_level, out_ch), c))
                    .collect::<Result<Vec<_>>>()?
            } else {
                vec![]
            };
            let sampler =
                if i + 1 < rev.len() { Some(ConvW::load(&b.pp("upsamplers").pp(0).pp("conv"), Conv2d::k3(out_ch, out_ch))?) } else { None };
            up.push(Level { resnets, attentions, sampler });
        }
        Ok(UNet {
            time_1: LinearW::load(&vb.pp("time_embedding").pp("linear_1"), c0, temb, true)?,
            time_2: LinearW::load(&vb.pp("time_embedding").pp("linear_2"), temb, temb, true)?,
            conv_in: ConvW::load(&vb.pp("conv_in"), Conv2d::k3(c.in_channels, c0))?,
            down,
            mid,
            up,
            config,
        })
    }

    /// Number of self-attention taps.
    pub fn tap_count(&self) -> usize {
        let d: usize = self.down.iter().map(|l| l.attentions.len()).sum();
        let u: usize = self.up.iter().map(|l| l.attentions.len()).sum();
        (d + 1 + u) * self.config.transformer_layers_per_block
    }

    /// Runs the UNet on `latent: [n, 4, h, w]` at `timestep` (a `[1]` f32 tensor) with
    /// the text embedding `text: [77, cross_dim]`, up to the last tap, and returns the
    /// taps in execution order.
    pub fn forward(&self, net: &mut Net<'_>, name: &str, latent: &Tensor, timestep: &Tensor, text: &Tensor) -> Result<Vec<Tap>> {
        self.forward_guided(net, name, latent, timestep, text, None)
    }

    /// The attention resolutions (tokens per side) of a latent `h` pixels high, from the
    /// first level down.
    pub fn attention_resolutions(&self, latent: usize) -> Vec<usize> {
        (0..self.config.block_out_channels.len()).map(|i| (latent >> i).max(1)).collect()
    }

    /// [`UNet::forward`] with geometry-guided self-attention where `guidance` has maps.
    pub fn forward_guided(
        &self,
        net: &mut Net<'_>,
        name: &str,
        latent: &Tensor,
        timestep: &Tensor,
        text: &Tensor,
        guidance: Option<&Guidance>,
    ) -> Result<Vec<Tap>> {
        let c0 = self.config.block_out_channels[0];
        // Time embedding (a constant of the run).
        let was = std::mem::replace(&mut net.differentiate, false);
        let emb = net.tensor_f32(&format!("{name}.time_proj"), &[1, c0]);
        TimestepEmbedding {
            flip_sin_to_cos: self.config.flip_sin_to_cos,
            freq_shift: self.config.freq_shift,
            ..TimestepEmbedding::sd15(c0)
        }
        .record(net.g, &format!("{name}.time_proj"), timestep, &emb)?;
        if net.dtype != DType::F32 {
            return Err(dstyle_engine::EngineError::Tensor {
                tensor: latent.name().into(),
                reason: "the UNet runs with f32 activations (f16 storage is not wired yet)".into(),
            }
            .into());
        }
        let t = net.linear(&format!("{name}.time_embedding.linear_1"), &self.time_1, &emb)?;
        let t = net.act(&format!("{name}.time_embedding.act"), Activation::Silu, &t)?;
        let t = net.linear(&format!("{name}.time_embedding.linear_2"), &self.time_2, &t)?;
        let temb_silu = net.act(&format!("{name}.time_embedding.silu"), Activation::Silu, &t)?;
        let text = text.reshape(&[1, text.shape()[0], text.shape()[1]])?;
        net.differentiate = was;
        let ctx = Context { text, temb_silu, guidance: guidance.cloned() };

        let mut taps = vec![];
        let mut x = net.conv(&format!("{name}.conv_in"), &self.conv_in, latent)?;
        let mut skips = vec![x.clone()];
        for (i, l) in self.down.iter().enumerate() {
            for (j, r) in l.resnets.iter().enumerate() {
                x = r.forward(net, &format!("{name}.down_blocks.{i}.resnets.{j}"), &x, Some(&ctx.temb_silu))?;
                if let Some(a) = l.attentions.get(j) {
                    x = a.forward(net, &format!("{name}.down_blocks.{i}.attentions.{j}"), &x, &ctx, &mut taps)?;
                }
                skips.push(x.clone());
            }
            if let Some(s) = &l.sampler {
                x = net.conv(&format!("{name}.down_blocks.{i}.downsamplers.0.conv"), s, &x)?;
                skips.push(x.clone());
            }
        }
        x = self.mid.0.forward(net, &format!("{name}.mid_block.resnets.0"), &x, Some(&ctx.temb_silu))?;
        x = self.mid.1.forward(net, &format!("{name}.mid_block.attentions.0"), &x, &ctx, &mut taps)?;
        x = self.mid.2.forward(net, &format!("{name}.mid_block.resnets.1"), &x, Some(&ctx.temb_silu))?;
        let total = self.tap_count();
        for (i, l) in self.up.iter().enumerate() {
            for (j, r) in l.resnets.iter().enumerate() {
                if taps.len() == total {
                    return Ok(taps); // nothing after the last tap feeds the loss
                }
                let skip = skips.pop().expect("one skip per up resnet");
                let cat = net.concat_channels(&format!("{name}.up_blocks.{i}.resnets.{j}.concat"), &x, &skip)?;
                x = r.forward(net, &format!("{name}.up_blocks.{i}.resnets.{j}"), &cat, Some(&ctx.temb_silu))?;
                if let Some(a) = l.attentions.get(j) {
                    x = a.forward(net, &format!("{name}.up_blocks.{i}.attentions.{j}"), &x, &ctx, &mut taps)?;
                }
            }
            if taps.len() == total {
                return Ok(taps);
            }
            if let Some(s) = &l.sampler {
                let u = net.upsample2x(&format!("{name}.up_blocks.{i}.upsamplers.0.upsample"), &x)?;
                x = net.conv(&format!("{name}.up_blocks.{i}.upsamplers.0.conv"), s, &u)?;
            }
        }
        Ok(taps)
    }
}
