//! Buffers and their memory (gpu-allocator), plus staging transfers.
use crate::device::Device;
use crate::error::{EngineError, Result, VkResultExt};
use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;
use std::sync::atomic::Ordering;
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
/// The memory behind a [`Buffer`].
enum Memory {
    /// From the engine's gpu-allocator.
    Gpu(Allocation),
    /// A dedicated allocation of the buffer's own (exportable buffers).
    Own { memory: vk::DeviceMemory, size: u64, memory_type: u32 },
    /// From the host's VMA allocator (`--features vk-mem`), with its mapping if host-visible.
    #[cfg(feature = "vk-mem")]
    Vma { allocation: vk_mem::Allocation, mapped: *mut u8, size: usize },
}

// SAFETY: the VMA allocation handle and its mapping are used only under the buffer's mutex.
unsafe impl Send for Memory {}

pub struct Buffer {
    pub(crate) device: Device,
    pub(crate) raw: vk::Buffer,
    allocation: Mutex<Option<Memory>>,
    /// Size in bytes.
    pub size: u64,
    /// Debug name.
    pub name: String,
    /// Unique id (used by the graph to track hazards).
    pub id: u64,
    /// Memory kind.
    pub kind: MemoryKind,
    /// The buffer's device address (`vkGetBufferDeviceAddress`), or 0 where the device
    /// has no buffer device addresses (and for imported or exported buffers).
    pub address: u64,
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
        Self::with_usage(device, name, size, kind, vk::BufferUsageFlags::empty())
    }

    /// As [`Buffer::new`], with further usage flags.
    pub(crate) fn with_usage(device: &Device, name: &str, size: u64, kind: MemoryKind, extra: vk::BufferUsageFlags) -> Result<Arc<Buffer>> {
        let size = size.max(4).div_ceil(4) * 4;
        if size > device.info().max_allocation_size && device.info().max_allocation_size > 0 {
            return Err(EngineError::Alloc {
                name: name.into(),
                bytes: size,
                reason: format!("larger than the device's maxMemoryAllocationSize ({} bytes)", device.info().max_allocation_size),
            });
        }
        let mut usage =
            vk::BufferUsageFlags::STORAGE_BUFFER | vk::BufferUsageFlags::TRANSFER_SRC | vk::BufferUsageFlags::TRANSFER_DST | extra;
        // Device addresses let a kernel read a tensor through a pointer (see
        // `Graph::dispatch_addressed`): on lavapipe such loads are vector gathers, where
        // storage-buffer loads are one branchy scalar load per lane.
        let addressable = device.addressable_buffers();
        if addressable {
            usage |= vk::BufferUsageFlags::SHADER_DEVICE_ADDRESS;
        }
        let ci = vk::BufferCreateInfo::default().size(size).usage(usage).sharing_mode(vk::SharingMode::EXCLUSIVE);
        #[cfg(feature = "vk-mem")]
        if let Some(vma) = &device.vma {
            return Self::new_vma(device, vma, name, &ci, kind);
        }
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
        device.live.buffers.fetch_add(1, Ordering::SeqCst);
        device.live.buffer_bytes.fetch_add(size, Ordering::SeqCst);
        // SAFETY: the buffer has SHADER_DEVICE_ADDRESS usage and bound memory.
        let address = if addressable {
            unsafe { device.raw.get_buffer_device_address(&vk::BufferDeviceAddressInfo::default().buffer(raw)) }
        } else {
            0
        };
        Ok(Arc::new(Buffer {
            device: device.clone(),
            raw,
            allocation: Mutex::new(Some(Memory::Gpu(alloc))),
            size,
            name: name.to_string(),
            id: device.next_id(),
            kind,
            address,
        }))
    }

    #[cfg(feature = "vk-mem")]
    fn new_vma(
        device: &Device,
        vma: &vk_mem::Allocator,
        name: &str,
        ci: &vk::BufferCreateInfo<'_>,
        kind: MemoryKind,
    ) -> Result<Arc<Buffer>> {
        use vk_mem::Alloc;
        let aci = vk_mem::AllocationCreateInfo {
            usage: match kind {
                MemoryKind::Device => vk_mem::MemoryUsage::AutoPreferDevice,
                _ => vk_mem::MemoryUsage::AutoPreferHost,
            },
            flags: match kind {
                MemoryKind::Device => vk_mem::AllocationCreateFlags::empty(),
                MemoryKind::Upload => vk_mem::AllocationCreateFlags::MAPPED | vk_mem::AllocationCreateFlags::HOST_ACCESS_SEQUENTIAL_WRITE,
                MemoryKind::Readback => vk_mem::AllocationCreateFlags::MAPPED | vk_mem::AllocationCreateFlags::HOST_ACCESS_RANDOM,
            },
            required_flags: match kind {
                MemoryKind::Device => vk::MemoryPropertyFlags::empty(),
                // The engine reads and writes mappings without flushes.
                _ => vk::MemoryPropertyFlags::HOST_VISIBLE | vk::MemoryPropertyFlags::HOST_COHERENT,
            },
            ..Default::default()
        };
        // SAFETY: valid create infos; VMA creates, allocates and binds.
        let (raw, allocation) = unsafe { vma.create_buffer(ci, &aci) }.map_err(|e| EngineError::Alloc {
            name: name.into(),
            bytes: ci.size,
            reason: format!("the host's VMA allocator: {e}"),
        })?;
        let info = vma.get_allocation_info(&allocation);
        device.set_name(raw, name);
        Ok(Arc::new(Buffer {
            device: device.clone(),
            raw,
            allocation: Mutex::new(Some(Memory::Vma { allocation, mapped: info.mapped_data as *mut u8, size: info.size as usize })),
            size: ci.size,
            name: name.to_string(),
            id: device.next_id(),
            kind,
            address: 0,
        }))
    }

    /// A device-local buffer in a dedicated allocation that can be exported as an
    /// opaque fd ([`Buffer::export_fd`]) for a host (another device, API or process) to
    /// import. Needs `VK_KHR_external_memory_fd` on the device (enabled by the host on
    /// the embedding path).
    pub fn new_exportable(device: &Device, name: &str, size: u64) -> Result<Arc<Buffer>> {
        if !device.features().external_memory_fd {
            return Err(EngineError::MissingFeature {
                device: device.info().name.clone(),
                what: format!("VK_KHR_external_memory_fd (not supported, or not enabled by the host) to export '{name}'"),
            });
        }
        let size = size.max(4).div_ceil(4) * 4;
        let handle = vk::ExternalMemoryHandleTypeFlags::OPAQUE_FD;
        let usage = vk::BufferUsageFlags::STORAGE_BUFFER | vk::BufferUsageFlags::TRANSFER_SRC | vk::BufferUsageFlags::TRANSFER_DST;
        let mut ext = vk::ExternalMemoryBufferCreateInfo::default().handle_types(handle);
        let ci = vk::BufferCreateInfo::default().size(size).usage(usage).sharing_mode(vk::SharingMode::EXCLUSIVE).push_next(&mut ext);
        let raw_dev = &device.raw;
        // SAFETY: valid create info.
        let raw = unsafe { raw_dev.create_buffer(&ci, None) }.vk(|| format!("creating exportable buffer '{name}'"))?;
        let made = (|| {
            // SAFETY: valid buffer.
            let req = unsafe { raw_dev.get_buffer_memory_requirements(raw) };
            // SAFETY: valid physical device.
            let mp = unsafe { device.instance.get_physical_device_memory_properties(device.physical) };
            let memory_type = (0..mp.memory_type_count)
                .find(|&i| {
                    req.memory_type_bits & (1 << i) != 0
                        && mp.memory_types[i as usize].property_flags.contains(vk::MemoryPropertyFlags::DEVICE_LOCAL)
                })
                .ok_or_else(|| EngineError::Alloc {
                    name: name.into(),
                    bytes: size,
                    reason: "no device-local memory type for an exportable buffer".into(),
                })?;
            let mut export = vk::ExportMemoryAllocateInfo::default().handle_types(handle);
            let mut dedicated = vk::MemoryDedicatedAllocateInfo::default().buffer(raw);
            let ai = vk::MemoryAllocateInfo::default()
                .allocation_size(req.size)
                .memory_type_index(memory_type)
                .push_next(&mut export)
                .push_next(&mut dedicated);
            // SAFETY: valid allocate info for this buffer.
            let memory = unsafe { raw_dev.allocate_memory(&ai, None) }.map_err(|e| EngineError::Alloc {
                name: name.into(),
                bytes: req.size,
                reason: format!("exportable allocation: {e}"),
            })?;
            // SAFETY: fresh dedicated memory of the buffer's requirements.
            if let Err(e) = unsafe { raw_dev.bind_buffer_memory(raw, memory, 0) } {
                // SAFETY: unbound, unused.
                unsafe { raw_dev.free_memory(memory, None) };
                return Err(EngineError::Vk { what: format!("binding memory of '{name}'"), result: e });
            }
            Ok(Memory::Own { memory, size: req.size, memory_type })
        })();
        let memory = match made {
            Ok(m) => m,
            Err(e) => {
                // SAFETY: unused buffer.
                unsafe { raw_dev.destroy_buffer(raw, None) };
                return Err(e);
            }
        };
        device.set_name(raw, name);
        Ok(Arc::new(Buffer {
            device: device.clone(),
            raw,
            allocation: Mutex::new(Some(memory)),
            size,
            name: name.to_string(),
            id: device.next_id(),
            kind: MemoryKind::Device,
            address: 0,
        }))
    }

    /// Exports the memory of an exportable buffer as an opaque fd (a new fd per call,
    /// owned by the caller), with what an importer needs.
    pub fn export_fd(&self) -> Result<ExportedMemory> {
        let g = self.allocation.lock().unwrap();
        let Some(Memory::Own { memory, size, memory_type }) = g.as_ref() else {
            return Err(EngineError::Tensor {
                tensor: self.name.clone(),
                reason: "not an exportable buffer (Buffer::new_exportable)".into(),
            });
        };
        let loader = ash::khr::external_memory_fd::Device::new(&self.device.instance, &self.device.raw);
        let gi = vk::MemoryGetFdInfoKHR::default().memory(*memory).handle_type(vk::ExternalMemoryHandleTypeFlags::OPAQUE_FD);
        // SAFETY: the memory was allocated exportable as an opaque fd.
        let fd = unsafe { loader.get_memory_fd(&gi) }.vk(|| format!("exporting the memory of '{}'", self.name))?;
        Ok(ExportedMemory {
            // SAFETY: vkGetMemoryFdKHR returns a new fd owned by the caller.
            fd: unsafe { std::os::fd::FromRawFd::from_raw_fd(fd) },
            allocation_size: *size,
            memory_type_index: *memory_type,
            bytes: self.size,
            device_uuid: self.device.info().device_uuid,
            driver_uuid: self.device.info().driver_uuid,
        })
    }

    /// The raw handle.
    pub fn raw(&self) -> vk::Buffer {
        self.raw
    }

    fn with_mapped<T>(&self, f: impl FnOnce(Option<&mut [u8]>) -> T) -> T {
        let mut g = self.allocation.lock().unwrap();
        match g.as_mut() {
            Some(Memory::Gpu(a)) => f(a.mapped_slice_mut()),
            #[cfg(feature = "vk-mem")]
            Some(Memory::Vma { mapped, size, .. }) if !mapped.is_null() => {
                // SAFETY: a persistent VMA mapping of `size` bytes, used under the mutex.
                f(Some(unsafe { std::slice::from_raw_parts_mut(*mapped, *size) }))
            }
            _ => f(None),
        }
    }

    /// Copies `data` into a host-visible buffer at byte `offset`.
    pub fn write_mapped(&self, offset: u64, data: &[u8]) -> Result<()> {
        self.with_mapped(|slice| {
            let slice =
                slice.ok_or_else(|| EngineError::Tensor { tensor: self.name.clone(), reason: "buffer is not host-visible".into() })?;
            let o = offset as usize;
            if o + data.len() > slice.len() {
                return Err(EngineError::Tensor {
                    tensor: self.name.clone(),
                    reason: format!("write of {} bytes at {o} overruns {} bytes", data.len(), slice.len()),
                });
            }
            slice[o..o + data.len()].copy_from_slice(data);
            Ok(())
        })
    }

    /// Copies bytes out of a host-visible buffer.
    pub fn read_mapped(&self, offset: u64, out: &mut [u8]) -> Result<()> {
        self.with_mapped(|slice| {
            let slice =
                slice.ok_or_else(|| EngineError::Tensor { tensor: self.name.clone(), reason: "buffer is not host-visible".into() })?;
            let o = offset as usize;
            if o + out.len() > slice.len() {
                return Err(EngineError::Tensor {
                    tensor: self.name.clone(),
                    reason: format!("read of {} bytes at {o} overruns {} bytes", out.len(), slice.len()),
                });
            }
            out.copy_from_slice(&slice[o..o + out.len()]);
            Ok(())
        })
    }
}

