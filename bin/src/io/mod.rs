//! File I/O shared by the library's writers and readers. [`write_atomic`] is the one
//! writer of every output and checkpoint file (temporary name, fsync, rename, so that a
//! reader never sees half a file); safetensors files of named f32 tensors (probe outputs,
//! traces, checkpoints) go through it.
pub mod run_folder;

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

/// A file could not be written: the disk is full, a permission or an I/O error. Nothing
/// was left under the file's name or a temporary one. The CLI exits 5 on it (retry
/// where there is room).
#[derive(Debug, thiserror::Error)]
#[error("cannot write {}: {reason}", path.display())]
pub struct WriteError {
    /// The file.
    pub path: PathBuf,
    /// What went wrong (the OS error).
    pub reason: String,
}

impl WriteError {
    /// An error writing `path`.
    pub fn new(path: &Path, reason: impl std::fmt::Display) -> WriteError {
        WriteError { path: path.to_path_buf(), reason: reason.to_string() }
    }
}

/// The temporary name `write_atomic` writes `path` under first: `.NAME.tmpPID` next to it.
pub fn temp_name(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp{}", std::process::id()))
}

/// Whether `name` is one of `write_atomic`'s temporary names (left behind only when a
/// process was killed while writing).
pub fn is_temp_name(name: &str) -> bool {
    name.starts_with('.') && name.rsplit_once(".tmp").is_some_and(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
}

/// The one writer of every output and checkpoint file: the bytes go to a temporary name
/// next to `path`, are flushed to the disk (`fsync`), renamed over `path`, and the folder
/// is flushed too. A reader (or a process after a crash or power loss) sees the old file
/// or the whole new one, never half of one. On failure the temporary file is removed and
/// the error names `path` and the OS error.
///
/// `DSTYLE_FAULT=write@K` (a test hook, see `dstyle_engine::fault`) makes the K-th call
/// of the process fail after writing half the bytes, as a full disk does;
/// `write-hang@K` stops it there for good (a test kills the process mid-write).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    use std::io::Write;
    let tmp = temp_name(path);
    use dstyle_engine::fault::{next_write_fault, FaultKind, FAULT_ENV};
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let injected = next_write_fault(&name);
    let res = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        if let Some((kind, what)) = injected {
            f.write_all(&bytes[..bytes.len() / 2])?;
            if kind == FaultKind::WriteHang {
                f.sync_all()?;
                eprintln!("{FAULT_ENV}={what}: {} stops half written", tmp.display());
                loop {
                    std::thread::sleep(std::time::Duration::from_secs(3600));
                }
            }
            return Err(std::io::Error::other(format!("No space left on device (injected: {FAULT_ENV}={what})")));
        }
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        return Err(WriteError::new(path, e));
    }
    // The rename itself reaches the disk when the folder is flushed. Some file systems
    // cannot fsync a folder; the file is complete either way.
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// FNV-1a, 64-bit: the checksum of checkpoints (detects torn or bit-flipped files; not a
/// cryptographic hash).
pub fn fnv1a64(chunks: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for c in chunks {
        for &b in *c {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

/// A named f32 tensor: name, shape, row-major values.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// Writes f32 tensors (and optional string metadata) to a safetensors file through
/// [`write_atomic`].
pub fn write_safetensors_with(path: &Path, tensors: &[NamedTensor], metadata: Option<HashMap<String, String>>) -> Result<(), WriteError> {
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(n, s, v)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), bytemuck::cast_slice(v))
                .map_err(|e| WriteError::new(path, format!("tensor '{n}': {e}")))?;
            Ok((n.clone(), view))
        })
        .collect::<Result<_, WriteError>>()?;
    let bytes = safetensors::serialize(views, metadata).map_err(|e| WriteError::new(path, e))?;
    write_atomic(path, &bytes)
}

/// Writes f32 tensors to a safetensors file through [`write_atomic`].
pub fn write_safetensors(path: &Path, tensors: &[NamedTensor]) -> Result<(), WriteError> {
    write_safetensors_with(path, tensors, None)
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
pub fn create_dir(dir: &Path) -> Result<(), WriteError> {
    std::fs::create_dir_all(dir).map_err(|e| WriteError::new(dir, format!("cannot create the folder: {e}")))
}
