//! The embedding path on lavapipe: a host creates its own instance (validation on, its
//! own messenger), device and queue; the engine checks what the host enabled, shares the
//! queue through the host's lock, waits on host semaphores, lets host submits wait on its
//! timeline, exports results as external memory and its timeline as an fd, and on drop
//! waits for its own work only.
use ash::vk;
use dstyle_engine::interop::{requirements, QueueLockFn, RequirementKind, SemaphoreWait};
use dstyle_engine::{DType, Device, DeviceOptions, DeviceSelector, ExternalDevice, Graph, HostEnabled, Tensor};
use dstyle_kernels::core::fill;
use std::ffi::{c_void, CStr, CString};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;

static HOST_VALIDATION_ERRORS: AtomicUsize = AtomicUsize::new(0);
static HOST_MESSAGES: Mutex<Vec<String>> = Mutex::new(Vec::new());

unsafe extern "system" fn host_callback(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    _types: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    _user: *mut c_void,
) -> vk::Bool32 {
    if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR) {
        HOST_VALIDATION_ERRORS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: the layer passes valid callback data for the call's duration.
        let msg = unsafe { CStr::from_ptr((*data).p_message).to_string_lossy().into_owned() };
        eprintln!("[host validation error] {msg}");
        HOST_MESSAGES.lock().unwrap().push(msg);
    }
    vk::FALSE
}

/// A host application: instance with validation and a messenger, one device, one queue.
struct Host {
    entry: ash::Entry,
    instance: ash::Instance,
    messenger: (ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT),
    pd: vk::PhysicalDevice,
    family: u32,
}

impl Host {
    fn new() -> Host {
        // SAFETY: plain Vulkan setup; destroyed in Drop.
        unsafe {
            let entry = ash::Entry::load().unwrap();
            let app = vk::ApplicationInfo::default().api_version(vk::API_VERSION_1_3);
            let layers = [c"VK_LAYER_KHRONOS_validation".as_ptr()];
            let exts = [ash::ext::debug_utils::NAME.as_ptr()];
            let ci = vk::InstanceCreateInfo::default().application_info(&app).enabled_layer_names(&layers).enabled_extension_names(&exts);
            let instance = entry.create_instance(&ci, None).expect("a Vulkan instance with the validation layer");
            let du = ash::ext::debug_utils::Instance::new(&entry, &instance);
            let mci = vk::DebugUtilsMessengerCreateInfoEXT::default()
                .message_severity(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR)
                .message_type(vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION | vk::DebugUtilsMessageTypeFlagsEXT::GENERAL)
                .pfn_user_callback(Some(host_callback));
            let m = du.create_debug_utils_messenger(&mci, None).unwrap();
            let pd = instance.enumerate_physical_devices().unwrap()[0];
            let family = instance
                .get_physical_device_queue_family_properties(pd)
                .iter()
                .position(|q| q.queue_flags.contains(vk::QueueFlags::COMPUTE))
                .unwrap() as u32;
            Host { entry, instance, messenger: (du, m), pd, family }
        }
    }

    /// A device with what `enabled` declares (the truth about what is enabled).
    fn device(&self, enabled: &HostEnabled) -> ash::Device {
        let f = &enabled.features;
        let mut f11 = vk::PhysicalDeviceVulkan11Features::default().storage_buffer16_bit_access(f.storage_f16);
        let mut f12 =
            vk::PhysicalDeviceVulkan12Features::default().timeline_semaphore(enabled.timeline_semaphore).shader_float16(f.shader_f16);
        let mut f13 = vk::PhysicalDeviceVulkan13Features::default()
            .synchronization2(enabled.synchronization2)
            .subgroup_size_control(f.subgroup_size_control)
            .compute_full_subgroups(f.compute_full_subgroups);
        let mut fa = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default().shader_buffer_float32_atomic_add(true);
        let base = vk::PhysicalDeviceFeatures::default().shader_int64(f.shader_int64);
        let names: Vec<CString> = enabled.extensions.iter().map(|e| CString::new(e.as_str()).unwrap()).collect();
        let ptrs: Vec<_> = names.iter().map(|n| n.as_ptr()).collect();
        let prio = [1.0];
        let qci = [vk::DeviceQueueCreateInfo::default().queue_family_index(self.family).queue_priorities(&prio)];
        let mut dci = vk::DeviceCreateInfo::default()
            .queue_create_infos(&qci)
            .enabled_extension_names(&ptrs)
            .enabled_features(&base)
            .push_next(&mut f11)
            .push_next(&mut f12)
            .push_next(&mut f13);
        if f.atomic_float_add {
            dci = dci.push_next(&mut fa);
        }
        // SAFETY: valid create info (features as the requirements list says are supported).
        unsafe { self.instance.create_device(self.pd, &dci, None) }.unwrap()
    }

