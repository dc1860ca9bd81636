//! diffusers' `ResnetBlock2D`, shared by the VAE encoder and the UNet.
use super::load::LoadLayers;
use super::Result;
use crate::weights::VarBuilder;
use dstyle_engine::Tensor;
use dstyle_kernels::autodiff::{ConvW, GroupNormW, LinearW, Net};
use dstyle_kernels::nn::Conv2d;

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
            norm1: vb.pp("norm1").load_group_norm(groups, cin, eps, true)?,
            conv1: vb.pp("conv1").load_conv(Conv2d::k3(cin, cout))?,
            temb: temb.map(|t| vb.pp("time_emb_proj").load_linear(t, cout, true)).transpose()?,
            norm2: vb.pp("norm2").load_group_norm(groups, cout, eps, true)?,
            conv2: vb.pp("conv2").load_conv(Conv2d::k3(cout, cout))?,
            shortcut: if cin != cout { Some(vb.pp("conv_shortcut").load_conv(Conv2d::k1(cin, cout))?) } else { None },
        })
    }

    /// The block on `x`; `temb_silu` is `silu(temb)` (`[1, temb]`) for blocks with a time
    /// projection (a constant of the run: no gradient flows into it).
    pub fn forward(&self, net: &mut Net<'_>, name: &str, x: &Tensor, temb_silu: Option<&Tensor>) -> Result<Tensor> {
        let h = net.group_norm(&format!("{name}.norm1"), &self.norm1, x)?;
        let mut h = net.conv(&format!("{name}.conv1"), &self.conv1, &h)?;
        if let (Some(proj), Some(t)) = (&self.temb, temb_silu) {
            let t = net.detached(|net| net.linear(&format!("{name}.time_emb_proj"), proj, t))?;
            let t = t.reshape(&[proj.lin.out])?;
            h = net.add_channel_bias(&format!("{name}.temb"), &h, &t)?;
        }
        let h = net.group_norm(&format!("{name}.norm2"), &self.norm2, &h)?;
        let s = match &self.shortcut {
            Some(c) => net.conv(&format!("{name}.conv_shortcut"), c, x)?,
            None => x.clone(),
        };
        // conv2(h) + s, the shortcut added in conv2's epilogue where it can be.
        Ok(net.conv_add(&format!("{name}.conv2"), &self.conv2, &h, &s, &format!("{name}.residual"))?)
    }
}
