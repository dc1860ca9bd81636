//! The `tiled` and `coopmat` kernel tiers of [`super::Attention`]
//! (`glsl/nn/attention_tile_{fwd,dq,dkdv}.comp` on `glsl/include/tile_mma.glsl`; design in
//! `glsl/include/attention_tile.glsl`).
//!
//! Every product (Q·K'ᵀ, dO·V'ᵀ, P·V', dS·K', Pᵀ·dO, dSᵀ·Q) is one workgroup tile multiply
//! of 32 × 32: SIMT FMAs from shared memory in `tiled`, cooperative matrices (f16 × f16 + f32)
//! in `coopmat`, or their emulation where the device has none. Scores and accumulators live
//! in shared memory; the accumulators hold `dch` head-dim columns, so head dims that do not
//! fit the device's shared memory split over `chunks` workgroups along z (each recomputes
//! the scores). The delta kernel is the portable one in every tier (a row reduction).
use super::Attention;
use dstyle_engine::{Device, EngineError, KernelTier, Result, Spec};

/// Queries per workgroup and keys per tile (keys per workgroup and queries per tile on
/// the key side): `AT` in attention_tile.glsl.
pub(super) const AT: u32 = 32;

/// K slice of the SIMT tile (head dims 40, 80, 160 are multiples of it).
const SIMT_BK: u32 = 8;

/// Most head-dim columns an accumulator holds (SD1.5's largest head dim): more would only
/// reserve shared memory that no SD shape uses.
const DCH_CAP: u32 = 160;

/// One of the three tile kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Pass {
    Forward,
    Dq,
    Dkdv,
}

impl Pass {
    pub(super) fn shader(self) -> &'static str {
        match self {
            Pass::Forward => "nn/attention_tile_fwd",
            Pass::Dq => "nn/attention_tile_dq",
            Pass::Dkdv => "nn/attention_tile_dkdv",
        }
    }
    /// AT × AT f32 score tiles of the kernel.
    fn score_tiles(self) -> u32 {
        match self {
            Pass::Dkdv => 2,
            _ => 1,
        }
    }
    /// AT-row f32 accumulators of the kernel.
    fn accumulators(self) -> u32 {
        match self {
            Pass::Dkdv => 2,
            _ => 1,
        }
    }
}

/// How one tile kernel runs: variant, specialisation (DCH_MAX), subgroup requirement and
/// the head-dim chunking.
pub(super) struct TilePlan {
    pub variant: &'static str,
    pub spec: Vec<(&'static str, Spec)>,
    pub subgroup: Option<u32>,
    /// Head-dim columns per workgroup (push constant `dch`).
    pub dch: u32,
    /// Workgroups along z (ceil(head_dim / dch)).
    pub chunks: u32,
}

fn variant(tier: KernelTier, native: bool, guided: bool, f16: bool) -> &'static str {
    match (tier, native, guided, f16) {
        (KernelTier::Tiled, _, true, true) => "guided_f16",
        (KernelTier::Tiled, _, true, false) => "guided",
        (KernelTier::Tiled, _, false, true) => "f16",
        (KernelTier::Tiled, _, false, false) => "",
        (_, true, true, true) => "coopmat_guided_f16",
        (_, true, true, false) => "coopmat_guided",
        (_, true, false, true) => "coopmat_f16",
        (_, true, false, false) => "coopmat",
        (_, false, true, true) => "coopmat_emu_guided_f16",
        (_, false, true, false) => "coopmat_emu_guided",
        (_, false, false, true) => "coopmat_emu_f16",
        (_, false, false, false) => "coopmat_emu",
    }
}

/// The plan of `pass` for attention `a` in `tier` (`tiled` or `coopmat`) on `dev`.
pub(super) fn plan(dev: &Device, a: &Attention, guided: bool, f16: bool, tier: KernelTier, pass: Pass) -> Result<TilePlan> {
    let info = dev.info();
    let d = a.head_dim as u32;
    let (mut spec, threads, subgroup, tile_bytes, variant) = match tier {
        KernelTier::Tiled => {
            // 64 invocations (4 × 4 per invocation) on CPUs and small devices, 256 (2 × 2)
            // on GPUs: 8 subgroups of 32 or 4 of 64.
            let gpu = info.device_type != dstyle_engine::vk::PhysicalDeviceType::CPU;
            let tm = if gpu && info.max_workgroup_invocations >= 256 { 2 } else { 4 };
            let threads = (AT / tm) * (AT / tm);
            let spec = vec![
                ("BM", Spec::U32(AT)),
                ("BN", Spec::U32(AT)),
                ("BK", Spec::U32(SIMT_BK)),
                ("TM", Spec::U32(tm)),
                ("TN", Spec::U32(tm)),
            ];
            // tile_mma.glsl's SIMT tiles: A BM × (BK + 1), B BK × (BN + 4), f32.
            let bytes = 4 * (AT * (SIMT_BK + 1) + SIMT_BK * (AT + 4));
            (spec, threads, None, bytes, variant(tier, false, guided, f16))
        }
        KernelTier::Coopmat => {
            let native = dev.coopmat_native() && dstyle_engine::shaders::find(pass.shader(), variant(tier, true, guided, f16)).is_some();
            // One subgroup per 32 × 32 tile; the emulated backend's f32 A (32 × 24), B
            // (16 × 40) and C (32 × 36) tiles bound what the hardware one needs.
            let sg = info.subgroup_size;
            (vec![], sg, Some(sg), 4 * (32 * 24 + 16 * 40 + 32 * 36), variant(tier, native, guided, f16))
        }
        KernelTier::Portable => {
            return Err(EngineError::Tensor { tensor: "attention".into(), reason: "internal: the portable tier has no tile plan".into() })
        }
    };
    // Fixed shared memory: the tile multiply, the score tiles, the resolved keys (an
    // AttnKey is at most 48 bytes) and two AT-long row vectors, 256 bytes of slack.
    let fixed = tile_bytes + pass.score_tiles() * 4 * AT * AT + 48 * AT + 2 * 4 * AT + 256;
    let per_col = pass.accumulators() * 4 * AT;
    let room = info.max_shared_memory.saturating_sub(fixed) / per_col;
    if room == 0 || threads > info.max_workgroup_invocations {
        return Err(EngineError::MissingFeature {
            device: info.name.clone(),
            what: format!(
                "{} bytes of shared memory and {threads} invocations per workgroup for the {tier} attention kernels",
                fixed + per_col
            ),
        });
    }
    // The accumulators are sized for DCH_MAX columns, one value per device and pass (so
    // one pipeline serves every head dim); head dims above it split into chunks.
    let dch_max = room.min(DCH_CAP);
    let chunks = d.div_ceil(dch_max);
    let dch = d.div_ceil(chunks);
    spec.push(("DCH_MAX", Spec::U32(dch_max)));
    spec.push(("local_size_x", Spec::U32(threads)));
    Ok(TilePlan { variant, spec, subgroup, dch, chunks })
}
