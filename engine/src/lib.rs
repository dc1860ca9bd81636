//! `dstyle-engine`: the Vulkan compute runtime of dstyle-vk.
//!
//! - [`Device`]: instance/device selection (or a host's device), features, validation,
//!   the queue and its timeline semaphore.
//! - [`Tensor`]: typed, named GPU memory with staging upload/download; large tensors are
//!   bound in ranges (see the [`tensor`] module docs).
//! - [`Kernel`]: a reflected compute pipeline, bound by name, specialised by name.
//! - [`Graph`] / [`Exec`]: nodes that declare their reads and writes, barriers derived
//!   from them, recorded once into one command buffer and replayed.
//! - [`interop`]: embedding on a host's device — what to enable, queue sharing, host
//!   semaphores, the exportable timeline, exported results.
//! - [`KernelTier`]: which kernel family (portable / tiled / coopmat) ops run on a device.
pub mod cpu;
pub mod device;
pub mod error;
pub mod fault;
pub mod graph;
pub mod interop;
pub mod kernel;
pub mod memory;
pub mod planner;
pub mod reflect;
pub mod tensor;
pub mod tier;
pub mod warmup;

pub use ash::vk;
pub use device::{
    enumerate_devices, format_uuid, AdapterInfo, Device, DeviceInfo, DeviceOptions, DeviceSelector, ExternalDevice, Features, LiveObjects,
    PciAddress,
};
/// The embedded shaders (ops check which variants were compiled).
pub use dstyle_glsl as shaders;
pub use error::{EngineError, Result};
pub use graph::{groups_1d, Exec, Graph, NodeTime, Profile, Timestamps};
pub use interop::{requirements, HostEnabled, QueueLock, Requirements, SemaphoreSignal, SemaphoreWait};
pub use kernel::{set_kernel_aliases, Kernel, Spec};
pub use memory::{Buffer, ExportedMemory, MemoryKind, PendingCopy};
pub use planner::MemoryReport;
pub use tensor::{Access, Bound, DType, Tensor, TensorKey, TensorRange};
pub use tier::{CoopMatShape, CoopType, KernelTier, ParseTierError};