    fn external(&self, dev: &ash::Device, enabled: HostEnabled) -> ExternalDevice {
        // SAFETY: the family was requested with one queue.
        let queue = unsafe { dev.get_device_queue(self.family, 0) };
        let mut ext = ExternalDevice::new(self.entry.clone(), self.instance.clone(), self.pd, dev.clone(), self.family, queue);
        ext.enabled = enabled;
        ext
    }

    fn everything(&self) -> HostEnabled {
        requirements(&self.instance, self.pd).all_enabled()
    }
}

impl Drop for Host {
    fn drop(&mut self) {
        // SAFETY: every device of this instance was destroyed by the test.
        unsafe {
            self.messenger.0.destroy_debug_utils_messenger(self.messenger.1, None);
            self.instance.destroy_instance(None);
        }
        let n = HOST_VALIDATION_ERRORS.load(Ordering::SeqCst);
        if !std::thread::panicking() {
            assert_eq!(n, 0, "host validation errors: {:#?}", HOST_MESSAGES.lock().unwrap());
        }
    }
}

/// # Safety
/// `dev` must be idle and not used afterwards.
unsafe fn destroy(dev: &ash::Device) {
    // SAFETY: the caller's contract.
    unsafe {
        dev.device_wait_idle().unwrap();
        dev.destroy_device(None);
    }
}

fn timeline(dev: &ash::Device, initial: u64) -> vk::Semaphore {
    let mut t = vk::SemaphoreTypeCreateInfo::default().semaphore_type(vk::SemaphoreType::TIMELINE).initial_value(initial);
    // SAFETY: valid device.
    unsafe { dev.create_semaphore(&vk::SemaphoreCreateInfo::default().push_next(&mut t), None) }.unwrap()
}

fn filled(d: &Device, name: &str, n: usize, v: f32) -> Tensor {
    let t = Tensor::new(d, name, &[n], DType::F32).unwrap();
    let mut g = Graph::new(d, name);
    fill(&mut g, &format!("{name}.fill"), &t, v).unwrap();
    g.build().unwrap().run().unwrap();
    t
}

/// The requirements list names everything, says what lavapipe supports, and a host
/// device that lacks a required feature, declares an unsupported extension or names a
/// bad queue family is refused with every problem named.
#[test]
fn host_device_is_checked_against_the_requirements() {
    let host = Host::new();
    let req = requirements(&host.instance, host.pd);
    let text = req.to_string();
    for name in ["Vulkan 1.3", "timelineSemaphore", "synchronization2", "shaderInt64", "VK_KHR_external_memory_fd", "VK_EXT_memory_budget"]
    {
        assert!(text.contains(name), "requirements must list {name}:\n{text}");
    }
    assert!(req.unsupported().is_empty(), "lavapipe has everything required:\n{text}");
    assert!(req.items.iter().any(|r| !r.required && r.kind == RequirementKind::Extension));
    assert!(req.extensions().contains(&"VK_KHR_external_memory_fd"), "lavapipe supports external memory fd:\n{text}");

    // Honest host without shaderInt64, and with a wrong API version and queue family.
    let mut enabled = host.everything();
    enabled.features.shader_int64 = false;
    let dev = host.device(&enabled);
    let mut ext = host.external(&dev, enabled.clone());
    ext.enabled.api_version = vk::API_VERSION_1_2;
    ext.queue_family_index = 99;
    let e = Device::from_external(ext, &DeviceOptions::default()).unwrap_err().to_string();
    assert!(e.contains("shaderInt64") && e.contains("API version 1.2") && e.contains("queue family 99"), "{e}");
    // A declared extension the device does not have.
    let mut ext = host.external(&dev, host.everything());
    ext.enabled.extensions.push("VK_NV_no_such_extension".into());
    let e = Device::from_external(ext, &DeviceOptions::default()).unwrap_err().to_string();
    assert!(e.contains("VK_NV_no_such_extension"), "{e}");
    // SAFETY: nothing else uses it.
    unsafe { destroy(&dev) };
}

