//! Embedding on a host's Vulkan device: what the host must enable ([`requirements`]),
//! what it says it enabled ([`HostEnabled`], checked by [`Device::from_external`]), queue
//! sharing ([`QueueLock`]), GPU-side synchronisation with the host ([`SemaphoreWait`],
//! [`SemaphoreSignal`], the engine's timeline by handle or exported as an fd) and the
//! memory budget.
//!
//! Results leave the engine without a round trip through files either as external memory
//! ([`crate::Buffer::new_exportable`], [`crate::Tensor::export`]) or copied into a
//! host-provided buffer ([`crate::Tensor::copy_to_host_buffer`]).
use crate::device::{AdapterInfo, Device, ExternalDevice};
use crate::error::{EngineError, Result, VkResultExt};
use ash::vk;
use std::ffi::CStr;
use std::os::fd::{FromRawFd, OwnedFd};
use std::sync::Mutex;

/// Exclusive use of a queue the host shares with the engine. Vulkan requires queue
/// submissions to be externally synchronised; the engine calls
/// [`QueueLock::with_queue`] around each of its `vkQueueSubmit2` calls, and the host's
/// implementation holds its own queue lock while running the closure.
pub trait QueueLock: Send + Sync + std::panic::RefUnwindSafe {
    /// Runs `submit` while nobody else submits to (or presents on) the queue.
    fn with_queue(&self, submit: &mut dyn FnMut());
}

/// The engine's own queue lock (when the host does not share the queue).
#[derive(Debug, Default)]
pub struct MutexQueueLock(Mutex<()>);

impl QueueLock for MutexQueueLock {
    fn with_queue(&self, submit: &mut dyn FnMut()) {
        let _g = self.0.lock().unwrap_or_else(|p| p.into_inner());
        submit();
    }
}

/// A [`QueueLock`] from a closure (the host's lock around the engine's submit).
pub struct QueueLockFn<F: Fn(&mut dyn FnMut()) + Send + Sync + std::panic::RefUnwindSafe>(pub F);

impl<F: Fn(&mut dyn FnMut()) + Send + Sync + std::panic::RefUnwindSafe> QueueLock for QueueLockFn<F> {
    fn with_queue(&self, submit: &mut dyn FnMut()) {
        (self.0)(submit)
    }
}

/// What a host enabled on the `VkDevice` it hands to [`Device::from_external`].
#[derive(Debug, Clone, Default)]
pub struct HostEnabled {
    /// The `apiVersion` of the host's instance (`VkApplicationInfo::apiVersion`); at
    /// least 1.3.
    pub api_version: u32,
    /// The device extensions it enabled (`VkDeviceCreateInfo::ppEnabledExtensionNames`).
    pub extensions: Vec<String>,
    /// `VkPhysicalDeviceVulkan12Features::timelineSemaphore` (required).
    pub timeline_semaphore: bool,
    /// `VkPhysicalDeviceVulkan13Features::synchronization2` (required).
    pub synchronization2: bool,
    /// The rest: `shader_int64` is required, the others optional (faster paths).
    pub features: crate::Features,
}

impl HostEnabled {
    /// Whether `name` is among the enabled extensions.
    pub fn has_extension(&self, name: &CStr) -> bool {
        let n = name.to_string_lossy();
        self.extensions.iter().any(|e| *e == n)
    }
}

/// What kind of thing a [`Requirement`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RequirementKind {
    /// The Vulkan API version (instance and device).
    ApiVersion,
    /// A queue family with compute.
    Queue,
    /// A device extension (`ppEnabledExtensionNames`).
    Extension,
    /// A device feature (a `VkPhysicalDevice*Features` member).
    Feature,
}

/// One thing the engine needs (or uses when present) on a host's device.
#[derive(Debug, Clone)]
pub struct Requirement {
    /// What it is.
    pub kind: RequirementKind,
    /// The Vulkan name: `VK_KHR_external_memory_fd`, `VkPhysicalDeviceVulkan12Features::timelineSemaphore`, …
    pub name: &'static str,
    /// Needed (`true`) or optional (a faster path or an interop feature).
    pub required: bool,
    /// Whether this physical device supports it.
    pub supported: bool,
    /// What the engine uses it for.
    pub purpose: &'static str,
}

/// Everything the engine needs from a device it is given, and what it uses when present.
#[derive(Debug, Clone)]
pub struct Requirements {
    /// The list, required first.
    pub items: Vec<Requirement>,
}

