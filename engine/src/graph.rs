//! The graph recorder.
//!
//! A [`Graph`] is a list of named nodes (kernel dispatches, fills, copies). Each node
//! declares the tensor ranges it reads and writes; [`Graph::build`] derives the barriers
//! from those declarations, allocates every descriptor set once, and records the whole
//! graph into ONE command buffer. The resulting [`Exec`] is replayed with
//! [`Exec::submit`] any number of times without re-recording; values that change per
//! replay live in GPU buffers (see [`Graph::replay_counter`]).
use crate::device::Device;
use crate::error::{EngineError, Result, VkResultExt};
use crate::fault::{self, FaultKind};
use crate::interop::{SemaphoreSignal, SemaphoreWait};
use crate::kernel::Kernel;
use crate::memory::{Buffer, MemoryKind};
use crate::planner::{self, MemoryReport, Use};
use crate::tensor::{Access, Bound, DType, Storage, Tensor, TensorRange};
use ash::vk;
use std::collections::{HashMap, HashSet};
use std::ffi::CString;
use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A bound range resolved to memory.
struct Res {
    buffer: Arc<Buffer>,
    offset: u64,
    size: u64,
}

impl Res {
    fn overlaps(&self, o: &Res) -> bool {
        self.buffer.id == o.buffer.id && self.offset < o.offset + o.size && o.offset < self.offset + self.size
    }
}

enum Op {
    /// `slots`: (binding, uniform) for the first `slots.len()` bounds; `addr`: for each
    /// further bound, the push-constant byte offset its device address is written to.
    Dispatch {
        kernel: Arc<Kernel>,
        groups: [u32; 3],
        push: Vec<u8>,
        slots: Vec<(u32, bool)>,
        addr: Vec<u32>,
    },
    Fill {
        value: u32,
    },
    Copy,
}

struct Node {
    name: String,
    /// The stage tag current when the node was added ([`Graph::set_stage`]).
    tag: Option<Arc<str>>,
    op: Op,
    /// For dispatches: one per slot, in slot order. Fill: [dst]. Copy: [src, dst].
    bounds: Vec<Bound>,
}

impl Node {
    fn stage(&self) -> vk::PipelineStageFlags2 {
        match self.op {
            Op::Dispatch { .. } => vk::PipelineStageFlags2::COMPUTE_SHADER,
            _ => vk::PipelineStageFlags2::TRANSFER,
        }
    }
    fn write_access(&self) -> vk::AccessFlags2 {
        match self.op {
            Op::Dispatch { .. } => vk::AccessFlags2::SHADER_STORAGE_WRITE,
            _ => vk::AccessFlags2::TRANSFER_WRITE,
        }
    }
}

/// A graph under construction.
pub struct Graph {
    device: Device,
    name: String,
    nodes: Vec<Node>,
    replay_counter: Option<Tensor>,
    stage: Option<Arc<str>>,
    /// [`Graph::set_warmup`].
    warmup: Option<bool>,
    /// [`Graph::set_timestamps`].
    timestamps: Option<Timestamps>,
}

/// Where a graph writes timestamp queries, and so how fine its [`Profile`] is.
///
/// On lavapipe a timestamp waits for all earlier work to drain before it reads the clock:
/// one after every node cost 20–45 µs per dispatch (`bench/benches/gemm.rs`'s 1000 tiny
/// dispatches: 47–69 µs each with them, 23–37 µs without), several percent of an iteration
/// of 2,000 dispatches. So CPU devices time stages by default; GPUs, where a timestamp
/// costs next to nothing, time every node. `DSTYLE_TIMESTAMPS=nodes|stages|off` overrides
/// the default, [`Graph::set_timestamps`] overrides both for one graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Timestamps {
    /// After every node: per-node times.
    Nodes,
    /// After the last node of each run of nodes with the same stage tag
    /// ([`Graph::set_stage`]): exact per-stage and total times; within a run the whole time
    /// is reported on its last node and 0 on the others.
    Stages,
    /// None: profiles are empty.
    Off,
}

impl Timestamps {
    /// The default for `device`: `DSTYLE_TIMESTAMPS` when set, else [`Timestamps::Stages`]
    /// on CPU devices and [`Timestamps::Nodes`] on others.
    pub fn for_device(device: &Device) -> Timestamps {
        match std::env::var("DSTYLE_TIMESTAMPS").ok().as_deref().map(str::trim) {
            Some("nodes") => Timestamps::Nodes,
            Some("stages") => Timestamps::Stages,
            Some("off") => Timestamps::Off,
            _ if device.info().device_type == vk::PhysicalDeviceType::CPU => Timestamps::Stages,
            _ => Timestamps::Nodes,
        }
    }
}

impl fmt::Debug for Graph {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Graph({}, {} nodes)", self.name, self.nodes.len())
    }
}

/// Splits a 1-D workgroup count over x and y so that neither exceeds 65,535 (the
/// minimum every device supports). Shaders recover the linear index as
/// `gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x` and return past the end.
pub fn groups_1d(groups: u64) -> [u32; 3] {
    const MAX: u64 = 65_535;
    if groups <= MAX {
        [groups as u32, 1, 1]
    } else {
        let y = groups.div_ceil(MAX);
        let x = groups.div_ceil(y);
        [x as u32, y as u32, 1]
    }
}

impl Graph {
    /// An empty graph.
    pub fn new(device: &Device, name: &str) -> Graph {
        Graph {
            device: device.clone(),
            name: name.to_string(),
            nodes: vec![],
            replay_counter: None,
            stage: None,
            warmup: None,
            timestamps: None,
        }
    }

    /// Overrides [`Timestamps::for_device`] for this graph (benchmarks that report
    /// per-node times ask for [`Timestamps::Nodes`]).
    pub fn set_timestamps(&mut self, t: Timestamps) {
        self.timestamps = Some(t);
    }

    /// Overrides `DSTYLE_WARMUP` for this graph's build: `Some(true)` warms its new kernels
    /// at build on a CPU device ([`crate::warmup`]), `Some(false)` leaves them to the first
    /// replay.
    pub fn set_warmup(&mut self, on: Option<bool>) {
        self.warmup = on;
    }

