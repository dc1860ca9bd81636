//! Instance and device: selection, features, validation, the queue and its timeline.
//!
//! A [`Device`] either owns its Vulkan instance and device ([`Device::new`]) or borrows a
//! host application's ([`Device::from_external`], the render-farm embedding path), in
//! which case it never destroys them.
use crate::error::{EngineError, Result, VkResultExt};
pub use crate::interop::{HostEnabled, QueueLock};
use crate::interop::{MutexQueueLock, SemaphoreSignal, SemaphoreWait};
use crate::kernel::KernelCache;
use crate::tier::{self, CoopMatShape, CoopType, KernelTier, KERNELS_ENV};
use ash::vk;
use gpu_allocator::vulkan::{Allocator, AllocatorCreateDesc};
use std::ffi::{c_void, CStr, CString};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Serialises the calls that make the Khronos validation layer touch its table of
/// command-buffer debug labels. The layer (at least Debian 12's 1.3.239) erases a command
/// buffer's labels, when the command buffer is freed, without the lock that guards the
/// table while labels are added (newer layers take it): a command pool destroyed on one
/// thread while another thread records labels can corrupt the table, and the process then
/// dies in the layer (seen in a test binary whose tests share one device: a null pointer
/// inside an unordered_map lookup in the layer's command-buffer Destroy). So every label
/// begin/end, command-buffer begin, and destruction of a command pool or a device goes
/// through this one process-wide lock (devices on one instance share the layer's table).
/// Uncontended, it costs nothing measurable next to the calls it guards.
static CB_LABELS: Mutex<()> = Mutex::new(());

/// The guard of [`CB_LABELS`].
pub(crate) fn cb_labels_lock() -> MutexGuard<'static, ()> {
    CB_LABELS.lock().unwrap_or_else(|e| e.into_inner())
}

const VALIDATION_LAYER: &CStr = c"VK_LAYER_KHRONOS_validation";

/// How to create a device.
#[derive(Debug, Clone, Default)]
pub struct DeviceOptions {
    /// Device index or case-insensitive name substring. `None`: `DSTYLE_DEVICE`, then
    /// the best device (discrete > integrated > virtual > CPU).
    pub selector: Option<String>,
    /// Enable the Khronos validation layer. `None`: on when `DSTYLE_VALIDATION=1`.
    pub validation: Option<bool>,
    /// Where to persist the `VkPipelineCache`. `None`: `$XDG_CACHE_HOME/dstyle-vk` or
    /// `~/.cache/dstyle-vk`; `DSTYLE_PIPELINE_CACHE=off` disables persistence.
    pub pipeline_cache_dir: Option<std::path::PathBuf>,
    /// Kernel tier for the ops that have several (GEMM, convolution). `None`:
    /// `DSTYLE_KERNELS`, else the device's default (see [`crate::tier`]).
    pub kernels: Option<KernelTier>,
}

/// Optional capabilities this engine uses when present. Kernels pick variants from these.
#[derive(Debug, Clone, Copy, Default)]
pub struct Features {
    /// 16-bit storage buffers (f16 tensors).
    pub storage_f16: bool,
    /// f16 arithmetic in shaders.
    pub shader_f16: bool,
    /// 64-bit integers in shaders (radix-sort keys).
    pub shader_int64: bool,
    /// `atomicAdd` on f32 in storage buffers (scatter of gradients).
    pub atomic_float_add: bool,
    /// Buffer device addresses.
    pub buffer_device_address: bool,
    /// Pipelines may require a subgroup size.
    pub subgroup_size_control: bool,
    /// Pipelines may require full subgroups.
    pub compute_full_subgroups: bool,
    /// Timestamp queries on the compute queue.
    pub timestamps: bool,
    /// `VK_KHR_cooperative_matrix` with its `cooperativeMatrix` feature (enabled when
    /// present; the coopmat kernels use it only with the f16 shape in
    /// [`DeviceInfo::coopmat_shape`]).
    pub cooperative_matrix: bool,
    /// `VK_KHR_external_memory_fd`: results exportable as an opaque fd
    /// ([`crate::Buffer::new_exportable`]).
    pub external_memory_fd: bool,
    /// `VK_KHR_external_semaphore_fd`: the engine's timeline exportable as an opaque fd
    /// (where the driver can export timeline semaphores; [`Device::export_timeline_fd`]).
    pub external_semaphore_fd: bool,
    /// `VK_EXT_memory_budget`: the memory pre-check uses what is free now
    /// ([`Device::memory_available`]) instead of the heap size.
    pub memory_budget: bool,
}

/// Limits and facts that matter to kernels.
#[derive(Debug, Clone)]
pub struct DeviceInfo {
    /// Device name.
    pub name: String,
    /// Driver name and info.
    pub driver: String,
    /// Vulkan API version the device reports.
    pub api_version: u32,
    /// Device type.
    pub device_type: vk::PhysicalDeviceType,
    /// Vendor and device ids.
    pub vendor_id: u32,
    /// Device id.
    pub device_id: u32,
    /// Pipeline cache UUID.
    pub pipeline_cache_uuid: [u8; 16],
    /// Default subgroup size.
    pub subgroup_size: u32,
    /// Subgroup size range when `subgroup_size_control` is on.
    pub subgroup_size_range: (u32, u32),
    /// `maxStorageBufferRange`: the most bytes one storage-buffer descriptor may cover.
    pub max_storage_buffer_range: u64,
    /// `minStorageBufferOffsetAlignment`.
    pub min_storage_offset_alignment: u64,
    /// `maxMemoryAllocationSize`.
    pub max_allocation_size: u64,
    /// `maxComputeWorkGroupCount`.
    pub max_workgroup_count: [u32; 3],
    /// `maxComputeWorkGroupInvocations`.
    pub max_workgroup_invocations: u32,
    /// `maxComputeSharedMemorySize`.
    pub max_shared_memory: u32,
    /// `maxPushConstantsSize`.
    pub max_push_constants: u32,
    /// Nanoseconds per timestamp tick.
    pub timestamp_period_ns: f32,
    /// Size of the largest device-local heap.
    pub device_local_heap: u64,
    /// Every shape `vkGetPhysicalDeviceCooperativeMatrixPropertiesKHR` lists (empty
    /// without `VK_KHR_cooperative_matrix`).
    pub coopmat_shapes: Vec<CoopMatShape>,
    /// The shape the coopmat kernels use, when listed: f16 × f16 + f32, 16×16×16,
    /// subgroup scope ([`tier::pick_coopmat_shape`]).
    pub coopmat_shape: Option<CoopMatShape>,
    /// `VkPhysicalDeviceIDProperties::deviceUUID` (what `--device uuid:…` matches).
    pub device_uuid: [u8; 16],
    /// `VkPhysicalDeviceIDProperties::driverUUID` (external memory and semaphores are
    /// shared only between devices with equal device and driver UUIDs).
    pub driver_uuid: [u8; 16],
    /// PCI address from `VK_EXT_pci_bus_info`, where the device has it (what
    /// `--device pci:…` matches).
    pub pci: Option<PciAddress>,
}

