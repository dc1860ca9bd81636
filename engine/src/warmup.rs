//! Kernel warm-up at graph build, for drivers that compile at the first dispatch.
//!
//! lavapipe (llvmpipe) creates a pipeline in milliseconds and JIT-compiles its machine
//! code at the pipeline's first *dispatch*, on the queue's single worker thread. Left
//! alone, a cold first replay spends nearly all its time compiling, one kernel after the
//! other on one core, inside a timed host wait. [`warm_up`] (called by
//! [`crate::Graph::build_with`]) moves that work to graph build:
//!
//! - every pipeline of the graph not yet compiled on this device is dispatched once with
//!   **zero workgroups**: llvmpipe still builds the shader variant (it does so before it
//!   looks at the grid) but no invocation runs, so nothing is read or written;
//! - the kernels are spread over the CPU's cores, biggest SPIR-V first: the main device
//!   compiles some, and helper threads, each with its own lavapipe instance and device
//!   (its own queue thread), compile the others at the same time. llvmpipe stores what it
//!   compiles in Mesa's on-disk shader cache, which the main device then reads when it
//!   warms the helpers' kernels itself (a cache hit costs milliseconds; with Mesa's cache
//!   disabled, the main device compiles them again and the helpers were wasted effort);
//! - progress is reported per kernel (`compiling kernels n/N` in `run`), and each kernel's
//!   compile has its own time bound ([`compile_timeout`]), so a long cold compile is never
//!   mistaken for a hang by the replay's watchdog, and a compiler that hangs is an error
//!   naming the kernel.
//!
//! **On by default on CPU devices** (`DSTYLE_WARMUP=off` turns it off; GPU drivers
//! compile at pipeline creation, so it never runs there). Measured with
//! `scripts/first-run.sh COMPARE=1` on the quiet 2-core machine, two paired runs in
//! opposite orders: the demo's cold first run (10 iterations) took 114.8 / 113.8 s with the
//! warm-up against 147.2 / 136.0 s without, the tiny multi-view probe 18.7 / 20.5 s
//! against 33.0 / 37.9 s; a warm run pays about 0.8 s more setup (the helper devices),
//! its iterations the same. (On the shared machine loaded by other jobs, load 7–13, an
//! earlier session measured the opposite: 91/141/155 s with the warm-up against
//! 62/107/68 s without for the probe, as a loaded machine gives a second compile thread
//! no second core.) The test suite (`scripts/test.sh`), which runs two test binaries at
//! once on two cores, sets it off; `tests/tests/engine.rs` tests it.
//! `DSTYLE_WARMUP_THREADS=n` sets how many compile at once (default: the CPU count; 1 =
//! the main device only). `DSTYLE_TRACE_PIPELINES=1` prints one line per warmed kernel
//! with its compile time.
use crate::device::{Device, DeviceOptions};
use crate::error::{EngineError, Result, VkResultExt};
use crate::kernel::{trace_pipelines, Kernel};
use crate::memory::{Buffer, MemoryKind};
use ash::vk;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A kernel to warm, with a descriptor set and push constants it can be bound with (the
/// graph's own, for its first dispatch of the kernel).
pub(crate) struct WarmItem {
    pub kernel: Arc<Kernel>,
    pub set: vk::DescriptorSet,
    pub push: Vec<u8>,
}

/// Whether graphs built on `dev` warm their new kernels: on CPU devices unless
/// `DSTYLE_WARMUP=off` (see the module docs; GPU drivers compile at pipeline creation).
pub fn enabled(dev: &Device) -> bool {
    on_for_cpu_devices() && dev.info().device_type == vk::PhysicalDeviceType::CPU
}

/// Whether the warm-up runs on CPU devices: unless `DSTYLE_WARMUP` turns it off (the
/// default where [`enabled`] has no device to ask, as in `dstyle-vk info`).
pub fn on_for_cpu_devices() -> bool {
    env_choice().unwrap_or(true)
}

/// `DSTYLE_WARMUP` as on (`Some(true)`), off, or unset (`None`: on, on CPU devices).
fn env_choice() -> Option<bool> {
    match std::env::var("DSTYLE_WARMUP").ok().as_deref().map(str::trim) {
        Some("off" | "0" | "false" | "no") => Some(false),
        Some("on" | "1" | "true" | "yes") => Some(true),
        _ => None,
    }
}

/// How many kernels compile at once (`DSTYLE_WARMUP_THREADS`, else the CPU count, 1..=8).
pub fn threads() -> usize {
    std::env::var("DSTYLE_WARMUP_THREADS")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .clamp(1, 8)
}

/// How long one kernel's compile may take before the warm-up calls it a hang
/// (`DSTYLE_COMPILE_TIMEOUT_S`, else the larger of the device's timeout and one hour: a
/// zero-sized dispatch runs no shader code, so only the compiler can be what is waited for).
pub fn compile_timeout(dev: &Device) -> Duration {
    std::env::var("DSTYLE_COMPILE_TIMEOUT_S")
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
        .map(Duration::from_secs)
        .unwrap_or_else(|| dev.default_timeout().max(Duration::from_secs(3600)))
}

/// Command buffers that dispatch zero workgroups of each kernel, with a progress mark
/// (kernels done) written to host-visible memory after each.
struct Batch {
    dev: Device,
    pool: vk::CommandPool,
    cb: vk::CommandBuffer,
    progress: Arc<Buffer>,
    /// The timeline value of its submission (0: not submitted).
    submitted: std::cell::Cell<u64>,
}

impl Batch {
    fn record(dev: &Device, what: &str, items: &[(&Kernel, vk::DescriptorSet, &[u8])]) -> Result<Batch> {
        let raw = &dev.raw;
        let progress = Buffer::new(dev, &format!("{what}.progress"), 4, MemoryKind::Readback)?;
        progress.write_mapped(0, &[0; 4])?;
        let pci = vk::CommandPoolCreateInfo::default().queue_family_index(dev.queue_family);
        // SAFETY: valid device; the pool is destroyed by Drop after the work completed.
        let pool = unsafe { raw.create_command_pool(&pci, None) }.vk(|| format!("creating the command pool of {what}"))?;
        let mut batch = Batch { dev: dev.clone(), pool, cb: vk::CommandBuffer::null(), progress, submitted: 0.into() };
        let ai = vk::CommandBufferAllocateInfo::default().command_pool(pool).command_buffer_count(1).level(vk::CommandBufferLevel::PRIMARY);
        // SAFETY: recording into a fresh command buffer of a pool this batch owns; the
        // pipelines, layouts and sets outlive the batch (the caller holds them).
        unsafe {
            let cb = raw.allocate_command_buffers(&ai).vk(|| format!("allocating the command buffer of {what}"))?[0];
            batch.cb = cb;
            let bi = vk::CommandBufferBeginInfo::default().flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT);
            {
                let _labels = crate::device::cb_labels_lock();
                raw.begin_command_buffer(cb, &bi).vk(|| format!("beginning {what}"))?;
            }
            for (i, (k, set, push)) in items.iter().enumerate() {
                raw.cmd_bind_pipeline(cb, vk::PipelineBindPoint::COMPUTE, k.pipeline);
                raw.cmd_bind_descriptor_sets(cb, vk::PipelineBindPoint::COMPUTE, k.layout, 0, &[*set], &[]);
                if !push.is_empty() {
                    raw.cmd_push_constants(cb, k.layout, vk::ShaderStageFlags::COMPUTE, 0, push);
                }
                raw.cmd_dispatch(cb, 0, 0, 0);
                raw.cmd_fill_buffer(cb, batch.progress.raw, 0, 4, i as u32 + 1);
            }
            let mb = [vk::MemoryBarrier2::default()
                .src_stage_mask(vk::PipelineStageFlags2::TRANSFER)
                .src_access_mask(vk::AccessFlags2::TRANSFER_WRITE)
                .dst_stage_mask(vk::PipelineStageFlags2::HOST)
                .dst_access_mask(vk::AccessFlags2::HOST_READ)];
            raw.cmd_pipeline_barrier2(cb, &vk::DependencyInfo::default().memory_barriers(&mb));
            raw.end_command_buffer(cb).vk(|| format!("ending {what}"))?;
        }
        Ok(batch)
    }

    /// Submits the batch and waits for it. `idle` bounds the time without a new progress
    /// mark; `tick` is called a few times a second with the marks so far.
    fn run(&self, what: &str, idle: Duration, names: &[String], tick: &mut dyn FnMut(usize)) -> Result<()> {
        let v = self.dev.submit(&[self.cb], what)?;
        self.submitted.set(v);
        let slice = Duration::from_millis(100);
        let mut mark = 0u32;
        let mut since = Instant::now();
        loop {
            match self.dev.wait_value(v, slice, what) {
                Ok(()) => {
                    tick(names.len());
                    return Ok(());
                }
                Err(EngineError::Timeout { .. }) => {
                    let mut b = [0u8; 4];
                    let _ = self.progress.read_mapped(0, &mut b);
                    let now = u32::from_le_bytes(b);
                    if now != mark {
                        mark = now;
                        since = Instant::now();
                        tick(mark as usize);
                    } else if since.elapsed() >= idle {
                        let stuck = names.get(mark as usize).cloned().unwrap_or_default();
                        // The batch is still in flight: Drop leaves its pool alone.
                        return Err(EngineError::Timeout {
                            what: format!("{what}: compiling kernel {stuck} made no progress"),
                            waited_ms: idle.as_millis() as u64,
                        });
                    }
                }
                Err(e) => return Err(e),
            }
        }
    }
}