    /// Tags every node added from now on with `stage` (None: untagged) and returns the
    /// previous tag. Profiles report the tag of each node ([`NodeTime::stage`]), so
    /// callers group timings by what recorded a node rather than by its name.
    pub fn set_stage(&mut self, stage: Option<&str>) -> Option<Arc<str>> {
        std::mem::replace(&mut self.stage, stage.map(Arc::from))
    }

    /// Tags the nodes added through the returned guard with `stage`; dropping the guard
    /// restores the previous tag (scopes nest).
    pub fn staged(&mut self, stage: &str) -> StageGuard<'_> {
        let previous = self.set_stage(Some(stage));
        StageGuard { graph: self, previous }
    }

    /// The device.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The graph's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of nodes so far.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Whether the graph has no nodes.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// A `u32` tensor holding how many times this graph has run to completion: 0 during
    /// the first replay, 1 during the second, and so on. The graph increments it as its
    /// last node. Kernels read per-replay values (iteration index, schedules) from it.
    pub fn replay_counter(&mut self) -> Result<Tensor> {
        if let Some(t) = &self.replay_counter {
            return Ok(t.clone());
        }
        let t = Tensor::new(&self.device, &format!("{}.replay_counter", self.name), &[1], DType::U32)?;
        t.upload_u32(&self.device, &[0])?;
        self.replay_counter = Some(t.clone());
        Ok(t)
    }

    fn range_checks(&self, node: &str, kernel: &str, b: &TensorRange) -> Result<()> {
        let info = self.device.info();
        if b.size > info.max_storage_buffer_range {
            return Err(EngineError::Binding {
                node: node.into(),
                kernel: kernel.into(),
                reason: format!(
                    "tensor '{}' binds {} bytes, more than maxStorageBufferRange ({}); the op must split it into ranges",
                    b.name, b.size, info.max_storage_buffer_range
                ),
            });
        }
        if b.offset % info.min_storage_offset_alignment.max(1) != 0 {
            return Err(EngineError::Binding {
                node: node.into(),
                kernel: kernel.into(),
                reason: format!(
                    "tensor '{}' is bound at byte offset {}, not a multiple of {}",
                    b.name, b.offset, info.min_storage_offset_alignment
                ),
            });
        }
        Ok(())
    }

    /// Adds a kernel dispatch. `bindings` name every binding of the kernel exactly once
    /// with its declared access; `push` is the kernel's push-constant struct, whose size
    /// must equal the shader's block.
    pub fn dispatch<P: bytemuck::Pod>(
        &mut self,
        name: &str,
        kernel: &Arc<Kernel>,
        groups: [u32; 3],
        push: &P,
        bindings: &[(&str, Bound)],
    ) -> Result<()> {
        self.dispatch_addressed(name, kernel, groups, push, bindings, &[])
    }

    /// As [`Graph::dispatch`], and besides the descriptor bindings, `addressed` tensors
    /// that the kernel reads or writes through buffer device addresses: for each, the
    /// byte offset in `push` of a `uint64_t` that receives the range's address when the
    /// graph is built (the memory plan fixes it then). Addressed ranges take part in the
    /// graph's hazard tracking like bound ones, and have no `maxStorageBufferRange`
    /// limit. Needs [`Device::addressable_buffers`].
    pub fn dispatch_addressed<P: bytemuck::Pod>(
        &mut self,
        name: &str,
        kernel: &Arc<Kernel>,
        groups: [u32; 3],
        push: &P,
        bindings: &[(&str, Bound)],
        addressed: &[(u32, Bound)],
    ) -> Result<()> {
        let label = kernel.label();
        let berr = |reason: String| EngineError::Binding { node: name.into(), kernel: label.clone(), reason };
        let push = bytemuck::bytes_of(push).to_vec();
        if push.len() as u32 != kernel.reflection.push_constant_size {
            return Err(berr(format!(
                "push constants are {} bytes, the shader's block is {}",
                push.len(),
                kernel.reflection.push_constant_size
            )));
        }
        let maxg = self.device.info().max_workgroup_count;
        if groups.iter().zip(maxg).any(|(&g, m)| g > m) {
            return Err(berr(format!("workgroup count {groups:?} exceeds the device limit {maxg:?}")));
        }
        let mut seen = HashSet::new();
        let mut slots = vec![];
        let mut bounds = vec![];
        for (bname, bound) in bindings {
            let info = kernel.reflection.binding(bname).ok_or_else(|| {
                berr(format!(
                    "the shader has no binding '{bname}'; it has {:?}",
                    kernel.reflection.bindings.iter().map(|b| &b.name).collect::<Vec<_>>()
                ))
            })?;
            if !seen.insert(*bname) {
                return Err(berr(format!("binding '{bname}' given twice")));
            }
            match (bound.access, info.readonly) {
                (Access::Write, true) => return Err(berr(format!("'{bname}' is declared written but the shader declares it readonly"))),
                (Access::Read, false) => {
                    return Err(berr(format!("'{bname}' is declared read-only but the shader may write it; declare it written")))
                }
                _ => {}
            }
            self.range_checks(name, &label, &bound.range)?;
            slots.push((info.binding, info.uniform));
            bounds.push(bound.clone());
        }
        if let Some(missing) = kernel.reflection.bindings.iter().find(|b| !seen.contains(b.name.as_str())) {
            return Err(berr(format!("binding '{}' is not given", missing.name)));
        }
        if !addressed.is_empty() && !self.device.addressable_buffers() {
            return Err(berr(
                "the kernel reads tensors by device address, and this device's buffers have none (no bufferDeviceAddress, or a host's VMA allocator)".into(),
            ));
        }
        let mut addr = vec![];
        for (offset, bound) in addressed {
            if offset % 8 != 0 || *offset as usize + 8 > push.len() {
                return Err(berr(format!(
                    "the address of '{}' goes to push-constant byte {offset}, not an aligned u64 within the {} bytes",
                    bound.range.name,
                    push.len()
                )));
            }
            addr.push(*offset);
            bounds.push(bound.clone());
        }
        self.nodes.push(Node {
            name: name.into(),
            tag: self.stage.clone(),
            op: Op::Dispatch { kernel: kernel.clone(), groups, push, slots, addr },
            bounds,
        });
        Ok(())
    }

    /// Fills a range with a repeated 32-bit pattern (`f32::to_bits` for floats).
    pub fn fill(&mut self, name: &str, dst: TensorRange, value: u32) -> Result<()> {
        if dst.offset % 4 != 0 || dst.size % 4 != 0 {
            return Err(EngineError::Graph {
                graph: self.name.clone(),
                reason: format!("fill '{name}' of '{}' is not 4-byte aligned", dst.name),
            });
        }
        self.nodes.push(Node {
            name: name.into(),
            tag: self.stage.clone(),
            op: Op::Fill { value },
            bounds: vec![Bound { range: dst, access: Access::Write }],
        });
        Ok(())
    }

    /// Copies `src` into `dst` (equal sizes, non-overlapping).
    pub fn copy(&mut self, name: &str, src: TensorRange, dst: TensorRange) -> Result<()> {
        if src.size != dst.size || src.overlaps(&dst) {
            return Err(EngineError::Graph {
                graph: self.name.clone(),
                reason: format!(
                    "copy '{name}' from '{}' ({} bytes) to '{}' ({} bytes): sizes differ or ranges overlap",
                    src.name, src.size, dst.name, dst.size
                ),
            });
        }
        self.nodes.push(Node {
            name: name.into(),
            tag: self.stage.clone(),
            op: Op::Copy,
            bounds: vec![Bound { range: src, access: Access::Read }, Bound { range: dst, access: Access::Write }],
        });
        Ok(())
    }

    /// Derives where barriers go: before node i when it reads what an unsynchronised
    /// earlier node wrote (RAW), writes what one wrote (WAW) or read (WAR). Returns, per
    /// node, the source stages and accesses the barrier must cover (empty: none).
    fn derive_barriers(&self, res: &[Vec<Res>]) -> Vec<Option<(vk::PipelineStageFlags2, vk::AccessFlags2)>> {
        let mut pending_reads: Vec<(&Res, vk::PipelineStageFlags2)> = vec![];
        let mut pending_writes: Vec<(&Res, vk::PipelineStageFlags2, vk::AccessFlags2)> = vec![];
        let mut out = vec![];
        for (node, rs) in self.nodes.iter().zip(res) {
            let mut hazard = false;
            for (b, r) in node.bounds.iter().zip(rs) {
                let raw_or_waw = pending_writes.iter().any(|(w, _, _)| w.overlaps(r));
                let war = b.access == Access::Write && pending_reads.iter().any(|(p, _)| p.overlaps(r));
                hazard |= raw_or_waw || war;
            }
            if hazard {
                let mut stages = vk::PipelineStageFlags2::empty();
                let mut access = vk::AccessFlags2::empty();
                for (_, s, a) in &pending_writes {
                    stages |= *s;
                    access |= *a;
                }
                for (_, s) in &pending_reads {
                    stages |= *s;
                }
                out.push(Some((stages, access)));
                pending_reads.clear();
                pending_writes.clear();
            } else {
                out.push(None);
            }
            for (b, r) in node.bounds.iter().zip(rs) {
                match b.access {
                    Access::Read => pending_reads.push((r, node.stage())),
                    Access::Write => pending_writes.push((r, node.stage(), node.write_access())),
                }
            }
        }
        out
    }

    /// Plans the transients and resolves every bound range to a buffer and offset.
    fn resolve(&self) -> Result<(Vec<Vec<Res>>, Vec<Arc<Buffer>>, MemoryReport)> {
        let mut uses: Vec<Use> = vec![];
        let mut index: HashMap<u64, usize> = HashMap::new();
        let mut report = MemoryReport::default();
        let mut persistent = HashSet::new();
        for (i, n) in self.nodes.iter().enumerate() {
            for b in &n.bounds {
                match &b.range.storage {
                    Storage::Transient(slot) => {
                        let k = *index.entry(slot.id).or_insert_with(|| {
                            uses.push(Use { slot: slot.clone(), first: i, last: i });
                            uses.len() - 1
                        });
                        uses[k].last = i;
                    }
                    Storage::Owned(buf) => {
                        if persistent.insert(buf.id) {
                            report.persistent_bytes += buf.size;
                        }
                    }
                }
            }
        }
        report.transient_count = uses.len();
        report.transient_bytes = uses.iter().map(|u| u.slot.bytes).sum();
        if fault::alloc_fault(&self.name) {
            return Err(EngineError::Alloc {
                name: format!("{}.arena.0", self.name),
                bytes: report.transient_bytes,
                reason: format!("out of device memory (injected: {}=alloc)", fault::FAULT_ENV),
            });
        }
        let (arenas, arena_bytes) = planner::plan(&self.device, &self.name, &uses)?;
        report.arena_bytes = arena_bytes;
        let res = self
            .nodes
            .iter()
            .map(|n| {
                n.bounds
                    .iter()
                    .map(|b| {
                        let (buffer, base) = b.range.storage.resolve().expect("planned above");
                        Res { buffer, offset: base + b.range.offset, size: b.range.size }
                    })
                    .collect()
            })
            .collect();
        Ok((res, arenas, report))
    }

    /// Allocates descriptors, records the command buffer once and returns the
    /// executable graph.
    pub fn build(self) -> Result<Exec> {
        self.build_with(&mut |_, _| {})
    }

    /// As [`Graph::build`], reporting the kernel warm-up ([`crate::warmup`]: on CPU
    /// drivers, every kernel new to the device is compiled here, not at the first
    /// replay) as `progress(kernels done, kernels to compile)`.
    pub fn build_with(mut self, progress: &mut dyn FnMut(usize, usize)) -> Result<Exec> {
        if let Some(counter) = self.replay_counter.clone() {
            // The graph's own bookkeeping belongs to no caller's stage.
            self.stage = None;
            let k = self.device.kernel("engine/counter_increment", "", &[])?;
            let name = format!("{}.replay_counter.increment", self.name);
            self.dispatch(&name, &k, [1, 1, 1], &(), &[("counter", counter.write())])?;
        }
        let (res, arenas, memory) = self.resolve()?;
        let barriers = self.derive_barriers(&res);
        let dev = self.device.clone();
        let raw = &dev.raw;
        let gname = self.name.clone();
        let gerr = |what: &str| format!("graph '{gname}': {what}");

        let mut exec = Exec {
            device: dev.clone(),
            name: self.name.clone(),
            pool: vk::CommandPool::null(),
            cb: vk::CommandBuffer::null(),
            dpool: vk::DescriptorPool::null(),
            query_pool: vk::QueryPool::null(),
            node_names: self.nodes.iter().map(|n| n.name.clone()).collect(),
            node_stages: self.nodes.iter().map(|n| n.tag.clone()).collect(),
            node_query: vec![],
            queries: 0,
            barrier_before: barriers.iter().map(|b| b.is_some()).collect(),
            last_submit: AtomicU64::new(0),
            replays: AtomicU64::new(0),
            _kernels: vec![],
            _buffers: vec![],
            replay_counter: self.replay_counter.clone(),
            recordings: AtomicU64::new(0),
            memory: MemoryReport::default(),
            progress: Buffer::new(&dev, &format!("{}.progress", self.name), 4, MemoryKind::Readback)?,
            cold_kernels: vec![],
        };
        let mut buffers: Vec<Arc<Buffer>> = arenas;
        let mut seen_buf = HashSet::new();
        for rs in &res {
            for r in rs {
                if seen_buf.insert(r.buffer.id) {
                    buffers.push(r.buffer.clone());
                }
            }
        }
        exec._buffers = buffers;
        exec.memory = memory;
        exec.progress.write_mapped(0, &[0; 4])?;

        // Descriptor pool sized for exactly this graph; sets allocated once.
        let dispatch_res: Vec<&Vec<Res>> =
            self.nodes.iter().zip(&res).filter(|(n, _)| matches!(n.op, Op::Dispatch { .. })).map(|(_, r)| r).collect();
        let dispatches: Vec<&Node> = self.nodes.iter().filter(|n| matches!(n.op, Op::Dispatch { .. })).collect();
        let (mut n_storage, mut n_uniform) = (0u32, 0u32);
        for n in &dispatches {
            if let Op::Dispatch { slots, .. } = &n.op {
                for (_, u) in slots {
                    if *u {
                        n_uniform += 1
                    } else {
                        n_storage += 1
                    }
                }
            }
        }
        let mut sizes = vec![];
        if n_storage > 0 {
            sizes.push(vk::DescriptorPoolSize { ty: vk::DescriptorType::STORAGE_BUFFER, descriptor_count: n_storage });
        }
        if n_uniform > 0 {
            sizes.push(vk::DescriptorPoolSize { ty: vk::DescriptorType::UNIFORM_BUFFER, descriptor_count: n_uniform });
        }
        let mut sets = vec![];
        // SAFETY: all handles are created here and owned by `exec`, which destroys them.
        unsafe {
            if !dispatches.is_empty() {
                let dpci = vk::DescriptorPoolCreateInfo::default().max_sets(dispatches.len() as u32).pool_sizes(&sizes);
                exec.dpool = raw.create_descriptor_pool(&dpci, None).vk(|| gerr("creating the descriptor pool"))?;
                dev.live.descriptor_pools.fetch_add(1, Ordering::SeqCst);
                dev.set_name(exec.dpool, &format!("{}.descriptors", self.name));
                let layouts: Vec<_> = dispatches
                    .iter()
                    .map(|n| match &n.op {
                        Op::Dispatch { kernel, .. } => kernel.set_layout,
                        _ => unreachable!(),
                    })
                    .collect();
                sets = raw
                    .allocate_descriptor_sets(&vk::DescriptorSetAllocateInfo::default().descriptor_pool(exec.dpool).set_layouts(&layouts))
                    .vk(|| gerr("allocating descriptor sets"))?;
                let mut infos: Vec<[vk::DescriptorBufferInfo; 1]> = vec![];
                let mut meta = vec![];
                for (si, n) in dispatches.iter().enumerate() {
                    if let Op::Dispatch { slots, .. } = &n.op {
                        for ((binding, uniform), r) in slots.iter().zip(dispatch_res[si]) {
                            infos.push([vk::DescriptorBufferInfo { buffer: r.buffer.raw, offset: r.offset, range: r.size }]);
                            meta.push((sets[si], *binding, *uniform));
                        }
                    }
                    dev.set_name(sets[si], &n.name);
                }
                let writes: Vec<_> = infos
                    .iter()
                    .zip(&meta)
                    .map(|(info, &(set, binding, uniform))| {
                        vk::WriteDescriptorSet::default()
                            .dst_set(set)
                            .dst_binding(binding)
                            .descriptor_type(if uniform { vk::DescriptorType::UNIFORM_BUFFER } else { vk::DescriptorType::STORAGE_BUFFER })
                            .buffer_info(info)
                    })
                    .collect();
                raw.update_descriptor_sets(&writes, &[]);
            }

            let granularity = self.timestamps.unwrap_or_else(|| Timestamps::for_device(&dev));
            let timestamps = dev.features().timestamps && !self.nodes.is_empty() && granularity != Timestamps::Off;
            // The query written after node i (0 is the start), or none.
            let mut next_query = 1u32;
            exec.node_query = (0..self.nodes.len())
                .map(|i| {
                    let mark = timestamps
                        && match granularity {
                            Timestamps::Nodes => true,
                            Timestamps::Stages => i + 1 == self.nodes.len() || self.nodes[i + 1].tag != self.nodes[i].tag,
                            Timestamps::Off => false,
                        };
                    mark.then(|| {
                        next_query += 1;
                        next_query - 1
                    })
                })
                .collect();
            exec.queries = next_query;
            if timestamps {
                let qci = vk::QueryPoolCreateInfo::default().query_type(vk::QueryType::TIMESTAMP).query_count(next_query);
                exec.query_pool = raw.create_query_pool(&qci, None).vk(|| gerr("creating the timestamp query pool"))?;
                dev.live.query_pools.fetch_add(1, Ordering::SeqCst);
                dev.set_name(exec.query_pool, &format!("{}.timestamps", self.name));
            }

            let pci = vk::CommandPoolCreateInfo::default().queue_family_index(dev.queue_family);
            exec.pool = raw.create_command_pool(&pci, None).vk(|| gerr("creating the command pool"))?;
            dev.live.command_pools.fetch_add(1, Ordering::SeqCst);
            exec.cb = raw
                .allocate_command_buffers(
                    &vk::CommandBufferAllocateInfo::default()
                        .command_pool(exec.pool)
                        .command_buffer_count(1)
                        .level(vk::CommandBufferLevel::PRIMARY),
                )
                .vk(|| gerr("allocating the command buffer"))?[0];
            dev.set_name(exec.cb, &self.name);
            let cb = exec.cb;
            {
                let _labels = crate::device::cb_labels_lock();
                raw.begin_command_buffer(cb, &vk::CommandBufferBeginInfo::default().flags(vk::CommandBufferUsageFlags::SIMULTANEOUS_USE))
                    .vk(|| gerr("beginning the command buffer"))?;
            }
            if timestamps {
                raw.cmd_reset_query_pool(cb, exec.query_pool, 0, exec.queries);
            }
            let all_dst_stage = vk::PipelineStageFlags2::COMPUTE_SHADER | vk::PipelineStageFlags2::TRANSFER;
            let all_dst_access = vk::AccessFlags2::SHADER_STORAGE_READ
                | vk::AccessFlags2::SHADER_STORAGE_WRITE
                | vk::AccessFlags2::UNIFORM_READ
                | vk::AccessFlags2::TRANSFER_READ
                | vk::AccessFlags2::TRANSFER_WRITE;
            // Earlier submissions (previous replays, uploads) complete before this one
            // touches memory: the queue gives order, this barrier gives visibility.
            let mb = [vk::MemoryBarrier2::default()
                .src_stage_mask(vk::PipelineStageFlags2::ALL_COMMANDS)
                .src_access_mask(vk::AccessFlags2::MEMORY_WRITE)
                .dst_stage_mask(all_dst_stage)
                .dst_access_mask(all_dst_access)];
            raw.cmd_pipeline_barrier2(cb, &vk::DependencyInfo::default().memory_barriers(&mb));
            if timestamps {
                raw.cmd_write_timestamp2(cb, vk::PipelineStageFlags2::ALL_COMMANDS, exec.query_pool, 0);
            }
            // Progress marks for the host-wait watchdog (see `Exec::wait`): the number of
            // nodes done so far in this replay, written into host-visible memory. Reading
            // timestamp queries mid-replay would block on lavapipe until the queue drains,
            // so the watchdog reads this instead. CPU drivers JIT-compile at first dispatch
            // and need a mark per node; on GPUs a mark every 32 nodes is plenty and cheap.
            raw.cmd_fill_buffer(cb, exec.progress.raw, 0, 4, 0);
            let progress_stride = if dev.info().device_type == vk::PhysicalDeviceType::CPU { 1 } else { 32 };
            let mut set_iter = sets.iter();
            let mut bound_pipeline = vk::Pipeline::null();
            let mut kernels: Vec<Arc<Kernel>> = vec![];
            let mut warm: Vec<crate::warmup::WarmItem> = vec![];
            for (i, node) in self.nodes.iter().enumerate() {
                if let Some((src_stage, src_access)) = barriers[i] {
                    let mb = [vk::MemoryBarrier2::default()
                        .src_stage_mask(src_stage)
                        .src_access_mask(src_access)
                        .dst_stage_mask(all_dst_stage)
                        .dst_access_mask(all_dst_access)];
                    raw.cmd_pipeline_barrier2(cb, &vk::DependencyInfo::default().memory_barriers(&mb));
                }
                let label = dev.debug_utils.as_ref().and_then(|du| CString::new(node.name.replace('\0', " ")).ok().map(|c| (du, c)));
                if let Some((du, c)) = &label {
                    let _labels = crate::device::cb_labels_lock();
                    du.cmd_begin_debug_utils_label(cb, &vk::DebugUtilsLabelEXT::default().label_name(c));
                }
                match &node.op {
                    Op::Dispatch { kernel, groups, push, slots, addr } => {
                        let set = *set_iter.next().unwrap();
                        let mut patched;
                        let mut push = push;
                        if !addr.is_empty() {
                            patched = push.clone();
                            for (j, off) in addr.iter().enumerate() {
                                let r = &res[i][slots.len() + j];
                                if r.buffer.address == 0 {
                                    return Err(EngineError::Graph {
                                        graph: gname.clone(),
                                        reason: format!(
                                            "node '{}' reads '{}' by device address, and its buffer has none (imported, or from the host's allocator)",
                                            node.name, r.buffer.name
                                        ),
                                    });
                                }
                                let a = r.buffer.address + r.offset;
                                patched[*off as usize..*off as usize + 8].copy_from_slice(&a.to_ne_bytes());
                            }
                            push = &patched;
                        }
                        if kernel.pipeline != bound_pipeline {
                            raw.cmd_bind_pipeline(cb, vk::PipelineBindPoint::COMPUTE, kernel.pipeline);
                            bound_pipeline = kernel.pipeline;
                        }
                        raw.cmd_bind_descriptor_sets(cb, vk::PipelineBindPoint::COMPUTE, kernel.layout, 0, &[set], &[]);
                        if !push.is_empty() {
                            raw.cmd_push_constants(cb, kernel.layout, vk::ShaderStageFlags::COMPUTE, 0, push);
                        }
                        if groups.iter().all(|&g| g > 0) {
                            raw.cmd_dispatch(cb, groups[0], groups[1], groups[2]);
                        }
                        if !kernels.iter().any(|k| Arc::ptr_eq(k, kernel)) {
                            kernels.push(kernel.clone());
                            if !kernel.warmed.load(Ordering::SeqCst) {
                                warm.push(crate::warmup::WarmItem { kernel: kernel.clone(), set, push: push.clone() });
                            }
                        }
                    }
                    Op::Fill { value } => {
                        let r = &res[i][0];
                        raw.cmd_fill_buffer(cb, r.buffer.raw, r.offset, r.size, *value);
                    }
                    Op::Copy => {
                        let (s, d) = (&res[i][0], &res[i][1]);
                        raw.cmd_copy_buffer(
                            cb,
                            s.buffer.raw,
                            d.buffer.raw,
                            &[vk::BufferCopy { src_offset: s.offset, dst_offset: d.offset, size: s.size }],
                        );
                    }
                }
                if let Some((du, _)) = &label {
                    let _labels = crate::device::cb_labels_lock();
                    du.cmd_end_debug_utils_label(cb);
                }
                if let Some(q) = exec.node_query[i] {
                    raw.cmd_write_timestamp2(cb, vk::PipelineStageFlags2::ALL_COMMANDS, exec.query_pool, q);
                }
                if (i + 1) % progress_stride == 0 || i + 1 == self.nodes.len() {
                    raw.cmd_fill_buffer(cb, exec.progress.raw, 0, 4, i as u32 + 1);
                }
            }
            // Results become visible to the host (readback tensors) and to later work.
            let mb = [vk::MemoryBarrier2::default()
                .src_stage_mask(all_dst_stage)
                .src_access_mask(vk::AccessFlags2::SHADER_STORAGE_WRITE | vk::AccessFlags2::TRANSFER_WRITE)
                .dst_stage_mask(vk::PipelineStageFlags2::HOST | all_dst_stage)
                .dst_access_mask(vk::AccessFlags2::HOST_READ | all_dst_access)];
            raw.cmd_pipeline_barrier2(cb, &vk::DependencyInfo::default().memory_barriers(&mb));
            raw.end_command_buffer(cb).vk(|| gerr("ending the command buffer"))?;
            exec._kernels = kernels;
            let cpu = dev.info().device_type == vk::PhysicalDeviceType::CPU;
            if self.warmup.map_or_else(|| crate::warmup::enabled(&dev), |on| on && cpu) {
                crate::warmup::warm_up(&dev, &self.name, warm, progress)?;
            } else if cpu && !warm.is_empty() {
                // The first replay compiles these at their first dispatch (see `Exec::wait`).
                exec.cold_kernels = warm.into_iter().map(|w| w.kernel).collect();
            }
        }
        dev.recorded_command_buffers.fetch_add(1, Ordering::SeqCst);
        exec.recordings.fetch_add(1, Ordering::SeqCst);
        Ok(exec)
    }
}