/// A buffer's memory exported as an opaque fd ([`Buffer::export_fd`]): import it with
/// `VkImportMemoryFdInfoKHR` (handle type `OPAQUE_FD`) into an allocation of
/// `allocation_size` bytes of a memory type compatible with `memory_type_index`, on a
/// device with the same device and driver UUIDs, and bind a buffer of `bytes` bytes to it
/// (created with `VkExternalMemoryBufferCreateInfo`, as a dedicated allocation).
#[derive(Debug)]
pub struct ExportedMemory {
    /// The fd (importing it transfers its ownership to the importing driver: use
    /// `into_raw_fd`).
    pub fd: std::os::fd::OwnedFd,
    /// `VkMemoryAllocateInfo::allocationSize` the importer must use.
    pub allocation_size: u64,
    /// The memory type on the exporting device.
    pub memory_type_index: u32,
    /// The bytes of data (the buffer's size).
    pub bytes: u64,
    /// The exporting device's UUID.
    pub device_uuid: [u8; 16],
    /// The exporting driver's UUID.
    pub driver_uuid: [u8; 16],
}

impl Drop for Buffer {
    fn drop(&mut self) {
        self.device.live.buffers.fetch_sub(1, Ordering::SeqCst);
        self.device.live.buffer_bytes.fetch_sub(self.size, Ordering::SeqCst);
        if self.device.faulted() {
            // A hung or lost replay may still use it: leak (see `Device::faulted`).
            return;
        }
        match self.allocation.lock().unwrap().take() {
            Some(Memory::Gpu(a)) => {
                // SAFETY: the last handle is gone; graphs hold handles while they may run.
                unsafe { self.device.raw.destroy_buffer(self.raw, None) };
                if let Some(al) = self.device.allocator.lock().unwrap().as_mut() {
                    let _ = al.free(a);
                }
            }
            Some(Memory::Own { memory, .. }) => {
                // SAFETY: as above; the memory is this buffer's alone (an importer holds its own reference).
                unsafe {
                    self.device.raw.destroy_buffer(self.raw, None);
                    self.device.raw.free_memory(memory, None);
                }
            }
            #[cfg(feature = "vk-mem")]
            Some(Memory::Vma { mut allocation, .. }) => {
                if let Some(vma) = &self.device.vma {
                    // SAFETY: the buffer and allocation were made together by this allocator.
                    unsafe { vma.destroy_buffer(self.raw, &mut allocation) };
                }
            }
            None => {
                // SAFETY: as above.
                unsafe { self.device.raw.destroy_buffer(self.raw, None) };
            }
        }
    }
}