/// A PCI address `domain:bus:device.function` (`VK_EXT_pci_bus_info`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PciAddress {
    /// PCI domain.
    pub domain: u32,
    /// Bus.
    pub bus: u32,
    /// Device.
    pub device: u32,
    /// Function.
    pub function: u32,
}

impl std::fmt::Display for PciAddress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:04x}:{:02x}:{:02x}.{:x}", self.domain, self.bus, self.device, self.function)
    }
}

impl std::str::FromStr for PciAddress {
    type Err = String;
    /// `DDDD:BB:DD.F` or `BB:DD.F` (domain 0), hexadecimal as `lspci` and `nvidia-smi` print it.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("'{s}' is not a PCI address (want DOMAIN:BUS:DEVICE.FUNCTION in hex, e.g. 0000:65:00.0)");
        let (rest, function) = s.trim().rsplit_once('.').ok_or_else(bad)?;
        let parts: Vec<&str> = rest.split(':').collect();
        let (domain, bus, device) = match parts.as_slice() {
            [d, b, v] => (*d, *b, *v),
            [b, v] => ("0", *b, *v),
            _ => return Err(bad()),
        };
        let hex = |x: &str| u32::from_str_radix(x, 16).map_err(|_| bad());
        Ok(PciAddress { domain: hex(domain)?, bus: hex(bus)?, device: hex(device)?, function: hex(function)? })
    }
}

/// Formats a UUID as `8-4-4-4-12` lowercase hex (the form `nvidia-smi -L` prints after `GPU-`).
pub fn format_uuid(u: &[u8; 16]) -> String {
    let h: String = u.iter().map(|b| format!("{b:02x}")).collect();
    format!("{}-{}-{}-{}-{}", &h[0..8], &h[8..12], &h[12..16], &h[16..20], &h[20..32])
}

/// Collected validation-layer messages.
#[derive(Debug, Default)]
pub struct ValidationLog {
    errors: AtomicUsize,
    warnings: AtomicUsize,
    messages: Mutex<Vec<String>>,
}

impl ValidationLog {
    /// Number of validation errors so far.
    pub fn error_count(&self) -> usize {
        self.errors.load(Ordering::SeqCst)
    }
    /// Number of validation warnings so far.
    pub fn warning_count(&self) -> usize {
        self.warnings.load(Ordering::SeqCst)
    }
    /// The error messages so far (at most the first 100 are kept).
    pub fn messages(&self) -> Vec<String> {
        self.messages.lock().unwrap().clone()
    }
}

unsafe extern "system" fn debug_callback(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    types: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    user: *mut c_void,
) -> vk::Bool32 {
    // SAFETY: `user` is the `ValidationLog` kept alive by the device for the messenger's life.
    let log = unsafe { &*(user as *const ValidationLog) };
    // SAFETY: the layer passes a valid callback-data pointer for the duration of the call.
    let msg = unsafe {
        let d = &*data;
        if d.p_message.is_null() {
            String::new()
        } else {
            CStr::from_ptr(d.p_message).to_string_lossy().into_owned()
        }
    };
    if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR) {
        log.errors.fetch_add(1, Ordering::SeqCst);
        eprintln!("[vulkan validation error] {msg}");
        let mut m = log.messages.lock().unwrap();
        if m.len() < 100 {
            m.push(msg);
        }
    } else if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::WARNING)
        && types.contains(vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION)
    {
        log.warnings.fetch_add(1, Ordering::SeqCst);
        log::warn!("[vulkan validation warning] {msg}");
    }
    vk::FALSE
}

/// A host application's Vulkan objects to build an engine on (the embedding path).
///
/// Vulkan cannot be asked what a `VkDevice` was created with, so the host states what it
/// enabled in [`ExternalDevice::enabled`] and [`Device::from_external`] checks that
/// against what the engine needs ([`crate::interop::requirements`] lists it: ask before
/// creating the device) and against what the physical device supports, failing with an
/// error that names each missing piece. The engine never destroys these objects.
#[derive(Clone)]
pub struct ExternalDevice {
    /// The loader entry.
    pub entry: ash::Entry,
    /// The host's instance.
    pub instance: ash::Instance,
    /// The physical device the host's device was created on.
    pub physical_device: vk::PhysicalDevice,
    /// The host's device.
    pub device: ash::Device,
    /// Family of `queue`; must support compute.
    pub queue_family_index: u32,
    /// The queue the engine submits to. Vulkan requires external synchronisation of
    /// queues: if the host also submits to it, it passes a [`QueueLock`] in `queue_lock`.
    pub queue: vk::Queue,
    /// What the host enabled (API version, extensions, features).
    pub enabled: HostEnabled,
    /// How the engine gets exclusive use of `queue` around each `vkQueueSubmit2`. `None`:
    /// a lock of the engine's own (the host then must not use the queue itself).
    pub queue_lock: Option<Arc<dyn QueueLock>>,
    /// The host's VMA allocator (`vk-mem`): when set, the engine allocates its memory
    /// through it instead of its own gpu-allocator.
    #[cfg(feature = "vk-mem")]
    pub vma: Option<Arc<vk_mem::Allocator>>,
}

impl ExternalDevice {
    /// The host's objects with nothing declared enabled yet; fill [`ExternalDevice::enabled`].
    pub fn new(
        entry: ash::Entry,
        instance: ash::Instance,
        physical_device: vk::PhysicalDevice,
        device: ash::Device,
        queue_family_index: u32,
        queue: vk::Queue,
    ) -> ExternalDevice {
        ExternalDevice {
            entry,
            instance,
            physical_device,
            device,
            queue_family_index,
            queue,
            enabled: HostEnabled::default(),
            queue_lock: None,
            #[cfg(feature = "vk-mem")]
            vma: None,
        }
    }
}

pub(crate) struct Timeline {
    pub semaphore: vk::Semaphore,
    /// Last value handed to a submission.
    pub last: u64,
}

/// Shared state of a device. Use through [`Device`] (a cheap, clonable handle).
pub struct DeviceInner {
    pub(crate) entry: ash::Entry,
    pub(crate) instance: ash::Instance,
    pub(crate) physical: vk::PhysicalDevice,
    pub(crate) raw: ash::Device,
    pub(crate) queue_family: u32,
    pub(crate) queue: vk::Queue,
    queue_lock: Arc<dyn QueueLock>,
    pub(crate) timeline: Mutex<Timeline>,
    pub(crate) timeline_sem: vk::Semaphore,
    /// Whether the timeline was created exportable (opaque fd).
    timeline_exportable: bool,
    /// Host semaphores the next submission waits on ([`Device::wait_before_next_submit`]).
    pending_waits: Mutex<Vec<SemaphoreWait>>,
    pub(crate) allocator: Mutex<Option<Allocator>>,
    #[cfg(feature = "vk-mem")]
    pub(crate) vma: Option<Arc<vk_mem::Allocator>>,
    pub(crate) debug_utils: Option<ash::ext::debug_utils::Device>,
    debug_instance: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    validation: Arc<ValidationLog>,
    pub(crate) info: DeviceInfo,
    pub(crate) features: Features,
    pub(crate) kernels: KernelCache,
    owned: bool,
    pub(crate) recorded_command_buffers: AtomicU64,
    pub(crate) next_id: AtomicU64,
    pub(crate) default_timeout: Duration,
    /// The highest timeline value of a submitted graph replay that may JIT-compile kernels
    /// at their first dispatch (a CPU driver, no warm-up): until the timeline passes it,
    /// plain host waits do not count time spent behind it ([`Device::wait_value_patient`]).
    pub(crate) cold_until: AtomicU64,
    tier: KernelTier,
    /// Set when a wait timed out or the device was lost: what is in flight may never
    /// finish, so nothing that it may use is destroyed any more (see [`Device::faulted`]).
    faulted: AtomicBool,
    /// Live Vulkan objects the engine created ([`Device::live_objects`]).
    pub(crate) live: LiveCounters,
}

