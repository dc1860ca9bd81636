//! Single-file LDM checkpoints (the original CompVis / A1111 layout: one `*.safetensors`
//! with `model.diffusion_model.*` (UNet), `first_stage_model.*` (VAE) and
//! `cond_stage_model.transformer.*` (CLIP text encoder)).
//!
//! The model code asks for diffusers names only. [`LdmTable`] is the ONE table from
//! diffusers module paths to LDM module paths (with the per-module leaf renames, e.g. a
//! UNet resnet's `norm1` is `in_layers.0`); [`LdmTable::view`] turns it into a
//! [`Rename`] for [`VarBuilder::renamed`], so the same `load` functions read both
//! layouts. The VAE mid-block attention stores `q`, `k`, `v`, `proj_out` as 1×1 convs
//! (`[c, c, 1, 1]`) where diffusers has linear `[c, c]` weights: the same bytes, accepted
//! as such.
//!
//! The configurations are inferred from the tensor shapes ([`infer_configs`]):
//! block_out_channels, layers_per_block, in/latent channels, cross-attention dim, linear
//! vs conv projections, transformer depth, which blocks have attention, the CLIP width,
//! depth, MLP width, vocabulary and positions, the VAE channels and whether it has a mid
//! attention and a `quant_conv`. What shapes cannot tell takes the SD1.5 value unless
//! [`LdmOptions`] overrides it:
//! - UNet attention heads: 8 in every block (SD1.5);
//! - CLIP heads: width / 64 (the CLIP family's 64-wide heads: 12 at SD1.5's 768);
//! - GroupNorm groups 32, norm epsilons, timestep embedding (`flip_sin_to_cos`, shift 0),
//!   CLIP `quick_gelu` and LayerNorm eps 1e-5, VAE `scaling_factor` 0.18215.
use super::clip::ClipTextEncoder;
use super::config::{ClipConfig, PerBlock, UNetConfig, VaeConfig};
use super::unet::UNet;
use super::vae::VaeEncoder;
use super::{Result, SdError};
use crate::weights::{Rename, Renamed, VarBuilder, WeightFiles};
use dstyle_engine::{DType, Device};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Key prefix of the UNet in an LDM checkpoint.
pub const UNET_PREFIX: &str = "model.diffusion_model.";
/// Key prefix of the VAE.
pub const VAE_PREFIX: &str = "first_stage_model.";
/// Key prefix of the CLIP text encoder (followed by `text_model.` in most files).
pub const CLIP_PREFIX: &str = "cond_stage_model.transformer.";

/// Which of the three models a name belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Component {
    /// `UNet2DConditionModel`.
    Unet,
    /// `AutoencoderKL` (encoder half).
    Vae,
    /// `CLIPTextModel`.
    Clip,
}

/// How the names inside a mapped module differ (the first dotted segment after it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Leaves {
    /// Identical below the module.
    Same,
    /// UNet `ResnetBlock2D` ↔ LDM `ResBlock`.
    UnetResnet,
    /// VAE `ResnetBlock2D` ↔ LDM `ResnetBlock`.
    VaeResnet,
    /// VAE mid-block `Attention` ↔ LDM `AttnBlock` (1×1-conv projections).
    VaeAttention,
}

impl Leaves {
    /// (diffusers segment, LDM segment, 1×1 conv stored for a linear weight).
    fn table(self) -> &'static [(&'static str, &'static str, bool)] {
        match self {
            Leaves::Same => &[],
            Leaves::UnetResnet => &[
                ("norm1", "in_layers.0", false),
                ("conv1", "in_layers.2", false),
                ("time_emb_proj", "emb_layers.1", false),
                ("norm2", "out_layers.0", false),
                ("conv2", "out_layers.3", false),
                ("conv_shortcut", "skip_connection", false),
            ],
            Leaves::VaeResnet => &[("conv_shortcut", "nin_shortcut", false)],
            Leaves::VaeAttention => &[
                ("group_norm", "norm", false),
                ("to_q", "q", true),
                ("to_k", "k", true),
                ("to_v", "v", true),
                ("to_out.0", "proj_out", true),
            ],
        }
    }
}