/// The engine on a host device with everything enabled: it runs, uses only what was
/// declared, shares the queue through the host's lock, and dropping it does not wait for
/// the host's own pending work (a submit blocked on a host semaphore).
#[test]
fn engine_on_a_host_device_waits_for_its_own_work_only() {
    let host = Host::new();
    let mut enabled = host.everything();
    enabled.features.storage_f16 = false; // declared off: the engine must not use it
    let dev = host.device(&enabled);
    let host_lock = Arc::new(Mutex::new(0usize));
    let mut ext = host.external(&dev, enabled);
    let queue = ext.queue;
    let l = host_lock.clone();
    ext.queue_lock = Some(Arc::new(QueueLockFn(move |submit: &mut dyn FnMut()| {
        let mut g = l.lock().unwrap();
        *g += 1;
        submit();
    })));
    let d = Device::from_external(ext, &DeviceOptions::default()).unwrap();
    assert!(!d.features().storage_f16 && d.features().shader_int64, "only what the host enabled");
    let t = filled(&d, "host.t", 33, 1.5);
    assert_eq!(t.download_f32(&d).unwrap(), vec![1.5; 33]);
    assert!(*host_lock.lock().unwrap() >= 2, "every engine submit goes through the host's lock");

    // The host's own work, blocked until the host signals its semaphore.
    let gate = timeline(&dev, 0);
    let waits = [vk::SemaphoreSubmitInfo::default().semaphore(gate).value(1).stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)];
    {
        let _g = host_lock.lock().unwrap();
        // SAFETY: the host holds its queue lock; an empty batch that waits on the gate.
        unsafe { dev.queue_submit2(queue, &[vk::SubmitInfo2::default().wait_semaphore_infos(&waits)], vk::Fence::null()) }.unwrap();
    }
    drop(t);
    let (tx, rx) = mpsc::channel();
    let dropper = std::thread::spawn(move || {
        drop(d);
        tx.send(()).unwrap();
    });
    let dropped = rx.recv_timeout(Duration::from_secs(60));
    // Unblock the host's work either way, so a failure does not hang the test.
    // SAFETY: host-side signal of the host's timeline.
    unsafe { dev.signal_semaphore(&vk::SemaphoreSignalInfo::default().semaphore(gate).value(1)) }.unwrap();
    dropper.join().unwrap();
    assert!(dropped.is_ok(), "dropping the engine waited for the host's pending work (vkDeviceWaitIdle?)");
    // SAFETY: the engine is gone; the host's objects are still valid.
    unsafe {
        dev.device_wait_idle().unwrap();
        dev.destroy_semaphore(gate, None);
        destroy(&dev);
    }
}

