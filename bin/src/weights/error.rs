//! Errors of weight loading. Each names the tensor (full dotted path) and the file.
use std::path::PathBuf;

/// Why a weight could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum WeightError {
    /// The file could not be opened or mapped.
    #[error("cannot read weights file {file}: {source}")]
    Io {
        /// The file.
        file: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not a valid safetensors file (bad header, truncated data, offsets out of range).
    #[error("{file} is not a valid safetensors file: {reason}")]
    Invalid {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A folder holds no `*.safetensors` file.
    #[error("no .safetensors file in {dir}")]
    NoFiles {
        /// The folder.
        dir: PathBuf,
    },
    /// The tensor is in none of the files.
    #[error("tensor '{tensor}' is missing from {files}{hint}")]
    Missing {
        /// Full tensor name.
        tensor: String,
        /// The files searched, comma separated.
        files: String,
        /// The model's diffusers name when the file uses another layout, then names close
        /// to it, if any.
        hint: String,
    },
    /// The tensor has another shape than the model expects.
    #[error("tensor '{tensor}'{alias} in {file} has shape {got:?}, the model expects {expected:?}")]
    Shape {
        /// Full tensor name.
        tensor: String,
        /// The model's diffusers name when the file uses another layout
        /// (`" (the model's diffusers name '...')"`), else empty.
        alias: String,
        /// The file it is in.
        file: PathBuf,
        /// Shape the model expects.
        expected: Vec<usize>,
        /// Shape in the file.
        got: Vec<usize>,
    },
    /// The tensor's dtype cannot be converted to floats.
    #[error("tensor '{tensor}' in {file} has dtype {dtype}, expected F32, F16 or BF16")]
    DType {
        /// Full tensor name.
        tensor: String,
        /// The file it is in.
        file: PathBuf,
        /// Its dtype, as the file spells it.
        dtype: String,
    },
    /// The same tensor name appears in two files.
    #[error("tensor '{tensor}' is in both {first} and {second}")]
    Duplicate {
        /// Full tensor name.
        tensor: String,
        /// One file.
        first: PathBuf,
        /// The other.
        second: PathBuf,
    },
    /// Allocating or uploading on the device failed.
    #[error("uploading tensor '{tensor}' from {file}: {source}")]
    Device {
        /// Full tensor name.
        tensor: String,
        /// The file it is in.
        file: PathBuf,
        /// The engine's error.
        source: Box<dstyle_engine::EngineError>,
    },
}
