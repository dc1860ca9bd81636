//! llvmpipe's SIMD width (`LP_NATIVE_VECTOR_WIDTH`) on CPUs with AVX-512.
//!
//! llvmpipe (under lavapipe) generates 256-bit code by default, subgroup size 8, even on
//! CPUs with AVX-512. With `LP_NATIVE_VECTOR_WIDTH=512` in the environment when the driver
//! loads, it generates 512-bit code with subgroup size 16. [`choose_vector_width`] sets
//! it when [`WIDE_BY_DEFAULT`] is on, the CPU has AVX-512 (F, BW, DQ, VL) and the user has
//! not set the variable; setting it yourself (to 256 for the driver's default) always wins.
//! `DSTYLE_WIDE_SIMD=off` keeps the driver's default, `on` asks for 512 even when
//! [`WIDE_BY_DEFAULT`] is off. llvmpipe reads the variable once per process, when its
//! first screen is created: [`crate::Device::new`] calls this before it creates its
//! instance, and the CLI calls it first thing. A host that embeds the engine on its own
//! device decides for itself.
use std::sync::OnceLock;

/// The variable llvmpipe reads.
pub const LP_WIDTH_ENV: &str = "LP_NATIVE_VECTOR_WIDTH";
/// The engine's switch.
pub const WIDE_ENV: &str = "DSTYLE_WIDE_SIMD";
/// Whether the engine asks for 512-bit llvmpipe code on AVX-512 CPUs without being told.
pub const WIDE_BY_DEFAULT: bool = false;

/// What decided llvmpipe's vector width in this process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum VectorWidth {
    /// The user set `LP_NATIVE_VECTOR_WIDTH` (its value).
    User(String),
    /// The engine set `LP_NATIVE_VECTOR_WIDTH=512` (AVX-512 CPU).
    Engine,
    /// Left to the driver (256 bits on x86); `avx512` says whether the CPU could do 512.
    DriverDefault {
        /// The CPU has AVX-512 F, BW, DQ and VL.
        avx512: bool,
    },
}

impl std::fmt::Display for VectorWidth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            VectorWidth::User(v) => write!(f, "{LP_WIDTH_ENV}={v} (set by you)"),
            VectorWidth::Engine => write!(
                f,
                "{LP_WIDTH_ENV}=512 (set by dstyle-vk: the CPU has AVX-512; set {LP_WIDTH_ENV}=256 or {WIDE_ENV}=off to keep 256 bits)"
            ),
            VectorWidth::DriverDefault { avx512: true } => {
                write!(
                    f,
                    "driver default (the CPU has AVX-512: {LP_WIDTH_ENV}=512 or {WIDE_ENV}=on gives llvmpipe 512-bit code, subgroup 16)"
                )
            }
            VectorWidth::DriverDefault { avx512: false } => write!(f, "driver default (no AVX-512)"),
        }
    }
}

/// Whether this CPU has the AVX-512 subsets llvmpipe's 512-bit code uses.
pub fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512dq")
            && is_x86_feature_detected!("avx512vl")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Decides llvmpipe's vector width once per process (see the module docs) and says what
/// was decided. Call it before any Vulkan instance exists in the process.
pub fn choose_vector_width() -> &'static VectorWidth {
    static CHOICE: OnceLock<VectorWidth> = OnceLock::new();
    CHOICE.get_or_init(|| {
        if let Some(v) = std::env::var_os(LP_WIDTH_ENV) {
            return VectorWidth::User(v.to_string_lossy().into_owned());
        }
        let avx512 = has_avx512();
        let want = match std::env::var(WIDE_ENV).ok().as_deref().map(str::trim) {
            Some("off" | "0" | "false" | "no") => false,
            Some("on" | "1" | "true" | "yes") => true,
            _ => WIDE_BY_DEFAULT,
        };
        if want && avx512 {
            // Before any driver is loaded (see above); the variable is only read by C code
            // that has not run yet in this process.
            std::env::set_var(LP_WIDTH_ENV, "512");
            VectorWidth::Engine
        } else {
            VectorWidth::DriverDefault { avx512 }
        }
    })
}
