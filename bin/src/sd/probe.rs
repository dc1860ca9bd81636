//! The single-view Attention-Aware Loss probe (issue 5): one graph that encodes the
//! rendered, content and style images, runs the UNet on each, builds the style and
//! content targets, the loss of SPEC.md §4 with an all-ones mask, and its gradient back
//! to the rendered image.
use super::clip::{empty_prompt_tokens, ClipTextEncoder};
use super::config::{ClipConfig, UNetConfig, VaeConfig};
use super::layers::Net;
use super::unet::UNet;
use super::vae::VaeEncoder;
use super::{Result, SdError};
use crate::weights::{VarBuilder, WeightFiles};
use dstyle_engine::{DType, Device, Graph, Tensor};
use dstyle_kernels::attention::{Attention, AttentionIo, Keys};
use dstyle_kernels::core;
use dstyle_kernels::loss::{AttentionLoss, LayerInputs};
use dstyle_kernels::tape::{Grads, Tape};
use std::path::Path;

/// The three frozen models of SD1.5.
#[derive(Debug)]
pub struct Sd15 {
    /// Text encoder.
    pub clip: ClipTextEncoder,
    /// VAE encoder.
    pub vae: VaeEncoder,
    /// UNet.
    pub unet: UNet,
}

impl Sd15 {
    /// Loads a diffusers folder (`text_encoder/`, `vae/`, `unet/`, each with
    /// `config.json` and `*.safetensors`), uploading weights as `dtype`.
    pub fn load_diffusers(device: &Device, dir: &Path, dtype: DType) -> Result<Sd15> {
        let sub = |name: &str| -> Result<(std::path::PathBuf, WeightFiles)> {
            let d = dir.join(name);
            if !d.is_dir() {
                return Err(SdError::Config {
                    file: d,
                    reason: format!("missing: a diffusers model folder has {name}/ with config.json and *.safetensors"),
                });
            }
            Ok((d.join("config.json"), WeightFiles::open_dir(&d)?))
        };
        let (cc, cf) = sub("text_encoder")?;
        let (vc, vf) = sub("vae")?;
        let (uc, uf) = sub("unet")?;
        Ok(Sd15 {
            clip: ClipTextEncoder::load(&VarBuilder::new(&cf, device, DType::F32), ClipConfig::from_file(&cc)?)?,
            vae: VaeEncoder::load(&VarBuilder::new(&vf, device, dtype), VaeConfig::from_file(&vc)?)?,
            unet: UNet::load(&VarBuilder::new(&uf, device, dtype), UNetConfig::from_file(&uc)?)?,
        })
    }
}

impl Sd15 {
    /// Loads a single-file LDM checkpoint (`model.diffusion_model.*`,
    /// `first_stage_model.*`, `cond_stage_model.transformer.*`; fp32, fp16 or bf16),
    /// with the configurations inferred from its tensor shapes and the SD1.5 values for
    /// what shapes cannot tell (see [`super::ldm`]).
    pub fn load_single_file(device: &Device, path: &Path, dtype: DType) -> Result<Sd15> {
        Sd15::load_single_file_with(device, path, dtype, &super::ldm::LdmOptions::default())
    }

    /// [`Sd15::load_single_file`] with overrides for what the shapes cannot tell.
    pub fn load_single_file_with(device: &Device, path: &Path, dtype: DType, opts: &super::ldm::LdmOptions) -> Result<Sd15> {
        Ok(super::ldm::load_single_file(device, path, dtype, opts)?.0)
    }

    /// Loads either layout: a folder as a diffusers model, a file as a single-file LDM
    /// checkpoint.
    pub fn load(device: &Device, path: &Path, dtype: DType) -> Result<Sd15> {
        Sd15::load_with(device, path, dtype, &super::ldm::LdmOptions::default())
    }

    /// [`Sd15::load`] with overrides for single files (ignored for diffusers folders,
    /// whose `config.json` files say everything).
    pub fn load_with(device: &Device, path: &Path, dtype: DType, opts: &super::ldm::LdmOptions) -> Result<Sd15> {
        if path.is_dir() {
            Sd15::load_diffusers(device, path, dtype)
        } else if path.is_file() {
            Sd15::load_single_file_with(device, path, dtype, opts)
        } else {
            Err(SdError::Config {
                file: path.to_path_buf(),
                reason: "no such file or folder (expected a diffusers folder or a single-file *.safetensors checkpoint)".into(),
            })
        }
    }
}

impl Sd15 {
    /// The given architectures with generated weights ([`VarBuilder::random`]): the
    /// full-size SD1.5 layout with `Default` configs, or small models of its layout.
    pub fn random(device: &Device, dtype: DType, seed: u64, clip: ClipConfig, vae: VaeConfig, unet: UNetConfig) -> Result<Sd15> {
        Ok(Sd15 {
            clip: ClipTextEncoder::load(&VarBuilder::random(device, DType::F32, seed), clip)?,
            vae: VaeEncoder::load(&VarBuilder::random(device, dtype, seed.wrapping_add(1)), vae)?,
            unet: UNet::load(&VarBuilder::random(device, dtype, seed.wrapping_add(2)), unet)?,
        })
    }
}

/// What the probe writes: persistent tensors the host reads after a replay.
#[derive(Debug)]
pub struct ProbeOutputs {
    /// `[1]` total loss, and the per-layer terms.
    pub loss: AttentionLoss,
    /// The used layers' taps of the rendered branch, `[1, heads, tokens, head_dim]`.
    pub taps: Vec<(usize, Tensor)>,
    /// `[4, h, w]` clamped latent of the rendered image.
    pub latent: Tensor,
    /// `[3, S, S]` dL/d(rendered image).
    pub grad_image: Tensor,
}