/// Counters of the Vulkan objects the engine holds (tests read them to prove that a long
/// run does not leak).
#[derive(Debug, Default)]
pub(crate) struct LiveCounters {
    pub(crate) buffers: AtomicU64,
    pub(crate) buffer_bytes: AtomicU64,
    pub(crate) command_pools: AtomicU64,
    pub(crate) descriptor_pools: AtomicU64,
    pub(crate) query_pools: AtomicU64,
}

/// How many Vulkan objects the engine holds on a device right now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LiveObjects {
    /// Buffers (each with its memory).
    pub buffers: u64,
    /// Bytes of those buffers.
    pub buffer_bytes: u64,
    /// Command pools (one per recorded graph, plus transfers in progress).
    pub command_pools: u64,
    /// Descriptor pools (one per recorded graph).
    pub descriptor_pools: u64,
    /// Timestamp query pools.
    pub query_pools: u64,
    /// Compute pipelines (cached for the device's life).
    pub pipelines: u64,
}

/// A Vulkan device with its queue, allocator, pipeline cache and timeline semaphore.
#[derive(Clone)]
pub struct Device(pub(crate) Arc<DeviceInner>);

impl std::fmt::Debug for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Device({})", self.0.info.name)
    }
}

impl std::ops::Deref for Device {
    type Target = DeviceInner;
    fn deref(&self) -> &DeviceInner {
        &self.0
    }
}

/// A physical device as listed by [`enumerate_devices`].
#[derive(Debug, Clone)]
pub struct AdapterInfo {
    /// Index in enumeration order (what `--device N` takes).
    pub index: usize,
    /// Facts about it.
    pub info: DeviceInfo,
    /// Optional features it supports.
    pub features: Features,
    /// Device-local memory free when listed (`VK_EXT_memory_budget`; `None` without it).
    pub memory_free_now: Option<u64>,
}

impl AdapterInfo {
    /// `index: name (uuid …, pci …)`, as device-not-found errors list it.
    pub fn describe(&self) -> String {
        let pci = self.info.pci.map(|p| format!(", pci {p}")).unwrap_or_default();
        format!("{}: {} (uuid {}{pci})", self.index, self.info.name, format_uuid(&self.info.device_uuid))
    }
}

/// What `--device` / `DSTYLE_DEVICE` / [`DeviceOptions::selector`] names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceSelector {
    /// `N`: the index in enumeration order.
    Index(usize),
    /// `uuid:…`: the device UUID (32 hex digits, dashes and a `GPU-` prefix ignored;
    /// a unique prefix of at least 8 digits is enough).
    Uuid(String),
    /// `pci:DDDD:BB:DD.F` (or `pci:BB:DD.F`): the PCI address (`VK_EXT_pci_bus_info`).
    Pci(PciAddress),
    /// Anything else: a case-insensitive substring of the device name.
    Name(String),
}

impl DeviceSelector {
    /// Parses a selector; a malformed `uuid:` or `pci:` one is an error saying why.
    pub fn parse(sel: &str) -> std::result::Result<DeviceSelector, String> {
        let sel = sel.trim();
        let lower = sel.to_lowercase();
        if let Some(u) = lower.strip_prefix("uuid:") {
            let hex: String = u.trim().trim_start_matches("gpu-").chars().filter(|c| *c != '-').collect();
            if hex.len() < 8 || hex.len() > 32 || !hex.chars().all(|c| c.is_ascii_hexdigit()) {
                return Err(format!(
                    "'{sel}': a device UUID is 32 hex digits (dashes allowed; at least the first 8), as `dstyle-vk info` prints it"
                ));
            }
            return Ok(DeviceSelector::Uuid(hex));
        }
        if let Some(p) = lower.strip_prefix("pci:") {
            return p.parse::<PciAddress>().map(DeviceSelector::Pci);
        }
        Ok(match sel.parse::<usize>() {
            Ok(i) => DeviceSelector::Index(i),
            Err(_) => DeviceSelector::Name(lower),
        })
    }

    /// Whether `a` is the device this selector names.
    pub fn matches(&self, a: &AdapterInfo) -> bool {
        match self {
            DeviceSelector::Index(i) => a.index == *i,
            DeviceSelector::Uuid(hex) => format_uuid(&a.info.device_uuid).replace('-', "").starts_with(hex.as_str()),
            DeviceSelector::Pci(p) => a.info.pci == Some(*p),
            DeviceSelector::Name(n) => a.info.name.to_lowercase().contains(n.as_str()),
        }
    }
}

fn load_entry() -> Result<ash::Entry> {
    // SAFETY: loading the system Vulkan loader; no other code runs during the load.
    unsafe { ash::Entry::load() }.map_err(|e| EngineError::NoLoader(e.to_string()))
}

fn create_instance(entry: &ash::Entry, validation: bool) -> Result<(ash::Instance, bool)> {
    // SAFETY: plain enumeration calls on a loaded entry.
    let layers = unsafe { entry.enumerate_instance_layer_properties() }.vk(|| "enumerating instance layers".into())?;
    let exts = unsafe { entry.enumerate_instance_extension_properties(None) }.vk(|| "enumerating instance extensions".into())?;
    let has_ext = |name: &CStr| exts.iter().any(|e| e.extension_name_as_c_str().is_ok_and(|n| n == name));
    let has_validation = layers.iter().any(|l| l.layer_name_as_c_str().is_ok_and(|n| n == VALIDATION_LAYER));
    if validation && !has_validation {
        return Err(EngineError::NoValidationLayer);
    }
    let debug_utils = has_ext(ash::ext::debug_utils::NAME);
    let app = vk::ApplicationInfo::default().application_name(c"dstyle-vk").engine_name(c"dstyle-engine").api_version(vk::API_VERSION_1_3);
    let mut ext_names = vec![];
    if debug_utils {
        ext_names.push(ash::ext::debug_utils::NAME.as_ptr());
    }
    let layer_names = if validation { vec![VALIDATION_LAYER.as_ptr()] } else { vec![] };
    let ci = vk::InstanceCreateInfo::default().application_info(&app).enabled_extension_names(&ext_names).enabled_layer_names(&layer_names);
    // SAFETY: valid create info with pointers that outlive the call.
    let instance = unsafe { entry.create_instance(&ci, None) }.vk(|| "creating the Vulkan instance".into())?;
    Ok((instance, debug_utils))
}