/// The diffusers → LDM mapping for one model layout: module paths (per component) to
/// LDM module paths, with the leaf renames of each module kind.
#[derive(Debug, Clone)]
pub struct LdmTable {
    modules: HashMap<(Component, String), (String, Leaves)>,
}

impl LdmTable {
    /// The table for these (inferred) configurations. `clip_root` is the LDM prefix of
    /// diffusers' `text_model` (`cond_stage_model.transformer.text_model` or, in files
    /// that omit it, `cond_stage_model.transformer`).
    pub fn new(unet: &UNetConfig, vae: &VaeConfig, clip_root: &str) -> LdmTable {
        let mut m = HashMap::new();
        let mut add = |c: Component, d: String, l: String, k: Leaves| {
            m.insert((c, d), (l, k));
        };
        use Component::*;
        let u = |s: String| format!("{UNET_PREFIX}{s}");
        // UNet.
        let n = unet.block_out_channels.len();
        let lpb = unet.layers_per_block;
        add(Unet, "time_embedding.linear_1".into(), u("time_embed.0".into()), Leaves::Same);
        add(Unet, "time_embedding.linear_2".into(), u("time_embed.2".into()), Leaves::Same);
        add(Unet, "conv_in".into(), u("input_blocks.0.0".into()), Leaves::Same);
        for i in 0..n {
            for j in 0..lpb {
                let k = 1 + i * (lpb + 1) + j;
                add(Unet, format!("down_blocks.{i}.resnets.{j}"), u(format!("input_blocks.{k}.0")), Leaves::UnetResnet);
                add(Unet, format!("down_blocks.{i}.attentions.{j}"), u(format!("input_blocks.{k}.1")), Leaves::Same);
            }
            if i + 1 < n {
                let k = 1 + i * (lpb + 1) + lpb;
                add(Unet, format!("down_blocks.{i}.downsamplers.0.conv"), u(format!("input_blocks.{k}.0.op")), Leaves::Same);
            }
        }
        add(Unet, "mid_block.resnets.0".into(), u("middle_block.0".into()), Leaves::UnetResnet);
        add(Unet, "mid_block.attentions.0".into(), u("middle_block.1".into()), Leaves::Same);
        add(Unet, "mid_block.resnets.1".into(), u("middle_block.2".into()), Leaves::UnetResnet);
        for i in 0..n {
            let cross = unet.up_block_types.get(i).is_some_and(|t| t == "CrossAttnUpBlock2D");
            for j in 0..=lpb {
                let k = i * (lpb + 1) + j;
                add(Unet, format!("up_blocks.{i}.resnets.{j}"), u(format!("output_blocks.{k}.0")), Leaves::UnetResnet);
                add(Unet, format!("up_blocks.{i}.attentions.{j}"), u(format!("output_blocks.{k}.1")), Leaves::Same);
            }
            if i + 1 < n {
                let k = i * (lpb + 1) + lpb;
                let slot = if cross { 2 } else { 1 };
                add(Unet, format!("up_blocks.{i}.upsamplers.0.conv"), u(format!("output_blocks.{k}.{slot}.conv")), Leaves::Same);
            }
        }
        add(Unet, "conv_norm_out".into(), u("out.0".into()), Leaves::Same);
        add(Unet, "conv_out".into(), u("out.2".into()), Leaves::Same);
        // VAE encoder.
        let v = |s: &str| format!("{VAE_PREFIX}{s}");
        for name in ["encoder.conv_in", "encoder.conv_out", "quant_conv"] {
            add(Vae, name.into(), v(name), Leaves::Same);
        }
        add(Vae, "encoder.conv_norm_out".into(), v("encoder.norm_out"), Leaves::Same);
        for i in 0..vae.block_out_channels.len() {
            for j in 0..vae.layers_per_block {
                add(Vae, format!("encoder.down_blocks.{i}.resnets.{j}"), v(&format!("encoder.down.{i}.block.{j}")), Leaves::VaeResnet);
            }
            add(Vae, format!("encoder.down_blocks.{i}.downsamplers.0.conv"), v(&format!("encoder.down.{i}.downsample.conv")), Leaves::Same);
        }
        add(Vae, "encoder.mid_block.resnets.0".into(), v("encoder.mid.block_1"), Leaves::VaeResnet);
        add(Vae, "encoder.mid_block.attentions.0".into(), v("encoder.mid.attn_1"), Leaves::VaeAttention);
        add(Vae, "encoder.mid_block.resnets.1".into(), v("encoder.mid.block_2"), Leaves::VaeResnet);
        // CLIP: one prefix.
        add(Clip, "text_model".into(), clip_root.to_string(), Leaves::Same);
        LdmTable { modules: m }
    }