impl Drop for Batch {
    fn drop(&mut self) {
        // A batch is dropped after its work completed, or before it was submitted; one
        // whose wait failed is still in flight and is waited for here (bounded).
        let v = self.submitted.get();
        if v == 0 || self.dev.wait_value(v, Duration::from_secs(5), "a warm-up batch").is_ok() {
            let _labels = crate::device::cb_labels_lock();
            // SAFETY: no submitted work uses the pool any more.
            unsafe { self.dev.raw.destroy_command_pool(self.pool, None) };
        }
    }
}

/// A helper thread's lavapipe device: a kernel is recreated there from its recipe and
/// dispatched with zero workgroups against a dummy buffer bound to every binding.
struct Helper {
    dev: Device,
    dummy: Arc<Buffer>,
}

impl Helper {
    fn new(main: &Device) -> Result<Helper> {
        let options = DeviceOptions {
            selector: Some(main.info().name.clone()),
            validation: Some(false),
            pipeline_cache_dir: None,
            kernels: Some(main.kernel_tier()),
        };
        let dev = Device::new(&options)?;
        dev.kernels.forget_path();
        let dummy = Buffer::with_usage(&dev, "warmup.dummy", 16 << 10, MemoryKind::Device, vk::BufferUsageFlags::UNIFORM_BUFFER)?;
        Ok(Helper { dev, dummy })
    }

