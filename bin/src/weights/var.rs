//! The path cursor: `vb.pp("down_blocks").pp(0).get("conv.weight", &[320, 4, 3, 3])`.
use super::{TensorMeta, WeightError, WeightFiles};
use dstyle_engine::{DType, Device, Tensor};
use safetensors::tensor::Dtype;
use std::sync::Arc;

/// The name a file gives a tensor the model asks for by its diffusers name (see [`Rename`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Renamed {
    /// The tensor's name in the file.
    pub name: String,
    /// The file stores this `[out, in]` linear weight as a `[out, in, 1, 1]` 1×1-conv
    /// weight (same bytes): accept that shape too.
    pub conv1x1_as_linear: bool,
}

/// A renaming view: the model code always asks for diffusers names; a checkpoint in
/// another layout (the single-file LDM layout, `crate::sd::ldm`) answers through this.
pub trait Rename: std::fmt::Debug + Send + Sync {
    /// The file's name for the diffusers name `name` (a full dotted path).
    fn rename(&self, name: &str) -> Renamed;
}

/// A position in the weight tree: a prefix of dotted diffusers module names, the files,
/// the device and the dtype tensors are uploaded as. Cheap to clone.
#[derive(Debug, Clone)]
pub struct VarBuilder<'a> {
    files: &'a WeightFiles,
    /// `Some(seed)`: every tensor is generated (see [`VarBuilder::random`]).
    random: Option<u64>,
    /// `Some`: the file uses other names than diffusers ([`VarBuilder::renamed`]).
    rename: Option<Arc<dyn Rename>>,
    device: Device,
    dtype: DType,
    prefix: Arc<str>,
}

impl<'a> VarBuilder<'a> {
    /// The device it uploads to.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The root of `files`, uploading as `dtype` (F32, or F16 storage).
    pub fn new(files: &'a WeightFiles, device: &Device, dtype: DType) -> VarBuilder<'a> {
        VarBuilder { files, random: None, rename: None, device: device.clone(), dtype, prefix: "".into() }
    }

    /// The root of `files` whose tensors are named differently from diffusers: every
    /// lookup goes through `rename` (paths, `contains`, errors), so the model code is the
    /// same for every layout. Errors name the file's tensor and the diffusers name.
    pub fn renamed(files: &'a WeightFiles, device: &Device, dtype: DType, rename: Arc<dyn Rename>) -> VarBuilder<'a> {
        VarBuilder { files, random: None, rename: Some(rename), device: device.clone(), dtype, prefix: "".into() }
    }

    /// The file's name of the full diffusers path `full`.
    fn file_name(&self, full: &str) -> Renamed {
        match &self.rename {
            Some(r) => r.rename(full),
            None => Renamed { name: full.to_string(), conv1x1_as_linear: false },
        }
    }

    /// `" (diffusers name '...')"` when renamed, else empty (for messages).
    fn alias(&self, full: &str, file_name: &str) -> String {
        if full == file_name {
            String::new()
        } else {
            format!(" (the model's diffusers name '{full}')")
        }
    }

    /// A builder that generates every tensor it is asked for, deterministically from
    /// `seed` and the tensor's full name: the SD1.5 architectures with random weights
    /// (tests, benchmarks, the demo without downloaded weights). Weights of rank ≥ 2 are
    /// uniform with variance 1/fan_in, norm scales 1 ± 0.1, biases and embeddings ±0.02.
    /// `contains` answers false, so optional tensors (a `to_q.bias`) are absent, as in SD1.5.
    pub fn random(device: &Device, dtype: DType, seed: u64) -> VarBuilder<'static> {
        static EMPTY: std::sync::OnceLock<WeightFiles> = std::sync::OnceLock::new();
        let files = EMPTY.get_or_init(|| WeightFiles::open(&[]).expect("an empty weight set"));
        VarBuilder { files, random: Some(seed), rename: None, device: device.clone(), dtype, prefix: "".into() }
    }

    fn generate(&self, full: &str, shape: &[usize], seed: u64) -> Vec<f32> {
        // FNV-1a of the name, mixed with the seed, drives a SplitMix64 stream.
        let mut h = 0xcbf2_9ce4_8422_2325u64 ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        for b in full.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
        let mut state = h;
        let mut next = move || {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        };
        let n: usize = shape.iter().product();
        let leaf = full.rsplit('.').next().unwrap_or("");
        let is_norm = full.contains("norm");
        if leaf == "bias" || full.contains("embedding") {
            (0..n).map(|_| 0.02 * next()).collect()
        } else if shape.len() == 1 && is_norm {
            (0..n).map(|_| 1.0 + 0.1 * next()).collect()
        } else {
            let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
            let a = (3.0 / fan_in as f32).sqrt();
            (0..n).map(|_| a * next()).collect()
        }
    }

    /// The child `name` (a module name or a list index).
    pub fn pp(&self, name: impl std::fmt::Display) -> VarBuilder<'a> {
        let prefix = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        VarBuilder { prefix: prefix.into(), ..self.clone() }
    }

