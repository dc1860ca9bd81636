//! Analytic floating-point operation counts (2 per multiply-add) of the model stages of
//! one iteration, from the model configuration: the convolutions, linear layers and
//! attention products of the VAE encoder and of the UNet (diffusers' SD1.5 block
//! layout: resnets with 3×3 convolutions and 1×1 shortcuts, transformers with 1×1
//! projections, self-attention, cross-attention over 77 text tokens and a GEGLU
//! feed-forward). Normalisations, activations, resampling and the bilinear sampling of
//! the geometry-guided attention are not counted (they are memory-bound and a few
//! percent of the total), so the counts are slight underestimates.
//!
//! Backward: only input gradients exist (the weights are frozen), so a convolution's or
//! linear layer's backward costs what its forward does, an attention's 2.5× its forward
//! (FlashAttention-2's count: recomputed QKᵀ, dP, dV, dQ, dK). Every attn1 is counted as
//! geometry-guided: each of the N views attends to the keys of all N views.
use crate::sd::config::{UNetConfig, VaeConfig};

/// Forward and backward counts of one model.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageFlops {
    /// Forward FLOPs.
    pub forward: f64,
    /// Input-gradient FLOPs.
    pub backward: f64,
}

impl StageFlops {
    fn dense(&mut self, macs: f64) {
        self.forward += 2.0 * macs;
        self.backward += 2.0 * macs;
    }
    fn attention(&mut self, queries: f64, keys: f64, channels: f64) {
        // QKᵀ and PV over every head: 2 · queries · keys · channels multiply-adds.
        let f = 4.0 * queries * keys * channels;
        self.forward += f;
        self.backward += 2.5 * f;
    }
    fn conv(&mut self, n: f64, cin: usize, cout: usize, k: usize, out_hw: usize) {
        self.dense(n * (cin * cout * k * k) as f64 * (out_hw * out_hw) as f64);
    }
    fn resnet(&mut self, n: f64, cin: usize, cout: usize, hw: usize) {
        self.conv(n, cin, cout, 3, hw);
        self.conv(n, cout, cout, 3, hw);
        if cin != cout {
            self.conv(n, cin, cout, 1, hw);
        }
    }
    /// A Transformer2DModel with one BasicTransformerBlock at `c` channels, `hw`² tokens.
    fn transformer(&mut self, views: usize, c: usize, hw: usize, ctx: usize) {
        let n = views as f64;
        let t = (hw * hw) as f64;
        let cf = c as f64;
        // proj_in, proj_out (1×1), attn1 q/k/v/out, attn2 q/out.
        self.dense(n * t * cf * cf * 8.0);
        // attn2 k/v over 77 text tokens of `ctx` channels.
        self.dense(n * 77.0 * ctx as f64 * cf * 2.0);
        // GEGLU: c → 2·4c, then 4c → c.
        self.dense(n * t * cf * (8.0 * cf) + n * t * (4.0 * cf) * cf);
        // attn1: every view's queries against the keys of all views; attn2: 77 keys.
        self.attention(n * t, n * t, cf);
        self.attention(n * t, 77.0, cf);
    }
}

/// The VAE encoder (to the latent mean) for `views` images of `size`².
pub fn vae_encoder(cfg: &VaeConfig, views: usize, size: usize) -> StageFlops {
    let n = views as f64;
    let mut f = StageFlops::default();
    let ch = &cfg.block_out_channels;
    let mut hw = size;
    f.conv(n, cfg.in_channels, ch[0], 3, hw);
    let mut cin = ch[0];
    for (i, &c) in ch.iter().enumerate() {
        for _ in 0..cfg.layers_per_block {
            f.resnet(n, cin, c, hw);
            cin = c;
        }
        if i + 1 < ch.len() {
            hw /= 2;
            f.conv(n, c, c, 3, hw);
        }
    }
    f.resnet(n, cin, cin, hw);
    if cfg.mid_block_add_attention {
        let t = (hw * hw) as f64;
        // Single-head attention with q/k/v/out projections.
        f.dense(n * t * (cin * cin) as f64 * 4.0);
        f.attention(n * t, t, cin as f64);
    }
    f.resnet(n, cin, cin, hw);
    f.conv(n, cin, 2 * cfg.latent_channels, 3, hw);
    if cfg.use_quant_conv {
        f.conv(n, 2 * cfg.latent_channels, 2 * cfg.latent_channels, 1, hw);
    }
    f
}

/// The UNet (down, mid and up blocks, conv_in/conv_out) for `views` latents of `latent`².
pub fn unet(cfg: &UNetConfig, views: usize, latent: usize) -> StageFlops {
    let n = views as f64;
    let mut f = StageFlops::default();
    let ch = &cfg.block_out_channels;
    let levels = ch.len();
    let attn = |t: &str| t.contains("CrossAttn");
    let mut hw = latent;
    f.conv(n, cfg.in_channels, ch[0], 3, hw);
    // Channels of every skip connection, in push order.
    let mut skips = vec![ch[0]];
    let mut cin = ch[0];
    for (i, &c) in ch.iter().enumerate() {
        for _ in 0..cfg.layers_per_block {
            f.resnet(n, cin, c, hw);
            if cfg.down_block_types.get(i).is_some_and(|t| attn(t)) {
                f.transformer(views, c, hw, cfg.cross_attention_dim);
            }
            cin = c;
            skips.push(c);
        }
        if i + 1 < levels {
            hw /= 2;
            f.conv(n, c, c, 3, hw);
            skips.push(c);
        }
    }
    let top = ch[levels - 1];
    f.resnet(n, top, top, hw);
    f.transformer(views, top, hw, cfg.cross_attention_dim);
    f.resnet(n, top, top, hw);
    let mut prev = top;
    for (j, &c) in ch.iter().rev().enumerate() {
        for _ in 0..=cfg.layers_per_block {
            let skip = skips.pop().unwrap_or(c);
            f.resnet(n, prev + skip, c, hw);
            if cfg.up_block_types.get(j).is_some_and(|t| attn(t)) {
                f.transformer(views, c, hw, cfg.cross_attention_dim);
            }
            prev = c;
        }
        if j + 1 < levels {
            hw *= 2;
            f.conv(n, c, c, 3, hw);
        }
    }
    f.conv(n, ch[0], cfg.in_channels, 3, hw);
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sd15_unet_at_64_latent_is_about_0_8_tflop_per_image() {
        // Published count for the SD1.5 UNet at 64×64 latents: ~0.8 TFLOP (≈ 400 GMAC)
        // per forward; with N = 1 geometry-guided attention is plain self-attention.
        let f = unet(&UNetConfig::default(), 1, 64);
        assert!(f.forward > 0.7e12 && f.forward < 0.9e12, "{:e}", f.forward);
        // The VAE encoder at 512²: ~1.1 TFLOP (≈ 540 GMAC).
        let v = vae_encoder(&VaeConfig::default(), 1, 512);
        assert!(v.forward > 0.9e12 && v.forward < 1.3e12, "{:e}", v.forward);
        assert!(f.backward > f.forward);
    }
}
