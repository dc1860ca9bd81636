//! Re-exports `shaderc`, linked statically against the system glslang (see `build.rs`).
//! Only build scripts depend on this crate: no shader compiler ships in the binaries.
pub use shaderc;