    /// The LDM name of the diffusers tensor `name` of `component`. Names outside the
    /// table keep their diffusers name under the component's prefix (and are reported
    /// missing under that name).
    pub fn ldm_name(&self, component: Component, name: &str) -> Renamed {
        let mut module = name;
        while let Some((parent, _)) = module.rsplit_once('.') {
            module = parent;
            if let Some((ldm, leaves)) = self.modules.get(&(component, module.to_string())) {
                let rest = &name[module.len() + 1..];
                for &(d, l, conv) in leaves.table() {
                    if let Some(tail) = rest.strip_prefix(d).and_then(|t| t.strip_prefix('.')) {
                        return Renamed { name: format!("{ldm}.{l}.{tail}"), conv1x1_as_linear: conv && tail == "weight" };
                    }
                }
                return Renamed { name: format!("{ldm}.{rest}"), conv1x1_as_linear: false };
            }
        }
        let prefix = match component {
            Component::Unet => UNET_PREFIX,
            Component::Vae => VAE_PREFIX,
            Component::Clip => CLIP_PREFIX,
        };
        Renamed { name: format!("{prefix}{name}"), conv1x1_as_linear: false }
    }

    /// The renaming view of one component, for [`VarBuilder::renamed`].
    pub fn view(self: &Arc<Self>, component: Component) -> Arc<dyn Rename> {
        Arc::new(View { table: self.clone(), component })
    }
}

#[derive(Debug)]
struct View {
    table: Arc<LdmTable>,
    component: Component,
}

impl Rename for View {
    fn rename(&self, name: &str) -> Renamed {
        self.table.ldm_name(self.component, name)
    }
}

/// What the tensor shapes cannot tell; `None` takes the SD1.5 value (module docs).
#[derive(Debug, Clone, Default)]
pub struct LdmOptions {
    /// UNet attention heads in every block (SD1.5: 8).
    pub unet_heads: Option<usize>,
    /// CLIP attention heads (default width / 64).
    pub clip_heads: Option<usize>,
    /// VAE latent scaling factor (SD1.5: 0.18215).
    pub vae_scaling_factor: Option<f32>,
}

/// The three configurations of an LDM checkpoint and the LDM prefix of CLIP's `text_model`.
#[derive(Debug, Clone)]
pub struct LdmConfigs {
    /// Text encoder.
    pub clip: ClipConfig,
    /// VAE.
    pub vae: VaeConfig,
    /// UNet.
    pub unet: UNetConfig,
    /// `cond_stage_model.transformer.text_model` or `cond_stage_model.transformer`.
    pub clip_root: String,
}

/// Which key families a set of names has, for the layout check.
fn families<'n>(names: impl Iterator<Item = &'n str>) -> [bool; 3] {
    let mut f = [false; 3];
    for n in names {
        f[0] |= n.starts_with(UNET_PREFIX);
        f[1] |= n.starts_with(VAE_PREFIX);
        f[2] |= n.starts_with(CLIP_PREFIX);
    }
    f
}