/// A [`Graph`] whose new nodes carry a stage tag ([`Graph::staged`]); derefs to the
/// graph and restores the previous tag when dropped.
pub struct StageGuard<'g> {
    graph: &'g mut Graph,
    previous: Option<Arc<str>>,
}

impl std::ops::Deref for StageGuard<'_> {
    type Target = Graph;
    fn deref(&self) -> &Graph {
        self.graph
    }
}

impl std::ops::DerefMut for StageGuard<'_> {
    fn deref_mut(&mut self) -> &mut Graph {
        self.graph
    }
}

impl Drop for StageGuard<'_> {
    fn drop(&mut self) {
        self.graph.stage = self.previous.take();
    }
}

/// A recorded graph: one command buffer, replayed by [`Exec::submit`].
pub struct Exec {
    device: Device,
    name: String,
    pool: vk::CommandPool,
    cb: vk::CommandBuffer,
    dpool: vk::DescriptorPool,
    query_pool: vk::QueryPool,
    node_names: Vec<String>,
    node_stages: Vec<Option<Arc<str>>>,
    /// The timestamp query written after each node, if any ([`Timestamps`]).
    node_query: Vec<Option<u32>>,
    /// Timestamp queries per replay (the start one included).
    queries: u32,
    barrier_before: Vec<bool>,
    last_submit: AtomicU64,
    /// Replays submitted so far (fault injection counts them).
    replays: AtomicU64,
    _kernels: Vec<Arc<Kernel>>,
    _buffers: Vec<Arc<Buffer>>,
    replay_counter: Option<Tensor>,
    recordings: AtomicU64,
    memory: MemoryReport,
    /// Host-visible progress mark of the replay in flight (see `Exec::wait`).
    progress: Arc<Buffer>,
    /// Kernels a CPU driver has not compiled yet: the first replay compiles them at their
    /// first dispatch, so its watchdog allows a compile's time without progress.
    cold_kernels: Vec<Arc<Kernel>>,
}

