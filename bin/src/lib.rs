//! `dstyle-vk` as a library: scene and camera I/O, tensor files ([`io`]), the SD1.5
//! models and the stylisation pipeline (with checkpoints to save and resume a run), on
//! the `dstyle-engine` runtime. The CLI (`src/main.rs`) is a thin layer over this.
pub mod bench;
pub mod eval;
pub mod io;
pub mod render;
pub mod report;
pub mod scene;
pub mod sd;
pub mod selfcheck;
pub mod stylize;
pub mod weights;

pub use dstyle_engine as engine;
pub use dstyle_kernels as kernels;
