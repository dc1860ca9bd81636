//! Stable Diffusion 1.5 on the engine (SPEC.md §3): the models mirror diffusers' /
//! transformers' module trees, so weight names follow from construction through the
//! [`crate::weights::VarBuilder`] path cursor; configurations come from `config.json`.
pub mod attention;
pub mod clip;
pub mod config;
pub mod images;
pub mod ldm;
pub mod load;
pub mod locate;
pub mod probe;
pub mod resnet;
pub mod unet;
pub mod vae;

use crate::weights::WeightError;
use dstyle_engine::EngineError;
use std::path::PathBuf;

pub use locate::locate_sd15;

/// Errors of the SD models.
#[derive(Debug, thiserror::Error)]
pub enum SdError {
    /// A weight could not be loaded.
    #[error(transparent)]
    Weights(#[from] WeightError),
    /// The engine failed.
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// A `config.json` could not be used.
    #[error("{file}: {reason}")]
    Config {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Result alias.
pub type Result<T, E = SdError> = std::result::Result<T, E>;
