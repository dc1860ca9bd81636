//! The bundled demo pieces of `dstyle-vk run --demo`: a procedural style image and a
//! small randomly initialised model of the SD1.5 layout (for machines without SD1.5
//! weights: it shows the machinery, not artistic quality). The demo scene itself is
//! `crate::scene::demo`.
use crate::sd::config::{ClipConfig, PerBlock, UNetConfig, VaeConfig};
use crate::sd::images::Rgb;
use crate::sd::Result;
use crate::sd::Sd15;
use dstyle_engine::{DType, Device};

/// The procedural demo style image: warm/cool diagonal bands with circles (256²).
pub fn demo_style() -> Rgb {
    let n = 256;
    let mut data = vec![0f32; 3 * n * n];
    for y in 0..n {
        for x in 0..n {
            let (u, v) = (x as f32 / n as f32, y as f32 / n as f32);
            let band = ((u + v) * 6.0).fract();
            let ring = (((u - 0.5).powi(2) + (v - 0.5).powi(2)).sqrt() * 14.0).fract();
            let warm = [0.95, 0.55 + 0.3 * band, 0.15];
            let cool = [0.1, 0.3 + 0.4 * ring, 0.8];
            let t = if (band < 0.5) ^ (ring < 0.3) { 1.0 } else { 0.0 };
            for c in 0..3 {
                data[(c * n + y) * n + x] = warm[c] * t + cool[c] * (1.0 - t);
            }
        }
    }
    Rgb { width: n, height: n, data }
}

/// The configurations of the demo model: SD1.5's block layout (CrossAttnDown ×3 + Down,
/// Up + CrossAttnUp ×3, 2 layers per block, 32 GroupNorm groups, GEGLU) with small
/// widths (UNet 32/64/64/64 channels; VAE 32 channels; CLIP 32 wide, 4 heads, 2 layers).
/// The UNet and CLIP have one head dim, 8 (UNet: 4 heads at 32 channels, 8 at 64), where
/// SD1.5 keeps 8 heads and varies the head dim: on a CPU driver every head dim is a
/// family of attention pipelines to JIT-compile at first use, and head dim 16's guided
/// kernels alone took about 54 s of a cold demo run, head dim 8's 17 s.
pub fn demo_configs() -> (ClipConfig, VaeConfig, UNetConfig) {
    let clip = ClipConfig { hidden_size: 32, intermediate_size: 64, num_attention_heads: 4, num_hidden_layers: 2, ..ClipConfig::default() };
    let vae = VaeConfig { block_out_channels: vec![32, 32, 32, 32], ..VaeConfig::default() };
    let unet = UNetConfig {
        block_out_channels: vec![32, 64, 64, 64],
        cross_attention_dim: 32,
        attention_head_dim: PerBlock::Many(vec![4, 8, 8, 8]),
        ..UNetConfig::default()
    };
    (clip, vae, unet)
}

/// The small random-weight model of the SD1.5 layout: what `run --model random`
/// (`crate::sd::locate::RANDOM_MODEL`) selects, and `--demo` uses without weights.
pub fn demo_model(dev: &Device, seed: u64) -> Result<Sd15> {
    demo_model_as(dev, seed, DType::F32)
}

/// [`demo_model`] with the VAE and UNet weights in `dtype` (f16 for `--precision f16`).
pub fn demo_model_as(dev: &Device, seed: u64, dtype: DType) -> Result<Sd15> {
    let (clip, vae, unet) = demo_configs();
    Sd15::random(dev, dtype, seed, clip, vae, unet)
}
