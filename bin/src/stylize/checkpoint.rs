//! Saving a run and resuming it. A checkpoint is a folder `DIR/checkpoint/` with
//! `state.safetensors` (the SH `sh`, Adam's `adam.m` / `adam.v`, `iteration` and the
//! loss `history`, all f32) and `run.json` (`{"inputs": …, "config": StyleConfig}`,
//! where `inputs` is whatever the caller describes its inputs with). Gradients are
//! summed deterministically, so a resumed run ends bit-identical to an uninterrupted
//! one.
//!
//! ```no_run
//! # use dstyle_vk::stylize::{checkpoint, Stylizer};
//! # fn f(st: &Stylizer, resumed: &Stylizer, out: &std::path::Path) -> dstyle_vk::sd::Result<()> {
//! checkpoint::save(out, st, &"my scene")?;
//! // Later, after building a Stylizer with the saved configuration:
//! let ck: checkpoint::Checkpoint<String> = checkpoint::load(out)?;
//! resumed.restore(&ck.state)?;
//! # Ok(()) }
//! ```
use super::config::StyleConfig;
use super::Stylizer;
use crate::io::{create_dir, read_safetensors_f32, write_safetensors, IoError};
use crate::sd::{Result, SdError};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The optimisation state of a run (host copies).
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    /// SH coefficients `[n, K, 3]`.
    pub sh: Vec<f32>,
    /// Adam first moments.
    pub adam_m: Vec<f32>,
    /// Adam second moments.
    pub adam_v: Vec<f32>,
    /// Iterations done.
    pub iteration: u32,
    /// The loss history (rows of [`super::history_columns`] values).
    pub history: Vec<f32>,
}

/// A loaded checkpoint.
#[derive(Debug, Clone)]
pub struct Checkpoint<I> {
    /// The caller's description of its inputs, as saved.
    pub inputs: I,
    /// The run's configuration.
    pub config: StyleConfig,
    /// The state to [`Stylizer::restore`].
    pub state: State,
}

#[derive(Serialize)]
struct MetaOut<'a, I> {
    inputs: &'a I,
    config: &'a StyleConfig,
}

#[derive(serde::Deserialize)]
struct MetaIn<I> {
    inputs: I,
    config: StyleConfig,
}

/// The checkpoint folder of an output folder.
pub fn folder(dir: &Path) -> PathBuf {
    dir.join("checkpoint")
}

impl Stylizer {
    /// Downloads the optimisation state (waits for nothing: call between iterations).
    pub fn state(&self) -> Result<State> {
        let dev = self.device();
        Ok(State {
            sh: self.scene.sh.download_f32(dev)?,
            adam_m: self.adam_m.download_f32(dev)?,
            adam_v: self.adam_v.download_f32(dev)?,
            iteration: self.step.download_u32(dev)?[0],
            history: self.history_raw()?,
        })
    }

    /// Restores SH, Adam moments, the iteration counter and the history (resume).
    pub fn restore(&self, state: &State) -> Result<()> {
        let dev = self.device();
        self.scene.sh.upload_f32(dev, &state.sh)?;
        self.adam_m.upload_f32(dev, &state.adam_m)?;
        self.adam_v.upload_f32(dev, &state.adam_v)?;
        self.step.upload_u32(dev, &[state.iteration])?;
        let mut h = self.history.read_mapped_f32()?;
        let n = state.history.len().min(h.len());
        h[..n].copy_from_slice(&state.history[..n]);
        self.history.upload_f32(dev, &h)?;
        Ok(())
    }
}

/// Writes the checkpoint of `st` into `dir/checkpoint/` (each file atomically).
pub fn save<I: Serialize>(dir: &Path, st: &Stylizer, inputs: &I) -> Result<()> {
    let ck = folder(dir);
    create_dir(&ck)?;
    let s = st.state()?;
    let tensors = vec![
        ("sh".to_string(), st.scene.sh.shape().to_vec(), s.sh),
        ("adam.m".into(), st.adam_m.shape().to_vec(), s.adam_m),
        ("adam.v".into(), st.adam_v.shape().to_vec(), s.adam_v),
        // f32 holds every iteration count below 2^24 exactly.
        ("iteration".into(), vec![1], vec![s.iteration as f32]),
        ("history".into(), st.history.shape().to_vec(), s.history),
    ];
    write_safetensors(&ck.join("state.safetensors"), &tensors)?;
    let path = ck.join("run.json");
    let json = serde_json::to_string_pretty(&MetaOut { inputs, config: &st.config }).map_err(|e| IoError::new(&path, e))?;
    crate::scene::write_atomic(&path, json.as_bytes()).map_err(|e| IoError::new(&path, e))?;
    Ok(())
}

/// Reads the checkpoint in `dir/checkpoint/`. A missing or foreign checkpoint is an
/// error naming the file.
pub fn load<I: DeserializeOwned>(dir: &Path) -> Result<Checkpoint<I>> {
    let ck = folder(dir);
    let bad = |file: &Path, reason: String| SdError::Config { file: file.to_path_buf(), reason };
    let cfg = ck.join("run.json");
    let text = std::fs::read_to_string(&cfg).map_err(|e| bad(&cfg, format!("cannot read the checkpoint: {e}")))?;
    let meta: MetaIn<I> = serde_json::from_str(&text).map_err(|e| bad(&cfg, format!("not a dstyle-vk checkpoint: {e}")))?;
    let path = ck.join("state.safetensors");
    let mut t = read_safetensors_f32(&path, &["sh", "adam.m", "adam.v", "iteration", "history"])
        .map_err(|e| bad(&path, format!("cannot read the checkpoint: {}", e.reason)))?;
    let mut take = |name: &str| t.remove(name).unwrap_or_default();
    let iteration = take("iteration").first().copied().ok_or_else(|| bad(&path, "checkpoint has an empty 'iteration'".into()))?;
    let state =
        State { sh: take("sh"), adam_m: take("adam.m"), adam_v: take("adam.v"), iteration: iteration as u32, history: take("history") };
    Ok(Checkpoint { inputs: meta.inputs, config: meta.config, state })
}
