//! Model configurations read from diffusers / transformers `config.json` files. Every
//! field has the SD1.5 value as its default, and any model of the SD1.5 family (other
//! widths, depths, head counts) is accepted.
use super::{Result, SdError};
use serde::Deserialize;
use std::path::Path;

fn read<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| SdError::Config { file: path.into(), reason: e.to_string() })?;
    serde_json::from_str(&text).map_err(|e| SdError::Config { file: path.into(), reason: format!("invalid JSON: {e}") })
}

/// `CLIPTextModel` configuration (`text_encoder/config.json`).
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct ClipConfig {
    /// Token vocabulary (49408).
    pub vocab_size: usize,
    /// Width (768).
    pub hidden_size: usize,
    /// MLP width (3072).
    pub intermediate_size: usize,
    /// Attention heads (12).
    pub num_attention_heads: usize,
    /// Layers (12).
    pub num_hidden_layers: usize,
    /// Positions (77).
    pub max_position_embeddings: usize,
    /// LayerNorm epsilon (1e-5).
    pub layer_norm_eps: f32,
    /// Activation (`quick_gelu`; `gelu` is accepted too).
    pub hidden_act: String,
}

impl Default for ClipConfig {
    fn default() -> Self {
        ClipConfig {
            vocab_size: 49408,
            hidden_size: 768,
            intermediate_size: 3072,
            num_attention_heads: 12,
            num_hidden_layers: 12,
            max_position_embeddings: 77,
            layer_norm_eps: 1e-5,
            hidden_act: "quick_gelu".into(),
        }
    }
}

impl ClipConfig {
    /// Reads and checks a `config.json`.
    pub fn from_file(path: &Path) -> Result<ClipConfig> {
        let c: ClipConfig = read(path)?;
        let bad = |reason: String| SdError::Config { file: path.into(), reason };
        if c.hidden_size == 0 || c.num_attention_heads == 0 || c.hidden_size % c.num_attention_heads != 0 {
            return Err(bad(format!("hidden_size {} is not a multiple of num_attention_heads {}", c.hidden_size, c.num_attention_heads)));
        }
        if c.max_position_embeddings < 77 {
            return Err(bad(format!("max_position_embeddings {} < 77 (SD prompts are 77 tokens)", c.max_position_embeddings)));
        }
        if c.vocab_size <= 49407 {
            return Err(bad(format!("vocab_size {} does not contain the CLIP start/end tokens 49406/49407", c.vocab_size)));
        }
        if !matches!(c.hidden_act.as_str(), "quick_gelu" | "gelu") {
            return Err(bad(format!("hidden_act '{}' is not supported (quick_gelu, gelu)", c.hidden_act)));
        }
        Ok(c)
    }
}

/// `AutoencoderKL` configuration (`vae/config.json`); only the encoder is used.
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct VaeConfig {
    /// Image channels (3).
    pub in_channels: usize,
    /// Latent channels (4).
    pub latent_channels: usize,
    /// Channels per down block (128, 256, 512, 512).
    pub block_out_channels: Vec<usize>,
    /// Resnets per block (2).
    pub layers_per_block: usize,
    /// GroupNorm groups (32).
    pub norm_num_groups: usize,
    /// Latent scale (0.18215).
    pub scaling_factor: f32,
    /// The mid block has its attention (true).
    pub mid_block_add_attention: bool,
    /// A `quant_conv` follows the encoder (true).
    pub use_quant_conv: bool,
    /// Block kinds (all `DownEncoderBlock2D`).
    pub down_block_types: Vec<String>,
}

impl Default for VaeConfig {
    fn default() -> Self {
        VaeConfig {
            in_channels: 3,
            latent_channels: 4,
            block_out_channels: vec![128, 256, 512, 512],
            layers_per_block: 2,
            norm_num_groups: 32,
            scaling_factor: 0.18215,
            mid_block_add_attention: true,
            use_quant_conv: true,
            down_block_types: vec!["DownEncoderBlock2D".into(); 4],
        }
    }
}

impl VaeConfig {
    /// Reads and checks a `config.json`.
    pub fn from_file(path: &Path) -> Result<VaeConfig> {
        let c: VaeConfig = read(path)?;
        let bad = |reason: String| SdError::Config { file: path.into(), reason };
        if c.block_out_channels.is_empty() || c.block_out_channels.iter().any(|&ch| ch == 0 || ch % c.norm_num_groups.max(1) != 0) {
            return Err(bad(format!(
                "block_out_channels {:?} must be non-empty multiples of norm_num_groups {}",
                c.block_out_channels, c.norm_num_groups
            )));
        }
        if c.down_block_types.len() != c.block_out_channels.len() || c.down_block_types.iter().any(|t| t != "DownEncoderBlock2D") {
            return Err(bad(format!(
                "down_block_types {:?}: one DownEncoderBlock2D per entry of block_out_channels expected",
                c.down_block_types
            )));
        }
        if c.layers_per_block == 0 || c.in_channels == 0 || c.latent_channels == 0 {
            return Err(bad("layers_per_block, in_channels and latent_channels must be positive".into()));
        }
        Ok(c)
    }

    /// The image-to-latent downscale factor (8 for SD1.5).
    pub fn downscale(&self) -> usize {
        1 << (self.block_out_channels.len() - 1)
    }
}