impl Requirements {
    /// Required items the device does not support (the engine cannot run there).
    pub fn unsupported(&self) -> Vec<&Requirement> {
        self.items.iter().filter(|r| r.required && !r.supported).collect()
    }
    /// The device extensions to enable: the required ones and the supported optional ones.
    pub fn extensions(&self) -> Vec<&'static str> {
        self.items.iter().filter(|r| r.kind == RequirementKind::Extension && (r.required || r.supported)).map(|r| r.name).collect()
    }
    /// What a host declares after enabling everything this list says to enable (every
    /// required item and every supported optional one) on this device.
    pub fn all_enabled(&self) -> HostEnabled {
        let on = |n: &str| self.items.iter().any(|r| r.name == n && (r.required || r.supported));
        HostEnabled {
            api_version: vk::API_VERSION_1_3,
            extensions: self.extensions().iter().map(|s| s.to_string()).collect(),
            timeline_semaphore: true,
            synchronization2: true,
            features: crate::Features {
                storage_f16: on(F_STORAGE16),
                shader_f16: on(F_FLOAT16),
                shader_int64: true,
                atomic_float_add: on(F_ATOMIC_ADD),
                buffer_device_address: false,
                subgroup_size_control: on(F_SSC),
                compute_full_subgroups: on(F_FULL_SUBGROUPS),
                timestamps: true,
                cooperative_matrix: on(F_COOPMAT),
                external_memory_fd: on(E_MEMORY_FD),
                external_semaphore_fd: on(E_SEMAPHORE_FD),
                memory_budget: on(E_BUDGET),
            },
        }
    }
}

impl std::fmt::Display for Requirements {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for r in &self.items {
            writeln!(
                f,
                "{:8} {:9} {:3} {} — {}",
                if r.required { "required" } else { "optional" },
                format!("{:?}", r.kind).to_lowercase(),
                if r.supported { "yes" } else { "no" },
                r.name,
                r.purpose
            )?;
        }
        Ok(())
    }
}

const F_TIMELINE: &str = "VkPhysicalDeviceVulkan12Features::timelineSemaphore";
const F_SYNC2: &str = "VkPhysicalDeviceVulkan13Features::synchronization2";
const F_INT64: &str = "VkPhysicalDeviceFeatures::shaderInt64";
const F_STORAGE16: &str = "VkPhysicalDeviceVulkan11Features::storageBuffer16BitAccess";
const F_FLOAT16: &str = "VkPhysicalDeviceVulkan12Features::shaderFloat16";
const F_SSC: &str = "VkPhysicalDeviceVulkan13Features::subgroupSizeControl";
const F_FULL_SUBGROUPS: &str = "VkPhysicalDeviceVulkan13Features::computeFullSubgroups";
const F_ATOMIC_ADD: &str = "VkPhysicalDeviceShaderAtomicFloatFeaturesEXT::shaderBufferFloat32AtomicAdd";
const F_COOPMAT: &str = "VkPhysicalDeviceCooperativeMatrixFeaturesKHR::cooperativeMatrix";
const E_ATOMIC: &str = "VK_EXT_shader_atomic_float";
const E_COOPMAT: &str = "VK_KHR_cooperative_matrix";
const E_MEMORY_FD: &str = "VK_KHR_external_memory_fd";
const E_SEMAPHORE_FD: &str = "VK_KHR_external_semaphore_fd";
const E_BUDGET: &str = "VK_EXT_memory_budget";