fn query_adapter(entry: &ash::Entry, instance: &ash::Instance, pd: vk::PhysicalDevice, index: usize) -> Option<AdapterInfo> {
    // SAFETY: queries on a valid physical device.
    unsafe {
        let props = instance.get_physical_device_properties(pd);
        if props.api_version < vk::API_VERSION_1_3 {
            return None;
        }
        let exts = instance.enumerate_device_extension_properties(pd).unwrap_or_default();
        let has = |name: &CStr| exts.iter().any(|e| e.extension_name_as_c_str().is_ok_and(|n| n == name));
        let mut driver = vk::PhysicalDeviceDriverProperties::default();
        let mut sub = vk::PhysicalDeviceSubgroupProperties::default();
        let mut ssc = vk::PhysicalDeviceSubgroupSizeControlProperties::default();
        let mut idp = vk::PhysicalDeviceIDProperties::default();
        let mut pci = vk::PhysicalDevicePCIBusInfoPropertiesEXT::default();
        let has_pci = has(ash::ext::pci_bus_info::NAME);
        let mut p2 =
            vk::PhysicalDeviceProperties2::default().push_next(&mut driver).push_next(&mut sub).push_next(&mut ssc).push_next(&mut idp);
        if has_pci {
            p2 = p2.push_next(&mut pci);
        }
        instance.get_physical_device_properties2(pd, &mut p2);
        let props = p2.properties;

        let mut f11 = vk::PhysicalDeviceVulkan11Features::default();
        let mut f12 = vk::PhysicalDeviceVulkan12Features::default();
        let mut f13 = vk::PhysicalDeviceVulkan13Features::default();
        let mut fa = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default();
        let has_atomic_float = has(ash::ext::shader_atomic_float::NAME);
        let has_coopmat = has(ash::khr::cooperative_matrix::NAME);
        let mut fcm = vk::PhysicalDeviceCooperativeMatrixFeaturesKHR::default();
        let mut f2 = vk::PhysicalDeviceFeatures2::default().push_next(&mut f11).push_next(&mut f12).push_next(&mut f13);
        if has_atomic_float {
            f2 = f2.push_next(&mut fa);
        }
        if has_coopmat {
            f2 = f2.push_next(&mut fcm);
        }
        instance.get_physical_device_features2(pd, &mut f2);
        let base = f2.features;
        if f12.timeline_semaphore == 0 || f13.synchronization2 == 0 {
            return None;
        }
        let qf = instance.get_physical_device_queue_family_properties(pd);
        let family = qf.iter().position(|q| q.queue_flags.contains(vk::QueueFlags::COMPUTE))?;
        let mem = instance.get_physical_device_memory_properties(pd);
        let device_local_heap = mem.memory_heaps[..mem.memory_heap_count as usize]
            .iter()
            .filter(|h| h.flags.contains(vk::MemoryHeapFlags::DEVICE_LOCAL))
            .map(|h| h.size)
            .max()
            .unwrap_or(0);
        let mut maint3 = vk::PhysicalDeviceMaintenance3Properties::default();
        let mut p2b = vk::PhysicalDeviceProperties2::default().push_next(&mut maint3);
        instance.get_physical_device_properties2(pd, &mut p2b);

        let cooperative_matrix = has_coopmat && fcm.cooperative_matrix != 0;
        let coopmat_shapes = if cooperative_matrix { coopmat_shapes(entry, instance, pd) } else { vec![] };
        let coopmat_shape = tier::pick_coopmat_shape(&coopmat_shapes);
        let lim = props.limits;
        let name = props.device_name_as_c_str().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let drv = format!(
            "{} {}",
            driver.driver_name_as_c_str().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            driver.driver_info_as_c_str().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
        );
        let info = DeviceInfo {
            name,
            driver: drv.trim().to_string(),
            api_version: props.api_version,
            device_type: props.device_type,
            vendor_id: props.vendor_id,
            device_id: props.device_id,
            pipeline_cache_uuid: props.pipeline_cache_uuid,
            subgroup_size: sub.subgroup_size,
            subgroup_size_range: (ssc.min_subgroup_size, ssc.max_subgroup_size),
            max_storage_buffer_range: lim.max_storage_buffer_range as u64,
            min_storage_offset_alignment: lim.min_storage_buffer_offset_alignment,
            max_allocation_size: maint3.max_memory_allocation_size,
            max_workgroup_count: lim.max_compute_work_group_count,
            max_workgroup_invocations: lim.max_compute_work_group_invocations,
            max_shared_memory: lim.max_compute_shared_memory_size,
            max_push_constants: lim.max_push_constants_size,
            timestamp_period_ns: lim.timestamp_period,
            device_local_heap,
            coopmat_shapes,
            coopmat_shape,
            device_uuid: idp.device_uuid,
            driver_uuid: idp.driver_uuid,
            pci: has_pci.then_some(PciAddress {
                domain: pci.pci_domain,
                bus: pci.pci_bus,
                device: pci.pci_device,
                function: pci.pci_function,
            }),
        };
        let features = Features {
            storage_f16: f11.storage_buffer16_bit_access != 0,
            shader_f16: f12.shader_float16 != 0,
            shader_int64: base.shader_int64 != 0,
            atomic_float_add: has_atomic_float && fa.shader_buffer_float32_atomic_add != 0,
            buffer_device_address: f12.buffer_device_address != 0,
            subgroup_size_control: f13.subgroup_size_control != 0,
            compute_full_subgroups: f13.compute_full_subgroups != 0,
            timestamps: qf[family].timestamp_valid_bits > 0 && lim.timestamp_compute_and_graphics != 0,
            cooperative_matrix,
            external_memory_fd: has(ash::khr::external_memory_fd::NAME),
            external_semaphore_fd: has(ash::khr::external_semaphore_fd::NAME),
            memory_budget: has(ash::ext::memory_budget::NAME),
        };
        let memory_free_now = crate::interop::memory_available(instance, pd, features.memory_budget);
        Some(AdapterInfo { index, info, features, memory_free_now })
    }
}

/// [`query_adapter`] for the embedding checks.
pub(crate) fn query_adapter_pub(entry: &ash::Entry, instance: &ash::Instance, pd: vk::PhysicalDevice) -> Option<AdapterInfo> {
    query_adapter(entry, instance, pd, 0)
}

/// The cooperative-matrix shapes a device lists (empty when the query fails: the
/// coopmat kernels then run emulated, which is correct, only slow).
///
/// # Safety
/// `pd` must be a physical device of `instance`, which supports `VK_KHR_cooperative_matrix`.
unsafe fn coopmat_shapes(entry: &ash::Entry, instance: &ash::Instance, pd: vk::PhysicalDevice) -> Vec<CoopMatShape> {
    let cm = ash::khr::cooperative_matrix::Instance::new(entry, instance);
    // SAFETY: the extension is supported by `pd` (checked by the caller).
    let props = unsafe { cm.get_physical_device_cooperative_matrix_properties(pd) }.unwrap_or_default();
    props
        .iter()
        .map(|p| CoopMatShape {
            m: p.m_size,
            n: p.n_size,
            k: p.k_size,
            a: CoopType::from_vk(p.a_type),
            b: CoopType::from_vk(p.b_type),
            c: CoopType::from_vk(p.c_type),
            result: CoopType::from_vk(p.result_type),
            saturating: p.saturating_accumulation != 0,
            subgroup_scope: p.scope == vk::ScopeKHR::SUBGROUP,
        })
        .collect()
}

