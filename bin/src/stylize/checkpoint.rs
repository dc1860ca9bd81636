//! Saving a run and resuming it. A checkpoint is ONE file, `state.safetensors`, in a
//! checkpoint folder (`DIR/checkpoint/` of an output folder, or a folder of its own): the
//! SH `sh`, Adam's `adam.m` / `adam.v`, `iteration` and the loss `history` (all f32), and
//! in the safetensors metadata the format, the caller's description of its `inputs`, the
//! `config` (a [`StyleConfig`]), a digest of the inputs the [`Stylizer`] was built from
//! (scene, cameras, style image, content photos) and a checksum of all of it. It is
//! written through [`crate::io::write_atomic`] (temporary name, fsync, rename), so a
//! crash leaves the previous checkpoint or the new one, never a torn one; a file that was
//! damaged afterwards fails its checksum. [`Stylizer::restore`] refuses a state built for
//! another configuration or other inputs. Gradients are summed deterministically, so a
//! resumed run ends bit-identical to an uninterrupted one.
//!
//! ```no_run
//! # use dstyle_vk::stylize::{checkpoint, Stylizer};
//! # fn f(st: &Stylizer, resumed: &Stylizer, out: &std::path::Path) -> dstyle_vk::sd::Result<()> {
//! checkpoint::save(out, st, &"my scene")?;
//! // Later, after building a Stylizer with the saved configuration and the same inputs:
//! let ck: checkpoint::Checkpoint<String> = checkpoint::load(out)?;
//! resumed.restore(&ck.state)?;
//! # Ok(()) }
//! ```
use super::config::StyleConfig;
use super::Stylizer;
use crate::io::{create_dir, fnv1a64, write_safetensors_with, WriteError};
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
    /// The configuration the state belongs to.
    pub config: StyleConfig,
    /// [`Stylizer::inputs_digest`] of the inputs it belongs to.
    pub inputs_digest: u64,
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

/// The format tag in a checkpoint's metadata.
const FORMAT: &str = "dstyle-vk checkpoint 2";
/// The tensors of a checkpoint, in checksum order.
const TENSORS: [&str; 5] = ["sh", "adam.m", "adam.v", "iteration", "history"];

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
            config: self.config.clone(),
            inputs_digest: self.inputs_digest,
        })
    }

    /// Restores SH, Adam moments, the iteration counter and the history (resume). A state
    /// of another configuration or other inputs, or of other sizes, is refused with an
    /// error saying what differs.
    pub fn restore(&self, state: &State) -> Result<()> {
        let refuse = |reason: String| SdError::Setting { field: "resume", reason };
        let (mine, theirs) = (serde_json::to_value(&self.config), serde_json::to_value(&state.config));
        if let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) = (&mine, &theirs) {
            let differ: Vec<String> = a
                .iter()
                .filter(|(k, v)| b.get(*k) != Some(*v))
                .map(|(k, v)| format!("{k} = {} here, {} in the checkpoint", v, b.get(k).cloned().unwrap_or_default()))
                .collect();
            if !differ.is_empty() {
                return Err(refuse(format!("the checkpoint belongs to another configuration: {}", differ.join("; "))));
            }
        }
        if state.inputs_digest != self.inputs_digest {
            return Err(refuse(format!(
                "the checkpoint belongs to other inputs (digest {:016x}, these are {:016x}): the scene, cameras, style image or content photos changed since it was written",
                state.inputs_digest, self.inputs_digest
            )));
        }
        let sizes = [
            ("sh", state.sh.len(), self.scene.sh.len()),
            ("adam.m", state.adam_m.len(), self.adam_m.len()),
            ("adam.v", state.adam_v.len(), self.adam_v.len()),
            ("history", state.history.len(), self.history.len()),
        ];
        if let Some((name, got, want)) = sizes.iter().find(|(_, g, w)| g != w) {
            return Err(refuse(format!("the checkpoint's '{name}' holds {got} values, this run's {want}")));
        }
        if state.iteration as usize > self.config.iters {
            return Err(refuse(format!("the checkpoint is at iteration {}, past the run's {}", state.iteration, self.config.iters)));
        }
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

/// The checksum over a checkpoint's metadata and tensors.
fn checksum(format: &str, inputs: &str, config: &str, digest: &str, tensors: &[(&str, &[usize], &[f32])]) -> u64 {
    let mut parts: Vec<Vec<u8>> = vec![format.into(), inputs.into(), config.into(), digest.into()];
    for (name, shape, values) in tensors {
        parts.push(name.as_bytes().to_vec());
        parts.push(shape.iter().flat_map(|d| (*d as u64).to_le_bytes()).collect());
        parts.push(bytemuck::cast_slice(values).to_vec());
    }
    let refs: Vec<&[u8]> = parts.iter().map(|p| p.as_slice()).collect();
    fnv1a64(&refs)
}

/// Writes the checkpoint of `st` into `dir/checkpoint/` ([`save_in`]).
pub fn save<I: Serialize>(dir: &Path, st: &Stylizer, inputs: &I) -> Result<()> {
    save_in(&folder(dir), st, inputs)
}

