//! Scenes and cameras: the Inria 3DGS PLY layout, `cameras.json`, COLMAP sparse models,
//! 3DGS output folders, and the procedural demo scene.
//!
//! Every reader returns a [`SceneError`] naming the file and the problem; none panics on
//! bad input (each case is tested in `tests/tests/scene.rs`).
pub mod cameras;
pub mod colmap;
pub mod demo;
pub mod ply;

pub use cameras::{read_cameras_json, select_cameras, write_cameras_json, Camera};
pub use ply::{read_ply, GaussianScene};

use std::path::{Path, PathBuf};

/// A problem with an input or output file.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The file's content is wrong.
    #[error("{}: {problem}", file.display())]
    Bad {
        /// The file.
        file: PathBuf,
        /// What is wrong, in words.
        problem: String,
    },
    /// A file could not be written (disk full, I/O error).
    #[error("{0}")]
    Write(crate::io::WriteError),
    /// The file could not be read.
    #[error("{}: {source}", file.display())]
    Io {
        /// The file.
        file: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

impl SceneError {
    pub(crate) fn bad(file: &Path, problem: impl Into<String>) -> SceneError {
        SceneError::Bad { file: file.to_path_buf(), problem: problem.into() }
    }
    pub(crate) fn io(file: &Path, source: std::io::Error) -> SceneError {
        SceneError::Io { file: file.to_path_buf(), source }
    }
}

/// Result of the scene readers.
pub type Result<T> = std::result::Result<T, SceneError>;

/// Reads a whole file, naming it on failure.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| SceneError::io(path, e))
}

pub use crate::io::write_atomic;

/// Where a scene argument points: the PLY, and the `cameras.json` next to it if it is a
/// 3DGS output folder.
#[derive(Debug, Clone)]
pub struct ScenePaths {
    /// The PLY file.
    pub ply: PathBuf,
    /// `cameras.json` of the output folder, when there is one.
    pub cameras: Option<PathBuf>,
}

/// Resolves a scene argument: a PLY file, or a 3DGS output folder
/// (`point_cloud/iteration_<N>/point_cloud.ply` with the highest N, plus `cameras.json`).
pub fn resolve_scene(path: &Path) -> Result<ScenePaths> {
    // A dstyle-vk output folder must be finished (its completion marker written last).
    let folder = if path.is_dir() { Some(path) } else { path.parent().filter(|p| !p.as_os_str().is_empty()) };
    if let Some(dir) = folder {
        use crate::io::run_folder::{status, Status, INCOMPLETE};
        match status(dir) {
            Status::Unfinished => {
                return Err(SceneError::bad(
                    dir,
                    format!("an unfinished dstyle-vk run ({INCOMPLETE} is there, no completion marker): resume it with `dstyle-vk run --resume {0} --out {0}` or run it again", dir.display()),
                ))
            }
            Status::Damaged(why) => return Err(SceneError::bad(dir, format!("a damaged dstyle-vk output folder: {why}"))),
            Status::NotARun | Status::Finished => {}
        }
    }
    if !path.is_dir() {
        if !path.exists() {
            return Err(SceneError::bad(path, "no such file or folder"));
        }
        return Ok(ScenePaths { ply: path.to_path_buf(), cameras: None });
    }
    let pc = path.join("point_cloud");
    let cams = path.join("cameras.json");
    let cameras = cams.is_file().then_some(cams);
    let direct = path.join("point_cloud.ply");
    if !pc.is_dir() {
        if direct.is_file() {
            return Ok(ScenePaths { ply: direct, cameras });
        }
        return Err(SceneError::bad(path, "not a 3DGS output folder: no point_cloud/ folder and no point_cloud.ply"));
    }
    let rd = std::fs::read_dir(&pc).map_err(|e| SceneError::io(&pc, e))?;
    let mut best: Option<(u64, PathBuf)> = None;
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(n) = name.strip_prefix("iteration_").and_then(|n| n.parse::<u64>().ok()) else { continue };
        let ply = e.path().join("point_cloud.ply");
        // A later iteration than the best so far (written out: `is_none_or` is newer than
        // the crate's minimum Rust).
        let later = match &best {
            Some((b, _)) => n > *b,
            None => true,
        };
        if ply.is_file() && later {
            best = Some((n, ply));
        }
    }
    match best {
        Some((_, ply)) => Ok(ScenePaths { ply, cameras }),
        None => Err(SceneError::bad(&pc, "no iteration_<N>/point_cloud.ply inside")),
    }
}

/// Loads cameras (here, above both readers, so neither imports the other) from a `cameras.json`, a COLMAP sparse model folder (`sparse/0` or a
/// folder holding `cameras.{bin,txt}` and `images.{bin,txt}`), or a dataset folder with
/// `sparse/0` inside.
pub fn load_cameras(path: &Path) -> Result<Vec<Camera>> {
    if path.is_dir() {
        for d in [path.to_path_buf(), path.join("sparse/0"), path.join("sparse")] {
            if d.join("cameras.bin").is_file() || d.join("cameras.txt").is_file() {
                return colmap::read_colmap(&d);
            }
        }
        if path.join("cameras.json").is_file() {
            return read_cameras_json(&path.join("cameras.json"));
        }
        return Err(SceneError::bad(path, "no cameras.json and no COLMAP model (cameras.bin/.txt) in this folder"));
    }
    if !path.exists() {
        return Err(SceneError::bad(path, "no such file"));
    }
    read_cameras_json(path)
}

impl From<crate::io::WriteError> for SceneError {
    fn from(e: crate::io::WriteError) -> SceneError {
        SceneError::Write(e)
    }
}
