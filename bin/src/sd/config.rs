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

/// Head counts: one number for every block, or one per block.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum PerBlock {
    /// The same for every block.
    One(usize),
    /// Per down block (the up blocks mirror them).
    Many(Vec<usize>),
}

/// `UNet2DConditionModel` configuration (`unet/config.json`), SD1.5 family.
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct UNetConfig {
    /// Latent channels in (4).
    pub in_channels: usize,
    /// Channels per level (320, 640, 1280, 1280).
    pub block_out_channels: Vec<usize>,
    /// Resnets per down block (2; up blocks have one more).
    pub layers_per_block: usize,
    /// Text embedding width (768).
    pub cross_attention_dim: usize,
    /// In SD1.x diffusers configs this is the number of heads (8), per block or for all.
    pub attention_head_dim: PerBlock,
    /// When set, the number of heads (newer configs).
    pub num_attention_heads: Option<PerBlock>,
    /// Down block kinds.
    pub down_block_types: Vec<String>,
    /// Up block kinds.
    pub up_block_types: Vec<String>,
    /// GroupNorm groups (32).
    pub norm_num_groups: usize,
    /// Resnet GroupNorm epsilon (1e-5).
    pub norm_eps: f32,
    /// Timestep embedding order (true).
    pub flip_sin_to_cos: bool,
    /// Timestep embedding frequency shift (0).
    pub freq_shift: f32,
    /// Linear instead of 1×1-conv transformer projections (false in SD1.5).
    pub use_linear_projection: bool,
    /// Transformer blocks per attention (1).
    pub transformer_layers_per_block: usize,
    /// Mid block kind.
    pub mid_block_type: String,
}

impl Default for UNetConfig {
    fn default() -> Self {
        UNetConfig {
            in_channels: 4,
            block_out_channels: vec![320, 640, 1280, 1280],
            layers_per_block: 2,
            cross_attention_dim: 768,
            attention_head_dim: PerBlock::One(8),
            num_attention_heads: None,
            down_block_types: ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"]
                .map(String::from)
                .to_vec(),
            up_block_types: ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"].map(String::from).to_vec(),
            norm_num_groups: 32,
            norm_eps: 1e-5,
            flip_sin_to_cos: true,
            freq_shift: 0.0,
            use_linear_projection: false,
            transformer_layers_per_block: 1,
            mid_block_type: "UNetMidBlock2DCrossAttn".into(),
        }
    }
}

impl UNetConfig {
    /// Reads and checks a `config.json`.
    pub fn from_file(path: &Path) -> Result<UNetConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| SdError::Config { file: path.into(), reason: e.to_string() })?;
        let mut v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| SdError::Config { file: path.into(), reason: format!("invalid JSON: {e}") })?;
        // `transformer_layers_per_block` may be a list in newer configs; SD1.5 uses one value.
        if let Some(t) = v.get("transformer_layers_per_block").and_then(|t| t.as_array()).and_then(|a| a.first().cloned()) {
            v["transformer_layers_per_block"] = t;
        }
        let c: UNetConfig =
            serde_json::from_value(v).map_err(|e| SdError::Config { file: path.into(), reason: format!("unexpected field value: {e}") })?;
        let bad = |reason: String| SdError::Config { file: path.into(), reason };
        let n = c.block_out_channels.len();
        if n == 0 || c.down_block_types.len() != n || c.up_block_types.len() != n {
            return Err(bad(format!(
                "{n} block_out_channels but {} down and {} up block types",
                c.down_block_types.len(),
                c.up_block_types.len()
            )));
        }
        for t in &c.down_block_types {
            if !matches!(t.as_str(), "CrossAttnDownBlock2D" | "DownBlock2D") {
                return Err(bad(format!("down block type '{t}' is not of the SD1.5 family")));
            }
        }
        for t in &c.up_block_types {
            if !matches!(t.as_str(), "CrossAttnUpBlock2D" | "UpBlock2D") {
                return Err(bad(format!("up block type '{t}' is not of the SD1.5 family")));
            }
        }
        if c.mid_block_type != "UNetMidBlock2DCrossAttn" {
            return Err(bad(format!("mid block type '{}' is not supported", c.mid_block_type)));
        }
        for (i, &ch) in c.block_out_channels.iter().enumerate() {
            let h = c.heads(i, ch);
            if ch % c.norm_num_groups.max(1) != 0 || h == 0 || ch % h != 0 {
                return Err(bad(format!("block {i}: {ch} channels do not split into {} groups and {h} heads", c.norm_num_groups)));
            }
        }
        Ok(c)
    }

    /// Heads of the attention at level `level` with `channels` channels.
    pub fn heads(&self, level: usize, _channels: usize) -> usize {
        let pick = |p: &PerBlock| match p {
            PerBlock::One(v) => *v,
            PerBlock::Many(v) => v.get(level).copied().unwrap_or(0),
        };
        // diffusers: `num_attention_heads = num_attention_heads or attention_head_dim`.
        self.num_attention_heads.as_ref().map(pick).unwrap_or_else(|| pick(&self.attention_head_dim))
    }
}