    fn compile(&self, k: &Kernel, idle: Duration) -> Result<()> {
        let spec: Vec<(&str, crate::kernel::Spec)> = k.spec.iter().map(|(n, v)| (n.as_str(), *v)).collect();
        let hk = self.dev.kernel_with(&k.name, &k.variant, &spec, k.subgroup)?;
        let raw = &self.dev.raw;
        let b = &hk.reflection.bindings;
        let n_uniform = b.iter().filter(|b| b.uniform).count() as u32;
        let n_storage = b.len() as u32 - n_uniform;
        let mut sizes = vec![];
        if n_storage > 0 {
            sizes.push(vk::DescriptorPoolSize { ty: vk::DescriptorType::STORAGE_BUFFER, descriptor_count: n_storage });
        }
        if n_uniform > 0 {
            sizes.push(vk::DescriptorPoolSize { ty: vk::DescriptorType::UNIFORM_BUFFER, descriptor_count: n_uniform });
        }
        if sizes.is_empty() {
            sizes.push(vk::DescriptorPoolSize { ty: vk::DescriptorType::STORAGE_BUFFER, descriptor_count: 1 });
        }
        // SAFETY: objects of the helper device, destroyed below after the work completed.
        unsafe {
            let dpool = raw
                .create_descriptor_pool(&vk::DescriptorPoolCreateInfo::default().max_sets(1).pool_sizes(&sizes), None)
                .vk(|| "creating a warm-up descriptor pool".into())?;
            let res = (|| {
                let layouts = [hk.set_layout];
                let set = raw
                    .allocate_descriptor_sets(&vk::DescriptorSetAllocateInfo::default().descriptor_pool(dpool).set_layouts(&layouts))
                    .vk(|| "allocating a warm-up descriptor set".into())?[0];
                let infos: Vec<[vk::DescriptorBufferInfo; 1]> =
                    b.iter().map(|_| [vk::DescriptorBufferInfo { buffer: self.dummy.raw, offset: 0, range: self.dummy.size }]).collect();
                let writes: Vec<_> = b
                    .iter()
                    .zip(&infos)
                    .map(|(bi, info)| {
                        vk::WriteDescriptorSet::default()
                            .dst_set(set)
                            .dst_binding(bi.binding)
                            .descriptor_type(if bi.uniform {
                                vk::DescriptorType::UNIFORM_BUFFER
                            } else {
                                vk::DescriptorType::STORAGE_BUFFER
                            })
                            .buffer_info(info)
                    })
                    .collect();
                raw.update_descriptor_sets(&writes, &[]);
                let push = vec![0u8; hk.reflection.push_constant_size as usize];
                let batch = Batch::record(&self.dev, "warm-up helper", &[(&hk, set, &push)])?;
                batch.run("warm-up helper", idle, &[hk.label()], &mut |_| {})
            })();
            // After a failed wait the work may still use the set: the pool then leaks.
            if res.is_ok() {
                raw.destroy_descriptor_pool(dpool, None);
            }
            res
        }
    }
}