    /// The dotted path of `name` below this position.
    pub fn path(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// The dtype tensors are uploaded as.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Whether `name` exists below this position (for legacy names handled at the leaf,
    /// e.g. `to_q` vs `query`).
    pub fn contains(&self, name: &str) -> bool {
        self.random.is_none() && self.files.contains(&self.file_name(&self.path(name)).name)
    }

    fn lookup(&self, name: &str, shape: &[usize]) -> Result<(String, &'a super::SafeFile, &'a TensorMeta), WeightError> {
        let model = self.path(name);
        let renamed = self.file_name(&model);
        let full = renamed.name;
        let alias = self.alias(&model, &full);
        let Some((file, meta)) = self.files.find(&full) else {
            return Err(WeightError::Missing { hint: format!("{alias}{}", self.hint(&full)), files: self.files.describe(), tensor: full });
        };
        let conv_ok = renamed.conv1x1_as_linear
            && shape.len() == 2
            && meta.shape.len() == 4
            && meta.shape[..2] == *shape
            && meta.shape[2..] == [1, 1];
        if meta.shape != shape && !conv_ok {
            return Err(WeightError::Shape {
                tensor: full,
                alias,
                file: file.path().to_path_buf(),
                expected: shape.to_vec(),
                got: meta.shape.clone(),
            });
        }
        if !matches!(meta.dtype, Dtype::F32 | Dtype::F16 | Dtype::BF16) {
            return Err(WeightError::DType { tensor: full, file: file.path().to_path_buf(), dtype: format!("{:?}", meta.dtype) });
        }
        Ok((full, file, meta))
    }

    /// Names under the longest module prefix of `full` that has any, to help with typos
    /// and legacy layouts.
    fn hint(&self, full: &str) -> String {
        let names = self.files.names();
        let mut parent = full;
        while let Some((p, _)) = parent.rsplit_once('.') {
            parent = p;
            let dotted = format!("{p}.");
            let near: Vec<&str> = names.iter().copied().filter(|n| n.starts_with(&dotted)).take(4).collect();
            if !near.is_empty() {
                return format!(" (present under '{parent}': {})", near.join(", "));
            }
        }
        String::new()
    }

    /// The tensor `name` as f32 values on the host, shape-checked.
    pub fn get_host(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, WeightError> {
        if let Some(seed) = self.random {
            return Ok(self.generate(&self.path(name), shape, seed));
        }
        let (_, file, meta) = self.lookup(name, shape)?;
        Ok(to_f32(meta.dtype, file.bytes(meta)))
    }

    /// The tensor `name`, shape-checked, uploaded to the device in this builder's dtype
    /// and named by its full path.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor, WeightError> {
        if let Some(seed) = self.random {
            let full = self.path(name);
            let derr = |source| WeightError::Device { tensor: full.clone(), file: "(generated)".into(), source: Box::new(source) };
            let t = Tensor::new(&self.device, &full, shape, self.dtype).map_err(derr)?;
            t.upload_f32(&self.device, &self.generate(&full, shape, seed)).map_err(derr)?;
            return Ok(t);
        }
        let (full, file, meta) = self.lookup(name, shape)?;
        let derr = |source| WeightError::Device { tensor: full.clone(), file: file.path().to_path_buf(), source: Box::new(source) };
        let t = Tensor::new(&self.device, &full, shape, self.dtype).map_err(derr)?;
        let raw = file.bytes(meta);
        match (meta.dtype, self.dtype) {
            // Same representation: upload the mapped bytes directly.
            (Dtype::F32, DType::F32) | (Dtype::F16, DType::F16) => t.upload_bytes(&self.device, raw),
            _ => t.upload_f32(&self.device, &to_f32(meta.dtype, raw)),
        }
        .map_err(derr)?;
        Ok(t)
    }
}

/// Little-endian F32 / F16 / BF16 bytes to f32 (exact: every F16 and BF16 value is an f32).
fn to_f32(dtype: Dtype, raw: &[u8]) -> Vec<f32> {
    match dtype {
        Dtype::F32 => raw.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
        Dtype::F16 => raw.chunks_exact(2).map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()).collect(),
        Dtype::BF16 => raw.chunks_exact(2).map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32()).collect(),
        _ => vec![],
    }
}
