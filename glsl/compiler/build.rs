//! Debian's `libshaderc_combined.a` does not contain glslang and SPIRV-Tools (Debian
//! builds shaderc against the system copies), so linking it statically leaves their
//! symbols undefined. This build script adds the system's static glslang / SPIRV-Tools
//! archives. They are passed unbundled (`-bundle`) so that they land on the final link line
//! after `shaderc_combined` and resolve its references.
//!
//! Debian 12's glslang is 12.0, which knows `GL_NV_cooperative_matrix` but not
//! `GL_KHR_cooperative_matrix` (glslang ≥ 13); bookworm-backports has no newer glslang.
//! The default build therefore compiles every shader except the hardware backend of the
//! coopmat tier (`glsl/build.rs` probes the compiler); the `build-from-source` feature
//! (`--features dstyle-glsl/coopmat-hw`) builds shaderc's vendored glslang 15 instead.
use std::path::Path;

fn main() {
    // Built from source (feature `build-from-source`), shaderc's own archive carries its
    // vendored glslang and SPIRV-Tools: linking the system ones as well would duplicate
    // every symbol.
    if std::env::var_os("CARGO_FEATURE_BUILD_FROM_SOURCE").is_some() {
        return;
    }
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_else(|_| "x86_64".into());
    let debian_arch = match arch.as_str() {
        "x86" => "i386",
        "arm" => "arm",
        other => other,
    };
    let mut dirs = vec![format!("/usr/lib/{debian_arch}-linux-gnu"), "/usr/lib64".into(), "/usr/lib".into()];
    if let Ok(d) = std::env::var("SHADERC_LIB_DIR") {
        dirs.insert(0, d);
    }
    let dir = dirs.iter().find(|d| Path::new(d).join("libglslang.a").exists()).unwrap_or_else(|| {
        panic!(
            "static glslang not found in {dirs:?}: install Debian's `glslang-dev`, \
                 `libshaderc-dev` and `spirv-tools` (scripts/setup.sh does this)"
        )
    });
    println!("cargo:rustc-link-search=native={dir}");
    // Order matters for static archives: users before providers.
    for lib in [
        "glslang",
        "MachineIndependent",
        "OSDependent",
        "OGLCompiler",
        "GenericCodeGen",
        "SPIRV",
        "SPIRV-Tools-opt",
        "SPIRV-Tools",
        "glslang-default-resource-limits",
    ] {
        if Path::new(dir).join(format!("lib{lib}.a")).exists() {
            println!("cargo:rustc-link-lib=static:-bundle={lib}");
        }
    }
    println!("cargo:rustc-link-lib=dylib=stdc++");
    println!("cargo:rerun-if-env-changed=SHADERC_LIB_DIR");
}