/// GPU-side synchronisation both ways: engine work gated on a host timeline value and a
/// host binary semaphore; a host submit that waits on the engine's timeline reads what
/// the engine wrote (copied into the host's buffer without a host-side wait).
#[test]
fn host_and_engine_wait_on_each_other_on_the_gpu() {
    let host = Host::new();
    let enabled = host.everything();
    let dev = host.device(&enabled);
    let ext = host.external(&dev, enabled);
    let queue = ext.queue;
    let d = Device::from_external(ext, &DeviceOptions::default()).unwrap();
    let n = 1000usize;
    let t = Tensor::new(&d, "sync.t", &[n], DType::F32).unwrap();
    t.upload_f32(&d, &vec![-1.0; n]).unwrap();
    let mut g = Graph::new(&d, "sync");
    fill(&mut g, "sync.fill", &t, 7.25).unwrap();
    let exec = g.build().unwrap();

    // A host binary semaphore signalled by a host submit, and a host timeline at 0.
    // SAFETY: valid device.
    let binary = unsafe { dev.create_semaphore(&vk::SemaphoreCreateInfo::default(), None) }.unwrap();
    let gate = timeline(&dev, 0);
    let sig = [vk::SemaphoreSubmitInfo::default().semaphore(binary).stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)];
    // SAFETY: nothing else submits now (the engine's own lock is not shared with this
    // host, which only submits between engine calls on this thread).
    unsafe { dev.queue_submit2(queue, &[vk::SubmitInfo2::default().signal_semaphore_infos(&sig)], vk::Fence::null()) }.unwrap();
    d.wait_before_next_submit(SemaphoreWait::binary(binary));
    let v = exec.submit_waiting(&[SemaphoreWait::timeline(gate, 5)]).unwrap();

    // Host buffer (host-visible) filled with a poison the copy must overwrite.
    let bytes = (n * 4) as u64;
    // SAFETY: plain host-side buffer setup.
    let (hbuf, hmem, ptr) = unsafe {
        let b = dev
            .create_buffer(
                &vk::BufferCreateInfo::default().size(bytes).usage(vk::BufferUsageFlags::TRANSFER_DST | vk::BufferUsageFlags::TRANSFER_SRC),
                None,
            )
            .unwrap();
        let req = dev.get_buffer_memory_requirements(b);
        let mp = host.instance.get_physical_device_memory_properties(host.pd);
        let ty = (0..mp.memory_type_count)
            .find(|&i| {
                req.memory_type_bits & (1 << i) != 0
                    && mp.memory_types[i as usize]
                        .property_flags
                        .contains(vk::MemoryPropertyFlags::HOST_VISIBLE | vk::MemoryPropertyFlags::HOST_COHERENT)
            })
            .unwrap();
        let m = dev.allocate_memory(&vk::MemoryAllocateInfo::default().allocation_size(req.size).memory_type_index(ty), None).unwrap();
        dev.bind_buffer_memory(b, m, 0).unwrap();
        let p = dev.map_memory(m, 0, bytes, vk::MemoryMapFlags::empty()).unwrap() as *mut f32;
        std::slice::from_raw_parts_mut(p, n).fill(-9.0);
        (b, m, p)
    };
    let copy = t.copy_to_host_buffer(&d, hbuf, 0, bytes).unwrap();
    assert!(copy.value() > v);
    std::thread::sleep(Duration::from_millis(200));
    assert!(d.completed_value().unwrap() < v, "the replay must wait for the host's timeline value 5");
    // SAFETY: the host-visible mapping is valid; nothing wrote it yet.
    assert!(unsafe { std::slice::from_raw_parts(ptr, n) }.iter().all(|&x| x == -9.0));

    // The host's own submit waits on the engine's timeline, then signals a fence.
    // SAFETY: valid device and handles.
    let fence = unsafe { dev.create_fence(&vk::FenceCreateInfo::default(), None) }.unwrap();
    let w = [vk::SemaphoreSubmitInfo::default()
        .semaphore(d.timeline_semaphore())
        .value(copy.value())
        .stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)];
    // SAFETY: as above (between engine calls, on this thread).
    unsafe { dev.queue_submit2(queue, &[vk::SubmitInfo2::default().wait_semaphore_infos(&w)], fence) }.unwrap();
    // SAFETY: host-side signal of the host's timeline releases the engine's replay.
    unsafe { dev.signal_semaphore(&vk::SemaphoreSignalInfo::default().semaphore(gate).value(5)) }.unwrap();
    // SAFETY: waiting on the host's fence.
    unsafe { dev.wait_for_fences(&[fence], true, 30_000_000_000) }.unwrap();
    assert!(d.completed_value().unwrap() >= copy.value());
    // SAFETY: the copy has completed (the fence followed the engine's timeline).
    let got = unsafe { std::slice::from_raw_parts(ptr, n) }.to_vec();
    assert!(got.iter().all(|&x| x == 7.25), "the host buffer holds the engine's result: {:?}", &got[..4]);
    drop(copy);
    drop(exec);
    drop(t);
    drop(d);
    // SAFETY: the engine is gone; the host's objects are idle.
    unsafe {
        dev.device_wait_idle().unwrap();
        dev.destroy_fence(fence, None);
        dev.destroy_semaphore(binary, None);
        dev.destroy_semaphore(gate, None);
        dev.unmap_memory(hmem);
        dev.destroy_buffer(hbuf, None);
        dev.free_memory(hmem, None);
        destroy(&dev);
    }
}