/// A transient command pool (counted in [`Device::live_objects`]) holding one command
/// buffer recorded by `record` between full memory barriers, ready to submit. On error
/// the pool is already destroyed.
fn record_one_shot(device: &Device, what: &str, record: impl FnOnce(vk::CommandBuffer)) -> Result<(vk::CommandPool, vk::CommandBuffer)> {
    let raw = &device.raw;
    let pci = vk::CommandPoolCreateInfo::default().queue_family_index(device.queue_family).flags(vk::CommandPoolCreateFlags::TRANSIENT);
    // SAFETY: valid device; the caller destroys the pool.
    let pool = unsafe { raw.create_command_pool(&pci, None) }.vk(|| format!("creating a command pool for {what}"))?;
    device.live.command_pools.fetch_add(1, Ordering::SeqCst);
    let res = (|| {
        let ai = vk::CommandBufferAllocateInfo::default().command_pool(pool).command_buffer_count(1).level(vk::CommandBufferLevel::PRIMARY);
        // SAFETY: valid pool.
        let cb = unsafe { raw.allocate_command_buffers(&ai) }.vk(|| format!("allocating a command buffer for {what}"))?[0];
        let bi = vk::CommandBufferBeginInfo::default().flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT);
        // SAFETY: recording into a fresh command buffer.
        unsafe {
            {
                let _labels = crate::device::cb_labels_lock();
                raw.begin_command_buffer(cb, &bi).vk(|| format!("beginning {what}"))?;
            }
            // Make earlier submissions' writes visible to this work, and its writes
            // visible to later submissions and the host.
            record_barrier(raw, cb);
            record(cb);
            record_barrier(raw, cb);
            raw.end_command_buffer(cb).vk(|| format!("ending {what}"))?;
        }
        Ok(cb)
    })();
    match res {
        Ok(cb) => Ok((pool, cb)),
        Err(e) => {
            destroy_pool(device, pool);
            Err(e)
        }
    }
}