impl fmt::Debug for Exec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Exec({}, {} nodes, {} barriers)", self.name, self.node_names.len(), self.barrier_count())
    }
}

/// Time spent in one node of a replay.
#[derive(Debug, Clone)]
pub struct NodeTime {
    /// Node name.
    pub name: String,
    /// The node's stage tag ([`Graph::set_stage`]); None when it was added untagged.
    pub stage: Option<Arc<str>>,
    /// Milliseconds.
    pub ms: f64,
}

/// Per-node timings of the last completed replay.
#[derive(Debug, Clone, Default)]
pub struct Profile {
    /// In execution order.
    pub nodes: Vec<NodeTime>,
}

impl Profile {
    /// Total milliseconds.
    pub fn total_ms(&self) -> f64 {
        self.nodes.iter().map(|n| n.ms).sum()
    }
    /// Sums nodes whose name starts with `prefix`.
    pub fn sum_prefix(&self, prefix: &str) -> f64 {
        self.nodes.iter().filter(|n| n.name.starts_with(prefix)).map(|n| n.ms).sum()
    }
}

impl fmt::Display for Profile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let total = self.total_ms().max(1e-12);
        let w = self.nodes.iter().map(|n| n.name.len()).max().unwrap_or(4).clamp(4, 72);
        writeln!(f, "{:<w$}  {:>10}  {:>6}", "node", "ms", "%")?;
        for n in &self.nodes {
            writeln!(f, "{:<w$}  {:>10.4}  {:>5.1}%", n.name, n.ms, 100.0 * n.ms / total)?;
        }
        write!(f, "{:<w$}  {:>10.4}", "total", self.total_ms())
    }
}

