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
use std::sync::Arc;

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

/// A byte range of a buffer, as bound to one descriptor.
#[derive(Debug, Clone)]
pub struct TensorRange {
    pub(crate) buffer: Arc<Buffer>,
    /// Byte offset into the buffer.
    pub offset: u64,
    /// Byte length.
    pub size: u64,
    /// Name of the tensor, for errors and labels.
    pub name: String,
}

impl TensorRange {
    /// Whether two ranges overlap in memory.
    pub fn overlaps(&self, other: &TensorRange) -> bool {
        self.buffer.id == other.buffer.id
            && self.offset < other.offset + other.size
            && other.offset < self.offset + self.size
    }
    /// The buffer's unique id.
    pub fn buffer_id(&self) -> u64 {
        self.buffer.id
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

/// A shaped, typed, named view of GPU memory. Cheap to clone (shares the buffer).
#[derive(Debug, Clone)]
pub struct Tensor {
    buffer: Arc<Buffer>,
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
    pub fn new_readback(
        device: &Device,
        name: &str,
        shape: &[usize],
        dtype: DType,
    ) -> Result<Tensor> {
        Self::with_kind(device, name, shape, dtype, MemoryKind::Readback)
    }

    fn with_kind(
        device: &Device,
        name: &str,
        shape: &[usize],
        dtype: DType,
        kind: MemoryKind,
    ) -> Result<Tensor> {
        let bytes = shape.iter().product::<usize>() as u64 * dtype.size();
        let buffer = Buffer::new(device, name, bytes, kind)?;
        Ok(Tensor {
            buffer,
            offset: 0,
            shape: shape.to_vec(),
            dtype,
            name: name.into(),
        })
    }

    /// A view of the same memory with another name and shape, starting `elem_offset`
    /// elements into this tensor. Fails if the view does not fit.
    pub fn view(&self, name: &str, elem_offset: usize, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if elem_offset + n > self.len() {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!(
                    "view '{name}' of {shape:?} at element {elem_offset} exceeds its {} elements",
                    self.len()
                ),
            });
        }
        Ok(Tensor {
            buffer: self.buffer.clone(),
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
    /// Byte offset into its buffer.
    pub fn byte_offset(&self) -> u64 {
        self.offset
    }
    /// The underlying buffer.
    pub fn buffer(&self) -> &Arc<Buffer> {
        &self.buffer
    }

    /// The whole tensor as a range (at least 4 bytes so that empty tensors can be bound).
    pub fn range(&self) -> TensorRange {
        TensorRange {
            buffer: self.buffer.clone(),
            offset: self.offset,
            size: self.bytes().max(4),
            name: self.name.to_string(),
        }
    }
    /// Elements `[start, start+len)` as a range.
    pub fn elem_range(&self, start: usize, len: usize) -> Result<TensorRange> {
        if start + len > self.len() {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!(
                    "range {start}..{} exceeds {} elements",
                    start + len,
                    self.len()
                ),
            });
        }
        let es = self.dtype.size();
        Ok(TensorRange {
            buffer: self.buffer.clone(),
            offset: self.offset + start as u64 * es,
            size: (len as u64 * es).max(4),
            name: self.name.to_string(),
        })
    }
    /// Bound for reading.
    pub fn read(&self) -> Bound {
        Bound {
            range: self.range(),
            access: Access::Read,
        }
    }
    /// Bound for writing.
    pub fn write(&self) -> Bound {
        Bound {
            range: self.range(),
            access: Access::Write,
        }
    }

    /// Splits the outer dimension into chunks whose bytes fit in `max_bytes` (normally
    /// `maxStorageBufferRange`), returning `(first_outer_index, count)` pairs.
    pub fn outer_chunks(&self, max_bytes: u64) -> Result<Vec<(usize, usize)>> {
        let outer = self.shape.first().copied().unwrap_or(1).max(1);
        let inner_bytes = (self.len() / outer) as u64 * self.dtype.size();
        if inner_bytes > max_bytes {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!("one slice along the outer dimension is {inner_bytes} bytes, more than the {max_bytes} one binding may cover"),
            });
        }
        let per = (max_bytes / inner_bytes.max(1)).max(1) as usize;
        Ok((0..outer)
            .step_by(per)
            .map(|s| (s, per.min(outer - s)))
            .collect())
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
        let staging = Buffer::new(
            device,
            &format!("{}.staging", self.name),
            data.len() as u64,
            MemoryKind::Upload,
        )?;
        staging.write_mapped(0, data)?;
        let (dst, off, size) = (self.buffer.raw, self.offset, data.len() as u64);
        one_shot(device, &format!("upload of '{}'", self.name), |cb| {
            let region = [vk::BufferCopy {
                src_offset: 0,
                dst_offset: off,
                size,
            }];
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
        let staging = Buffer::new(
            device,
            &format!("{}.readback", self.name),
            n,
            MemoryKind::Readback,
        )?;
        let (src, off) = (self.buffer.raw, self.offset);
        one_shot(device, &format!("download of '{}'", self.name), |cb| {
            let region = [vk::BufferCopy {
                src_offset: off,
                dst_offset: 0,
                size: n,
            }];
            // SAFETY: both buffers are alive and large enough.
            unsafe { device.raw.cmd_copy_buffer(cb, src, staging.raw, &region) };
        })?;
        staging.read_mapped(0, &mut out)?;
        Ok(out)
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
            DType::U32 => Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: "f32 upload into a u32 tensor".into(),
            }),
        }
    }

    /// Downloads as f32 (f16 widened).
    pub fn download_f32(&self, device: &Device) -> Result<Vec<f32>> {
        let b = self.download_bytes(device)?;
        match self.dtype {
            DType::F32 => Ok(bytemuck::pod_collect_to_vec(&b)),
            DType::F16 => Ok(bytemuck::pod_collect_to_vec::<u8, half::f16>(&b)
                .iter()
                .map(|h| h.to_f32())
                .collect()),
            DType::U32 => Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: "f32 download of a u32 tensor".into(),
            }),
        }
    }

    /// Uploads u32 values.
    pub fn upload_u32(&self, device: &Device, data: &[u32]) -> Result<()> {
        self.check_len(data.len())?;
        if self.dtype != DType::U32 {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: "u32 upload into a float tensor".into(),
            });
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
        self.buffer.read_mapped(self.offset, &mut b)?;
        Ok(bytemuck::pod_collect_to_vec(&b))
    }

    fn check_len(&self, n: usize) -> Result<()> {
        if n != self.len() {
            return Err(EngineError::Tensor {
                tensor: self.name.to_string(),
                reason: format!(
                    "{n} values for {} elements (shape {:?})",
                    self.len(),
                    self.shape
                ),
            });
        }
        Ok(())
    }
}