/// Writes the checkpoint of `st` into the checkpoint folder `ck`: one file, atomically
/// (the previous checkpoint stays until the new one is complete on the disk).
pub fn save_in<I: Serialize>(ck: &Path, st: &Stylizer, inputs: &I) -> Result<()> {
    create_dir(ck)?;
    let path = ck.join("state.safetensors");
    let s = st.state()?;
    let tensors = vec![
        ("sh".to_string(), st.scene.sh.shape().to_vec(), s.sh),
        ("adam.m".into(), st.adam_m.shape().to_vec(), s.adam_m),
        ("adam.v".into(), st.adam_v.shape().to_vec(), s.adam_v),
        // f32 holds every iteration count below 2^24 exactly.
        ("iteration".into(), vec![1], vec![s.iteration as f32]),
        ("history".into(), st.history.shape().to_vec(), s.history),
    ];
    let inputs = serde_json::to_string(inputs).map_err(|e| WriteError::new(&path, e))?;
    let config = serde_json::to_string(&st.config).map_err(|e| WriteError::new(&path, e))?;
    let digest = format!("{:016x}", s.inputs_digest);
    let views: Vec<(&str, &[usize], &[f32])> = tensors.iter().map(|(n, sh, v)| (n.as_str(), sh.as_slice(), v.as_slice())).collect();
    let sum = checksum(FORMAT, &inputs, &config, &digest, &views);
    let meta: std::collections::HashMap<String, String> = [
        ("format", FORMAT.to_string()),
        ("inputs", inputs),
        ("config", config),
        ("inputs_digest", digest),
        ("checksum", format!("{sum:016x}")),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    write_safetensors_with(&path, &tensors, Some(meta))?;
    Ok(())
}

/// The checkpoint file that `dir` names: `dir/state.safetensors` when `dir` is a
/// checkpoint folder, else `dir/checkpoint/state.safetensors` (an output folder).
pub fn file(dir: &Path) -> PathBuf {
    let own = dir.join("state.safetensors");
    if own.is_file() {
        own
    } else {
        folder(dir).join("state.safetensors")
    }
}

/// Reads the checkpoint that `dir` names ([`file`]). A missing, foreign, torn or
/// corrupt checkpoint (checksum mismatch) is an error naming the file.
pub fn load<I: DeserializeOwned>(dir: &Path) -> Result<Checkpoint<I>> {
    let path = file(dir);
    let bad = |reason: String| SdError::Config { file: path.clone(), reason };
    let bytes = std::fs::read(&path).map_err(|e| {
        use crate::io::run_folder::{status, Status};
        match status(dir) {
            Status::Finished => {
                bad(format!("{} is a finished run (its completion marker run.json is there): nothing to resume", dir.display()))
            }
            _ => bad(format!("cannot read the checkpoint: {e}")),
        }
    })?;
    let corrupt = |why: String| bad(format!("the checkpoint is corrupt ({why}); it cannot be resumed: start the run again"));
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| corrupt(e.to_string()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| corrupt(e.to_string()))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let get = |k: &str| meta.get(k).cloned().ok_or_else(|| bad(format!("not a dstyle-vk checkpoint (no '{k}' in its metadata)")));
    let format = get("format")?;
    if format != FORMAT {
        return Err(bad(format!("checkpoint format '{format}', this dstyle-vk reads '{FORMAT}'")));
    }
    let (inputs, config, digest, sum) = (get("inputs")?, get("config")?, get("inputs_digest")?, get("checksum")?);
    let mut values = vec![];
    for name in TENSORS {
        let t = st.tensor(name).map_err(|_| corrupt(format!("no tensor '{name}'")))?;
        if t.dtype() != safetensors::Dtype::F32 {
            return Err(corrupt(format!("tensor '{name}' is {:?}, not F32", t.dtype())));
        }
        values.push((name, t.shape().to_vec(), bytemuck::pod_collect_to_vec::<u8, f32>(t.data())));
    }
    let views: Vec<(&str, &[usize], &[f32])> = values.iter().map(|(n, sh, v)| (*n, sh.as_slice(), v.as_slice())).collect();
    let want = format!("{:016x}", checksum(&format, &inputs, &config, &digest, &views));
    if want != sum {
        return Err(corrupt(format!("checksum {sum} recorded, {want} computed")));
    }
    let inputs: I = serde_json::from_str(&inputs).map_err(|e| bad(format!("its inputs do not parse: {e}")))?;
    let config: StyleConfig = serde_json::from_str(&config).map_err(|e| bad(format!("its configuration does not parse: {e}")))?;
    let inputs_digest = u64::from_str_radix(&digest, 16).map_err(|e| bad(format!("its inputs digest does not parse: {e}")))?;
    let mut take = |name: &str| values.iter_mut().find(|(n, _, _)| *n == name).map(|(_, _, v)| std::mem::take(v)).unwrap_or_default();
    let iteration = take("iteration").first().copied().ok_or_else(|| corrupt("an empty 'iteration'".into()))?;
    let state = State {
        sh: take("sh"),
        adam_m: take("adam.m"),
        adam_v: take("adam.v"),
        iteration: iteration as u32,
        history: take("history"),
        config: config.clone(),
        inputs_digest,
    };
    Ok(Checkpoint { inputs, config, state })
}