impl Exec {
    /// The graph's name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Node names in execution order.
    pub fn node_names(&self) -> &[String] {
        &self.node_names
    }
    /// Node stage tags in execution order ([`Graph::set_stage`]).
    pub fn node_stages(&self) -> &[Option<Arc<str>>] {
        &self.node_stages
    }
    /// Number of barriers the recorder derived (not counting the fixed one at the start
    /// and end of the command buffer).
    pub fn barrier_count(&self) -> usize {
        self.barrier_before.iter().filter(|b| **b).count()
    }
    /// Whether a barrier precedes node `i`.
    pub fn barrier_before(&self, i: usize) -> bool {
        self.barrier_before[i]
    }
    /// Device memory the graph uses (persistent tensors and planned arenas).
    pub fn memory(&self) -> MemoryReport {
        self.memory
    }
    /// How many times this graph's command buffer has been recorded (1: replays never
    /// re-record).
    pub fn recordings(&self) -> u64 {
        self.recordings.load(Ordering::SeqCst)
    }
    /// The replay counter, if the graph asked for one.
    pub fn replay_counter(&self) -> Option<&Tensor> {
        self.replay_counter.as_ref()
    }

    /// Submits one replay and returns its timeline value. Several replays may be in
    /// flight; they execute in submission order.
    pub fn submit(&self) -> Result<u64> {
        self.submit_after(&[])
    }