/// Lists the Vulkan devices this engine can use (Vulkan 1.3 with timeline semaphores and
/// synchronization2).
pub fn enumerate_devices() -> Result<Vec<AdapterInfo>> {
    crate::cpu::choose_vector_width();
    let entry = load_entry()?;
    let (instance, _) = create_instance(&entry, false)?;
    // SAFETY: the instance is valid; it is destroyed before returning.
    let pds = unsafe { instance.enumerate_physical_devices() }.vk(|| "enumerating physical devices".into());
    let out = pds.map(|pds| pds.iter().enumerate().filter_map(|(i, &pd)| query_adapter(&entry, &instance, pd, i)).collect());
    unsafe { instance.destroy_instance(None) };
    out
}

fn type_rank(t: vk::PhysicalDeviceType) -> u32 {
    match t {
        vk::PhysicalDeviceType::DISCRETE_GPU => 0,
        vk::PhysicalDeviceType::INTEGRATED_GPU => 1,
        vk::PhysicalDeviceType::VIRTUAL_GPU => 2,
        vk::PhysicalDeviceType::CPU => 3,
        _ => 4,
    }
}

fn env_flag(name: &str) -> Option<bool> {
    std::env::var(name).ok().map(|v| matches!(v.as_str(), "1" | "true" | "on" | "yes"))
}

impl Device {
    /// Creates an instance and a device, choosing the device by `options.selector`,
    /// `DSTYLE_DEVICE`, or preference (discrete first).
    pub fn new(options: &DeviceOptions) -> Result<Device> {
        crate::cpu::choose_vector_width();
        let validation = options.validation.or_else(|| env_flag("DSTYLE_VALIDATION")).unwrap_or(false);
        let entry = load_entry()?;
        let (instance, has_debug_utils) = create_instance(&entry, validation)?;
        let result = Self::new_on_instance(&entry, &instance, has_debug_utils, validation, options);
        if result.is_err() {
            // SAFETY: nothing else was created from this instance (or it was destroyed).
            unsafe { instance.destroy_instance(None) };
        }
        result
    }

    fn new_on_instance(
        entry: &ash::Entry,
        instance: &ash::Instance,
        has_debug_utils: bool,
        validation: bool,
        options: &DeviceOptions,
    ) -> Result<Device> {
        // SAFETY: valid instance.
        let pds = unsafe { instance.enumerate_physical_devices() }.vk(|| "enumerating physical devices".into())?;
        let adapters: Vec<_> =
            pds.iter().enumerate().filter_map(|(i, &pd)| query_adapter(entry, instance, pd, i).map(|a| (pd, a))).collect();
        if adapters.is_empty() {
            return Err(EngineError::NoDevice(format!(
                " ({} physical device(s), none with Vulkan 1.3, timeline semaphores and synchronization2)",
                pds.len()
            )));
        }
        let selector = options.selector.clone().or_else(|| std::env::var("DSTYLE_DEVICE").ok()).filter(|s| !s.is_empty());
        let (pd, adapter) = match &selector {
            Some(sel) => {
                let parsed = DeviceSelector::parse(sel).map_err(|reason| EngineError::BadOption { option: "--device".into(), reason })?;
                adapters.iter().find(|(_, a)| parsed.matches(a)).cloned().ok_or_else(|| EngineError::DeviceNotFound {
                    selector: sel.clone(),
                    available: adapters.iter().map(|(_, a)| a.describe()).collect::<Vec<_>>().join(", "),
                })?
            }
            None => adapters.iter().min_by_key(|(_, a)| (type_rank(a.info.device_type), a.index)).cloned().unwrap(),
        };
        let family = {
            // SAFETY: valid physical device.
            let qf = unsafe { instance.get_physical_device_queue_family_properties(pd) };
            // Prefer a compute-only family (async compute on GPUs), else any compute family.
            qf.iter()
                .position(|q| q.queue_flags.contains(vk::QueueFlags::COMPUTE) && !q.queue_flags.contains(vk::QueueFlags::GRAPHICS))
                .or_else(|| qf.iter().position(|q| q.queue_flags.contains(vk::QueueFlags::COMPUTE)))
                .unwrap() as u32
        };
        let f = adapter.features;
        let mut f11 = vk::PhysicalDeviceVulkan11Features::default().storage_buffer16_bit_access(f.storage_f16);
        let mut f12 = vk::PhysicalDeviceVulkan12Features::default()
            .timeline_semaphore(true)
            .shader_float16(f.shader_f16)
            .buffer_device_address(f.buffer_device_address);
        let mut f13 = vk::PhysicalDeviceVulkan13Features::default()
            .synchronization2(true)
            .subgroup_size_control(f.subgroup_size_control)
            .compute_full_subgroups(f.compute_full_subgroups);
        let mut fa = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default().shader_buffer_float32_atomic_add(true);
        let base = vk::PhysicalDeviceFeatures::default().shader_int64(f.shader_int64);
        let prio = [1.0f32];
        let qci = [vk::DeviceQueueCreateInfo::default().queue_family_index(family).queue_priorities(&prio)];
        let mut ext_names = vec![];
        if f.atomic_float_add {
            ext_names.push(ash::ext::shader_atomic_float::NAME.as_ptr());
        }
        let mut fcm = vk::PhysicalDeviceCooperativeMatrixFeaturesKHR::default().cooperative_matrix(true);
        if f.cooperative_matrix {
            ext_names.push(ash::khr::cooperative_matrix::NAME.as_ptr());
        }
        // Interop extensions (exportable results and timeline, the memory budget): no
        // cost when unused.
        for (on, name) in [
            (f.external_memory_fd, ash::khr::external_memory_fd::NAME),
            (f.external_semaphore_fd, ash::khr::external_semaphore_fd::NAME),
            (f.memory_budget, ash::ext::memory_budget::NAME),
        ] {
            if on {
                ext_names.push(name.as_ptr());
            }
        }
        let mut dci = vk::DeviceCreateInfo::default()
            .queue_create_infos(&qci)
            .enabled_extension_names(&ext_names)
            .enabled_features(&base)
            .push_next(&mut f11)
            .push_next(&mut f12)
            .push_next(&mut f13);
        if f.atomic_float_add {
            dci = dci.push_next(&mut fa);
        }
        if f.cooperative_matrix {
            dci = dci.push_next(&mut fcm);
        }
        // SAFETY: valid create info; features were checked as supported.
        let raw = unsafe { instance.create_device(pd, &dci, None) }.vk(|| format!("creating device '{}'", adapter.info.name))?;
        // SAFETY: the family index was requested with one queue.
        let queue = unsafe { raw.get_device_queue(family, 0) };
        let messenger = if has_debug_utils && validation {
            let du = ash::ext::debug_utils::Instance::new(entry, instance);
            Some(du)
        } else {
            None
        };
        #[cfg(feature = "vk-mem")]
        let vma = None;
        #[cfg(not(feature = "vk-mem"))]
        let vma = ();
        Self::assemble(
            entry.clone(),
            instance.clone(),
            pd,
            raw,
            family,
            queue,
            adapter,
            has_debug_utils,
            messenger,
            true,
            options,
            None,
            vma,
        )
    }

