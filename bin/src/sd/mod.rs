//! Stable Diffusion 1.5 on the engine (docs/method.md §3): the models mirror diffusers' /
//! transformers' module trees, so weight names follow from construction through the
//! [`crate::weights::VarBuilder`] path cursor; configurations come from `config.json`.
pub mod attention;
pub mod clip;
pub mod config;
pub mod images;
pub mod ldm;
pub mod load;
pub mod locate;
pub mod model;
pub mod probe;
pub mod resnet;
pub mod unet;
pub mod vae;

use crate::weights::WeightError;
use dstyle_engine::EngineError;
use std::path::PathBuf;

pub use locate::locate_sd15;
pub use model::Sd15;

/// Errors of the SD models.
#[derive(Debug, thiserror::Error)]
pub enum SdError {
    /// A weight could not be loaded.
    #[error(transparent)]
    Weights(#[from] WeightError),
    /// The engine failed.
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// A file could not be read.
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    /// A file could not be written (disk full, I/O error).
    #[error("{0}")]
    Write(crate::io::WriteError),
    /// A setting is out of range. `field` names the [`crate::stylize::StyleConfig`]
    /// field or the [`crate::stylize::StyleInputs`] member (`views`, `layers`,
    /// `content_photos`, …); front ends map it to their own option names.
    #[error("{field}: {reason}")]
    Setting {
        /// The field.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The run does not fit in the device's memory; `try_instead` lists settings
    /// (field, value) that would make it smaller.
    #[error("{reason}; try {}", suggestions(try_instead))]
    Memory {
        /// How much is needed and how much there is.
        reason: String,
        /// `(field, value)` pairs, e.g. `("size", "256")`, `("recompute_content", "true")`.
        try_instead: Vec<(&'static str, String)>,
    },
    /// A `config.json` could not be used.
    #[error("{file}: {reason}")]
    Config {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// An output or checkpoint file could not be written (disk full, permissions, an
    /// I/O error): the inputs were fine, the run may be retried elsewhere.
    #[error("writing the output failed: {0}")]
    Output(crate::io::IoError),
    /// The run produced a non-finite loss or colour and stopped before writing it.
    #[error("{0}")]
    NonFinite(String),
    /// The caller's [`crate::stylize::job::CancelToken`] stopped the setup.
    #[error("cancelled")]
    Cancelled,
}

/// `size = 256, views = 2 or recompute_content = true`.
fn suggestions(s: &[(&'static str, String)]) -> String {
    let items: Vec<String> = s.iter().map(|(f, v)| format!("{f} = {v}")).collect();
    match items.split_last() {
        Some((last, rest)) if !rest.is_empty() => format!("{} or {last}", rest.join(", ")),
        Some((last, _)) => last.clone(),
        None => "other settings".into(),
    }
}

/// Result alias.
pub type Result<T, E = SdError> = std::result::Result<T, E>;

impl From<crate::io::WriteError> for SdError {
    fn from(e: crate::io::WriteError) -> SdError {
        SdError::Write(e)
    }
}
