//! The VAE encoder (diffusers' `AutoencoderKL.encoder` + `quant_conv`), forward and
//! input backward: image in [0, 1] → `latent_dist.mean · scaling_factor`.
//!
//! Module tree: `encoder.conv_in`, `encoder.down_blocks.<i>.resnets.<j>`,
//! `encoder.down_blocks.<i>.downsamplers.0.conv` (3×3 stride 2 after (0,1,0,1) padding),
//! `encoder.mid_block.{resnets.0, attentions.0, resnets.1}`, `encoder.conv_norm_out`,
//! `encoder.conv_out`, `quant_conv`.
use super::attention::AttentionBlock;
use super::config::VaeConfig;
use super::load::LoadLayers;
use super::resnet::Resnet;
use super::Result;
use crate::weights::VarBuilder;
use dstyle_engine::Tensor;
use dstyle_kernels::autodiff::{ConvW, GroupNormW, Net};
use dstyle_kernels::core::Strided4;
use dstyle_kernels::nn::conv::Conv2d;

/// A loaded VAE encoder.
#[derive(Debug)]
pub struct VaeEncoder {
    /// Configuration.
    pub config: VaeConfig,
    conv_in: ConvW,
    blocks: Vec<(Vec<Resnet>, Option<ConvW>)>,
    mid: (Resnet, Option<AttentionBlock>, Resnet),
    norm_out: GroupNormW,
    conv_out: ConvW,
    quant_conv: Option<ConvW>,
}

impl VaeEncoder {
    /// The weights' dtype, which is the activation dtype its forward runs in.
    pub fn dtype(&self) -> dstyle_engine::DType {
        self.conv_in.w.dtype()
    }

    /// Loads the encoder half of an `AutoencoderKL` (names from the file root).
    pub fn load(vb: &VarBuilder<'_>, config: VaeConfig) -> Result<VaeEncoder> {
        let c = &config;
        let e = vb.pp("encoder");
        let (g, eps) = (c.norm_num_groups, 1e-6);
        let ch = &c.block_out_channels;
        let mut blocks = vec![];
        let mut cin = ch[0];
        for (i, &cout) in ch.iter().enumerate() {
            let b = e.pp("down_blocks").pp(i);
            let resnets = (0..c.layers_per_block)
                .map(|j| Resnet::load(&b.pp("resnets").pp(j), if j == 0 { cin } else { cout }, cout, g, eps, None))
                .collect::<Result<Vec<_>>>()?;
            let down = if i + 1 < ch.len() { Some(b.pp("downsamplers").pp(0).pp("conv").load_conv(Conv2d::vae_down(cout))?) } else { None };
            blocks.push((resnets, down));
            cin = cout;
        }
        let last = *ch.last().unwrap();
        let m = e.pp("mid_block");
        let attn = if c.mid_block_add_attention { Some(AttentionBlock::load(&m.pp("attentions").pp(0), last, g, eps)?) } else { None };
        let mid = (
            Resnet::load(&m.pp("resnets").pp(0), last, last, g, eps, None)?,
            attn,
            Resnet::load(&m.pp("resnets").pp(1), last, last, g, eps, None)?,
        );
        let lc2 = 2 * c.latent_channels;
        Ok(VaeEncoder {
            conv_in: e.pp("conv_in").load_conv(Conv2d::k3(c.in_channels, ch[0]))?,
            blocks,
            mid,
            norm_out: e.pp("conv_norm_out").load_group_norm(g, last, eps, true)?,
            conv_out: e.pp("conv_out").load_conv(Conv2d::k3(last, lc2))?,
            quant_conv: if c.use_quant_conv { Some(vb.pp("quant_conv").load_conv(Conv2d::k1(lc2, lc2))?) } else { None },
            config,
        })
    }

    /// `image: [N, 3, S, S]` in [0, 1] → `latent_dist.mean · scaling_factor`,
    /// `[N, latent_channels, S/8, S/8]` (before any clamp).
    pub fn forward(&self, net: &mut Net<'_>, name: &str, image: &Tensor) -> Result<Tensor> {
        // An f32 image into an f16 net: the precision boundary (no-op at equal dtypes;
        // the stylisation casts before calling, carrying the loss scale).
        let image = net.cast(&format!("{name}.cast"), image, net.dtype, 1.0)?;
        let x = net.affine(&format!("{name}.preprocess"), &image, 2.0, -1.0)?;
        let mut x = net.conv(&format!("{name}.encoder.conv_in"), &self.conv_in, &x)?;
        for (i, (resnets, down)) in self.blocks.iter().enumerate() {
            for (j, r) in resnets.iter().enumerate() {
                x = r.forward(net, &format!("{name}.encoder.down_blocks.{i}.resnets.{j}"), &x, None)?;
            }
            if let Some(d) = down {
                x = net.conv(&format!("{name}.encoder.down_blocks.{i}.downsamplers.0.conv"), d, &x)?;
            }
        }
        x = self.mid.0.forward(net, &format!("{name}.encoder.mid_block.resnets.0"), &x, None)?;
        if let Some(a) = &self.mid.1 {
            x = a.forward(net, &format!("{name}.encoder.mid_block.attentions.0"), &x)?;
        }
        x = self.mid.2.forward(net, &format!("{name}.encoder.mid_block.resnets.1"), &x, None)?;
        let x = net.group_norm(&format!("{name}.encoder.conv_norm_out"), &self.norm_out, &x)?;
        let mut moments = net.conv(&format!("{name}.encoder.conv_out"), &self.conv_out, &x)?;
        if let Some(q) = &self.quant_conv {
            moments = net.conv(&format!("{name}.quant_conv"), q, &moments)?;
        }
        // latent_dist.mean: the first latent_channels of the moments, then the scale.
        let s = moments.shape().to_vec();
        let (n, lc, hw) = (s[0], self.config.latent_channels, s[2] * s[3]);
        let pick = Strided4 {
            shape: [1, n, lc, hw],
            src_stride: [0, 2 * lc * hw, hw, 1],
            dst_stride: [0, lc * hw, hw, 1],
            src_offset: 0,
            dst_offset: 0,
        };
        let mean = net.permute(&format!("{name}.latent_mean"), &moments, &[n, lc, s[2], s[3]], pick)?;
        Ok(net.affine(&format!("{name}.scale"), &mean, self.config.scaling_factor, 0.0)?)
    }
}
