//! Memory planning of transient tensors (activations).
//!
//! Each transient lives from the first to the last node that touches it. Slots are
//! placed, largest first, at the lowest offset of an arena where no slot with an
//! overlapping lifetime sits (interval colouring by first fit). Forward-only
//! intermediates therefore share memory, while those a backward node reads stay alive
//! until it. Arenas are capped at 1 GiB (and the device's allocation limit).
use crate::device::Device;
use crate::error::{EngineError, Result};
use crate::memory::{Buffer, MemoryKind};
use crate::tensor::Slot;
use std::sync::Arc;

/// Alignment of every slot (covers every device's storage-offset alignment).
const ALIGN: u64 = 256;

/// What a built graph uses.
#[derive(Debug, Clone, Copy, Default)]
pub struct MemoryReport {
    /// Bytes of persistent tensors the graph binds (weights, parameters, outputs).
    pub persistent_bytes: u64,
    /// Sum of the transient tensors' sizes (what they would take unplanned).
    pub transient_bytes: u64,
    /// Bytes of the arenas the planner allocated for them.
    pub arena_bytes: u64,
    /// Number of transient tensors.
    pub transient_count: usize,
}

impl MemoryReport {
    /// Peak device memory of the graph: persistent tensors plus the arenas.
    pub fn peak_bytes(&self) -> u64 {
        self.persistent_bytes + self.arena_bytes
    }
}

impl std::fmt::Display for MemoryReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
        write!(
            f,
            "peak {:.1} MiB: persistent {:.1} MiB, {} transients of {:.1} MiB planned into {:.1} MiB",
            mib(self.peak_bytes()),
            mib(self.persistent_bytes),
            self.transient_count,
            mib(self.transient_bytes),
            mib(self.arena_bytes)
        )
    }
}

/// One transient's lifetime in node indices (inclusive).
pub(crate) struct Use {
    pub slot: Arc<Slot>,
    pub first: usize,
    pub last: usize,
}

/// Places the slots and allocates the arenas; every slot is resolved afterwards.
pub(crate) fn plan(device: &Device, graph: &str, uses: &[Use]) -> Result<(Vec<Arc<Buffer>>, u64)> {
    let cap = device.info().max_allocation_size.clamp(ALIGN, 1 << 30);
    let mut order: Vec<usize> = (0..uses.len()).collect();
    order.sort_by_key(|&i| (std::cmp::Reverse(uses[i].slot.bytes), uses[i].first));
    // (arena, offset, bytes, first, last)
    let mut placed: Vec<(usize, u64, u64, usize, usize)> = vec![];
    let mut arena_count = 0usize;
    let mut where_: Vec<(usize, u64)> = vec![(0, 0); uses.len()];
    for &i in &order {
        let u = &uses[i];
        if u.slot.resolved.get().is_some() {
            return Err(EngineError::Graph {
                graph: graph.into(),
                reason: format!("transient tensor '{}' already belongs to another graph", u.slot.name),
            });
        }
        let bytes = u.slot.bytes.div_ceil(ALIGN) * ALIGN;
        if bytes > cap {
            return Err(EngineError::Alloc {
                name: u.slot.name.clone(),
                bytes,
                reason: format!("a transient tensor larger than one arena ({cap} bytes)"),
            });
        }
        let mut spot = None;
        for a in 0..arena_count {
            let mut busy: Vec<(u64, u64)> =
                placed.iter().filter(|p| p.0 == a && p.3 <= u.last && u.first <= p.4).map(|p| (p.1, p.1 + p.2)).collect();
            busy.sort_unstable();
            let mut off = 0u64;
            for (s, e) in busy {
                if off + bytes <= s {
                    break;
                }
                off = off.max(e);
            }
            if off + bytes <= cap {
                spot = Some((a, off));
                break;
            }
        }
        let (a, off) = spot.unwrap_or_else(|| {
            arena_count += 1;
            (arena_count - 1, 0)
        });
        placed.push((a, off, bytes, u.first, u.last));
        where_[i] = (a, off);
    }
    let mut sizes = vec![0u64; arena_count];
    for p in &placed {
        sizes[p.0] = sizes[p.0].max(p.1 + p.2);
    }
    let arenas: Vec<Arc<Buffer>> = sizes
        .iter()
        .enumerate()
        .map(|(a, &sz)| Buffer::new(device, &format!("{graph}.arena.{a}"), sz, MemoryKind::Device))
        .collect::<Result<_>>()?;
    for (i, u) in uses.iter().enumerate() {
        let (a, off) = where_[i];
        let _ = u.slot.resolved.set((arenas[a].clone(), off));
    }
    Ok((arenas, sizes.iter().sum()))
}