/// A result exported as an opaque fd is imported by a second device (the host's
/// renderer) into its own allocation and read back there; the timeline exports as an
/// fd where the driver can export timelines, and says why not elsewhere.
#[test]
fn results_and_timeline_export_to_another_device() {
    let host = Host::new();
    let enabled = host.everything();
    assert!(enabled.features.external_memory_fd, "lavapipe has VK_KHR_external_memory_fd");
    let dev = host.device(&enabled);
    let d = Device::from_external(host.external(&dev, enabled.clone()), &DeviceOptions::default()).unwrap();
    let n = 777usize;
    let t = Tensor::new(&d, "result.sh", &[n], DType::F32).unwrap();
    let want: Vec<f32> = (0..n).map(|i| i as f32 * 0.5 - 3.0).collect();
    t.upload_f32(&d, &want).unwrap();
    let (keep, exported) = t.export(&d).unwrap();
    assert_eq!(exported.bytes, (n * 4) as u64);

    // The second device: import the fd, bind a buffer, copy into host-visible memory.
    let dev2 = host.device(&enabled);
    // SAFETY: plain import on a device of the same physical device (same UUIDs).
    unsafe {
        use std::os::fd::IntoRawFd;
        let handle = vk::ExternalMemoryHandleTypeFlags::OPAQUE_FD;
        let mut ebci = vk::ExternalMemoryBufferCreateInfo::default().handle_types(handle);
        let usage = vk::BufferUsageFlags::TRANSFER_SRC | vk::BufferUsageFlags::STORAGE_BUFFER;
        let ib = dev2.create_buffer(&vk::BufferCreateInfo::default().size(exported.bytes).usage(usage).push_next(&mut ebci), None).unwrap();
        // An opaque fd is imported with the exporter's allocation size and memory type
        // (same device and driver UUIDs); the import takes ownership of the fd.
        assert_eq!(exported.device_uuid, d.info().device_uuid);
        let raw_fd = exported.fd.into_raw_fd();
        let mut import = vk::ImportMemoryFdInfoKHR::default().handle_type(handle).fd(raw_fd);
        let mut ded = vk::MemoryDedicatedAllocateInfo::default().buffer(ib);
        let ai = vk::MemoryAllocateInfo::default()
            .allocation_size(exported.allocation_size)
            .memory_type_index(exported.memory_type_index)
            .push_next(&mut import)
            .push_next(&mut ded);
        let im = dev2.allocate_memory(&ai, None).expect("importing the exported fd");
        dev2.bind_buffer_memory(ib, im, 0).unwrap();
        // Read back through a host-visible staging buffer on the second device.
        let bytes = exported.bytes;
        let sb = dev2.create_buffer(&vk::BufferCreateInfo::default().size(bytes).usage(vk::BufferUsageFlags::TRANSFER_DST), None).unwrap();
        let req = dev2.get_buffer_memory_requirements(sb);
        let mp = host.instance.get_physical_device_memory_properties(host.pd);
        let ty = (0..mp.memory_type_count)
            .find(|&i| {
                req.memory_type_bits & (1 << i) != 0
                    && mp.memory_types[i as usize]
                        .property_flags
                        .contains(vk::MemoryPropertyFlags::HOST_VISIBLE | vk::MemoryPropertyFlags::HOST_COHERENT)
            })
            .unwrap();
        let sm = dev2.allocate_memory(&vk::MemoryAllocateInfo::default().allocation_size(req.size).memory_type_index(ty), None).unwrap();
        dev2.bind_buffer_memory(sb, sm, 0).unwrap();
        let q2 = dev2.get_device_queue(host.family, 0);
        let pool = dev2.create_command_pool(&vk::CommandPoolCreateInfo::default().queue_family_index(host.family), None).unwrap();
        let cb = dev2
            .allocate_command_buffers(
                &vk::CommandBufferAllocateInfo::default().command_pool(pool).command_buffer_count(1).level(vk::CommandBufferLevel::PRIMARY),
            )
            .unwrap()[0];
        dev2.begin_command_buffer(cb, &vk::CommandBufferBeginInfo::default()).unwrap();
        dev2.cmd_copy_buffer(cb, ib, sb, &[vk::BufferCopy { src_offset: 0, dst_offset: 0, size: bytes }]);
        let mb = [vk::MemoryBarrier2::default()
            .src_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
            .src_access_mask(vk::AccessFlags2::MEMORY_WRITE)
            .dst_stage_mask(vk::PipelineStageFlags2::HOST)
            .dst_access_mask(vk::AccessFlags2::HOST_READ)];
        dev2.cmd_pipeline_barrier2(cb, &vk::DependencyInfo::default().memory_barriers(&mb));
        dev2.end_command_buffer(cb).unwrap();
        let cbi = [vk::CommandBufferSubmitInfo::default().command_buffer(cb)];
        dev2.queue_submit2(q2, &[vk::SubmitInfo2::default().command_buffer_infos(&cbi)], vk::Fence::null()).unwrap();
        dev2.queue_wait_idle(q2).unwrap();
        let p = dev2.map_memory(sm, 0, bytes, vk::MemoryMapFlags::empty()).unwrap() as *const f32;
        let got = std::slice::from_raw_parts(p, n).to_vec();
        assert_eq!(got, want, "the second device reads the engine's result through the imported memory");
        dev2.unmap_memory(sm);
        dev2.destroy_command_pool(pool, None);
        dev2.destroy_buffer(sb, None);
        dev2.free_memory(sm, None);
        dev2.destroy_buffer(ib, None);
        dev2.free_memory(im, None);
    }

    // The timeline: exported and imported where the driver can export timelines.
    if d.timeline_exportable() {
        let fd = d.export_timeline_fd().unwrap();
        let v = d.last_submitted();
        // SAFETY: import into a new timeline semaphore of the second device.
        unsafe {
            use std::os::fd::IntoRawFd;
            let s2 = timeline(&dev2, 0);
            let esf = ash::khr::external_semaphore_fd::Device::new(&host.instance, &dev2);
            let ii = vk::ImportSemaphoreFdInfoKHR::default()
                .semaphore(s2)
                .handle_type(vk::ExternalSemaphoreHandleTypeFlags::OPAQUE_FD)
                .fd(fd.into_raw_fd());
            esf.import_semaphore_fd(&ii).unwrap();
            let sems = [s2];
            let vals = [v];
            dev2.wait_semaphores(&vk::SemaphoreWaitInfo::default().semaphores(&sems).values(&vals), 30_000_000_000).unwrap();
            assert!(dev2.get_semaphore_counter_value(s2).unwrap() >= v);
            dev2.destroy_semaphore(s2, None);
        }
    } else {
        let e = d.export_timeline_fd().unwrap_err().to_string();
        assert!(e.contains("VK_KHR_external_semaphore_fd") || e.contains("timeline"), "{e}");
        eprintln!("timeline export not available here: {e}");
    }
    // Exporting needs the extension: a device without it says so.
    let mut off = enabled.clone();
    off.extensions.retain(|e| e != "VK_KHR_external_memory_fd");
    off.features.external_memory_fd = false;
    let dev3 = host.device(&off);
    let d3 = Device::from_external(host.external(&dev3, off), &DeviceOptions::default()).unwrap();
    let t3 = Tensor::new(&d3, "no.export", &[4], DType::F32).unwrap();
    let e = t3.export(&d3).unwrap_err().to_string();
    assert!(e.contains("VK_KHR_external_memory_fd") && e.contains("no.export"), "{e}");
    drop((t3, d3, keep, t, d));
    // SAFETY: all engine objects are gone.
    unsafe {
        destroy(&dev3);
        destroy(&dev2);
        destroy(&dev);
    }
}