/// Checks that `files` (opened from `path`) is an LDM checkpoint with all three key
/// families; otherwise an "unknown layout" / "incomplete" error naming the file.
pub fn check_layout(files: &WeightFiles, path: &Path) -> Result<()> {
    let names = files.names();
    let [u, v, c] = families(names.iter().copied());
    let bad = |reason: String| SdError::Config { file: path.to_path_buf(), reason };
    if !u && !v && !c {
        let sample: Vec<&str> = names.iter().copied().take(3).collect();
        let diffusers = names.iter().any(|n| n.starts_with("down_blocks.") || n.starts_with("encoder.") || n.starts_with("text_model."));
        return Err(bad(format!(
            "unknown layout: a single-file checkpoint has LDM keys ({UNET_PREFIX}*, {VAE_PREFIX}*, {CLIP_PREFIX}*), this file has none \
             ({} tensors, e.g. {:?}){}",
            names.len(),
            sample,
            if diffusers {
                "; it looks like one component of a diffusers model: pass the diffusers folder (unet/, vae/, text_encoder/) instead"
            } else {
                ""
            }
        )));
    }
    let missing: Vec<&str> = [
        (u, "the UNet (model.diffusion_model.*)"),
        (v, "the VAE (first_stage_model.*)"),
        (c, "the text encoder (cond_stage_model.transformer.*)"),
    ]
    .iter()
    .filter(|(has, _)| !has)
    .map(|(_, what)| *what)
    .collect();
    if !missing.is_empty() {
        return Err(bad(format!("incomplete LDM checkpoint: no tensors of {}", missing.join(", "))));
    }
    Ok(())
}

/// Shape lookups for inference, with errors naming the tensor and file.
struct Shapes<'a> {
    files: &'a WeightFiles,
    path: &'a Path,
}

impl Shapes<'_> {
    fn get(&self, name: &str) -> Option<&[usize]> {
        self.files.find(name).map(|(_, m)| m.shape.as_slice())
    }
    fn need(&self, name: &str, rank: usize) -> Result<&[usize]> {
        match self.get(name) {
            Some(s) if s.len() == rank => Ok(s),
            Some(s) => Err(self.bad(format!("tensor '{name}' has shape {s:?}, expected rank {rank} (cannot infer the configuration)"))),
            None => Err(self.bad(format!("tensor '{name}' is missing (needed to infer the configuration)"))),
        }
    }
    fn has(&self, name: &str) -> bool {
        self.files.contains(name)
    }
    /// The largest `i` + 1 such that `format(i)` is present, counting from 0.
    fn count(&self, f: impl Fn(usize) -> String) -> usize {
        (0..).take_while(|&i| self.has(&f(i))).count()
    }
    fn bad(&self, reason: String) -> SdError {
        SdError::Config { file: self.path.to_path_buf(), reason }
    }
}

/// Infers the UNet, VAE and CLIP configurations of an LDM checkpoint from its shapes
/// (module docs for what is inferred and what defaults).
pub fn infer_configs(files: &WeightFiles, path: &Path, opts: &LdmOptions) -> Result<LdmConfigs> {
    check_layout(files, path)?;
    let s = Shapes { files, path };
    let (clip, clip_root) = infer_clip(&s, opts)?;
    Ok(LdmConfigs { unet: infer_unet(&s, opts)?, vae: infer_vae(&s, opts)?, clip, clip_root })
}

