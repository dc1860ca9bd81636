//! Typed GPU tensors: a named, shaped view of a buffer.
//!
//! ## Tensors larger than `maxStorageBufferRange`
//! One storage-buffer descriptor covers at most `maxStorageBufferRange` bytes (128 MiB on
//! lavapipe). We bind by **ranges**: a kernel node binds a [`TensorRange`] (a tensor, or a
//! slice of one along its outer dimension), and an op whose tensor exceeds the limit
//! splits its work into several dispatches, each binding a range that fits (see
//! [`Tensor::outer_chunks`]). A binding that would exceed the limit is an error naming the
//! tensor. Buffer device addresses were the alternative; ranges keep every kernel on the
//! same descriptor path and need no pointer arithmetic in GLSL.
use crate::device::Device;
use crate::error::{EngineError, Result};
use crate::memory::{one_shot, Buffer, MemoryKind};
use ash::vk;
use std::sync::{Arc, OnceLock};

/// Element type of a tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DType {
    /// 32-bit float.
    F32,
    /// 16-bit float (storage only; kernels accumulate in f32).
    F16,
    /// 32-bit unsigned integer.
    U32,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> u64 {
        match self {
            DType::F32 | DType::U32 => 4,
            DType::F16 => 2,
        }
    }
}

/// How a node accesses a binding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Read only.
    Read,
    /// Written (the previous contents may also be read).
    Write,
}

/// Memory of a transient tensor: given an address by the graph planner when the graph
/// that uses it is built (lifetimes that do not overlap share memory).
#[derive(Debug)]
pub struct Slot {
    pub(crate) id: u64,
    pub(crate) bytes: u64,
    pub(crate) name: String,
    pub(crate) resolved: OnceLock<(Arc<Buffer>, u64)>,
}

/// Where a tensor's bytes live.
#[derive(Debug, Clone)]
pub(crate) enum Storage {
    /// A buffer of its own (persistent: weights, parameters, optimiser state, outputs).
    Owned(Arc<Buffer>),
    /// Planned memory (activations).
    Transient(Arc<Slot>),
}

impl Storage {
    pub(crate) fn key(&self) -> (bool, u64) {
        match self {
            Storage::Owned(b) => (false, b.id),
            Storage::Transient(s) => (true, s.id),
        }
    }
    /// The buffer and the byte offset of the storage's start, once known.
    pub(crate) fn resolve(&self) -> Option<(Arc<Buffer>, u64)> {
        match self {
            Storage::Owned(b) => Some((b.clone(), 0)),
            Storage::Transient(s) => s.resolved.get().cloned(),
        }
    }
}

/// A byte range of a tensor's storage, as bound to one descriptor.
#[derive(Debug, Clone)]
pub struct TensorRange {
    pub(crate) storage: Storage,
    /// Byte offset into the storage.
    pub offset: u64,
    /// Byte length.
    pub size: u64,
    /// Name of the tensor, for errors and labels.
    pub name: String,
}

impl TensorRange {
    /// Whether two ranges overlap in memory (transients: within the same slot; the
    /// graph compares planned addresses when it derives barriers).
    pub fn overlaps(&self, other: &TensorRange) -> bool {
        self.storage.key() == other.storage.key() && self.offset < other.offset + other.size && other.offset < self.offset + self.size
    }
    /// Whether this range lives in planned (transient) memory.
    pub fn is_transient(&self) -> bool {
        matches!(self.storage, Storage::Transient(_))
    }
}

/// A bound range with its declared access.
#[derive(Debug, Clone)]
pub struct Bound {
    /// The range.
    pub range: TensorRange,
    /// Declared access.
    pub access: Access,
}

/// See [`Tensor::key`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TensorKey {
    transient: bool,
    storage: u64,
    offset: u64,
    bytes: u64,
}

/// A shaped, typed, named view of GPU memory. Cheap to clone (shares the buffer).
#[derive(Debug, Clone)]
pub struct Tensor {
    storage: Storage,
    offset: u64,
    shape: Vec<usize>,
    dtype: DType,
    name: Arc<str>,
}

