//! The UNet (diffusers' `UNet2DConditionModel`, SD1.5 family) as far as the self-attention
//! taps reach: every `attn1` of every `BasicTransformerBlock` is a tap (its result before
//! `to_out`, with its queries, keys and values); the layers after the last tap
//! (`conv_norm_out`, `conv_out`) never run, since the loss only reads taps.
//!
//! Module tree: `time_embedding.linear_{1,2}`, `conv_in`, `down_blocks.<i>.{resnets,
//! attentions, downsamplers.0.conv}`, `mid_block.{resnets, attentions}`,
//! `up_blocks.<i>.{resnets, attentions, upsamplers.0.conv}`; the blocks are
//! [`super::resnet::Resnet`] and [`super::attention::SpatialTransformer`].
use super::attention::SpatialTransformer;
use super::config::UNetConfig;
use super::load::LoadLayers;
use super::resnet::Resnet;
use super::Result;
use crate::weights::VarBuilder;
use dstyle_engine::{DType, Tensor};
use dstyle_kernels::autodiff::{ConvW, LinearW, Net};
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

/// Geometry guidance of a multi-view batch (docs/method.md §5): per attention resolution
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

#[derive(Debug, Clone)]
struct Level {
    resnets: Vec<Resnet>,
    attentions: Vec<SpatialTransformer>,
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
    mid: (Resnet, SpatialTransformer, Resnet),
    up: Vec<Level>,
}

impl UNet {
    /// The weights' dtype, which is the activation dtype its forward runs in.
    pub fn dtype(&self) -> DType {
        self.conv_in.w.dtype()
    }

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
                    .map(|j| SpatialTransformer::load(&b.pp("attentions").pp(j), out, c.heads(i, out), c))
                    .collect::<Result<Vec<_>>>()?
            } else {
                vec![]
            };
            let sampler = if i + 1 < ch.len() {
                Some(b.pp("downsamplers").pp(0).pp("conv").load_conv(Conv2d::new(out, out, 3, 2, 1))?)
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
            SpatialTransformer::load(&m.pp("attentions").pp(0), last, c.heads(ch.len() - 1, last), c)?,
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
                    .map(|j| SpatialTransformer::load(&b.pp("attentions").pp(j), out_ch, c.heads(heads_level, out_ch), c))
                    .collect::<Result<Vec<_>>>()?
            } else {
                vec![]
            };
            let sampler =
                if i + 1 < rev.len() { Some(b.pp("upsamplers").pp(0).pp("conv").load_conv(Conv2d::k3(out_ch, out_ch))?) } else { None };
            up.push(Level { resnets, attentions, sampler });
        }
        Ok(UNet {
            time_1: vb.pp("time_embedding").pp("linear_1").load_linear(c0, temb, true)?,
            time_2: vb.pp("time_embedding").pp("linear_2").load_linear(temb, temb, true)?,
            conv_in: vb.pp("conv_in").load_conv(Conv2d::k3(c.in_channels, c0))?,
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
        if net.dtype != self.dtype() || latent.dtype() != net.dtype {
            return Err(dstyle_engine::EngineError::Tensor {
                tensor: latent.name().into(),
                reason: format!(
                    "the UNet's weights are {:?}, the net runs {:?} and the latent is {:?}: one dtype for all three",
                    self.dtype(),
                    net.dtype,
                    latent.dtype()
                ),
            }
            .into());
        }
        let &[tokens, width] = text.shape() else {
            return Err(dstyle_engine::EngineError::Tensor {
                tensor: text.name().into(),
                reason: format!("the text embedding must be [tokens, width], got {:?}", text.shape()),
            }
            .into());
        };
        // The text embedding is f32 (CLIP runs once, in f32): a constant of the run.
        let text = net.detached(|net| net.cast(&format!("{name}.text.cast"), &text.reshape(&[1, tokens, width])?, net.dtype, 1.0))?;
        // The time embedding is a constant of the run.
        let temb_silu = net.detached(|net| -> Result<Tensor> {
            let emb = net.tensor_f32(&format!("{name}.time_proj"), &[1, c0]);
            TimestepEmbedding {
                flip_sin_to_cos: self.config.flip_sin_to_cos,
                freq_shift: self.config.freq_shift,
                ..TimestepEmbedding::sd15(c0)
            }
            .record(net.g, &format!("{name}.time_proj"), timestep, &emb)?;
            let emb = net.cast(&format!("{name}.time_proj.cast"), &emb, net.dtype, 1.0)?;
            let t = net.linear(&format!("{name}.time_embedding.linear_1"), &self.time_1, &emb)?;
            let t = net.act(&format!("{name}.time_embedding.act"), Activation::Silu, &t)?;
            let t = net.linear(&format!("{name}.time_embedding.linear_2"), &self.time_2, &t)?;
            Ok(net.act(&format!("{name}.time_embedding.silu"), Activation::Silu, &t)?)
        })?;
        let temb = Some(&temb_silu);

        let mut taps = vec![];
        let mut x = net.conv(&format!("{name}.conv_in"), &self.conv_in, latent)?;
        let mut skips = vec![x.clone()];
        for (i, l) in self.down.iter().enumerate() {
            for (j, r) in l.resnets.iter().enumerate() {
                x = r.forward(net, &format!("{name}.down_blocks.{i}.resnets.{j}"), &x, temb)?;
                if let Some(a) = l.attentions.get(j) {
                    x = a.forward(net, &format!("{name}.down_blocks.{i}.attentions.{j}"), &x, &text, guidance, &mut taps)?;
                }
                skips.push(x.clone());
            }
            if let Some(s) = &l.sampler {
                x = net.conv(&format!("{name}.down_blocks.{i}.downsamplers.0.conv"), s, &x)?;
                skips.push(x.clone());
            }
        }
        x = self.mid.0.forward(net, &format!("{name}.mid_block.resnets.0"), &x, temb)?;
        x = self.mid.1.forward(net, &format!("{name}.mid_block.attentions.0"), &x, &text, guidance, &mut taps)?;
        x = self.mid.2.forward(net, &format!("{name}.mid_block.resnets.1"), &x, temb)?;
        let total = self.tap_count();
        for (i, l) in self.up.iter().enumerate() {
            for (j, r) in l.resnets.iter().enumerate() {
                if taps.len() == total {
                    return Ok(taps); // nothing after the last tap feeds the loss
                }
                let skip = skips.pop().expect("one skip per up resnet");
                let cat = net.concat_channels(&format!("{name}.up_blocks.{i}.resnets.{j}.concat"), &x, &skip)?;
                x = r.forward(net, &format!("{name}.up_blocks.{i}.resnets.{j}"), &cat, temb)?;
                if let Some(a) = l.attentions.get(j) {
                    x = a.forward(net, &format!("{name}.up_blocks.{i}.attentions.{j}"), &x, &text, guidance, &mut taps)?;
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
