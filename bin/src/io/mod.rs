//! File I/O shared by the library's writers and readers: safetensors files of named f32
//! tensors (probe outputs, traces, checkpoints), written to a temporary name and renamed
//! so that a reader never sees half a file.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// A file could not be read or written.
#[derive(Debug, thiserror::Error)]
#[error("{}: {reason}", path.display())]
pub struct IoError {
    /// The file.
    pub path: PathBuf,
    /// What went wrong.
    pub reason: String,
}

impl IoError {
    /// An error about `path`.
    pub fn new(path: &Path, reason: impl std::fmt::Display) -> IoError {
        IoError { path: path.to_path_buf(), reason: reason.to_string() }
    }
}

/// A named f32 tensor: name, shape, row-major values.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// Writes f32 tensors to a safetensors file atomically (a temporary name next to it,
/// then renamed).
pub fn write_safetensors(path: &Path, tensors: &[NamedTensor]) -> Result<(), IoError> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> =
        tensors.iter().map(|(n, s, v)| (n.clone(), s.clone(), bytemuck::cast_slice(v).to_vec())).collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
        .iter()
        .map(|(n, s, b)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).map_err(|e| IoError::new(path, e))?;
            Ok((n.clone(), view))
        })
        .collect::<Result<_, IoError>>()?;
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    safetensors::serialize_to_file(views, None, &tmp).map_err(|e| IoError::new(&tmp, format!("cannot write: {e}")))?;
    std::fs::rename(&tmp, path).map_err(|e| IoError::new(path, format!("cannot rename {}: {e}", tmp.display())))
}

/// Reads the f32 tensors `names` of a safetensors file (values only, row-major). A
/// missing file, a corrupt file or a missing name is an error naming the file.
pub fn read_safetensors_f32(path: &Path, names: &[&str]) -> Result<HashMap<String, Vec<f32>>, IoError> {
    let bytes = std::fs::read(path).map_err(|e| IoError::new(path, format!("cannot read: {e}")))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| IoError::new(path, format!("corrupt safetensors file: {e}")))?;
    let mut out = HashMap::new();
    for &name in names {
        let t = st.tensor(name).map_err(|_| IoError::new(path, format!("has no tensor '{name}'")))?;
        if t.dtype() != safetensors::Dtype::F32 {
            return Err(IoError::new(path, format!("tensor '{name}' is {:?}, not F32", t.dtype())));
        }
        out.insert(name.to_string(), bytemuck::pod_collect_to_vec::<u8, f32>(t.data()));
    }
    Ok(out)
}

/// Creates a folder and its parents.
pub fn create_dir(dir: &Path) -> Result<(), IoError> {
    std::fs::create_dir_all(dir).map_err(|e| IoError::new(dir, format!("cannot create the folder: {e}")))
}
