//! `dstyle-kernels`: typed GPU ops that add nodes to an engine [`Graph`](dstyle_engine::Graph).
//!
//! Each op checks shapes and dtypes (errors name the tensors), picks the shader variant
//! for the tensors' dtype (f32, or f16 storage with f32 arithmetic) and the device, and
//! splits work that exceeds one binding's range (`maxStorageBufferRange`) into several
//! dispatches. Push constants are `#[repr(C)]` structs whose size the engine checks
//! against the shader's reflected block.
//!
//! The [`autodiff`] layer sits on top: [`autodiff::Net`] records a model's forward and
//! the input-gradient rule of each op on a [`autodiff::Tape`]; each rule is defined beside
//! its op.
//!
//! Layout: general ops in [`core`] (elementwise, copies, reductions, clamp, GEMM), [`nn`]
//! (network layers and attention), [`autodiff`] and [`optim`]; the Gaussian-splatting
//! renderer in [`render`] (rasteriser and radix sort); the DiffStyle3D method's own ops in
//! [`method`] (loss, geometry-guided correspondences, the iteration's schedule/guard/history
//! ops). Shader folders under `glsl/` have the same names.
pub mod autodiff;
pub mod core;
pub mod method;
pub mod nn;
pub mod optim;
pub mod render;

pub use dstyle_engine as engine;
use dstyle_engine::{DType, Device, EngineError, Result, Tensor};

/// The shader variant for a dtype on this device.
pub(crate) fn variant_for(device: &Device, t: &Tensor) -> Result<&'static str> {
    match t.dtype() {
        DType::F32 => Ok(""),
        DType::F16 if device.features().storage_f16 => Ok("f16"),
        DType::F16 => Err(EngineError::MissingFeature {
            device: device.info().name.clone(),
            what: format!("16-bit storage buffers (tensor '{}' is f16)", t.name()),
        }),
        DType::U32 => Err(EngineError::Tensor { tensor: t.name().into(), reason: "this op takes float tensors".into() }),
    }
}

/// Whether `DSTYLE_PAIRS=off` turns off the pair kernels of CPU devices (the `pairs` /
/// `bda_pair3` variants of the convolutions, GroupNorm and the binary ops, which read f32
/// operands as aligned 64-bit pairs by device address), for side-by-side timings.
pub(crate) fn pairs_off() -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OFF.get_or_init(|| std::env::var("DSTYLE_PAIRS").is_ok_and(|v| v.trim() == "off"))
}

/// Fails unless all tensors share the first one's dtype.
pub(crate) fn same_dtype(ts: &[&Tensor]) -> Result<()> {
    let d = ts[0].dtype();
    for t in ts {
        if t.dtype() != d {
            return Err(EngineError::Tensor {
                tensor: t.name().into(),
                reason: format!("dtype {:?} differs from '{}' ({d:?})", t.dtype(), ts[0].name()),
            });
        }
    }
    Ok(())
}

/// Largest element count one binding may cover for this dtype, rounded down to a
/// multiple of `quantum` elements and of the offset alignment.
pub(crate) fn max_binding_elems(device: &Device, dtype: DType, quantum: usize) -> usize {
    let info = device.info();
    let align_elems = (info.min_storage_offset_alignment.max(4) / dtype.size()).max(1) as usize;
    let q = lcm(quantum.max(1), align_elems);
    let max = (info.max_storage_buffer_range / dtype.size()) as usize;
    (max / q) * q
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

fn lcm(a: usize, b: usize) -> usize {
    a / gcd(a, b) * b
}