    /// Builds an engine on a host application's instance, device and queue, after
    /// checking [`ExternalDevice::enabled`] against the engine's requirements
    /// ([`crate::interop::requirements`]) and the device's support: the error lists
    /// every missing piece. The engine never destroys the host's objects; dropping the
    /// last [`Device`] handle waits for the engine's own submissions only (never
    /// `vkDeviceWaitIdle`) and frees what the engine created.
    pub fn from_external(ext: ExternalDevice, options: &DeviceOptions) -> Result<Device> {
        let mut adapter = crate::interop::check_host_device(&ext)?;
        let on = &ext.enabled;
        // Only what the host says it enabled may be used.
        let sup = adapter.features;
        let want = on.features;
        adapter.features = Features {
            storage_f16: sup.storage_f16 && want.storage_f16,
            shader_f16: sup.shader_f16 && want.shader_f16,
            shader_int64: sup.shader_int64 && want.shader_int64,
            atomic_float_add: sup.atomic_float_add && want.atomic_float_add && on.has_extension(ash::ext::shader_atomic_float::NAME),
            buffer_device_address: sup.buffer_device_address && want.buffer_device_address,
            subgroup_size_control: sup.subgroup_size_control && want.subgroup_size_control,
            compute_full_subgroups: sup.compute_full_subgroups && want.compute_full_subgroups,
            timestamps: sup.timestamps,
            cooperative_matrix: sup.cooperative_matrix && want.cooperative_matrix && on.has_extension(ash::khr::cooperative_matrix::NAME),
            external_memory_fd: sup.external_memory_fd && on.has_extension(ash::khr::external_memory_fd::NAME),
            external_semaphore_fd: sup.external_semaphore_fd && on.has_extension(ash::khr::external_semaphore_fd::NAME),
            // A physical-device query: usable wherever the device supports it.
            memory_budget: sup.memory_budget,
        };
        let lock = ext.queue_lock.clone();
        #[cfg(feature = "vk-mem")]
        let vma = ext.vma.clone();
        #[cfg(not(feature = "vk-mem"))]
        let vma = ();
        Self::assemble(
            ext.entry,
            ext.instance,
            ext.physical_device,
            ext.device,
            ext.queue_family_index,
            ext.queue,
            adapter,
            false,
            None,
            false,
            options,
            lock,
            vma,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        entry: ash::Entry,
        instance: ash::Instance,
        physical: vk::PhysicalDevice,
        raw: ash::Device,
        queue_family: u32,
        queue: vk::Queue,
        adapter: AdapterInfo,
        has_debug_utils: bool,
        messenger_loader: Option<ash::ext::debug_utils::Instance>,
        owned: bool,
        options: &DeviceOptions,
        queue_lock: Option<Arc<dyn QueueLock>>,
        #[cfg(feature = "vk-mem")] vma: Option<Arc<vk_mem::Allocator>>,
        #[cfg(not(feature = "vk-mem"))] _vma: (),
    ) -> Result<Device> {
        let validation = Arc::new(ValidationLog::default());
        let debug_instance = match messenger_loader {
            Some(du) => {
                let ci = vk::DebugUtilsMessengerCreateInfoEXT::default()
                    .message_severity(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR | vk::DebugUtilsMessageSeverityFlagsEXT::WARNING)
                    .message_type(
                        vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
                            | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE
                            | vk::DebugUtilsMessageTypeFlagsEXT::GENERAL,
                    )
                    .pfn_user_callback(Some(debug_callback))
                    .user_data(Arc::as_ptr(&validation) as *mut c_void);
                // SAFETY: the log outlives the messenger (destroyed first in Drop).
                let m = unsafe { du.create_debug_utils_messenger(&ci, None) }.vk(|| "creating the debug messenger".into())?;
                Some((du, m))
            }
            None => None,
        };
        let debug_utils = has_debug_utils.then(|| ash::ext::debug_utils::Device::new(&instance, &raw));
        let allocator = Allocator::new(&AllocatorCreateDesc {
            instance: instance.clone(),
            device: raw.clone(),
            physical_device: physical,
            debug_settings: Default::default(),
            buffer_device_address: adapter.features.buffer_device_address,
            allocation_sizes: Default::default(),
        })
        .map_err(|e| EngineError::Alloc { name: "allocator".into(), bytes: 0, reason: e.to_string() })?;
        // The timeline is created exportable (opaque fd) where the device can export
        // timeline semaphores; a host waits on it by handle either way.
        let timeline_exportable = adapter.features.external_semaphore_fd
            && crate::interop::timeline_exportable(&instance, physical, vk::ExternalSemaphoreHandleTypeFlags::OPAQUE_FD);
        let mut tci = vk::SemaphoreTypeCreateInfo::default().semaphore_type(vk::SemaphoreType::TIMELINE).initial_value(0);
        let mut eci = vk::ExportSemaphoreCreateInfo::default().handle_types(vk::ExternalSemaphoreHandleTypeFlags::OPAQUE_FD);
        let mut sci = vk::SemaphoreCreateInfo::default().push_next(&mut tci);
        if timeline_exportable {
            sci = sci.push_next(&mut eci);
        }
        // SAFETY: valid device.
        let timeline_sem = unsafe { raw.create_semaphore(&sci, None) }.vk(|| "creating the timeline semaphore".into())?;
        let kernels = KernelCache::new(&raw, &adapter.info, options.pipeline_cache_dir.clone())?;
        let tier = match options.kernels {
            Some(t) => t,
            None => match std::env::var(KERNELS_ENV) {
                Ok(v) if !v.trim().is_empty() => {
                    v.parse::<KernelTier>().map_err(|e| EngineError::BadOption { option: KERNELS_ENV.into(), reason: e.to_string() })?
                }
                _ => tier::default_tier(&adapter.info, &adapter.features),
            },
        };
        if tier == KernelTier::Coopmat && !tier::coopmat_native(&adapter.info, &adapter.features) {
            log::warn!(
                "kernel tier coopmat on '{}' without the f16 cooperative-matrix shape: its kernels run the emulated tile multiply",
                adapter.info.name
            );
        }
        let timeout_s = std::env::var("DSTYLE_TIMEOUT_S").ok().and_then(|v| v.parse::<u64>().ok()).unwrap_or(600);
        let inner = DeviceInner {
            entry,
            instance,
            physical,
            raw,
            queue_family,
            queue,
            queue_lock: queue_lock.unwrap_or_else(|| Arc::new(MutexQueueLock::default())),
            timeline: Mutex::new(Timeline { semaphore: timeline_sem, last: 0 }),
            timeline_sem,
            cold_until: AtomicU64::new(0),
            timeline_exportable,
            pending_waits: Mutex::new(Vec::new()),
            allocator: Mutex::new(Some(allocator)),
            #[cfg(feature = "vk-mem")]
            vma,
            debug_utils,
            debug_instance,
            validation,
            info: adapter.info,
            features: adapter.features,
            kernels,
            owned,
            recorded_command_buffers: AtomicU64::new(0),
            next_id: AtomicU64::new(1),
            default_timeout: Duration::from_secs(timeout_s),
            tier,
            faulted: AtomicBool::new(false),
            live: LiveCounters::default(),
        };
        let dev = Device(Arc::new(inner));
        dev.set_name(timeline_sem, "engine.timeline");
        Ok(dev)
    }

    /// Facts about the device.
    pub fn info(&self) -> &DeviceInfo {
        &self.0.info
    }
    /// Optional features enabled on the device.
    pub fn features(&self) -> &Features {
        &self.0.features
    }
    /// Whether the engine's buffers have device addresses (`bufferDeviceAddress`
    /// enabled, and memory from the engine's own allocator rather than a host's VMA),
    /// as [`crate::Graph::dispatch_addressed`] needs.
    pub fn addressable_buffers(&self) -> bool {
        #[cfg(feature = "vk-mem")]
        if self.0.vma.is_some() {
            return false;
        }
        self.0.features.buffer_device_address
    }
    /// The kernel tier ops use on this device: [`DeviceOptions::kernels`], else
    /// `DSTYLE_KERNELS`, else [`Device::default_kernel_tier`].
    pub fn kernel_tier(&self) -> KernelTier {
        self.0.tier
    }
    /// The tier this device would use without an override: `portable` on CPU devices,
    /// `tiled` on GPUs (`coopmat` stays opt-in until verified on hardware; see [`crate::tier`]).
    pub fn default_kernel_tier(&self) -> KernelTier {
        tier::default_tier(&self.0.info, &self.0.features)
    }
    /// Every tier that runs on this device (all three; `coopmat` is emulated where
    /// [`Device::coopmat_native`] is false).
    pub fn supported_tiers(&self) -> Vec<KernelTier> {
        tier::supported_tiers(&self.0.info, &self.0.features)
    }
    /// Whether the coopmat tier uses real cooperative matrices here (else its kernels
    /// run the emulated tile multiply).
    pub fn coopmat_native(&self) -> bool {
        tier::coopmat_native(&self.0.info, &self.0.features)
    }
    /// The validation-layer log (empty counters when validation is off).
    pub fn validation(&self) -> &ValidationLog {
        &self.0.validation
    }
    /// Whether the validation layer is on.
    pub fn validation_enabled(&self) -> bool {
        self.0.debug_instance.is_some()
    }
    /// The physical device.
    pub fn physical_device(&self) -> vk::PhysicalDevice {
        self.0.physical
    }
    /// The raw `ash` device, for hosts that interoperate.
    pub fn raw(&self) -> &ash::Device {
        &self.0.raw
    }
    /// How many command buffers graphs have recorded on this device (tests read this to
    /// prove replays do not re-record).
    pub fn command_buffers_recorded(&self) -> u64 {
        self.0.recorded_command_buffers.load(Ordering::SeqCst)
    }
    /// The default host-wait timeout (`DSTYLE_TIMEOUT_S`, 600 s unless set).
    pub fn default_timeout(&self) -> Duration {
        self.0.default_timeout
    }

    /// Waits until the timeline reaches `value`, allowing `timeout` of waiting **behind
    /// no compile**: while a graph replay submitted before `value` may still be
    /// JIT-compiling kernels at their first dispatch ([`Device::note_cold_submission`]),
    /// the clock does not run (up to the compile bound, [`crate::warmup::compile_timeout`]).
    /// Work that makes no progress marks of its own (uploads, downloads, all submitted work)
    /// waits with this: on lavapipe a download issued by one thread while another thread's
    /// first replay compiles queues behind that compile, which can outlast the default
    /// timeout without anything being hung.
    pub fn wait_value_patient(&self, value: u64, timeout: Duration, what: &str) -> Result<()> {
        let start = Instant::now();
        let slice = timeout.clamp(Duration::from_millis(1), Duration::from_millis(250));
        let mut idle_since = Instant::now();
        loop {
            match self.wait_value(value, slice, what) {
                Err(EngineError::Timeout { .. }) => {
                    if self.patient_for(value, start) {
                        idle_since = Instant::now();
                    } else if idle_since.elapsed() >= timeout {
                        return Err(EngineError::Timeout { what: what.to_string(), waited_ms: timeout.as_millis() as u64 });
                    }
                }
                other => return other,
            }
        }
    }

    /// Whether a wait for `value` that began at `start` should not count the time now:
    /// a replay before it may be compiling, the device has not faulted, and the compile
    /// bound has not passed.
    pub(crate) fn patient_for(&self, value: u64, start: Instant) -> bool {
        !self.faulted() && self.cold_in_flight(value) && start.elapsed() < crate::warmup::compile_timeout(self)
    }

    /// Whether a replay submitted before timeline value `before` may still be compiling
    /// kernels at their first dispatch ([`Device::note_cold_submission`]).
    pub(crate) fn cold_in_flight(&self, before: u64) -> bool {
        let cold = self.0.cold_until.load(Ordering::SeqCst);
        cold > 0 && cold < before && self.completed_value().map_or(true, |done| done < cold)
    }

    /// Records that the submission with timeline value `value` may JIT-compile kernels
    /// at their first dispatch (see [`Device::wait_value_patient`]).
    pub(crate) fn note_cold_submission(&self, value: u64) {
        self.0.cold_until.fetch_max(value, Ordering::SeqCst);
    }

    /// Whether the device has faulted: a host wait timed out or the device was lost.
    /// Submitted work may then never finish, so from here on the engine destroys nothing
    /// that work may use (graphs, buffers, the device itself are leaked when dropped: the
    /// process is expected to exit or to drop the device). A retry needs a new device.
    pub fn faulted(&self) -> bool {
        self.0.faulted.load(Ordering::SeqCst)
    }

    /// Marks the device faulted ([`Device::faulted`]).
    pub fn mark_faulted(&self) {
        self.0.faulted.store(true, Ordering::SeqCst);
    }

    /// The Vulkan objects the engine holds on this device now.
    pub fn live_objects(&self) -> LiveObjects {
        let l = &self.0.live;
        LiveObjects {
            buffers: l.buffers.load(Ordering::SeqCst),
            buffer_bytes: l.buffer_bytes.load(Ordering::SeqCst),
            command_pools: l.command_pools.load(Ordering::SeqCst),
            descriptor_pools: l.descriptor_pools.load(Ordering::SeqCst),
            query_pools: l.query_pools.load(Ordering::SeqCst),
            pipelines: self.0.kernels.len() as u64,
        }
    }

    pub(crate) fn next_id(&self) -> u64 {
        self.0.next_id.fetch_add(1, Ordering::Relaxed)
    }

    /// Gives a Vulkan object a debug name (no-op without debug utils).
    pub fn set_name<H: vk::Handle>(&self, handle: H, name: &str) {
        if let Some(du) = &self.0.debug_utils {
            let Ok(cname) = CString::new(name.replace('\0', " ")) else {
                return;
            };
            let info = vk::DebugUtilsObjectNameInfoEXT::default().object_handle(handle).object_name(&cname);
            // SAFETY: valid handle of this device.
            let _ = unsafe { du.set_debug_utils_object_name(&info) };
        }
    }

    /// Submits command buffers, signalling the timeline with a fresh value, and returns it.
    pub(crate) fn submit(&self, cbs: &[vk::CommandBuffer], what: &str) -> Result<u64> {
        self.submit_after(cbs, &[], what)
    }

    /// As [`Device::submit`], the work first waiting on other timeline semaphores reaching
    /// the given values (a host's semaphores, or another queue's).
    pub(crate) fn submit_after(&self, cbs: &[vk::CommandBuffer], waits: &[(vk::Semaphore, u64)], what: &str) -> Result<u64> {
        let waits: Vec<SemaphoreWait> = waits.iter().map(|&(s, v)| SemaphoreWait::timeline(s, v)).collect();
        self.submit_sync(cbs, &waits, &[], what)
    }

    /// Submits command buffers that first wait on `waits` (host semaphores, binary or
    /// timeline, plus any queued by [`Device::wait_before_next_submit`]) and then signal
    /// the engine's timeline with a fresh value (returned) and `signals`. The queue is
    /// held through the [`QueueLock`] for the `vkQueueSubmit2` call only.
    pub(crate) fn submit_sync(
        &self,
        cbs: &[vk::CommandBuffer],
        waits: &[SemaphoreWait],
        signals: &[SemaphoreSignal],
        what: &str,
    ) -> Result<u64> {
        let mut tl = self.0.timeline.lock().unwrap();
        let mut pending = self.0.pending_waits.lock().unwrap();
        let value = tl.last + 1;
        let cb_infos: Vec<_> = cbs.iter().map(|&cb| vk::CommandBufferSubmitInfo::default().command_buffer(cb)).collect();
        let mut sig =
            vec![vk::SemaphoreSubmitInfo::default().semaphore(tl.semaphore).value(value).stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)];
        sig.extend(signals.iter().map(|s| s.info()));
        let wait: Vec<_> = pending.iter().chain(waits).map(|w| w.info()).collect();
        let submit = [vk::SubmitInfo2::default().wait_semaphore_infos(&wait).command_buffer_infos(&cb_infos).signal_semaphore_infos(&sig)];
        let mut res = vk::Result::SUCCESS;
        let (raw, queue) = (&self.0.raw, self.0.queue);
        self.0.queue_lock.with_queue(&mut || {
            // SAFETY: the queue lock gives exclusive use of the queue; command buffers are executable.
            res = match unsafe { raw.queue_submit2(queue, &submit, vk::Fence::null()) } {
                Ok(()) => vk::Result::SUCCESS,
                Err(e) => e,
            };
        });
        if res == vk::Result::ERROR_DEVICE_LOST {
            self.mark_faulted();
        }
        if res != vk::Result::SUCCESS {
            return Err(EngineError::Vk { what: format!("submitting {what}"), result: res });
        }
        pending.clear();
        tl.last = value;
        Ok(value)
    }