impl Tensor {
    /// Allocates a device-local tensor.
    pub fn new(device: &Device, name: &str, shape: &[usize], dtype: DType) -> Result<Tensor> {
        Self::with_kind(device, name, shape, dtype, MemoryKind::Device)
    }

    /// Allocates a tensor in host-visible memory (for asynchronous readback such as the
    /// loss shown by a progress bar).
    pub fn new_readback(device: &Device, name: &str, shape: &[usize], dtype: DType) -> Result<Tensor> {
        Self::with_kind(device, name, shape, dtype, MemoryKind::Readback)
    }

    fn with_kind(device: &Device, name: &str, shape: &[usize], dtype: DType, kind: MemoryKind) -> Result<Tensor> {
        let bytes = shape.iter().product::<usize>() as u64 * dtype.size();
        let buffer = Buffer::new(device, name, bytes, kind)?;
        Ok(Tensor { storage: Storage::Owned(buffer), offset: 0, shape: shape.to_vec(), dtype, name: name.into() })
    }

    /// A transient tensor (an activation): it has no memory until the graph using it is
    /// built, when the planner places it in a shared arena by lifetime. Its contents are
    /// only meaningful between its first and last use inside a replay; results the host
    /// reads must be persistent tensors ([`Tensor::new`]). A transient belongs to one graph.
    pub fn transient(device: &Device, name: &str, shape: &[usize], dtype: DType) -> Tensor {
        let bytes = (shape.iter().product::<usize>() as u64 * dtype.size()).max(4);
        let slot = Slot { id: device.next_id(), bytes, name: name.to_string(), resolved: OnceLock::new() };
        Tensor { storage: Storage::Transient(Arc::new(slot)), offset: 0, shape: shape.to_vec(), dtype, name: name.into() }
    }

    /// Identity of the memory this tensor denotes (storage, byte offset, bytes): two
    /// handles with the same key are the same tensor for gradient bookkeeping.
    pub fn key(&self) -> TensorKey {
        let (transient, id) = self.storage.key();
        TensorKey { transient, storage: id, offset: self.offset, bytes: self.bytes() }
    }

    /// Whether it lives in planned memory.
    pub fn is_transient(&self) -> bool {
        matches!(self.storage, Storage::Transient(_))
    }

    fn resolved(&self) -> Result<(Arc<Buffer>, u64)> {
        self.storage.resolve().map(|(b, o)| (b, o + self.offset)).ok_or_else(|| EngineError::Tensor {
            tensor: self.name.to_string(),
            reason: "transient tensor has no memory until its graph is built".into(),
        })
    }