/// What the engine needs from `physical_device` and what it uses when present, each with
/// whether the device supports it. A host calls this before creating its `VkDevice`,
/// enables [`Requirements::extensions`] and the features listed, and declares them in
/// [`ExternalDevice::enabled`] ([`Requirements::all_enabled`] is that declaration when
/// everything supported is enabled).
pub fn requirements(instance: &ash::Instance, physical_device: vk::PhysicalDevice) -> Requirements {
    // SAFETY: queries on a valid physical device.
    let (props, exts, qf) = unsafe {
        (
            instance.get_physical_device_properties(physical_device),
            instance.enumerate_device_extension_properties(physical_device).unwrap_or_default(),
            instance.get_physical_device_queue_family_properties(physical_device),
        )
    };
    let has = |n: &str| exts.iter().any(|e| e.extension_name_as_c_str().is_ok_and(|x| x.to_bytes() == n.as_bytes()));
    let mut f11 = vk::PhysicalDeviceVulkan11Features::default();
    let mut f12 = vk::PhysicalDeviceVulkan12Features::default();
    let mut f13 = vk::PhysicalDeviceVulkan13Features::default();
    let mut fa = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default();
    let mut fcm = vk::PhysicalDeviceCooperativeMatrixFeaturesKHR::default();
    let api13 = props.api_version >= vk::API_VERSION_1_3;
    let base = if api13 {
        let mut f2 = vk::PhysicalDeviceFeatures2::default().push_next(&mut f11).push_next(&mut f12).push_next(&mut f13);
        if has(E_ATOMIC) {
            f2 = f2.push_next(&mut fa);
        }
        if has(E_COOPMAT) {
            f2 = f2.push_next(&mut fcm);
        }
        // SAFETY: valid physical device; the chain's structs are supported (1.3, extensions checked).
        unsafe { instance.get_physical_device_features2(physical_device, &mut f2) };
        f2.features
    } else {
        vk::PhysicalDeviceFeatures::default()
    };
    let b = |v: vk::Bool32| v != 0;
    let r = |kind, name, required, supported, purpose| Requirement { kind, name, required, supported, purpose };
    use RequirementKind::*;
    let items = vec![
        r(ApiVersion, "Vulkan 1.3", true, api13, "core synchronization2 and the 1.3 feature structs"),
        r(
            Queue,
            "a queue family with VK_QUEUE_COMPUTE_BIT",
            true,
            qf.iter().any(|q| q.queue_flags.contains(vk::QueueFlags::COMPUTE)),
            "every engine submission",
        ),
        r(Feature, F_TIMELINE, true, b(f12.timeline_semaphore), "the engine's timeline semaphore (submission order, host waits)"),
        r(Feature, F_SYNC2, true, b(f13.synchronization2), "vkQueueSubmit2 and the graph's derived barriers"),
        r(
            Feature,
            F_INT64,
            true,
            b(base.shader_int64),
            "deterministic 64-bit fixed-point gradient sums (splat backward, guided attention)",
        ),
        r(Feature, F_STORAGE16, false, b(f11.storage_buffer16_bit_access), "f16 tensors (half the memory of the model and activations)"),
        r(Feature, F_FLOAT16, false, b(f12.shader_float16), "f16 arithmetic in shaders"),
        r(Feature, F_SSC, false, b(f13.subgroup_size_control), "kernels that require a subgroup size"),
        r(Feature, F_FULL_SUBGROUPS, false, b(f13.compute_full_subgroups), "kernels that require full subgroups"),
        r(Extension, E_ATOMIC, false, has(E_ATOMIC), "native float atomics (with the feature below)"),
        r(Feature, F_ATOMIC_ADD, false, has(E_ATOMIC) && b(fa.shader_buffer_float32_atomic_add), "faster gradient scatters"),
        r(Extension, E_COOPMAT, false, has(E_COOPMAT), "the coopmat kernel tier on hardware (with the feature below)"),
        r(Feature, F_COOPMAT, false, has(E_COOPMAT) && b(fcm.cooperative_matrix), "tensor-core GEMM and convolution"),
        r(Extension, E_MEMORY_FD, false, has(E_MEMORY_FD), "results exported as external memory (opaque fd)"),
        r(Extension, E_SEMAPHORE_FD, false, has(E_SEMAPHORE_FD), "the timeline semaphore exported as an opaque fd"),
        r(
            Extension,
            E_BUDGET,
            false,
            has(E_BUDGET),
            "the memory pre-check uses what is free now (nothing to enable: a physical-device query)",
        ),
    ];
    Requirements { items }
}