    /// Injected device faults (`DSTYLE_FAULT`, see [`crate::fault`]) for replay `n`: an
    /// error for `device-lost@n`, an extra wait that never completes for `hang@n`.
    fn injected_fault(&self, n: u64) -> Result<Option<vk::Semaphore>> {
        if fault::replay_fault(FaultKind::DeviceLost, &self.name, n) {
            self.device.mark_faulted();
            return Err(EngineError::DeviceLost {
                graph: self.name.clone(),
                last_node: format!("{} (injected: {}=device-lost@{n})", self.last_completed_node(), fault::FAULT_ENV),
            });
        }
        if fault::replay_fault(FaultKind::Hang, &self.name, n) {
            // A timeline semaphore nobody signals: the replay waits on it forever. It is
            // never destroyed (the queue waits on it until the process ends).
            let mut tci = vk::SemaphoreTypeCreateInfo::default().semaphore_type(vk::SemaphoreType::TIMELINE).initial_value(0);
            let sci = vk::SemaphoreCreateInfo::default().push_next(&mut tci);
            // SAFETY: valid device.
            let sem = unsafe { self.device.raw.create_semaphore(&sci, None) }.vk(|| "creating the hang semaphore".into())?;
            log::warn!("{}=hang@{n}: replay {n} of graph '{}' will never complete", fault::FAULT_ENV, self.name);
            return Ok(Some(sem));
        }
        Ok(None)
    }