/// Destroys a pool made by [`record_one_shot`] whose work is done or was never submitted.
fn destroy_pool(device: &Device, pool: vk::CommandPool) {
    let _labels = crate::device::cb_labels_lock();
    // SAFETY: the pool is idle (its work completed or was never submitted).
    unsafe { device.raw.destroy_command_pool(pool, None) };
    device.live.command_pools.fetch_sub(1, Ordering::SeqCst);
}

/// Runs a one-shot command buffer (uploads, downloads) and waits for it.
pub(crate) fn one_shot(device: &Device, what: &str, record: impl FnOnce(vk::CommandBuffer)) -> Result<()> {
    let (pool, cb) = record_one_shot(device, what, record)?;
    let res = (|| {
        let v = device.submit(&[cb], what)?;
        device.wait_value_patient(v, device.default_timeout().max(Duration::from_secs(1)), what)
    })();
    if matches!(res, Err(EngineError::Timeout { .. })) {
        device.mark_faulted();
    }
    if !device.faulted() {
        destroy_pool(device, pool);
    }
    res
}

/// A copy submitted without waiting ([`crate::Tensor::copy_to_host_buffer`]): it signals the
/// engine's timeline with [`PendingCopy::value`]. Dropping it waits for that value (the
/// command buffer and the source must live until then).
pub struct PendingCopy {
    device: Device,
    pool: vk::CommandPool,
    value: u64,
    _src: Arc<Buffer>,
}