    /// Makes the engine's next submission (whatever it is: a replay, an upload) wait on a
    /// host semaphore — binary (signalled by a host submit before that one) or timeline
    /// (reaching a value). This is how a host gates a whole job on its own GPU work
    /// without threading semaphores through the job API.
    pub fn wait_before_next_submit(&self, wait: SemaphoreWait) {
        self.0.pending_waits.lock().unwrap().push(wait);
    }

    /// The engine's timeline semaphore: every engine submission signals it with a fresh
    /// value ([`Device::last_submitted`]). A host waits on it in its own submits (or with
    /// `vkWaitSemaphores`) to consume results on the GPU.
    pub fn timeline_semaphore(&self) -> vk::Semaphore {
        self.0.timeline_sem
    }

    /// Whether the timeline was created exportable as an opaque fd (the device has
    /// `VK_KHR_external_semaphore_fd`, enabled, and can export timeline semaphores).
    pub fn timeline_exportable(&self) -> bool {
        self.0.timeline_exportable
    }

    /// The timeline value most recently handed to a submission.
    pub fn last_submitted(&self) -> u64 {
        self.0.timeline.lock().unwrap().last
    }

    /// The timeline value the device has reached.
    pub fn completed_value(&self) -> Result<u64> {
        // SAFETY: valid semaphore.
        unsafe { self.0.raw.get_semaphore_counter_value(self.0.timeline_sem) }.vk(|| "reading the timeline".into())
    }