/// Compiles every kernel of `items` not yet compiled on `dev` (see the module docs).
/// `progress(done, total)` is called from this thread.
pub(crate) fn warm_up(dev: &Device, graph: &str, mut items: Vec<WarmItem>, progress: &mut dyn FnMut(usize, usize)) -> Result<()> {
    items.retain(|it| !it.kernel.warmed.load(Ordering::SeqCst));
    if items.is_empty() {
        return Ok(());
    }
    // Longest first: the biggest shaders take longest to compile.
    items.sort_by_key(|it| std::cmp::Reverse(it.kernel.code_words));
    let n = items.len();
    let idle = compile_timeout(dev);
    let trace = trace_pipelines();
    let t_all = Instant::now();
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let by_helpers: Mutex<Vec<usize>> = Mutex::new(vec![]);
    let helpers_running = AtomicUsize::new(0);
    let n_helpers = (threads() - 1).min(n - 1);
    progress(0, n);
    let what = format!("warm-up of graph '{graph}'");
    let main_result: Result<()> = std::thread::scope(|s| {
        for h in 0..n_helpers {
            helpers_running.fetch_add(1, Ordering::SeqCst);
            let (items, next, done, by_helpers, helpers_running) = (&items, &next, &done, &by_helpers, &helpers_running);
            s.spawn(move || {
                match Helper::new(dev) {
                    Ok(helper) => loop {
                        let i = next.fetch_add(1, Ordering::SeqCst);
                        if i >= items.len() {
                            break;
                        }
                        let t0 = Instant::now();
                        let r = helper.compile(&items[i].kernel, idle);
                        if trace {
                            eprintln!(
                                "dstyle-vk warm-up {} compiled in {:.1} ms (helper {}){}",
                                items[i].kernel.describe(),
                                t0.elapsed().as_secs_f64() * 1e3,
                                h + 1,
                                r.as_ref().err().map_or(String::new(), |e| format!(": {e}"))
                            );
                        }
                        if let Err(e) = &r {
                            log::warn!("warm-up helper: {e} (the main device compiles {})", items[i].kernel.label());
                        }
                        by_helpers.lock().unwrap().push(i);
                        done.fetch_add(1, Ordering::SeqCst);
                    },
                    Err(e) => log::warn!("warm-up helper device: {e} (kernels compile on the main device only)"),
                }
                // Dropping the helper's instance flushes its writes to Mesa's disk cache.
                helpers_running.fetch_sub(1, Ordering::SeqCst);
            });
        }
        loop {
            let i = next.fetch_add(1, Ordering::SeqCst);
            if i >= n {
                break;
            }
            let it = &items[i];
            let t0 = Instant::now();
            let batch = Batch::record(dev, &what, &[(&it.kernel, it.set, &it.push)])?;
            batch.run(&what, idle, &[it.kernel.label()], &mut |_| progress(done.load(Ordering::SeqCst).min(n - 1), n))?;
            drop(batch);
            it.kernel.warmed.store(true, Ordering::SeqCst);
            if trace {
                eprintln!("dstyle-vk warm-up {} compiled in {:.1} ms (main)", it.kernel.describe(), t0.elapsed().as_secs_f64() * 1e3);
            }
            done.fetch_add(1, Ordering::SeqCst);
            progress(done.load(Ordering::SeqCst).min(n - 1), n);
        }
        while helpers_running.load(Ordering::SeqCst) > 0 {
            std::thread::sleep(Duration::from_millis(100));
            progress(done.load(Ordering::SeqCst).min(n - 1), n);
        }
        Ok(())
    });
    main_result?;
    // The main device warms the helpers' kernels too: Mesa's disk cache makes these hits.
    let mut rest = by_helpers.into_inner().unwrap();
    rest.sort_unstable();
    if !rest.is_empty() {
        let t0 = Instant::now();
        let list: Vec<(&Kernel, vk::DescriptorSet, &[u8])> =
            rest.iter().map(|&i| (&*items[i].kernel, items[i].set, items[i].push.as_slice())).collect();
        let names: Vec<String> = rest.iter().map(|&i| items[i].kernel.label()).collect();
        let batch = Batch::record(dev, &what, &list)?;
        batch.run(&what, idle, &names, &mut |_| progress(n - 1, n))?;
        for &i in &rest {
            items[i].kernel.warmed.store(true, Ordering::SeqCst);
        }
        if trace {
            eprintln!(
                "dstyle-vk warm-up: {} kernels from the helpers loaded on the main device in {:.1} ms",
                rest.len(),
                t0.elapsed().as_secs_f64() * 1e3
            );
        }
    }
    progress(n, n);
    if trace {
        eprintln!(
            "dstyle-vk warm-up of graph '{graph}': {n} kernels in {:.1} s ({} compile threads)",
            t_all.elapsed().as_secs_f64(),
            n_helpers + 1
        );
    }
    Ok(())
}