impl std::fmt::Debug for PendingCopy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PendingCopy(timeline value {})", self.value)
    }
}

impl PendingCopy {
    /// The engine timeline value the copy signals.
    pub fn value(&self) -> u64 {
        self.value
    }
    /// Waits for the copy (with the device's default timeout).
    pub fn wait(self) -> Result<()> {
        self.device.wait_value_patient(self.value, self.device.default_timeout(), "a copy to a host buffer")
    }
}

impl Drop for PendingCopy {
    fn drop(&mut self) {
        if let Err(e) = self.device.wait_value_patient(self.value, self.device.default_timeout(), "a copy to a host buffer") {
            log::error!("copy to a host buffer still pending at drop ({e}); leaking its command pool");
            return;
        }
        destroy_pool(&self.device, self.pool);
    }
}

/// Records and submits `src[src_offset..+n] → dst[dst_offset..]` (dst: a host's buffer),
/// with barriers making earlier engine writes visible and the copy visible to later work.
pub(crate) fn submit_copy(
    device: &Device,
    what: &str,
    src: Arc<Buffer>,
    src_offset: u64,
    dst: vk::Buffer,
    dst_offset: u64,
    n: u64,
) -> Result<PendingCopy> {
    // SAFETY (in the closure): both buffers outlive the copy (the source is kept alive by the PendingCopy).
    let (pool, cb) = record_one_shot(device, what, |cb| unsafe {
        device.raw.cmd_copy_buffer(cb, src.raw, dst, &[vk::BufferCopy { src_offset, dst_offset, size: n }])
    })?;
    match device.submit(&[cb], what) {
        Ok(value) => Ok(PendingCopy { device: device.clone(), pool, value, _src: src }),
        Err(e) => {
            destroy_pool(device, pool);
            Err(e)
        }
    }
}

/// A full memory barrier: earlier writes visible to later reads and writes (host included).
///
/// # Safety
/// `cb` must be recording.
unsafe fn record_barrier(raw: &ash::Device, cb: vk::CommandBuffer) {
    let mb = [vk::MemoryBarrier2::default()
        .src_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
        .src_access_mask(vk::AccessFlags2::MEMORY_WRITE)
        .dst_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS | vk::PipelineStageFlags2::HOST)
        .dst_access_mask(vk::AccessFlags2::MEMORY_READ | vk::AccessFlags2::MEMORY_WRITE | vk::AccessFlags2::HOST_READ)];
    // SAFETY: the caller's command buffer is recording.
    unsafe { raw.cmd_pipeline_barrier2(cb, &vk::DependencyInfo::default().memory_barriers(&mb)) };
}