/// Checks a host's declaration against [`requirements`] and the device; returns the
/// adapter facts with the supported features (the caller intersects them with what was
/// enabled).
pub(crate) fn check_host_device(ext: &ExternalDevice) -> Result<AdapterInfo> {
    let req = requirements(&ext.instance, ext.physical_device);
    let on = &ext.enabled;
    // SAFETY: queries on a valid physical device.
    let props = unsafe { ext.instance.get_physical_device_properties(ext.physical_device) };
    let name = props.device_name_as_c_str().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let mut problems: Vec<String> =
        req.unsupported().iter().map(|r| format!("the device does not support {} (needed for {})", r.name, r.purpose)).collect();
    let ver = |v: u32| format!("{}.{}", vk::api_version_major(v), vk::api_version_minor(v));
    if on.api_version < vk::API_VERSION_1_3 {
        problems.push(format!(
            "the host declares API version {} (HostEnabled::api_version); create the instance with apiVersion 1.3 or later",
            ver(on.api_version)
        ));
    }
    // SAFETY: valid physical device.
    let qf = unsafe { ext.instance.get_physical_device_queue_family_properties(ext.physical_device) };
    match qf.get(ext.queue_family_index as usize) {
        None => problems.push(format!("queue family {} does not exist (the device has {})", ext.queue_family_index, qf.len())),
        Some(q) if !q.queue_flags.contains(vk::QueueFlags::COMPUTE) => {
            problems.push(format!("queue family {} has no VK_QUEUE_COMPUTE_BIT ({:?})", ext.queue_family_index, q.queue_flags))
        }
        _ => {}
    }
    if ext.queue == vk::Queue::null() {
        problems.push("the queue handle is VK_NULL_HANDLE".into());
    }
    for (enabled, n) in [(on.timeline_semaphore, F_TIMELINE), (on.synchronization2, F_SYNC2), (on.features.shader_int64, F_INT64)] {
        if !enabled {
            problems.push(format!("the host did not enable {n} (required)"));
        }
    }
    // Declared optional features must be supported (else the host's declaration is wrong).
    let f = &on.features;
    for (enabled, n) in [
        (f.storage_f16, F_STORAGE16),
        (f.shader_f16, F_FLOAT16),
        (f.subgroup_size_control, F_SSC),
        (f.compute_full_subgroups, F_FULL_SUBGROUPS),
        (f.atomic_float_add, F_ATOMIC_ADD),
        (f.cooperative_matrix, F_COOPMAT),
    ] {
        if enabled && !req.items.iter().any(|r| r.name == n && r.supported) {
            problems.push(format!("the host declares {n} enabled, but the device does not support it"));
        }
    }
    for e in &on.extensions {
        // SAFETY: valid physical device.
        let exts = unsafe { ext.instance.enumerate_device_extension_properties(ext.physical_device) }.unwrap_or_default();
        if !exts.iter().any(|x| x.extension_name_as_c_str().is_ok_and(|n| n.to_bytes() == e.as_bytes())) {
            problems.push(format!("the host declares extension {e} enabled, but the device does not support it"));
        }
    }
    for (need, e) in [(f.atomic_float_add, E_ATOMIC), (f.cooperative_matrix, E_COOPMAT)] {
        if need && !on.extensions.iter().any(|x| x == e) {
            problems.push(format!("a feature of {e} is declared enabled but the extension is not in HostEnabled::extensions"));
        }
    }
    // Cross-check the declaration where Vulkan lets us: a device command of an extension
    // that was not enabled has no entry point.
    for (e, cmd) in [(E_MEMORY_FD, c"vkGetMemoryFdKHR"), (E_SEMAPHORE_FD, c"vkGetSemaphoreFdKHR")] {
        if on.extensions.iter().any(|x| x == e) {
            // SAFETY: valid device and a NUL-terminated name.
            let p = unsafe { (ext.instance.fp_v1_0().get_device_proc_addr)(ext.device.handle(), cmd.as_ptr()) };
            if p.is_none() {
                problems.push(format!(
                    "the host declares {e} enabled, but the device has no {} entry point (not enabled at vkCreateDevice?)",
                    cmd.to_string_lossy()
                ));
            }
        }
    }
    if !problems.is_empty() {
        return Err(EngineError::HostDevice { device: name, problems: problems.join("; ") });
    }
    crate::device::query_adapter_pub(&ext.entry, &ext.instance, ext.physical_device).ok_or_else(|| EngineError::MissingFeature {
        device: name,
        what: "Vulkan 1.3 with timeline semaphores and synchronization2".into(),
    })
}

/// Whether `pd` can export a timeline semaphore with `handle` (driver capability; the
/// extension must also be enabled).
pub(crate) fn timeline_exportable(instance: &ash::Instance, pd: vk::PhysicalDevice, handle: vk::ExternalSemaphoreHandleTypeFlags) -> bool {
    let mut tci = vk::SemaphoreTypeCreateInfo::default().semaphore_type(vk::SemaphoreType::TIMELINE);
    let info = vk::PhysicalDeviceExternalSemaphoreInfo::default().handle_type(handle).push_next(&mut tci);
    let mut props = vk::ExternalSemaphoreProperties::default();
    // SAFETY: valid physical device (core 1.1 query).
    unsafe { instance.get_physical_device_external_semaphore_properties(pd, &info, &mut props) };
    props.external_semaphore_features.contains(vk::ExternalSemaphoreFeatureFlags::EXPORTABLE)
}

