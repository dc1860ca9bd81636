//! Inputs for the PyTorch/diffusers peer of the iteration (`bench/peers/iteration.py`):
//! diffusers `config.json` files of the same architecture (random weights there too: only
//! time is compared), `meta.json`, and `inputs.safetensors` with the renders, SH and
//! correspondences of the last timed iteration. The layout is the one
//! `bench/benches/iteration.rs` writes for the CPU comparison.
use crate::io::write_safetensors;
use crate::sd::config::{ClipConfig, UNetConfig, VaeConfig};
use crate::sd::{Result, SdError};
use crate::stylize::Stylizer;
use dstyle_engine::Device;
use serde_json::json;
use std::path::Path;

fn write(path: &Path, v: &serde_json::Value) -> Result<()> {
    let io = |e: std::io::Error| SdError::Config { file: path.to_path_buf(), reason: format!("writing the peer's inputs: {e}") };
    std::fs::create_dir_all(path.parent().unwrap_or(Path::new("."))).map_err(io)?;
    Ok(crate::io::write_atomic(path, serde_json::to_string_pretty(v).unwrap_or_default().as_bytes())?)
}

/// diffusers / transformers configurations of the model.
fn configs(clip: &ClipConfig, vae: &VaeConfig, unet: &UNetConfig) -> [(&'static str, serde_json::Value); 3] {
    let heads: Vec<usize> = unet.block_out_channels.iter().enumerate().map(|(i, &c)| unet.heads(i, c)).collect();
    [
        (
            "unet",
            json!({
                "_class_name": "UNet2DConditionModel",
                "in_channels": unet.in_channels, "out_channels": unet.in_channels,
                "block_out_channels": unet.block_out_channels, "layers_per_block": unet.layers_per_block,
                "cross_attention_dim": unet.cross_attention_dim,
                // SD1.x naming: attention_head_dim is the number of heads.
                "attention_head_dim": heads,
                "down_block_types": unet.down_block_types, "up_block_types": unet.up_block_types,
                "mid_block_type": unet.mid_block_type, "norm_num_groups": unet.norm_num_groups,
                "norm_eps": unet.norm_eps, "flip_sin_to_cos": unet.flip_sin_to_cos, "freq_shift": unet.freq_shift,
                "use_linear_projection": unet.use_linear_projection,
                "transformer_layers_per_block": unet.transformer_layers_per_block,
            }),
        ),
        (
            "vae",
            json!({
                "_class_name": "AutoencoderKL",
                "in_channels": vae.in_channels, "out_channels": vae.in_channels, "latent_channels": vae.latent_channels,
                "block_out_channels": vae.block_out_channels, "layers_per_block": vae.layers_per_block,
                "norm_num_groups": vae.norm_num_groups, "scaling_factor": vae.scaling_factor,
                "mid_block_add_attention": vae.mid_block_add_attention, "use_quant_conv": vae.use_quant_conv,
                "down_block_types": vae.down_block_types,
                "up_block_types": vec!["UpDecoderBlock2D"; vae.down_block_types.len()],
            }),
        ),
        (
            "text_encoder",
            json!({
                "architectures": ["CLIPTextModel"], "model_type": "clip_text_model",
                "vocab_size": clip.vocab_size, "hidden_size": clip.hidden_size,
                "intermediate_size": clip.intermediate_size, "num_attention_heads": clip.num_attention_heads,
                "num_hidden_layers": clip.num_hidden_layers, "max_position_embeddings": clip.max_position_embeddings,
                "layer_norm_eps": clip.layer_norm_eps, "hidden_act": clip.hidden_act,
                "bos_token_id": 49406, "eos_token_id": 49407,
            }),
        ),
    ]
}

/// Writes the peer's inputs for `st` (built with the geometry kept) into `dir`.
pub fn write_inputs(
    dev: &Device,
    st: &Stylizer,
    clip: &ClipConfig,
    vae: &VaeConfig,
    unet: &UNetConfig,
    sh_coeffs: usize,
    dir: &Path,
) -> Result<()> {
    for (sub, v) in configs(clip, vae, unet) {
        write(&dir.join(sub).join("config.json"), &v)?;
    }
    let mut t: Vec<(String, Vec<usize>, Vec<f32>)> = vec![
        ("render".into(), st.splat.image.shape().to_vec(), st.splat.image.download_f32(dev)?),
        ("sh".into(), st.scene.sh.shape().to_vec(), st.scene.sh.download_f32(dev)?),
    ];
    for c in st.probe.iter().flat_map(|p| &p.corr) {
        t.push((format!("grid.{}", c.res), c.grid.shape().to_vec(), c.grid.download_f32(dev)?));
        t.push((format!("visible.{}", c.res), c.visible.shape().to_vec(), c.visible.download_f32(dev)?));
        t.push((format!("mask_g.{}", c.res), c.mask.shape().to_vec(), c.mask.download_f32(dev)?));
    }
    write_safetensors(&dir.join("inputs.safetensors"), &t)?;
    let cfg = &st.config;
    let meta = json!({
        "size": cfg.size, "views": cfg.views, "layers": cfg.layers, "content_weight": cfg.content_weight,
        "lr_dc": cfg.lr_dc, "lr_rest": cfg.lr_rest, "sh_coeffs": sh_coeffs,
    });
    write(&dir.join("meta.json"), &meta)
}