fn infer_unet(s: &Shapes<'_>, opts: &LdmOptions) -> Result<UNetConfig> {
    let p = UNET_PREFIX;
    let conv_in = s.need(&format!("{p}input_blocks.0.0.weight"), 4)?;
    let (c0, in_channels) = (conv_in[0], conv_in[1]);
    // Input blocks after conv_in: resnets (with an optional transformer) and downsamplers.
    let block_at =
        |k: usize| s.has(&format!("{p}input_blocks.{k}.0.in_layers.0.weight")) || s.has(&format!("{p}input_blocks.{k}.0.op.weight"));
    let blocks = (1..).take_while(|&k| block_at(k)).count();
    let downs: Vec<usize> = (1..=blocks).filter(|k| s.has(&format!("{p}input_blocks.{k}.0.op.weight"))).collect();
    let levels = downs.len() + 1;
    let lpb = downs.first().map(|&k| k - 1).unwrap_or(blocks);
    if lpb == 0 || blocks != levels * lpb + downs.len() || downs.iter().enumerate().any(|(i, &k)| k != (i + 1) * (lpb + 1)) {
        return Err(s.bad(format!(
            "cannot infer the UNet layout: {blocks} input blocks with downsamplers at {downs:?} do not form levels of equal depth"
        )));
    }
    let mut block_out_channels = vec![];
    let mut down_block_types = vec![];
    for i in 0..levels {
        let k = 1 + i * (lpb + 1);
        block_out_channels.push(s.need(&format!("{p}input_blocks.{k}.0.in_layers.2.weight"), 4)?[0]);
        let cross = s.has(&format!("{p}input_blocks.{k}.1.proj_in.weight"));
        down_block_types.push(if cross { "CrossAttnDownBlock2D" } else { "DownBlock2D" }.to_string());
    }
    let up_block_types = (0..levels)
        .map(|i| {
            let cross = s.has(&format!("{p}output_blocks.{}.1.proj_in.weight", i * (lpb + 1)));
            if cross { "CrossAttnUpBlock2D" } else { "UpBlock2D" }.to_string()
        })
        .collect();
    let mid = format!("{p}middle_block.1");
    let proj_in = s.get(&format!("{mid}.proj_in.weight")).map(|v| v.len());
    let depth = s.count(|k| format!("{mid}.transformer_blocks.{k}.attn2.to_k.weight"));
    let cross_attention_dim = s.need(&format!("{mid}.transformer_blocks.0.attn2.to_k.weight"), 2)?[1];
    if s.get(&format!("{p}time_embed.0.weight")).is_some_and(|t| t.len() != 2 || t[1] != c0) {
        return Err(s.bad(format!("tensor '{p}time_embed.0.weight' does not take the {c0} channels of conv_in")));
    }
    let heads = opts.unet_heads.unwrap_or(8);
    let c = UNetConfig {
        in_channels,
        block_out_channels,
        layers_per_block: lpb,
        cross_attention_dim,
        attention_head_dim: PerBlock::One(heads),
        num_attention_heads: None,
        down_block_types,
        up_block_types,
        use_linear_projection: proj_in == Some(2),
        transformer_layers_per_block: depth.max(1),
        ..UNetConfig::default()
    };
    for (i, &ch) in c.block_out_channels.iter().enumerate() {
        if ch % heads != 0 || ch % c.norm_num_groups != 0 {
            return Err(s.bad(format!(
                "UNet level {i}: {ch} channels do not split into {heads} heads and {} groups (set the head count with LdmOptions::unet_heads, --unet-heads on the command line)",
                c.norm_num_groups
            )));
        }
    }
    Ok(c)
}

fn infer_vae(s: &Shapes<'_>, opts: &LdmOptions) -> Result<VaeConfig> {
    let e = format!("{VAE_PREFIX}encoder");
    let conv_in = s.need(&format!("{e}.conv_in.weight"), 4)?;
    let levels = s.count(|i| format!("{e}.down.{i}.block.0.conv1.weight"));
    let lpb = s.count(|j| format!("{e}.down.0.block.{j}.conv1.weight"));
    if levels == 0 || lpb == 0 {
        return Err(s.bad(format!("tensor '{e}.down.0.block.0.conv1.weight' is missing (needed to infer the VAE configuration)")));
    }
    let block_out_channels =
        (0..levels).map(|i| Ok(s.need(&format!("{e}.down.{i}.block.0.conv1.weight"), 4)?[0])).collect::<Result<Vec<_>>>()?;
    let conv_out = s.need(&format!("{e}.conv_out.weight"), 4)?;
    let c = VaeConfig {
        in_channels: conv_in[1],
        latent_channels: conv_out[0] / 2,
        block_out_channels,
        layers_per_block: lpb,
        scaling_factor: opts.vae_scaling_factor.unwrap_or(0.18215),
        mid_block_add_attention: s.has(&format!("{e}.mid.attn_1.q.weight")),
        use_quant_conv: s.has(&format!("{VAE_PREFIX}quant_conv.weight")),
        down_block_types: vec!["DownEncoderBlock2D".into(); levels],
        ..VaeConfig::default()
    };
    if conv_out[0] % 2 != 0 {
        return Err(s.bad(format!("tensor '{e}.conv_out.weight' has {} output channels: mean and log-variance expected", conv_out[0])));
    }
    Ok(c)
}