/// A semaphore a submission waits on.
#[derive(Debug, Clone, Copy)]
pub struct SemaphoreWait {
    /// The semaphore (the host's).
    pub semaphore: vk::Semaphore,
    /// For a timeline semaphore the value to wait for; ignored for a binary one.
    pub value: u64,
    /// The stages that wait (`ALL_COMMANDS` unless narrowed).
    pub stages: vk::PipelineStageFlags2,
}

impl SemaphoreWait {
    /// Wait until a timeline semaphore reaches `value`.
    pub fn timeline(semaphore: vk::Semaphore, value: u64) -> SemaphoreWait {
        SemaphoreWait { semaphore, value, stages: vk::PipelineStageFlags2::ALL_COMMANDS }
    }
    /// Wait for (and unsignal) a binary semaphore signalled by an earlier submission.
    pub fn binary(semaphore: vk::Semaphore) -> SemaphoreWait {
        SemaphoreWait { semaphore, value: 0, stages: vk::PipelineStageFlags2::ALL_COMMANDS }
    }
    pub(crate) fn info(&self) -> vk::SemaphoreSubmitInfo<'static> {
        vk::SemaphoreSubmitInfo::default().semaphore(self.semaphore).value(self.value).stage_mask(self.stages)
    }
}

/// A semaphore a submission signals besides the engine's timeline.
#[derive(Debug, Clone, Copy)]
pub struct SemaphoreSignal {
    /// The semaphore (the host's).
    pub semaphore: vk::Semaphore,
    /// For a timeline semaphore the value to set; ignored for a binary one.
    pub value: u64,
}

impl SemaphoreSignal {
    pub(crate) fn info(&self) -> vk::SemaphoreSubmitInfo<'static> {
        vk::SemaphoreSubmitInfo::default().semaphore(self.semaphore).value(self.value).stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
    }
}

impl Device {
    /// Exports the engine's timeline semaphore as an opaque fd (a new fd per call, owned
    /// by the caller) for another device or process to import. Fails, saying why, where
    /// [`Device::timeline_exportable`] is false.
    pub fn export_timeline_fd(&self) -> Result<OwnedFd> {
        if !self.timeline_exportable() {
            return Err(EngineError::MissingFeature {
                device: self.info().name.clone(),
                what: if self.features().external_semaphore_fd {
                    "exportable timeline semaphores (VK_KHR_external_semaphore_fd is enabled, but the driver cannot export a timeline as an opaque fd)".into()
                } else {
                    "VK_KHR_external_semaphore_fd (not supported, or not enabled by the host)".into()
                },
            });
        }
        let loader = ash::khr::external_semaphore_fd::Device::new(&self.instance, &self.raw);
        let gi =
            vk::SemaphoreGetFdInfoKHR::default().semaphore(self.timeline_sem).handle_type(vk::ExternalSemaphoreHandleTypeFlags::OPAQUE_FD);
        // SAFETY: the semaphore was created exportable as an opaque fd.
        let fd = unsafe { loader.get_semaphore_fd(&gi) }.vk(|| "exporting the timeline semaphore".into())?;
        // SAFETY: vkGetSemaphoreFdKHR returns a new fd owned by the caller.
        Ok(unsafe { OwnedFd::from_raw_fd(fd) })
    }

    /// Device-local memory the engine may still allocate: with `VK_EXT_memory_budget`
    /// the largest device-local heap's budget less its current usage (what is free now,
    /// other processes included), otherwise that heap's size.
    pub fn memory_available(&self) -> u64 {
        memory_available(&self.instance, self.physical, self.features().memory_budget).unwrap_or(self.info().device_local_heap)
    }
}

/// `budget - usage` of the largest device-local heap, where `VK_EXT_memory_budget` is there.
pub fn memory_available(instance: &ash::Instance, pd: vk::PhysicalDevice, has_budget: bool) -> Option<u64> {
    if !has_budget {
        return None;
    }
    let mut budget = vk::PhysicalDeviceMemoryBudgetPropertiesEXT::default();
    let mut p2 = vk::PhysicalDeviceMemoryProperties2::default().push_next(&mut budget);
    // SAFETY: valid physical device supporting VK_EXT_memory_budget.
    unsafe { instance.get_physical_device_memory_properties2(pd, &mut p2) };
    let mem = p2.memory_properties;
    (0..mem.memory_heap_count as usize)
        .filter(|&h| mem.memory_heaps[h].flags.contains(vk::MemoryHeapFlags::DEVICE_LOCAL))
        .max_by_key(|&h| mem.memory_heaps[h].size)
        .map(|h| budget.heap_budget[h].saturating_sub(budget.heap_usage[h]))
        .filter(|&b| b > 0)
}
