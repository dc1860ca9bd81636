//! Buffers and their memory (gpu-allocator), plus staging transfers.
use crate::device::Device;
use crate::error::{EngineError, Result, VkResultExt};
use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Where a buffer lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MemoryKind {
    /// Device-local; the kernels' memory.
    Device,
    /// Host-visible for uploads.
    Upload,
    /// Host-visible and cached for readback (progress values, downloads).
    Readback,
}

/// A Vulkan buffer with its memory. Freed when the last handle drops.
pub struct Buffer {
    pub(crate) device: Device,
    pub(crate) raw: vk::Buffer,
    allocation: Mutex<Option<Allocation>>,
    /// Size in bytes.
    pub size: u64,
    /// Debug name.
    pub name: String,
    /// Unique id (used by the graph to track hazards).
    pub id: u64,
    /// Memory kind.
    pub kind: MemoryKind,
}

impl std::fmt::Debug for Buffer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Buffer({}, {} bytes)", self.name, self.size)
    }
}

impl Buffer {
    /// Creates a buffer of `size` bytes (rounded up to 4) usable as storage and for
    /// transfers.
    pub fn new(device: &Device, name: &str, size: u64, kind: MemoryKind) -> Result<Arc<Buffer>> {
        let size = size.max(4).div_ceil(4) * 4;
        if size > device.info().max_allocation_size && device.info().max_allocation_size > 0 {
            return Err(EngineError::Alloc {
                name: name.into(),
                bytes: size,
                reason: format!("larger than the device's maxMemoryAllocationSize ({} bytes)", device.info().max_allocation_size),
            });
        }
        let usage = vk::BufferUsageFlags::STORAGE_BUFFER | vk::BufferUsageFlags::TRANSFER_SRC | vk::BufferUsageFlags::TRANSFER_DST;
        let ci = vk::BufferCreateInfo::default().size(size).usage(usage).sharing_mode(vk::SharingMode::EXCLUSIVE);
        // SAFETY: valid create info.
        let raw = unsafe { device.raw.create_buffer(&ci, None) }.vk(|| format!("creating buffer '{name}'"))?;
        // SAFETY: valid buffer.
        let req = unsafe { device.raw.get_buffer_memory_requirements(raw) };
        let location = match kind {
            MemoryKind::Device => MemoryLocation::GpuOnly,
            MemoryKind::Upload => MemoryLocation::CpuToGpu,
            MemoryKind::Readback => MemoryLocation::GpuToCpu,
        };
        // Large tensors get their own allocation: gpu-allocator's blocks are 256 MiB.
        let scheme = if size >= 64 << 20 { AllocationScheme::DedicatedBuffer(raw) } else { AllocationScheme::GpuAllocatorManaged };
        let alloc = {
            let mut guard = device.allocator.lock().unwrap();
            let a = guard.as_mut().expect("allocator alive while the device is");
            a.allocate(&AllocationCreateDesc { name, requirements: req, location, linear: true, allocation_scheme: scheme })
        };
        let alloc = match alloc {
            Ok(a) => a,
            Err(e) => {
                // SAFETY: the buffer has no memory bound and is not in use.
                unsafe { device.raw.destroy_buffer(raw, None) };
                return Err(EngineError::Alloc { name: name.into(), bytes: size, reason: e.to_string() });
            }
        };
        // SAFETY: memory from the allocator matches the requirements.
        unsafe { device.raw.bind_buffer_memory(raw, alloc.memory(), alloc.offset()) }.vk(|| format!("binding memory of '{name}'"))?;
        device.set_name(raw, name);
        Ok(Arc::new(Buffer {
            device: device.clone(),
            raw,
            allocation: Mutex::new(Some(alloc)),
            size,
            name: name.to_string(),
            id: device.next_id(),
            kind,
        }))
    }

    /// The raw handle.
    pub fn raw(&self) -> vk::Buffer {
        self.raw
    }

