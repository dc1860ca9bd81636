//! The path cursor: `vb.pp("down_blocks").pp(0).get("conv.weight", &[320, 4, 3, 3])`.
use super::{TensorMeta, WeightError, WeightFiles};
use dstyle_engine::{DType, Device, Tensor};
use safetensors::tensor::Dtype;
use std::sync::Arc;

/// A position in the weight tree: a prefix of dotted diffusers module names, the files,
/// the device and the dtype tensors are uploaded as. Cheap to clone.
#[derive(Debug, Clone)]
pub struct VarBuilder<'a> {
    files: &'a WeightFiles,
    device: Device,
    dtype: DType,
    prefix: Arc<str>,
}

impl<'a> VarBuilder<'a> {
    /// The root of `files`, uploading as `dtype` (F32, or F16 storage).
    pub fn new(files: &'a WeightFiles, device: &Device, dtype: DType) -> VarBuilder<'a> {
        VarBuilder { files, device: device.clone(), dtype, prefix: "".into() }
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
        self.files.contains(&self.path(name))
    }

    fn lookup(&self, name: &str, shape: &[usize]) -> Result<(String, &'a super::SafeFile, &'a TensorMeta), WeightError> {
        let full = self.path(name);
        let Some((file, meta)) = self.files.find(&full) else {
            return Err(WeightError::Missing { hint: self.hint(&full), files: self.files.describe(), tensor: full });
        };
        if meta.shape != shape {
            return Err(WeightError::Shape {
                tensor: full,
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
        let (_, file, meta) = self.lookup(name, shape)?;
        Ok(to_f32(meta.dtype, file.bytes(meta)))
    }

    /// The tensor `name`, shape-checked, uploaded to the device in this builder's dtype
    /// and named by its full path.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor, WeightError> {
        let (full, file, meta) = self.lookup(name, shape)?;
        let derr = |source| WeightError::Device { tensor: full.clone(), file: file.path().to_path_buf(), source };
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