fn infer_clip(s: &Shapes<'_>, opts: &LdmOptions) -> Result<(ClipConfig, String)> {
    let with = format!("{CLIP_PREFIX}text_model");
    let root =
        if s.has(&format!("{with}.embeddings.token_embedding.weight")) { with } else { CLIP_PREFIX.trim_end_matches('.').to_string() };
    let tok = s.need(&format!("{root}.embeddings.token_embedding.weight"), 2)?;
    let pos = s.need(&format!("{root}.embeddings.position_embedding.weight"), 2)?;
    let hidden = tok[1];
    let layers = s.count(|i| format!("{root}.encoder.layers.{i}.mlp.fc1.weight"));
    let fc1 = s.need(&format!("{root}.encoder.layers.0.mlp.fc1.weight"), 2)?;
    let heads = match opts.clip_heads {
        Some(h) => h,
        None if hidden >= 64 && hidden % 64 == 0 => hidden / 64,
        None => {
            return Err(s.bad(format!(
                "cannot infer the text encoder's head count: width {hidden} is not a multiple of 64 (set it with LdmOptions::clip_heads, --clip-heads on the command line)"
            )))
        }
    };
    if heads == 0 || hidden % heads != 0 {
        return Err(s.bad(format!("text encoder width {hidden} does not split into {heads} heads")));
    }
    let c = ClipConfig {
        vocab_size: tok[0],
        hidden_size: hidden,
        intermediate_size: fc1[0],
        num_attention_heads: heads,
        num_hidden_layers: layers,
        max_position_embeddings: pos[0],
        ..ClipConfig::default()
    };
    Ok((c, root))
}

/// The three models of a single-file checkpoint and the configurations inferred for
/// them ([`crate::sd::Sd15`] bundles the models).
#[derive(Debug)]
pub struct LdmModels {
    /// Text encoder.
    pub clip: ClipTextEncoder,
    /// VAE encoder.
    pub vae: VaeEncoder,
    /// UNet.
    pub unet: UNet,
    /// What was inferred from the tensor shapes.
    pub configs: LdmConfigs,
}

/// Loads a single-file LDM checkpoint: checks the layout, infers the configurations,
/// and loads the three models through the [`LdmTable`] views.
pub fn load_single_file(device: &Device, path: &Path, dtype: DType, opts: &LdmOptions) -> Result<LdmModels> {
    if !path.is_file() {
        return Err(SdError::Config {
            file: path.to_path_buf(),
            reason: "not a file (a single-file checkpoint is one *.safetensors)".into(),
        });
    }
    let files = WeightFiles::open(&[PathBuf::from(path)])?;
    let cfg = infer_configs(&files, path, opts)?;
    let table = Arc::new(LdmTable::new(&cfg.unet, &cfg.vae, &cfg.clip_root));
    let vb = |c: Component, dt: DType| VarBuilder::renamed(&files, device, dt, table.view(c));
    Ok(LdmModels {
        clip: ClipTextEncoder::load(&vb(Component::Clip, DType::F32), cfg.clip.clone())?,
        vae: VaeEncoder::load(&vb(Component::Vae, dtype), cfg.vae.clone())?,
        unet: UNet::load(&vb(Component::Unet, dtype), cfg.unet.clone())?,
        configs: cfg,
    })
}
