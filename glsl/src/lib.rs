//! Every compute shader of dstyle-vk, compiled from `glsl/**/*.comp` at build time.
//!
//! Shaders are looked up by their path without extension (`"core/gemm"`) and a variant
//! name (`""` is the portable base variant, others are declared in the shader header with
//! `// @variant NAME: DEFINES`).

/// One compiled shader variant.
#[derive(Debug, Clone, Copy)]
pub struct Shader {
    /// Path below `glsl/` without the `.comp` extension, e.g. `core/gemm`.
    pub name: &'static str,
    /// Variant name; empty for the portable base variant.
    pub variant: &'static str,
    /// Source file, for error messages.
    pub source: &'static str,
    /// SPIR-V bytes (little endian words).
    pub spirv: &'static [u8],
}

impl Shader {
    /// SPIR-V as words (copied: `include_bytes!` gives no alignment guarantee).
    pub fn words(&self) -> Vec<u32> {
        self.spirv.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    }
}

include!(concat!(env!("OUT_DIR"), "/shaders.rs"));

/// Finds a shader by name and variant.
pub fn find(name: &str, variant: &str) -> Option<&'static Shader> {
    SHADERS.iter().find(|s| s.name == name && s.variant == variant)
}