    /// As [`Exec::submit`], the replay first waiting on host semaphores, binary or
    /// timeline ([`SemaphoreWait`]), and also signalling `signals` (host semaphores).
    pub fn submit_sync(&self, waits: &[SemaphoreWait], signals: &[SemaphoreSignal]) -> Result<u64> {
        let n = self.replays.fetch_add(1, Ordering::SeqCst) + 1;
        let mut waits = waits.to_vec();
        if let Some(sem) = self.injected_fault(n)? {
            waits.push(SemaphoreWait::timeline(sem, 1));
        }
        self.reset_progress_mark();
        let v = self.device.submit_sync(&[self.cb], &waits, signals, &format!("graph '{}'", self.name)).map_err(|e| self.map_lost(e))?;
        self.last_submit.store(v, Ordering::SeqCst);
        if self.cold_kernels.iter().any(|k| !k.warmed.load(Ordering::SeqCst)) {
            self.device.note_cold_submission(v);
        }
        Ok(v)
    }

    /// As [`Exec::submit_sync`] without signals.
    pub fn submit_waiting(&self, waits: &[SemaphoreWait]) -> Result<u64> {
        self.submit_sync(waits, &[])
    }

    /// As [`Exec::submit`], the replay first waiting on timeline semaphores (for example a
    /// host renderer's) reaching the given values.
    pub fn submit_after(&self, waits: &[(vk::Semaphore, u64)]) -> Result<u64> {
        let waits: Vec<SemaphoreWait> = waits.iter().map(|&(sem, v)| SemaphoreWait::timeline(sem, v)).collect();
        self.submit_sync(&waits, &[])
    }

    /// Waits for the replay with timeline value `value`.
    ///
    /// `timeout` bounds how long the device may go **without progress**, not the whole
    /// wait: a replay that takes longer than `timeout` but keeps completing nodes (or
    /// replays) is waited for. Progress is read from the replay's progress marks and the
    /// timeline value, so a long first run on a CPU driver that JIT-compiles pipelines at
    /// their first dispatch is not mistaken for a hang. A real hang fails with
    /// [`EngineError::Timeout`] naming the last node that completed.
    ///
    /// While a kernel of the graph has never run on a CPU driver (no warm-up, see
    /// [`crate::warmup`]), one node can be a JIT compile of minutes without a progress
    /// mark: the bound is then the compile bound ([`crate::warmup::compile_timeout`]) if
    /// that is longer, and the error says a kernel may have been compiling.
    pub fn wait(&self, value: u64, timeout: Duration) -> Result<()> {
        let what = format!("graph '{}' (timeline value {value})", self.name);
        let cold = self.cold_kernels.iter().any(|k| !k.warmed.load(Ordering::SeqCst));
        let timeout = if cold { timeout.max(crate::warmup::compile_timeout(&self.device)) } else { timeout };
        let start = Instant::now();
        let mut behind_cold = false;
        // Poll in slices so progress can be observed between them.
        let slice = timeout.clamp(Duration::from_millis(1), Duration::from_millis(250));
        let mut mark = self.progress_mark();
        let mut idle_since = Instant::now();
        loop {
            match self.device.wait_value(value, slice, &what) {
                Ok(()) => {
                    if cold {
                        // Completed once: every kernel of the graph has been compiled.
                        for k in &self.cold_kernels {
                            k.warmed.store(true, Ordering::SeqCst);
                        }
                    }
                    return Ok(());
                }
                Err(EngineError::Timeout { .. }) => {
                    let now = self.progress_mark();
                    if now != mark {
                        mark = now;
                        idle_since = Instant::now();
                    } else if self.device.patient_for(value, start) {
                        // Queued behind another graph's first replay (another thread's),
                        // this one cannot start before that replay's compiles end.
                        behind_cold = true;
                        idle_since = Instant::now();
                    } else if idle_since.elapsed() >= timeout {
                        // The device is hung (or far slower than the watchdog allows): what
                        // is queued may never finish, so nothing it uses may be destroyed.
                        self.device.mark_faulted();
                        let waiting_for_start = mark.1 as usize == self.node_names.len() && mark.0 + 1 >= value;
                        let last = match mark.1 {
                            0 => "none yet".to_string(),
                            // The marks are the previous replay's: this one never started.
                            _ if waiting_for_start => "none yet (the replay never started)".to_string(),
                            n => self.node_names.get(n as usize - 1).cloned().unwrap_or_default(),
                        };
                        let next = if waiting_for_start { 0 } else { mark.1 as usize };
                        let stuck = self.node_names.get(next).map_or(String::new(), |n| format!(", stuck before node {n}"));
                        return Err(EngineError::Timeout {
                            what: format!(
                                "{what}: no progress; last node that completed: {last}{stuck}{}",
                                if cold {
                                    " (its next node's kernel may have been compiling: a first run on a CPU driver)"
                                } else if behind_cold {
                                    " (queued behind another graph's first run, which may have been compiling kernels on a CPU driver)"
                                } else {
                                    ""
                                }
                            ),
                            waited_ms: timeout.as_millis() as u64,
                        });
                    }
                }
                Err(e) => return Err(self.map_lost(e)),
            }
        }
    }