    /// A view of the same memory with another name and shape, starting `elem_offset`
    /// elements into this tensor. Fails if the view does not fit.
    pub fn view(&self, name: &str, elem_offset: usize, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if elem_offset + n > self.len() {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!("view '{name}' of {shape:?} at element {elem_offset} exceeds its {} elements", self.len()),
            });
        }
        Ok(Tensor {
            storage: self.storage.clone(),
            offset: self.offset + elem_offset as u64 * self.dtype.size(),
            shape: shape.to_vec(),
            dtype: self.dtype,
            name: name.into(),
        })
    }

    /// The same memory with another shape (same element count).
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        if shape.iter().product::<usize>() != self.len() {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!("cannot reshape {:?} to {shape:?}", self.shape),
            });
        }
        let mut t = self.clone();
        t.shape = shape.to_vec();
        Ok(t)
    }

    /// Name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    /// Element type.
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Size in bytes.
    pub fn bytes(&self) -> u64 {
        self.len() as u64 * self.dtype.size()
    }
    /// Byte offset into its storage.
    pub fn byte_offset(&self) -> u64 {
        self.offset
    }
    /// The underlying buffer and the tensor's byte offset in it (for transients only
    /// after their graph is built).
    pub fn buffer(&self) -> Result<(Arc<Buffer>, u64)> {
        self.resolved()
    }

    /// The whole tensor as a range (at least 4 bytes so that empty tensors can be bound).
    pub fn range(&self) -> TensorRange {
        TensorRange { storage: self.storage.clone(), offset: self.offset, size: self.bytes().max(4), name: self.name.to_string() }
    }
    /// Elements `[start, start+len)` as a range.
    pub fn elem_range(&self, start: usize, len: usize) -> Result<TensorRange> {
        if start + len > self.len() {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!("range {start}..{} exceeds {} elements", start + len, self.len()),
            });
        }
        let es = self.dtype.size();
        Ok(TensorRange {
            storage: self.storage.clone(),
            offset: self.offset + start as u64 * es,
            size: (len as u64 * es).max(4),
            name: self.name.to_string(),
        })
    }
    /// Bound for reading.
    pub fn read(&self) -> Bound {
        Bound { range: self.range(), access: Access::Read }
    }
    /// Bound for writing.
    pub fn write(&self) -> Bound {
        Bound { range: self.range(), access: Access::Write }
    }

    /// Splits the outer dimension into chunks whose bytes fit in `max_bytes` (normally
    /// `maxStorageBufferRange`), returning `(first_outer_index, count)` pairs.
    pub fn outer_chunks(&self, max_bytes: u64) -> Result<Vec<(usize, usize)>> {
        let outer = self.shape.first().copied().unwrap_or(1).max(1);
        let inner_bytes = (self.len() / outer) as u64 * self.dtype.size();
        if inner_bytes > max_bytes {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!(
                    "one slice along the outer dimension is {inner_bytes} bytes, more than the {max_bytes} one binding may cover"
                ),
            });
        }
        let per = (max_bytes / inner_bytes.max(1)).max(1) as usize;
        Ok((0..outer).step_by(per).map(|s| (s, per.min(outer - s))).collect())
    }

    /// Uploads raw bytes (exactly `self.bytes()` of them).
    pub fn upload_bytes(&self, device: &Device, data: &[u8]) -> Result<()> {
        if data.len() as u64 != self.bytes() {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!("upload of {} bytes into {} bytes", data.len(), self.bytes()),
            });
        }
        if data.is_empty() {
            return Ok(());
        }
        let staging = Buffer::new(device, &format!("{}.staging", self.name), data.len() as u64, MemoryKind::Upload)?;
        staging.write_mapped(0, data)?;
        let (buf, off) = self.resolved()?;
        let (dst, size) = (buf.raw, data.len() as u64);
        one_shot(device, &format!("upload of '{}'", self.name), |cb| {
            let region = [vk::BufferCopy { src_offset: 0, dst_offset: off, size }];
            // SAFETY: both buffers are alive and large enough.
            unsafe { device.raw.cmd_copy_buffer(cb, staging.raw, dst, &region) };
        })
    }

    /// Downloads raw bytes.
    pub fn download_bytes(&self, device: &Device) -> Result<Vec<u8>> {
        let n = self.bytes();
        let mut out = vec![0u8; n as usize];
        if n == 0 {
            return Ok(out);
        }
        let staging = Buffer::new(device, &format!("{}.readback", self.name), n, MemoryKind::Readback)?;
        let (buf, off) = self.resolved()?;
        let src = buf.raw;
        one_shot(device, &format!("download of '{}'", self.name), |cb| {
            let region = [vk::BufferCopy { src_offset: off, dst_offset: 0, size: n }];
            // SAFETY: both buffers are alive and large enough.
            unsafe { device.raw.cmd_copy_buffer(cb, src, staging.raw, &region) };
        })?;
        staging.read_mapped(0, &mut out)?;
        Ok(out)
    }

    /// Copies the tensor into a new exportable buffer ([`Buffer::new_exportable`]) and
    /// exports it as an opaque fd: the way results (the stylised SH, renders) reach a host
    /// renderer on the GPU. The copy has completed when this returns; the buffer must stay
    /// alive while the importer uses the memory (Vulkan keeps the memory alive for an
    /// importer that imported it, but not the contents' meaning).
    pub fn export(&self, device: &Device) -> Result<(Arc<Buffer>, crate::memory::ExportedMemory)> {
        let buf = Buffer::new_exportable(device, &format!("{}.export", self.name), self.bytes())?;
        let (src, off) = self.resolved()?;
        let n = self.bytes();
        let dst = buf.raw;
        one_shot(device, &format!("export of '{}'", self.name), |cb| {
            let region = [vk::BufferCopy { src_offset: off, dst_offset: 0, size: n }];
            // SAFETY: both buffers are alive and large enough.
            unsafe { device.raw.cmd_copy_buffer(cb, src.raw, dst, &region) };
        })?;
        let exported = buf.export_fd()?;
        Ok((buf, exported))
    }

    /// Copies the tensor into a buffer the host owns (created with `TRANSFER_DST` usage,
    /// at least `dst_offset + self.bytes()` bytes) and returns the timeline value the
    /// copy signals, without waiting: the host waits on the engine's timeline semaphore
    /// for [`crate::memory::PendingCopy::value`] in its own submit (or with
    /// [`Device::wait_value`]); dropping the [`crate::memory::PendingCopy`] waits for the copy.
    pub fn copy_to_host_buffer(
        &self,
        device: &Device,
        dst: vk::Buffer,
        dst_offset: u64,
        dst_size: u64,
    ) -> Result<crate::memory::PendingCopy> {
        if dst_offset.checked_add(self.bytes()).map_or(true, |end| end > dst_size) {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!("{} bytes at offset {dst_offset} do not fit the host buffer of {dst_size} bytes", self.bytes()),
            });
        }
        let (src, off) = self.resolved()?;
        let n = self.bytes();
        crate::memory::submit_copy(device, &format!("copy of '{}' to a host buffer", self.name), src, off, dst, dst_offset, n)
    }

    /// Uploads f32 values, converting to the tensor's dtype (f16 rounds to nearest).
    pub fn upload_f32(&self, device: &Device, data: &[f32]) -> Result<()> {
        self.check_len(data.len())?;
        match self.dtype {
            DType::F32 => self.upload_bytes(device, bytemuck::cast_slice(data)),
            DType::F16 => {
                let h: Vec<half::f16> = data.iter().map(|&x| half::f16::from_f32(x)).collect();
                self.upload_bytes(device, bytemuck::cast_slice(&h))
            }
            DType::U32 => Err(EngineError::Tensor { tensor: self.name.to_string(), reason: "f32 upload into a u32 tensor".into() }),
        }
    }

    /// Downloads as f32 (f16 widened).
    pub fn download_f32(&self, device: &Device) -> Result<Vec<f32>> {
        let b = self.download_bytes(device)?;
        match self.dtype {
            DType::F32 => Ok(bytemuck::pod_collect_to_vec(&b)),
            DType::F16 => Ok(bytemuck::pod_collect_to_vec::<u8, half::f16>(&b).iter().map(|h| h.to_f32()).collect()),
            DType::U32 => Err(EngineError::Tensor { tensor: self.name.to_string(), reason: "f32 download of a u32 tensor".into() }),
        }
    }

    /// Uploads u32 values.
    pub fn upload_u32(&self, device: &Device, data: &[u32]) -> Result<()> {
        self.check_len(data.len())?;
        if self.dtype != DType::U32 {
            return Err(EngineError::Tensor { tensor: self.name.to_string(), reason: "u32 upload into a float tensor".into() });
        }
        self.upload_bytes(device, bytemuck::cast_slice(data))
    }

    /// Downloads u32 values.
    pub fn download_u32(&self, device: &Device) -> Result<Vec<u32>> {
        Ok(bytemuck::pod_collect_to_vec(&self.download_bytes(device)?))
    }

    /// Reads a host-visible ([`Tensor::new_readback`]) tensor without a transfer.
    pub fn read_mapped_f32(&self) -> Result<Vec<f32>> {
        let mut b = vec![0u8; self.bytes() as usize];
        let (buf, off) = self.resolved()?;
        buf.read_mapped(off, &mut b)?;
        Ok(bytemuck::pod_collect_to_vec(&b))
    }

    fn check_len(&self, n: usize) -> Result<()> {
        if n != self.len() {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!("{n} values for {} elements (shape {:?})", self.len(), self.shape),
            });
        }
        Ok(())
    }
}