/// `--device uuid:…` / `pci:…` / index / name, and the memory budget.
#[test]
fn devices_are_chosen_by_uuid_pci_index_or_name() {
    let adapters = dstyle_engine::enumerate_devices().unwrap();
    let a = &adapters[0];
    let uuid = dstyle_engine::format_uuid(&a.info.device_uuid);
    assert_eq!(uuid.len(), 36);
    for sel in [format!("uuid:{uuid}"), format!("uuid:GPU-{}", uuid.to_uppercase()), format!("uuid:{}", &uuid.replace('-', "")[..8])] {
        let s = DeviceSelector::parse(&sel).unwrap();
        assert!(s.matches(a), "{sel} must match {}", a.describe());
    }
    assert!(!DeviceSelector::parse("uuid:00000000-0000-0000-0000-00000000dead").unwrap().matches(a) || a.info.device_uuid[15] == 0xad);
    assert!(DeviceSelector::parse("uuid:xyz").unwrap_err().contains("32 hex digits"));
    assert!(DeviceSelector::parse("pci:zz").unwrap_err().contains("PCI address"));
    assert_eq!(
        DeviceSelector::parse("pci:65:00.1").unwrap(),
        DeviceSelector::Pci(dstyle_engine::PciAddress { domain: 0, bus: 0x65, device: 0, function: 1 })
    );
    assert_eq!(DeviceSelector::parse("0").unwrap(), DeviceSelector::Index(0));
    match a.info.pci {
        Some(p) => assert!(DeviceSelector::parse(&format!("pci:{p}")).unwrap().matches(a)),
        None => assert!(!DeviceSelector::parse("pci:0000:00:00.0").unwrap().matches(a)),
    }
    // Opening by UUID opens that device; a UUID that matches nothing lists the devices.
    let d = Device::new(&DeviceOptions { selector: Some(format!("uuid:{uuid}")), validation: Some(true), ..Default::default() }).unwrap();
    assert_eq!(d.info().device_uuid, a.info.device_uuid);
    // Budget: free now is positive and at most the heap.
    let free = d.memory_available();
    assert!(free > 0 && free <= d.info().device_local_heap, "free {free} heap {}", d.info().device_local_heap);
    assert_eq!(a.features.memory_budget, a.memory_free_now.is_some());
    assert_eq!(d.validation().error_count(), 0, "{:#?}", d.validation().messages());
    drop(d);
    let e = Device::new(&DeviceOptions { selector: Some("pci:00ff:ff:1f.7".into()), validation: Some(false), ..Default::default() })
        .unwrap_err()
        .to_string();
    assert!(e.contains("pci:00ff:ff:1f.7") && e.contains("uuid "), "{e}");
}

