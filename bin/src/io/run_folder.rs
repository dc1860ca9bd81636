//! An output folder that looks finished is finished. A run marks its folder unfinished
//! before it writes anything there (`run.incomplete`, after removing a stale completion
//! marker), writes its outputs, then writes the completion marker `run.json` last (with
//! the size and checksum of every output) and only then removes `run.incomplete`. Readers
//! of a scene folder (`eval`, `render`, `run --scene`) and `run --resume` check the
//! folder with [`status`]: a folder with `run.incomplete`, or whose `run.json` lists a
//! file that is missing or differs, is not taken as a finished run.
//!
//! A [`RunFolder`] dropped without [`RunFolder::finish`] (a run that failed cleanly:
//! a device fault, a full disk) removes the outputs it may have written, so no partial
//! output is left; it keeps `run.incomplete` only when a checkpoint inside the folder
//! lets the run be resumed.
use super::{fnv1a64, is_temp_name, write_atomic, WriteError};
use std::path::{Path, PathBuf};

/// The marker of a run in progress (or killed).
pub const INCOMPLETE: &str = "run.incomplete";
/// The completion marker, written last.
pub const COMPLETE: &str = "run.json";

/// What an output folder holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Status {
    /// Not a dstyle-vk run folder (neither marker).
    NotARun,
    /// A run started here and did not finish (`run.incomplete` is there).
    Unfinished,
    /// `run.json` is there and every output it lists is as recorded.
    Finished,
    /// `run.json` is there but does not match the folder (the reason).
    Damaged(String),
}

/// Checks an output folder (see the module docs).
pub fn status(dir: &Path) -> Status {
    if dir.join(INCOMPLETE).exists() {
        return Status::Unfinished;
    }
    let marker = dir.join(COMPLETE);
    let Ok(text) = std::fs::read_to_string(&marker) else { return Status::NotARun };
    let Ok(json) = serde_json::from_str::<serde_json::Value>(&text) else {
        return Status::Damaged(format!("{} does not parse", marker.display()));
    };
    // A run.json of another tool, or of a dstyle-vk without recorded outputs: not ours to judge.
    let Some(files) = json.get("output_files").and_then(|f| f.as_object()) else { return Status::NotARun };
    for (name, rec) in files {
        let path = dir.join(name);
        let Ok(bytes) = std::fs::read(&path) else {
            return Status::Damaged(format!("{name}, listed in {COMPLETE}, is missing"));
        };
        let want_len = rec.get("bytes").and_then(|b| b.as_u64());
        let want_sum = rec.get("fnv1a64").and_then(|s| s.as_str()).map(str::to_string);
        if want_len != Some(bytes.len() as u64) || want_sum != Some(format!("{:016x}", fnv1a64(&[&bytes]))) {
            return Status::Damaged(format!("{name} differs from what {COMPLETE} records (size or checksum)"));
        }
    }
    Status::Finished
}

/// A run's hold on its output folder (see the module docs).
#[derive(Debug)]
pub struct RunFolder {
    dir: PathBuf,
    outputs: Vec<String>,
    created: bool,
    finished: bool,
}

fn remove_stale_temps(dir: &Path) {
    let Ok(rd) = std::fs::read_dir(dir) else { return };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if e.file_type().is_ok_and(|t| t.is_dir()) {
            remove_stale_temps(&e.path());
        } else if is_temp_name(&name) {
            // A writer killed mid-write left it; a live one (another process) keeps its own.
            let pid = name.rsplit_once(".tmp").map(|(_, p)| p.to_string()).unwrap_or_default();
            let alive = pid == std::process::id().to_string() || Path::new("/proc").join(&pid).exists();
            if !alive {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

impl RunFolder {
    /// Starts a run in `dir` (created if needed): removes a stale completion marker and
    /// temporary files that killed writers left, and writes `run.incomplete`. `outputs`
    /// are the files and folders (relative) the run writes, removed again if it fails.
    pub fn begin(dir: &Path, outputs: &[&str]) -> Result<RunFolder, WriteError> {
        let created = !dir.exists();
        std::fs::create_dir_all(dir).map_err(|e| WriteError::new(dir, format!("cannot create the folder: {e}")))?;
        let marker = dir.join(COMPLETE);
        if marker.exists() {
            std::fs::remove_file(&marker)
                .map_err(|e| WriteError::new(&marker, format!("cannot remove the stale completion marker: {e}")))?;
        }
        remove_stale_temps(dir);
        let note = serde_json::json!({"pid": std::process::id(), "note": "a dstyle-vk run started here and has not finished; `dstyle-vk run --resume` continues it when a checkpoint exists"});
        write_atomic(&dir.join(INCOMPLETE), note.to_string().as_bytes())?;
        Ok(RunFolder { dir: dir.to_path_buf(), outputs: outputs.iter().map(|s| s.to_string()).collect(), created, finished: false })
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes the completion marker `run.json` (the caller's JSON object plus
    /// `output_files`: the size and checksum of every file under the outputs that
    /// exist), then
    /// removes `run.incomplete`.
    pub fn finish(mut self, mut run_json: serde_json::Value) -> Result<(), WriteError> {
        let marker = self.dir.join(COMPLETE);
        let mut files = serde_json::Map::new();
        let mut stack: Vec<PathBuf> = self.outputs.iter().filter(|o| *o != COMPLETE).map(PathBuf::from).collect();
        while let Some(rel) = stack.pop() {
            let path = self.dir.join(&rel);
            if !path.exists() {
                // An output this run does not make (renders off).
                continue;
            }
            if path.is_dir() {
                let rd = std::fs::read_dir(&path).map_err(|e| WriteError::new(&path, format!("cannot list: {e}")))?;
                stack.extend(rd.flatten().map(|e| rel.join(e.file_name())));
            } else {
                let bytes =
                    std::fs::read(&path).map_err(|e| WriteError::new(&marker, format!("cannot read back {}: {e}", path.display())))?;
                let key = rel.to_string_lossy().replace('\\', "/");
                files.insert(key, serde_json::json!({"bytes": bytes.len(), "fnv1a64": format!("{:016x}", fnv1a64(&[&bytes]))}));
            }
        }
        if let Some(o) = run_json.as_object_mut() {
            o.insert("output_files".into(), serde_json::Value::Object(files));
        }
        let text = serde_json::to_string_pretty(&run_json).map_err(|e| WriteError::new(&marker, e))?;
        write_atomic(&marker, text.as_bytes())?;
        let inc = self.dir.join(INCOMPLETE);
        std::fs::remove_file(&inc).map_err(|e| WriteError::new(&inc, format!("cannot remove: {e}")))?;
        self.finished = true;
        Ok(())
    }
}

impl Drop for RunFolder {
    fn drop(&mut self) {
        if self.finished {
            return;
        }
        for o in &self.outputs {
            let p = self.dir.join(o);
            if p.is_dir() {
                let _ = std::fs::remove_dir_all(&p);
            } else {
                let _ = std::fs::remove_file(&p);
            }
        }
        // renders/before and renders/after leave an empty renders/.
        for o in &self.outputs {
            if let Some(parent) = Path::new(o).parent().filter(|p| !p.as_os_str().is_empty()) {
                let _ = std::fs::remove_dir(self.dir.join(parent));
            }
        }
        let resumable = crate::stylize::checkpoint::folder(&self.dir).join("state.safetensors").is_file();
        if !resumable {
            let _ = std::fs::remove_file(self.dir.join(INCOMPLETE));
            if self.created {
                let _ = std::fs::remove_dir(&self.dir);
            }
        }
    }
}
