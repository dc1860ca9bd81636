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
use dstyle_engine::{Bound, DType, Device, EngineError, Graph, Kernel, Result, Tensor, TensorRange};
use std::sync::Arc;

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

/// Whether `DSTYLE_PAIRS=off` turns off the pair kernels of CPU devices (side-by-side
/// timings; see [`pair_loads`]).
fn pairs_off() -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OFF.get_or_init(|| std::env::var("DSTYLE_PAIRS").is_ok_and(|v| v.trim() == "off"))
}

/// Whether the CPU forms of ops without pair operands apply on `dev` (the splatting's
/// `bcast` raster kernels): a CPU device, and `DSTYLE_PAIRS=off` not set (the one switch
/// for every CPU form, for side-by-side timings).
pub(crate) fn cpu_forms(dev: &Device) -> bool {
    dev.info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU && !pairs_off()
}

/// Workgroups at most of the streaming kernels that loop over their elements by grid
/// stride (the brightness guard's scale, which mostly writes nothing): enough to fill a
/// GPU, few enough that lavapipe's cost per workgroup (about a microsecond, whatever it
/// does) stays small. Not for kernels whose every element does work: on lavapipe the
/// loop's body costs more per element than a workgroup saves (Adam in this form was
/// 1.1-1.2x slower side by side in one process at 288K and 4.8M parameters).
pub(crate) const STREAM_MAX_GROUPS: usize = 1024;

/// Workgroups of `wg` invocations for a grid-stride loop over `len` elements: one
/// element per invocation up to [`STREAM_MAX_GROUPS`] workgroups, at least one.
pub(crate) fn stream_groups(len: usize, wg: usize) -> usize {
    len.div_ceil(wg).clamp(1, STREAM_MAX_GROUPS)
}

/// The condition every pair kernel shares (the `bda_pair3` variants of the 3×3
/// convolutions, `pairs` of GroupNorm and the binary ops, `rows` of LayerNorm, which read
/// f32 operands as aligned 64-bit pairs by device address): the op reads its operands by
/// address (`addressed`: [`core::gemm::GemmLoads::Address`], the default on CPU devices),
/// they are f32, every range it reads or writes that way starts 8-byte aligned, and
/// `DSTYLE_PAIRS=off` is not set. Each op adds its own shape conditions.
pub(crate) fn pair_loads<'a>(addressed: bool, dtype: DType, ranges: impl IntoIterator<Item = &'a TensorRange>) -> bool {
    addressed && dtype == DType::F32 && !pairs_off() && ranges.into_iter().all(|r| r.offset % 8 == 0)
}

/// One dispatch of an op whose variants read `ops` either by device address or through
/// bindings: with `addressed` (the address variant's push block, whose first fields are the
/// addresses of `ops` in order, 8 bytes each) by address, else through the bindings named
/// in `ops`, with `push`. `rest` is bound by name either way.
#[allow(clippy::too_many_arguments)]
pub(crate) fn dispatch_ops<A: bytemuck::Pod, P: bytemuck::Pod>(
    g: &mut Graph,
    name: &str,
    kernel: &Arc<Kernel>,
    groups: [u32; 3],
    addressed: Option<&A>,
    push: &P,
    ops: &[(&str, Bound)],
    rest: &[(&str, Bound)],
) -> Result<()> {
    match addressed {
        Some(a) => {
            let by_addr: Vec<(u32, Bound)> = ops.iter().enumerate().map(|(i, (_, b))| (8 * i as u32, b.clone())).collect();
            g.dispatch_addressed(name, kernel, groups, a, rest, &by_addr)
        }
        None => {
            let mut named = ops.to_vec();
            named.extend_from_slice(rest);
            g.dispatch(name, kernel, groups, push, &named)
        }
    }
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