/// With `--features vk-mem` the engine allocates through the host's VMA allocator: the
/// host's statistics count the engine's buffers, and uploads/readbacks go through its
/// mappings.
#[cfg(feature = "vk-mem")]
#[test]
fn engine_allocates_through_the_hosts_vma() {
    let host = Host::new();
    let enabled = host.everything();
    let dev = host.device(&enabled);
    let vma = Arc::new(
        // SAFETY: the allocator is created on the host's live device and dropped before it.
        unsafe { vk_mem::Allocator::new(vk_mem::AllocatorCreateInfo::new(&host.instance, &dev, host.pd)) }.unwrap(),
    );
    let before = vma.calculate_statistics().unwrap().total.statistics.allocationCount;
    let mut ext = host.external(&dev, enabled);
    ext.vma = Some(vma.clone());
    let d = Device::from_external(ext, &DeviceOptions::default()).unwrap();
    let t = filled(&d, "vma.t", 513, -2.5);
    let during = vma.calculate_statistics().unwrap().total.statistics.allocationCount;
    assert!(during > before, "the engine's tensors are VMA allocations ({before} → {during})");
    assert_eq!(t.download_f32(&d).unwrap(), vec![-2.5; 513]);
    drop(t);
    drop(d);
    let after = vma.calculate_statistics().unwrap().total.statistics.allocationCount;
    assert_eq!(after, before, "the engine freed what it allocated through VMA");
    drop(vma);
    // SAFETY: the engine and the allocator are gone.
    unsafe { destroy(&dev) };
}
