//! Sinusoidal timestep embedding (`glsl/nn/timestep_embed.comp`), diffusers'
//! `get_timestep_embedding`. The timesteps live in a GPU buffer so that a recorded graph
//! can be replayed with other timesteps.
use super::expect_shape;
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, EngineError, Graph, Result, Tensor};

/// Parameters of the embedding (SD1.5's UNet: `flip_sin_to_cos = true`, `freq_shift = 0`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimestepEmbedding {
    /// Embedding width (320 in SD1.5).
    pub dim: usize,
    /// Output `[cos | sin]` instead of `[sin | cos]`.
    pub flip_sin_to_cos: bool,
    /// `downscale_freq_shift`.
    pub freq_shift: f32,
    /// `max_period` (10000).
    pub max_period: f32,
    /// `scale` (1).
    pub scale: f32,
}

impl TimestepEmbedding {
    /// SD1.5's settings for width `dim`.
    pub fn sd15(dim: usize) -> TimestepEmbedding {
        TimestepEmbedding { dim, flip_sin_to_cos: true, freq_shift: 0.0, max_period: 10000.0, scale: 1.0 }
    }

    /// `emb: [n, dim]` (f32) from `timesteps: [n]` (f32).
    pub fn record(&self, g: &mut Graph, name: &str, timesteps: &Tensor, emb: &Tensor) -> Result<()> {
        for t in [timesteps, emb] {
            if t.dtype() != DType::F32 {
                return Err(EngineError::Tensor { tensor: t.name().into(), reason: "timestep embedding is f32".into() });
            }
        }
        let n = timesteps.len();
        expect_shape(emb, &[n, self.dim], "timestep embedding")?;
        let dev = g.device().clone();
        let k = dev.kernel("nn/timestep_embed", "", &[])?;
        let push = TsPush {
            n: n as u32,
            dim: self.dim as u32,
            flip: u32::from(self.flip_sin_to_cos),
            freq_shift: self.freq_shift,
            max_period: self.max_period,
            scale: self.scale,
        };
        g.dispatch(name, &k, groups_1d(((n * self.dim) as u64).div_ceil(64)), &push, &[("t", timesteps.read()), ("e", emb.write())])
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct TsPush {
    n: u32,
    dim: u32,
    flip: u32,
    freq_shift: f32,
    max_period: f32,
    scale: f32,
}
