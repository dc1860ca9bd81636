//! The SD1.5 model bundle ([`Sd15`]: text encoder, VAE encoder, UNet) and its loaders:
//! a diffusers folder, a single-file LDM checkpoint (through [`super::ldm`]), or
//! generated weights of a given architecture.
use super::clip::ClipTextEncoder;
use super::config::{ClipConfig, UNetConfig, VaeConfig};
use super::ldm::{self, LdmOptions};
use super::unet::UNet;
use super::vae::VaeEncoder;
use super::{Result, SdError};
use crate::weights::{VarBuilder, WeightFiles};
use dstyle_engine::{DType, Device};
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
    /// The activation dtype of the VAE and the UNet: their weights' dtype (the `dtype`
    /// they were loaded with; CLIP is always f32).
    pub fn dtype(&self) -> DType {
        self.unet.dtype()
    }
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
    /// what shapes cannot tell (see [`ldm`]).
    pub fn load_single_file(device: &Device, path: &Path, dtype: DType) -> Result<Sd15> {
        Sd15::load_single_file_with(device, path, dtype, &LdmOptions::default())
    }

    /// [`Sd15::load_single_file`] with overrides for what the shapes cannot tell.
    pub fn load_single_file_with(device: &Device, path: &Path, dtype: DType, opts: &LdmOptions) -> Result<Sd15> {
        let m = ldm::load_single_file(device, path, dtype, opts)?;
        Ok(Sd15 { clip: m.clip, vae: m.vae, unet: m.unet })
    }

    /// Loads either layout: a folder as a diffusers model, a file as a single-file LDM
    /// checkpoint.
    pub fn load(device: &Device, path: &Path, dtype: DType) -> Result<Sd15> {
        Sd15::load_with(device, path, dtype, &LdmOptions::default())
    }

    /// [`Sd15::load`] with overrides for single files (ignored for diffusers folders,
    /// whose `config.json` files say everything).
    pub fn load_with(device: &Device, path: &Path, dtype: DType, opts: &LdmOptions) -> Result<Sd15> {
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