/// Adds the whole probe to `g`. Images are `[3, S, S]` in [0, 1]; `layers` are tap
/// indices in execution order.
pub fn build_probe(
    g: &mut Graph,
    sd: &Sd15,
    render: &Tensor,
    content: &Tensor,
    style: &Tensor,
    layers: &[usize],
    content_weight: f32,
) -> Result<ProbeOutputs> {
    let dev = g.device().clone();
    let s = render.shape().to_vec();
    let img = |t: &Tensor| t.reshape(&[1, s[0], s[1], s[2]]);
    let n_taps = sd.unet.tap_count();
    if let Some(&bad) = layers.iter().find(|&&l| l >= n_taps) {
        return Err(SdError::Config {
            file: "--layers".into(),
            reason: format!("layer {bad} does not exist: the UNet has {n_taps} self-attention layers (0..{n_taps})"),
        });
    }
    let ids = Tensor::new(&dev, "text_encoder.ids", &[77], DType::U32)?;
    ids.upload_u32(&dev, &empty_prompt_tokens())?;
    let timestep = Tensor::new(&dev, "unet.timestep", &[1], DType::F32)?;
    timestep.upload_f32(&dev, &[1.0])?;
    let mut tape = Tape::new();
    let text = sd.clip.forward(g, "text_encoder", &ids, None)?;

    // Detached branches: style keys/values and content targets.
    let style_taps = {
        let mut net = Net { g, tape: &mut tape, dtype: DType::F32, differentiate: false };
        let z = sd.vae.forward(&mut net, "style.vae", &img(style)?)?;
        sd.unet.forward(&mut net, "style.unet", &z, &timestep, &text)?
    };
    let content_taps = {
        let mut net = Net { g, tape: &mut tape, dtype: DType::F32, differentiate: false };
        let z = sd.vae.forward(&mut net, "content.vae", &img(content)?)?;
        sd.unet.forward(&mut net, "content.unet", &z, &timestep, &text)?
    };
    // The optimised branch.
    let render4 = img(render)?;
    let (latent, taps) = {
        let mut net = Net { g, tape: &mut tape, dtype: DType::F32, differentiate: true };
        let z = sd.vae.forward(&mut net, "render.vae", &render4)?;
        let z = net.clamp("render.latent.clamp", &z, -4.0, 4.0)?;
        let taps = sd.unet.forward(&mut net, "render.unet", &z, &timestep, &text)?;
        (z, taps)
    };
    let latent_out = Tensor::new(&dev, "probe.latent", &latent.shape()[1..], DType::F32)?;
    core::copy(g, "probe.latent.copy", &latent, &latent_out)?;

    let mut loss = AttentionLoss::new(g, "loss", layers.len(), content_weight)?;
    loss.begin(g, "loss")?;
    let mut inputs = vec![];
    let mut tap_out = vec![];
    for (li, &l) in layers.iter().enumerate() {
        let t = &taps[l];
        let st = style_taps[l].k.clone();
        let sv = style_taps[l].v.clone();
        // A^s = softmax(Q_N K_sᵀ/√d) V_s: the rendered queries on the style's keys (detached).
        let [b, h, nq, d] = [t.q.shape()[0], t.q.shape()[1], t.q.shape()[2], t.q.shape()[3]];
        let att = Attention::new(b, h, nq, st.shape()[2], d);
        let target = Tensor::transient(&dev, &format!("loss.{l}.style_target"), t.q.shape(), DType::F32);
        let lse = Tensor::transient(&dev, &format!("loss.{l}.style_target.lse"), &att.row_shape(), DType::F32);
        let io = AttentionIo { q: &t.q, k: &st, v: &sv, keys: Keys::Plain { bias: None }, o: &target, lse: &lse };
        att.forward(g, &format!("loss.{l}.style_target"), &io)?;
        let mask = Tensor::transient(&dev, &format!("loss.{l}.mask"), &[b, nq], DType::F32);
        core::fill(g, &format!("loss.{l}.mask"), &mask, 1.0)?;
        let x = LayerInputs { taps: &t.out, style: &target, content: &content_taps[l].out, mask: &mask };
        loss.forward(g, &format!("loss.{l}"), li, x)?;
        let keep = Tensor::new(&dev, &format!("probe.tap.{l}"), t.out.shape(), DType::F32)?;
        core::copy(g, &format!("probe.tap.{l}.copy"), &t.out, &keep)?;
        tap_out.push((l, keep));
        inputs.push((target, mask));
    }
    // Backward: the loss seeds dL/dA_N of each used tap, the tape does the rest.
    let mut grads = Grads::new();
    for (li, &l) in layers.iter().enumerate() {
        let t = &taps[l];
        let (target, mask) = &inputs[li];
        let d_tap = Tensor::transient(&dev, &format!("loss.{l}.d_tap"), t.out.shape(), DType::F32);
        let x = LayerInputs { taps: &t.out, style: target, content: &content_taps[l].out, mask };
        loss.backward(g, &format!("loss.{l}"), li, x, &d_tap, 1.0)?;
        grads.seed(&t.out, d_tap);
    }
    tape.backward(g, &mut grads)?;
    let grad_image = Tensor::new(&dev, "probe.grad_image", &s, DType::F32)?;
    match grads.get(&render4) {
        Some(gi) => core::copy(g, "probe.grad_image.copy", &gi, &grad_image)?,
        None => core::fill(g, "probe.grad_image.zero", &grad_image, 0.0)?,
    }
    Ok(ProbeOutputs { loss, taps: tap_out, latent: latent_out, grad_image })
}
