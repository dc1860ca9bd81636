//! Loading the kernels' layer weights from the app's weight files. The weight structs
//! ([`ConvW`], [`GroupNormW`], [`LinearW`], [`LayerNormW`]) are plain data of the
//! autodiff layer in `dstyle_kernels`; how their tensors are named and stored is this
//! application's business, so the loaders are an extension of [`VarBuilder`] here:
//! `vb.pp("conv1").load_conv(Conv2d::k3(320, 320))?` reads `conv1.weight` and `conv1.bias`.
use crate::weights::{VarBuilder, WeightError};
use dstyle_kernels::autodiff::{ConvW, GroupNormW, LayerNormW, LinearW};
use dstyle_kernels::nn::{Conv2d, GroupNorm, LayerNorm, Linear};

/// Loaders of layer weights below a [`VarBuilder`] position (diffusers' `weight` and
/// `bias` leaves, shape-checked against the layer).
pub trait LoadLayers {
    /// A convolution: `weight` `[cout, cin, kh, kw]` and `bias` `[cout]`.
    fn load_conv(&self, conv: Conv2d) -> Result<ConvW, WeightError>;
    /// A GroupNorm (`silu`: fused SiLU after it): `weight` and `bias` `[channels]`.
    fn load_group_norm(&self, groups: usize, channels: usize, eps: f32, silu: bool) -> Result<GroupNormW, WeightError>;
    /// A linear layer: `weight` `[out, inp]` and, when `bias`, `bias` `[out]`.
    fn load_linear(&self, inp: usize, out: usize, bias: bool) -> Result<LinearW, WeightError>;
    /// A LayerNorm over `channels`: `weight` and `bias` `[channels]`.
    fn load_layer_norm(&self, channels: usize, eps: f32) -> Result<LayerNormW, WeightError>;
}

impl LoadLayers for VarBuilder<'_> {
    fn load_conv(&self, conv: Conv2d) -> Result<ConvW, WeightError> {
        let w = self.get("weight", &[conv.cout, conv.cin, conv.k[0], conv.k[1]])?;
        Ok(ConvW { conv, w, b: Some(self.get("bias", &[conv.cout])?) })
    }

    fn load_group_norm(&self, groups: usize, channels: usize, eps: f32, silu: bool) -> Result<GroupNormW, WeightError> {
        Ok(GroupNormW {
            gn: GroupNorm { groups, channels, eps, silu },
            w: self.get("weight", &[channels])?,
            b: self.get("bias", &[channels])?,
        })
    }

    fn load_linear(&self, inp: usize, out: usize, bias: bool) -> Result<LinearW, WeightError> {
        let w = self.get("weight", &[out, inp])?;
        let b = if bias { Some(self.get("bias", &[out])?) } else { None };
        // Rows padded where their stride would crowd the CPU's cache sets (CPU devices).
        let name = w.name().to_string();
        LinearW { lin: Linear::new(inp, out), w, b }.padded(self.device()).map_err(|source| WeightError::Device {
            tensor: name,
            file: "(padding the rows on the device)".into(),
            source: Box::new(source),
        })
    }

    fn load_layer_norm(&self, channels: usize, eps: f32) -> Result<LayerNormW, WeightError> {
        Ok(LayerNormW { ln: LayerNorm { channels, eps }, w: self.get("weight", &[channels])?, b: self.get("bias", &[channels])? })
    }
}