    /// Copies `data` into a host-visible buffer at byte `offset`.
    pub fn write_mapped(&self, offset: u64, data: &[u8]) -> Result<()> {
        let mut g = self.allocation.lock().unwrap();
        let a = g.as_mut().unwrap();
        let slice = a
            .mapped_slice_mut()
            .ok_or_else(|| EngineError::Tensor { tensor: self.name.clone(), reason: "buffer is not host-visible".into() })?;
        let o = offset as usize;
        if o + data.len() > slice.len() {
            return Err(EngineError::Tensor {
                tensor: self.name.clone(),
                reason: format!("write of {} bytes at {o} overruns {} bytes", data.len(), slice.len()),
            });
        }
        slice[o..o + data.len()].copy_from_slice(data);
        Ok(())
    }

    /// Copies bytes out of a host-visible buffer.
    pub fn read_mapped(&self, offset: u64, out: &mut [u8]) -> Result<()> {
        let g = self.allocation.lock().unwrap();
        let a = g.as_ref().unwrap();
        let slice = a
            .mapped_slice()
            .ok_or_else(|| EngineError::Tensor { tensor: self.name.clone(), reason: "buffer is not host-visible".into() })?;
        let o = offset as usize;
        if o + out.len() > slice.len() {
            return Err(EngineError::Tensor {
                tensor: self.name.clone(),
                reason: format!("read of {} bytes at {o} overruns {} bytes", out.len(), slice.len()),
            });
        }
        out.copy_from_slice(&slice[o..o + out.len()]);
        Ok(())
    }
}

impl Drop for Buffer {
    fn drop(&mut self) {
        // SAFETY: the last handle is gone; graphs hold handles while they may run.
        unsafe { self.device.raw.destroy_buffer(self.raw, None) };
        if let Some(a) = self.allocation.lock().unwrap().take() {
            if let Some(al) = self.device.allocator.lock().unwrap().as_mut() {
                let _ = al.free(a);
            }
        }
    }
}

/// Runs a one-shot command buffer (uploads, downloads) and waits for it.
pub(crate) fn one_shot(device: &Device, what: &str, record: impl FnOnce(vk::CommandBuffer)) -> Result<()> {
    let raw = &device.raw;
    let pci = vk::CommandPoolCreateInfo::default().queue_family_index(device.queue_family).flags(vk::CommandPoolCreateFlags::TRANSIENT);
    // SAFETY: valid device; the pool is destroyed before returning.
    let pool = unsafe { raw.create_command_pool(&pci, None) }.vk(|| format!("creating a command pool for {what}"))?;
    let res = (|| {
        let ai = vk::CommandBufferAllocateInfo::default().command_pool(pool).command_buffer_count(1).level(vk::CommandBufferLevel::PRIMARY);
        // SAFETY: valid pool.
        let cb = unsafe { raw.allocate_command_buffers(&ai) }.vk(|| format!("allocating a command buffer for {what}"))?[0];
        let bi = vk::CommandBufferBeginInfo::default().flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT);
        // SAFETY: recording into a fresh command buffer.
        unsafe {
            raw.begin_command_buffer(cb, &bi).vk(|| format!("beginning {what}"))?;
            // Make earlier submissions' writes visible to this transfer, and this
            // transfer's writes visible to later submissions.
            let mb = [vk::MemoryBarrier2::default()
                .src_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
                .src_access_mask(vk::AccessFlags2::MEMORY_WRITE)
                .dst_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
                .dst_access_mask(vk::AccessFlags2::MEMORY_READ | vk::AccessFlags2::MEMORY_WRITE)];
            raw.cmd_pipeline_barrier2(cb, &vk::DependencyInfo::default().memory_barriers(&mb));
            record(cb);
            let mb = [vk::MemoryBarrier2::default()
                .src_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
                .src_access_mask(vk::AccessFlags2::MEMORY_WRITE)
                .dst_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS | vk::PipelineStageFlags2::HOST)
                .dst_access_mask(vk::AccessFlags2::MEMORY_READ | vk::AccessFlags2::MEMORY_WRITE | vk::AccessFlags2::HOST_READ)];
            raw.cmd_pipeline_barrier2(cb, &vk::DependencyInfo::default().memory_barriers(&mb));
            raw.end_command_buffer(cb).vk(|| format!("ending {what}"))?;
        }
        let v = device.submit(&[cb], what)?;
        device.wait_value(v, device.default_timeout().max(Duration::from_secs(1)), what)
    })();
    // SAFETY: the work has completed (or failed to submit); the pool is idle.
    unsafe { raw.destroy_command_pool(pool, None) };
    res
}
