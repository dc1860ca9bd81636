//! Memory-mapped safetensors files and the name index over a set of them.
use super::WeightError;
use memmap2::Mmap;
use safetensors::tensor::{Dtype, SafeTensors};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// One tensor's entry in a file's header.
#[derive(Debug, Clone)]
pub struct TensorMeta {
    /// Element type, as the file spells it (`F32`, `F16`, `BF16`, ...).
    pub dtype: Dtype,
    /// Shape.
    pub shape: Vec<usize>,
    /// Byte range within the file.
    pub range: (usize, usize),
}

/// A memory-mapped safetensors file whose header has been parsed and validated (the
/// `safetensors` crate checks that the offsets tile the data exactly and that the file
/// is not truncated).
#[derive(Debug)]
pub struct SafeFile {
    path: PathBuf,
    map: Mmap,
    tensors: HashMap<String, TensorMeta>,
}

impl SafeFile {
    /// Maps and validates `path`.
    pub fn open(path: &Path) -> Result<SafeFile, WeightError> {
        let io = |source| WeightError::Io { file: path.to_path_buf(), source };
        let f = std::fs::File::open(path).map_err(io)?;
        // SAFETY: the mapping is read-only; a file changed by another process while
        // mapped would only change the values read (weights are not modified in place by
        // anything we run), never memory safety of our own data structures, which are
        // built from a validated copy of the header.
        let map = unsafe { Mmap::map(&f) }.map_err(io)?;
        let (n, meta) = SafeTensors::read_metadata(&map).map_err(|e| WeightError::Invalid {
            file: path.to_path_buf(),
            reason: match e {
                safetensors::SafeTensorError::MetadataIncompleteBuffer => {
                    format!("the data is not as long as its header says (file of {} bytes: truncated?)", map.len())
                }
                other => other.to_string(),
            },
        })?;
        let base = 8 + n;
        let tensors = meta
            .tensors()
            .into_iter()
            .map(|(name, info)| {
                let (s, e) = info.data_offsets;
                (name, TensorMeta { dtype: info.dtype, shape: info.shape.clone(), range: (base + s, base + e) })
            })
            .collect();
        Ok(SafeFile { path: path.to_path_buf(), map, tensors })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
    /// Tensor names in this file.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(|s| s.as_str())
    }
    /// A tensor's header entry.
    pub fn meta(&self, name: &str) -> Option<&TensorMeta> {
        self.tensors.get(name)
    }
    /// A tensor's raw bytes (validated to lie inside the file).
    pub fn bytes(&self, meta: &TensorMeta) -> &[u8] {
        &self.map[meta.range.0..meta.range.1]
    }
}

/// A set of safetensors files searched together (a diffusers component folder may split
/// its weights over several files).
#[derive(Debug)]
pub struct WeightFiles {
    files: Vec<SafeFile>,
    index: HashMap<String, usize>,
}

impl WeightFiles {
    /// Opens the given files; a tensor name present in two of them is an error.
    pub fn open(paths: &[PathBuf]) -> Result<WeightFiles, WeightError> {
        let mut files = vec![];
        let mut index = HashMap::new();
        for p in paths {
            let f = SafeFile::open(p)?;
            for name in f.names() {
                if let Some(&prev) = index.get(name) {
                    let prev: usize = prev;
                    return Err(WeightError::Duplicate {
                        tensor: name.to_string(),
                        first: files.get(prev).map(|f: &SafeFile| f.path.clone()).unwrap_or_default(),
                        second: p.clone(),
                    });
                }
                index.insert(name.to_string(), files.len());
            }
            files.push(f);
        }
        Ok(WeightFiles { files, index })
    }

    /// Opens every `*.safetensors` file in `dir` (sorted by name).
    pub fn open_dir(dir: &Path) -> Result<WeightFiles, WeightError> {
        let rd = std::fs::read_dir(dir).map_err(|source| WeightError::Io { file: dir.to_path_buf(), source })?;
        let mut paths: Vec<PathBuf> =
            rd.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "safetensors")).collect();
        paths.sort();
        if paths.is_empty() {
            return Err(WeightError::NoFiles { dir: dir.to_path_buf() });
        }
        WeightFiles::open(&paths)
    }

    /// The file holding `name` and its entry.
    pub fn find(&self, name: &str) -> Option<(&SafeFile, &TensorMeta)> {
        let f = &self.files[*self.index.get(name)?];
        Some((f, f.meta(name)?))
    }

    /// Whether `name` is present.
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// All tensor names, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.index.keys().map(|s| s.as_str()).collect();
        v.sort();
        v
    }

    /// The files, comma separated (for messages).
    pub fn describe(&self) -> String {
        self.files.iter().map(|f| f.path.display().to_string()).collect::<Vec<_>>().join(", ")
    }
}