    /// A new replay has completed no node yet: the mark the previous one left is cleared
    /// (when no replay of this graph is in flight; the replay's own first command clears
    /// it again on the device).
    fn reset_progress_mark(&self) {
        let last = self.last_submit.load(Ordering::SeqCst);
        if self.device.completed_value().is_ok_and(|done| done >= last) {
            let _ = self.progress.write_mapped(0, &[0; 4]);
        }
    }

    /// What changes while the device makes progress: the completed timeline value and the
    /// replay's progress mark (nodes done, written by the command buffer into host-visible
    /// memory; a hint without a barrier, which is all a watchdog needs).
    fn progress_mark(&self) -> (u64, u32) {
        let done = self.device.completed_value().unwrap_or(0);
        let mut b = [0u8; 4];
        let _ = self.progress.read_mapped(0, &mut b);
        (done, u32::from_le_bytes(b))
    }

    /// Whether the replay with timeline value `value` has completed.
    pub fn is_done(&self, value: u64) -> Result<bool> {
        Ok(self.device.completed_value().map_err(|e| self.map_lost(e))? >= value)
    }

    /// Submits one replay and waits for it (with the device's default timeout).
    pub fn run(&self) -> Result<()> {
        let v = self.submit()?;
        self.wait(v, self.device.default_timeout())
    }

    fn map_lost(&self, e: EngineError) -> EngineError {
        match e {
            EngineError::Vk { result: vk::Result::ERROR_DEVICE_LOST, .. } => {
                self.device.mark_faulted();
                EngineError::DeviceLost { graph: self.name.clone(), last_node: self.last_completed_node() }
            }
            other => other,
        }
    }

    /// Best-effort name of the last node whose end timestamp was written (for device-loss
    /// reports).
    fn last_completed_node(&self) -> String {
        if self.query_pool == vk::QueryPool::null() {
            return "unknown (no timestamp queries on this device)".into();
        }
        let n = self.queries as usize;
        let mut data = vec![[0u64; 2]; n];
        // SAFETY: valid pool; results with availability are 2 u64 per query.
        let r = unsafe {
            self.device.raw.get_query_pool_results(
                self.query_pool,
                0,
                &mut data,
                vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WITH_AVAILABILITY,
            )
        };
        if r.is_err() && r != Err(vk::Result::NOT_READY) {
            return "unknown (timestamps unreadable)".into();
        }
        match data.iter().rposition(|d| d[1] != 0) {
            Some(0) | None => "none yet".into(),
            Some(q) => match self.node_query.iter().position(|&nq| nq == Some(q as u32)) {
                Some(i) => self.node_names[i].clone(),
                None => "unknown".into(),
            },
        }
    }

    /// Per-node times of the last completed replay (call after waiting for it).
    pub fn profile(&self) -> Result<Profile> {
        if self.query_pool == vk::QueryPool::null() {
            return Ok(Profile::default());
        }
        let n = self.queries as usize;
        let mut data = vec![0u64; n];
        // SAFETY: valid pool; the replay completed.
        unsafe {
            self.device.raw.get_query_pool_results(
                self.query_pool,
                0,
                &mut data,
                vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
            )
        }
        .vk(|| format!("reading timestamps of graph '{}'", self.name))?;
        let period = self.device.info().timestamp_period_ns as f64;
        // A node with a timestamp after it gets the time since the previous one (its own
        // with per-node timestamps, its run's with per-stage ones); the others 0.
        let mut prev = 0usize;
        let nodes = self
            .node_names
            .iter()
            .enumerate()
            .map(|(i, name)| {
                let ms = match self.node_query[i] {
                    Some(q) => {
                        let d = data[q as usize].saturating_sub(data[prev]) as f64 * period * 1e-6;
                        prev = q as usize;
                        d
                    }
                    None => 0.0,
                };
                NodeTime { name: name.clone(), stage: self.node_stages[i].clone(), ms }
            })
            .collect();
        Ok(Profile { nodes })
    }
}

impl Drop for Exec {
    fn drop(&mut self) {
        if self.device.faulted() {
            // A hung or lost replay may still use the command buffer, descriptors and
            // memory: leak them (see `Device::faulted`).
            std::mem::forget(std::mem::take(&mut self._buffers));
            return;
        }
        let v = self.last_submit.load(Ordering::SeqCst);
        if v > 0 {
            if let Err(e) = self.device.wait_value_patient(v, self.device.default_timeout(), "a graph being dropped") {
                // Still running (or the device is lost): destroying its command buffer,
                // descriptors or memory now would be undefined behaviour. Leak them.
                log::error!("graph '{}' dropped while its replay may still run ({e}); leaking its Vulkan objects", self.name);
                std::mem::forget(std::mem::take(&mut self._buffers));
                return;
            }
        }
        let raw = &self.device.raw;
        // SAFETY: the last replay has completed; these objects belong to this graph.
        unsafe {
            let live = &self.device.live;
            if self.pool != vk::CommandPool::null() {
                let _labels = crate::device::cb_labels_lock();
                raw.destroy_command_pool(self.pool, None);
                live.command_pools.fetch_sub(1, Ordering::SeqCst);
            }
            if self.dpool != vk::DescriptorPool::null() {
                raw.destroy_descriptor_pool(self.dpool, None);
                live.descriptor_pools.fetch_sub(1, Ordering::SeqCst);
            }
            if self.query_pool != vk::QueryPool::null() {
                raw.destroy_query_pool(self.query_pool, None);
                live.query_pools.fetch_sub(1, Ordering::SeqCst);
            }
        }
    }
}