    /// Waits until the timeline reaches `value`, or fails with [`EngineError::Timeout`].
    pub fn wait_value(&self, value: u64, timeout: Duration, what: &str) -> Result<()> {
        let sems = [self.0.timeline_sem];
        let vals = [value];
        let wi = vk::SemaphoreWaitInfo::default().semaphores(&sems).values(&vals);
        let ns = u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX);
        // SAFETY: valid semaphore; waiting on the host.
        match unsafe { self.0.raw.wait_semaphores(&wi, ns) } {
            Ok(()) => Ok(()),
            Err(vk::Result::TIMEOUT) => Err(EngineError::Timeout { what: what.to_string(), waited_ms: timeout.as_millis() as u64 }),
            Err(result) => {
                if result == vk::Result::ERROR_DEVICE_LOST {
                    self.mark_faulted();
                }
                Err(EngineError::Vk { what: format!("waiting for {what}"), result })
            }
        }
    }

    /// Waits for all submitted work.
    pub fn wait_idle(&self) -> Result<()> {
        let v = self.last_submitted();
        self.wait_value_patient(v, self.default_timeout(), "all submitted work")
    }
}

impl Drop for DeviceInner {
    fn drop(&mut self) {
        if self.faulted.load(Ordering::SeqCst) {
            // Work may still be queued (a hung or lost device): waiting for the device
            // could block forever and destroying it under that work is undefined. Leak it;
            // the driver reclaims everything when the process exits.
            log::error!("device '{}' faulted: its Vulkan objects are leaked, not destroyed", self.info.name);
            return;
        }
        // SAFETY: the last handle is gone; nothing else uses these objects.
        unsafe {
            // Only the engine's own work: a host device may be busy with the host's (never
            // vkDeviceWaitIdle on it). Every engine submission signals the timeline.
            let last = self.timeline.lock().map(|t| t.last).unwrap_or(0);
            let sems = [self.timeline_sem];
            let vals = [last];
            let ns = u64::try_from(self.default_timeout.as_nanos()).unwrap_or(u64::MAX);
            if let Err(e) = self.raw.wait_semaphores(&vk::SemaphoreWaitInfo::default().semaphores(&sems).values(&vals), ns) {
                // Destroying what may still run would be undefined behaviour: leak it.
                log::error!("engine device dropped while its work may still run ({e}); leaking its Vulkan objects");
                return;
            }
            self.kernels.destroy(&self.raw);
            self.raw.destroy_semaphore(self.timeline_sem, None);
            drop(self.allocator.lock().unwrap().take());
            if self.owned {
                let _labels = cb_labels_lock();
                self.raw.destroy_device(None);
                if let Some((du, m)) = self.debug_instance.take() {
                    du.destroy_debug_utils_messenger(m, None);
                }
                self.instance.destroy_instance(None);
            }
        }
        let _ = &self.entry;
    }
}
