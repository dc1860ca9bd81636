//! Flash attention, forward and backward, with plain or geometry-guided keys
//! (`glsl/nn/attention_fwd.comp`, `attention_bwd_{delta,dq,dkdv}.comp`; the key/value side
//! in `glsl/include/attention_kv.glsl`, or `attention_kv_guided.glsl` for guided keys).
//!
//! One op, [`Attention`]: its shape and options, and the tensors of one call in an
//! [`AttentionIo`] whose [`Keys`] say where the keys come from.
//!
//! ## Layout and semantics
//! - Q, O, dQ, dO: `(batch, heads, queries, head_dim)`, contiguous, one dtype (f32, or f16
//!   storage with f32 arithmetic).
//! - `S = scale · Q K'ᵀ + bias` with `scale` = 1/√head_dim by default, `O = softmax(S) V'`.
//! - LSE: f32 `(batch, heads, queries)`, natural-log logsumexp of each row of S, saved by
//!   the forward for the backward. A row whose every key is masked has O = 0,
//!   LSE = −∞, and zero gradients (PyTorch gives NaN there).
//!
//! ### Plain keys ([`Keys::Plain`])
//! K', V' are K, V: `(batch, heads, keys, head_dim)`. The optional bias is f32 of shape
//! `(batch, keys)` or `(1, keys)` (broadcast), added per key for every head and query. A
//! bias ≤ −1e30 (−∞ included) masks the key; −1e4 is an ordinary large negative logit
//! (so a row "masked" with −1e4 everywhere is plain softmax, as in PyTorch). Causal mode
//! masks key j for query i when j > i (top-left aligned, PyTorch's `is_causal=True`).
//!
//! ### Geometry-guided keys ([`Keys::Guided`], docs/method.md §5)
//! The batch is N views of res×res tokens (nq = res², token t = y·res + x) and every view
//! attends to the keys of all N views: nk = N·nq (see [`Attention::guided`]). K, V and
//! their gradients: f32 `(N, heads, nq, head_dim)`. `grid`: f32 `[N, N, res, res, 2]`,
//! grid[b][j][t] the align-corners normalised (gx, gy) ∈ [−1, 1]² position in view j of
//! view b's token t; `visible`: f32 `[N, N, res, res]`, 0/1 (> 0.5 is visible). Both come
//! from [`crate::method::gga::Correspondences`].
//!
//! For view b the keys are the N·nq pairs (j, t), j-major (key index j·nq + t): K'(j, t)
//! is K_j's `[res, res, d]` map of the head bilinearly sampled at grid[b][j][t]
//! (align-corners, `sx = (gx+1)/2·(res−1)` clamped to `[0, res−1]`, the 4 neighbours
//! clamped to the token grid: for in-range grids exactly `grid_sample(align_corners=True)`),
//! V' likewise, and the key is masked (as by a −∞ bias) where visible[b][j][t] = 0. The
//! own view is read directly: key (b, t) is token t of K_b, always visible (grid[b][b]
//! and visible[b][b], the identity and 1, are not read), so no row is fully masked.
//! K'/V' are never materialised: each key lane samples its key once per tile. Not causal.
//!
//! ## Backward (FlashAttention-2)
//! `D = rowsum(dO ∘ O)` (`delta`, f32 `(batch, heads, queries)`, scratch supplied by
//! the caller), then one kernel over query blocks for dQ and one over key blocks for dK and
//! dV, both recomputing `P = exp(S − LSE)` tile by tile. The attention matrix is never
//! stored. Guided keys: each key lane owns sampled key (j, t) of view b and scatters its
//! gradient with the same 4 bilinear weights into dK_j / dV_j through deterministic
//! fixed-point accumulators (see `guided.rs`), so the gradients are bit-identical from run
//! to run. The grid and visibility get no gradient (frozen geometry).
//!
//! ## Tiles
//! TQ queries (forward, dQ) or one key (dK/dV) per lane; keys (resp. queries) come in
//! tiles of one subgroup, read one after the other by `subgroupBroadcast` (the
//! register-tiling style of `core/gemm`). The loops over head_dim and TQ are unrolled
//! (they index per-lane register rows), the loop over a tile is not: that keeps each
//! pipeline small enough for lavapipe to JIT-compile (tens of seconds at head_dim 40–80);
//! above [`UNROLLED_MAX_HEAD_DIM`] (and, with `DSTYLE_ATTN_ROLLED=small`, below
//! [`SMALL_HEAD_DIM`]) the head_dim loops stay rolled as well (the `rolled` variants).
//! Subgroup size, subgroups per workgroup and TQ are specialization constants
//! ([`AttentionPath`]), head_dim too (it sizes the per-lane register rows); the bias, causal and geometry sizes are push constants, so one pipeline serves every mask
//! and view count of a head_dim and dtype.
//!
//! ## CPU forms (portable tier, [`AttentionPath::pairs`])
//! On CPU devices (which read by device address, [`crate::pair_loads`]) f32 calls at even
//! head dims take two forms that fit lavapipe, where every load whose address differs
//! across lanes is a gather or a per-lane loop of about the same cost whatever it carries:
//! - plain keys run the `pairs` variants: K and V rows of every key tile, and the dK/dV
//!   kernel's per-tile Q and dO rows, by address as aligned 64-bit pairs; dQ takes TQ
//!   queries per lane like the forward;
//! - guided keys run *materialised* (`guided::Sampled`): K', V' sampled once into
//!   transient `(N, heads, N·nq, head_dim)` tensors with a bias that masks the invisible
//!   keys, the plain pair kernels over them, and the plain backward's dK', dV' scattered
//!   back through the same bilinear weights into the deterministic fixed-point sums
//!   (`glsl/nn/attention_guided_keys.comp`). The fused kernels read 4 taps per key element
//!   for every tile of queries instead. Where K' would not fit one binding the fused
//!   kernels run.
//!
//! One demo iteration at 128², N = 4 (`iteration_nodes`, `DSTYLE_PAIRS` off / on / off /
//! on): the guided attention's rows 726 / 410 / 819 / 397 ms.
//!
//! ## Kernel tiers
//! The above is the `portable` tier. [`Attention::forward`] / [`Attention::backward`] run
//! the device's tier ([`Device::kernel_tier`]; `forward_tier` / `backward_tier` take one
//! explicitly): `tiled` and `coopmat` run `glsl/nn/attention_tile_{fwd,dq,dkdv}.comp`,
//! every product a 32×32 workgroup tile multiply of `glsl/include/tile_mma.glsl` (SIMT
//! FMAs, or f16 × f16 + f32 cooperative matrices, emulated where the device has none),
//! scores and accumulators in shared memory, head dims split into chunks that fit it
//! (`tiles.rs`). Same layouts, masks, lse and guided sampling/scatter; the coopmat tier
//! rounds its operands (Q·scale, K', V', P, dO, dS) to f16.
//!
//! ## Limits
//! Each tensor is bound whole, so it must fit one binding (`maxStorageBufferRange`,
//! 128 MiB on lavapipe: e.g. 4 views × 8 heads × 16,384 tokens × 40 × f32 = 84 MiB);
//! the engine's error names the tensor otherwise. Splitting along batch·heads is the
//! way to lift that if a caller needs it. batch·heads ≤ 65,535 (one y workgroup each).
//! Guided keys: f32 or f16 storage (the fixed-point dK/dV sums are converted to either),
//! and the backward needs `shaderInt64` ([`EngineError::MissingFeature`] otherwise).
mod guided;
mod rules;
mod tiles;

use crate::core::gemm::GemmLoads;
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, Bound, DType, Device, EngineError, Graph, Kernel, KernelTier, Result, Spec, Tensor};
use std::sync::Arc;

/// Largest head dimension of the portable path: every lane keeps four head_dim-long
/// rows in registers (forward: Q, O accumulator, K and V tile rows).
pub const MAX_HEAD_DIM: usize = 256;

/// Largest head dim whose portable kernels unroll their loops over head_dim; above it
/// they run the `rolled` variants, whose head_dim loops stay loops (`ATTN_ROLLED` in
/// `glsl/include/attention_kv.glsl`), so the per-lane rows are indexed dynamically.
/// `DSTYLE_ATTN_ROLLED=small` rolls head dims below [`SMALL_HEAD_DIM`] as well
/// ([`rolled_policy`]).
///
/// The trade, measured on lavapipe (2 cores, nothing else running; fwd + bwd of 4 views ×
/// 2 heads × 1024 tokens, `bench/examples/attention_cold.rs`, Mesa's cache off):
///
/// | head dim | keys   | cold JIT unrolled → rolled | warm unrolled → rolled |
/// |----------|--------|----------------------------|------------------------|
/// | 16       | plain  | 11 s → 3 s                 | 0.47 s → 2.0 s         |
/// | 32       | plain  | 35 s → 4 s                 | 1.0 s → 3.5 s          |
/// | 16       | guided | 62 s → 12 s                | 2.5 s → 8.6 s          |
/// | 32       | guided | 178 s → 18 s               | 4.7 s → 15.4 s         |
/// | 80 (fwd) | plain  | 35 s → 2.7 s               | 0.53 s → 2.5 s         |
/// | 160 (fwd)| plain  | 69 s → 8 s                 | 2.5 s → 8.2 s          |
///
/// SD1.5's head dims are 40, 80 and 160: 40 and 80 run at its large token counts (4096 and
/// 1024 at a 64² latent) and keep the unrolled kernels; 160 only at 16² and 8² tokens,
/// under 2% of the UNet's attention FLOPs, so it takes the cold-start gain (its unrolled
/// forward + backward took ~540 s of cold JIT). Head dims under 40 are the small demo and
/// test models': rolled, one iteration of the demo model at 128², N = 4 (`dstyle-vk bench
/// --what iteration --size 128 --views 4 --model demo --tier portable`) spent 5.5 s
/// instead of 3.8 s in the UNet (17.5 s vs 17.0 s per iteration), while its cold start
/// saved about 250 s of attention JIT; so the default keeps them unrolled (the warm path
/// is what a long run pays) and the test suite (`scripts/test.sh`), which only ever runs
/// cold, rolls them.
pub const UNROLLED_MAX_HEAD_DIM: usize = 128;

/// Head dims below this are rolled too under `DSTYLE_ATTN_ROLLED=small`.
pub const SMALL_HEAD_DIM: usize = 33;

/// Whether the portable kernels at `head_dim` run the `rolled` variants: above
/// [`UNROLLED_MAX_HEAD_DIM`] always; below [`SMALL_HEAD_DIM`] where `DSTYLE_ATTN_ROLLED`
/// is `small` (read once per process).
pub fn rolled_policy(head_dim: usize) -> bool {
    static SMALL: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let small = *SMALL.get_or_init(|| std::env::var("DSTYLE_ATTN_ROLLED").is_ok_and(|v| v.trim() == "small"));
    head_dim > UNROLLED_MAX_HEAD_DIM || (small && head_dim < SMALL_HEAD_DIM)
}

/// The portable kernel variant for a key-side variant (`""`, `"f16"`, `"guided"`,
/// `"guided_f16"`) at a head dim: the rolled one where [`rolled_policy`] says so.
pub fn portable_variant(variant: &'static str, head_dim: usize) -> &'static str {
    if !rolled_policy(head_dim) {
        return variant;
    }
    match variant {
        "" => "rolled",
        "f16" => "rolled_f16",
        "guided" => "rolled_guided",
        "guided_f16" => "rolled_guided_f16",
        "pairs" => "rolled_pairs",
        other => other, // no rolled form: the kernel's own variant
    }
}

/// Shape and options of one multi-head attention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attention {
    /// Batch size (views, for guided keys).
    pub batch: usize,
    /// Heads.
    pub heads: usize,
    /// Query tokens.
    pub nq: usize,
    /// Key / value tokens each query sees (batch·nq for guided keys).
    pub nk: usize,
    /// Head dimension.
    pub head_dim: usize,
    /// Causal masking (key j hidden from query i when j > i); plain keys only.
    pub causal: bool,
    /// Logit scale (default 1/√head_dim).
    pub scale: f32,
}

/// How the attention kernels run on a device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttentionPath {
    /// Subgroup size: queries per subgroup and keys per tile.
    pub sg: u32,
    /// Independent subgroups per workgroup.
    pub nsub: u32,
    /// Forward: queries per lane at head_dim ≤ 64 (each K/V broadcast feeds this many
    /// FMAs; halved at head_dim ≤ 128 and 1 above, to bound registers and JIT time).
    pub tq: u32,
    /// The CPU forms where they apply: the plain `pairs` kernels (K, V, and in the
    /// backward Q, dO, by address as 64-bit pairs) and guided keys materialised
    /// (`guided::Sampled`), see [`crate::pair_loads`]. `for_device` sets it; tests clear
    /// it to run the other kernels on the same device.
    pub pairs: bool,
}

impl AttentionPath {
    /// The portable path for this device: one subgroup-wide tile, 4 subgroups per
    /// workgroup (on llvmpipe each subgroup is one 8-wide SIMD register; on 32-wide GPUs
    /// this gives 128-invocation workgroups).
    pub fn for_device(device: &Device) -> AttentionPath {
        let sg = device.info().subgroup_size.clamp(4, 64);
        let nsub = (128 / sg).clamp(1, 8).min(device.info().max_workgroup_invocations / sg).max(1);
        // Measured on llvmpipe (1×8×1024×1024×40 forward): 4 queries per lane is 4× faster
        // than 1. 32-wide GPUs keep 1 (register pressure) until a dedicated variant exists.
        let tq = if sg <= 16 { 4 } else { 1 };
        AttentionPath { sg, nsub, tq, pairs: true }
    }

    /// Queries per lane of the forward for a head dimension.
    pub fn tq_for(&self, head_dim: usize) -> u32 {
        match head_dim {
            0..=64 => self.tq,
            65..=128 => self.tq.div_ceil(2),
            _ => 1,
        }
        .max(1)
    }
}

/// Where the keys and values of an attention come from.
#[derive(Debug, Clone, Copy)]
pub enum Keys<'a> {
    /// K and V rows as they are, with an optional additive f32 bias / mask of shape
    /// `(batch, keys)` or `(1, keys)`.
    Plain {
        /// The bias (≤ −1e30 masks a key), or none.
        bias: Option<&'a Tensor>,
    },
    /// Geometry-guided: every view's K/V bilinearly sampled at per-token grids, keys
    /// masked where invisible (module doc).
    Guided {
        /// f32 `[N, N, res, res, 2]` sampling positions.
        grid: &'a Tensor,
        /// f32 `[N, N, res, res]` visibility (> 0.5 visible).
        visible: &'a Tensor,
    },
}

/// The tensors of one attention call; the forward writes `o` and `lse`, the backward
/// reads them.
#[derive(Debug, Clone, Copy)]
pub struct AttentionIo<'a> {
    /// Queries.
    pub q: &'a Tensor,
    /// Keys.
    pub k: &'a Tensor,
    /// Values.
    pub v: &'a Tensor,
    /// Where the keys come from (and their bias or geometry).
    pub keys: Keys<'a>,
    /// Output O.
    pub o: &'a Tensor,
    /// Row logsumexp, f32 `(batch, heads, queries)`.
    pub lse: &'a Tensor,
}

/// The input/output tensors of a backward pass.
#[derive(Debug, Clone, Copy)]
pub struct AttentionGrads<'a> {
    /// Gradient of the loss with respect to O (input).
    pub dout: &'a Tensor,
    /// Scratch for D = rowsum(dO ∘ O): f32 `(batch, heads, queries)`.
    pub delta: &'a Tensor,
    /// Output dQ.
    pub dq: &'a Tensor,
    /// Output dK.
    pub dk: &'a Tensor,
    /// Output dV.
    pub dv: &'a Tensor,
}

/// The push-constant header every attention kernel shares (`ATTN_PUSH_HEADER` in
/// `glsl/include/attention_kv.glsl`); each key side appends its own tail.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct AttnPushHeader {
    heads: u32,
    nq: u32,
    nk: u32,
    scale: f32,
    causal: u32,
}

/// Push constants with plain keys.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PlainPush {
    header: AttnPushHeader,
    bias_batch_stride: u32,
    has_bias: u32,
}

/// The tail the tile kernels append to either key side's push block (`ATTN_PUSH_TAIL` in
/// `glsl/include/attention_tile.glsl`): head dim and accumulator columns per workgroup.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct TileTail {
    head_dim: u32,
    dch: u32,
}

/// Plain keys' push block followed by the tile tail.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PlainTilePush {
    base: PlainPush,
    tail: TileTail,
}

/// Plain keys' push block behind the addresses of K, V, Q and dO (the `pairs` variants;
/// filled in by the graph, 8 bytes each; u32 words so that the struct has the shader
/// block's size, which has no padding after its last u32).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PairsPush {
    addr: [u32; 8],
    base: PlainPush,
}

/// Guided keys' push block followed by the tile tail.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GuidedTilePush {
    base: guided::GuidedPush,
    tail: TileTail,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct DeltaPush {
    rows: u32,
    head_dim: u32,
}

/// What the checks resolved about the key side of a call: the shader variant, the push
/// tail and the key-side bindings.
enum Side<'a> {
    Plain { variant: &'static str, bias: Option<&'a Tensor>, stride: u32 },
    Guided(guided::Geometry<'a>),
}

pub(crate) fn terr(t: &Tensor, reason: String) -> EngineError {
    EngineError::Tensor { tensor: t.name().into(), reason }
}

/// Fails unless `t` has dtype `dtype` and shape `want`.
pub(crate) fn expect(t: &Tensor, what: &str, want: &[usize], dtype: DType) -> Result<()> {
    if t.dtype() != dtype {
        return Err(terr(t, format!("attention {what} must be {dtype:?}, it is {:?}", t.dtype())));
    }
    if t.shape() != want {
        return Err(terr(t, format!("attention {what} must have shape {want:?}, it has {:?}", t.shape())));
    }
    Ok(())
}

impl Attention {
    /// Non-causal attention with plain keys and scale 1/√head_dim.
    pub fn new(batch: usize, heads: usize, nq: usize, nk: usize, head_dim: usize) -> Attention {
        Attention { batch, heads, nq, nk, head_dim, causal: false, scale: 1.0 / (head_dim as f32).sqrt() }
    }

    /// Geometry-guided attention of N views of res×res tokens: batch N, nq = res²,
    /// nk = N·res² keys per view, scale 1/√head_dim.
    pub fn guided(views: usize, heads: usize, res: usize, head_dim: usize) -> Attention {
        Attention::new(views, heads, res * res, views * res * res, head_dim)
    }

    /// The same attention with causal masking on or off.
    pub fn causal(mut self, causal: bool) -> Attention {
        self.causal = causal;
        self
    }

    /// Forward floating-point operations (QKᵀ and PV over every key, masked or not; the
    /// causal saving and the guided bilinear sampling not counted).
    pub fn flops_forward(&self) -> f64 {
        4.0 * (self.batch * self.heads) as f64 * self.nq as f64 * self.nk as f64 * self.head_dim as f64
    }

    /// Backward floating-point operations as counted by FlashAttention-2 (2.5× the
    /// forward: recomputed QKᵀ, dP, dV, dQ, dK).
    pub fn flops_backward(&self) -> f64 {
        2.5 * self.flops_forward()
    }

    /// Shape of Q, O, dQ and dO.
    pub fn qshape(&self) -> [usize; 4] {
        [self.batch, self.heads, self.nq, self.head_dim]
    }

    /// Shape of K, V, dK and dV for these keys (guided: every view's own tokens).
    pub fn kshape(&self, keys: &Keys<'_>) -> [usize; 4] {
        match keys {
            Keys::Plain { .. } => [self.batch, self.heads, self.nk, self.head_dim],
            Keys::Guided { .. } => self.qshape(),
        }
    }

    /// Shape of the LSE and delta tensors.
    pub fn row_shape(&self) -> [usize; 3] {
        [self.batch, self.heads, self.nq]
    }

    /// The one limits check of forward and backward: sizes, dtypes and shapes of `io`,
    /// and what the key side resolves to.
    fn check<'a>(&self, dev: &Device, io: &AttentionIo<'a>) -> Result<Side<'a>> {
        let q = io.q;
        if self.head_dim == 0 || self.head_dim > MAX_HEAD_DIM {
            return Err(terr(q, format!("head_dim {} outside 1..={MAX_HEAD_DIM}", self.head_dim)));
        }
        if self.batch * self.heads > dev.info().max_workgroup_count[1] as usize {
            return Err(terr(q, format!("batch·heads = {} exceeds the device's y workgroup limit", self.batch * self.heads)));
        }
        let side = match io.keys {
            Keys::Plain { bias } => {
                same_dtype(&[q, io.k, io.v])?;
                let stride = match bias {
                    None => 0,
                    Some(b) if b.dtype() != DType::F32 => {
                        return Err(terr(b, format!("attention bias must be f32, it is {:?}", b.dtype())))
                    }
                    Some(b) if b.shape() == [self.batch, self.nk] => self.nk as u32,
                    Some(b) if b.shape() == [1, self.nk] => 0,
                    Some(b) => {
                        let (full, row) = ([self.batch, self.nk], [1, self.nk]);
                        return Err(terr(b, format!("attention bias must have shape {full:?} or {row:?}, it has {:?}", b.shape())));
                    }
                };
                Side::Plain { variant: variant_for(dev, q)?, bias, stride }
            }
            Keys::Guided { grid, visible } => Side::Guided(guided::Geometry::check(dev, self, io, grid, visible)?),
        };
        let dt = q.dtype();
        let ks = self.kshape(&io.keys);
        expect(q, "Q", &self.qshape(), dt)?;
        expect(io.k, "K", &ks, dt)?;
        expect(io.v, "V", &ks, dt)?;
        expect(io.o, "O", &self.qshape(), dt)?;
        expect(io.lse, "LSE", &self.row_shape(), DType::F32)?;
        Ok(side)
    }

    fn header(&self) -> AttnPushHeader {
        AttnPushHeader {
            heads: self.heads as u32,
            nq: self.nq as u32,
            nk: self.nk as u32,
            scale: self.scale,
            causal: u32::from(self.causal),
        }
    }

    /// Loads kernel `name` for this key side with TQ queries per lane (`None`: a kernel
    /// without a TQ constant).
    fn kernel(&self, dev: &Device, name: &str, side: &Side<'_>, path: AttentionPath, tq: Option<u32>, pairs: bool) -> Result<Arc<Kernel>> {
        let mut spec = vec![
            ("SG", Spec::U32(path.sg)),
            ("NSUB", Spec::U32(path.nsub)),
            ("HEAD_DIM", Spec::U32(self.head_dim as u32)),
            ("local_size_x", Spec::U32(path.sg * path.nsub)),
        ];
        if let Some(tq) = tq {
            spec.push(("TQ", Spec::U32(tq)));
        }
        let variant = match side {
            _ if pairs => "pairs",
            Side::Plain { variant, .. } => variant,
            Side::Guided(geo) => guided::variant(geo.f16),
        };
        dev.kernel_with(name, portable_variant(variant, self.head_dim), &spec, Some(path.sg))
    }

    /// Whether the portable kernels of this call run the `pairs` variants (plain keys, an
    /// even head dim, and [`crate::pair_loads`] for Q, K, V and, in the backward, dO).
    fn pairs(&self, dev: &Device, path: AttentionPath, io: &AttentionIo<'_>, side: &Side<'_>, dout: Option<&Tensor>) -> bool {
        path.pairs && matches!(side, Side::Plain { .. }) && self.pair_operands(dev, io, dout)
    }

    /// The operand conditions of [`Attention::pairs`]: an even head dim and
    /// [`crate::pair_loads`] for Q, K, V and dO.
    fn pair_operands(&self, dev: &Device, io: &AttentionIo<'_>, dout: Option<&Tensor>) -> bool {
        let addressed = GemmLoads::for_dtype(dev, io.q.dtype()) == GemmLoads::Address;
        let mut ranges = vec![io.q.range(), io.k.range(), io.v.range()];
        ranges.extend(dout.map(|t| t.range()));
        self.head_dim % 2 == 0 && crate::pair_loads(addressed, io.q.dtype(), ranges.iter())
    }

    /// Whether a guided call on the portable tier runs materialised ([`guided::Sampled`]):
    /// where the plain pair kernels apply to it and K' fits a binding.
    fn materialised(&self, dev: &Device, path: AttentionPath, io: &AttentionIo<'_>, side: &Side<'_>, dout: Option<&Tensor>) -> bool {
        path.pairs && matches!(side, Side::Guided(geo) if geo.fits(dev, self)) && self.pair_operands(dev, io, dout)
    }

    /// The one dispatch path of the fwd/dq/dkdv kernels: the kernel's own bindings plus
    /// K, V and the key side's, with the header + key-side push constants. `pairs`: a
    /// `pairs` kernel, which reads K, V, Q and this tensor (dO; the forward passes Q) by
    /// address.
    fn dispatch(
        &self,
        g: &mut Graph,
        node: &str,
        kernel: &Arc<Kernel>,
        groups: [u32; 3],
        io: &AttentionIo<'_>,
        side: &Side<'_>,
        mut bindings: Vec<(&'static str, Bound)>,
        tail: Option<TileTail>,
        pairs: Option<&Tensor>,
    ) -> Result<()> {
        if pairs.is_none() {
            bindings.push(("k", io.k.read()));
            bindings.push(("v", io.v.read()));
        }
        match side {
            Side::Plain { bias, stride, .. } => {
                // Without a bias tensor the binding is never read; K stands in for it.
                bindings.push(("bias", bias.unwrap_or(io.k).read()));
                let push = PlainPush { header: self.header(), bias_batch_stride: *stride, has_bias: u32::from(bias.is_some()) };
                if let Some(g2) = pairs {
                    let addr = [(0, io.k.read()), (8, io.v.read()), (16, io.q.read()), (24, g2.read())];
                    return g.dispatch_addressed(node, kernel, groups, &PairsPush { addr: [0; 8], base: push }, &bindings, &addr);
                }
                match tail {
                    None => g.dispatch(node, kernel, groups, &push, &bindings),
                    Some(tail) => g.dispatch(node, kernel, groups, &PlainTilePush { base: push, tail }, &bindings),
                }
            }
            Side::Guided(geo) => {
                bindings.extend(geo.bindings());
                let push = geo.push(self.header());
                match tail {
                    None => g.dispatch(node, kernel, groups, &push, &bindings),
                    Some(tail) => g.dispatch(node, kernel, groups, &GuidedTilePush { base: push, tail }, &bindings),
                }
            }
        }
    }

    /// Adds the forward: `o = softmax(scale·q k'ᵀ + bias) v'` and the row logsumexp `lse`,
    /// in the device's kernel tier ([`Device::kernel_tier`]).
    pub fn forward(&self, g: &mut Graph, name: &str, io: &AttentionIo<'_>) -> Result<()> {
        let tier = g.device().kernel_tier();
        self.forward_tier(g, name, io, tier)
    }

    /// [`Attention::forward`] in an explicit kernel tier (tests, benchmarks, selfcheck).
    pub fn forward_tier(&self, g: &mut Graph, name: &str, io: &AttentionIo<'_>, tier: KernelTier) -> Result<()> {
        if tier == KernelTier::Portable {
            let path = AttentionPath::for_device(g.device());
            return self.forward_with(g, name, io, path);
        }
        let dev = g.device().clone();
        let side = self.check(&dev, io)?;
        if self.batch * self.heads * self.nq == 0 {
            return Ok(());
        }
        let (kern, chunks, tail) = self.tile_kernel(&dev, io, &side, tier, tiles::Pass::Forward)?;
        let groups = [self.nq.div_ceil(tiles::AT as usize) as u32, (self.batch * self.heads) as u32, chunks];
        self.dispatch(
            g,
            name,
            &kern,
            groups,
            io,
            &side,
            vec![("q", io.q.read()), ("o", io.o.write()), ("lse", io.lse.write())],
            Some(tail),
            None,
        )
    }

    /// A tile kernel of `pass` for this call in `tier`, its workgroups along z and its push
    /// tail.
    fn tile_kernel(
        &self,
        dev: &Device,
        io: &AttentionIo<'_>,
        side: &Side<'_>,
        tier: KernelTier,
        pass: tiles::Pass,
    ) -> Result<(Arc<Kernel>, u32, TileTail)> {
        let guided = matches!(side, Side::Guided(_));
        let f16 = variant_for(dev, io.q)? == "f16";
        let plan = tiles::plan(dev, self, guided, f16, tier, pass)?;
        let kernel = dev.kernel_with(pass.shader(), plan.variant, &plan.spec, plan.subgroup)?;
        Ok((kernel, plan.chunks, TileTail { head_dim: self.head_dim as u32, dch: plan.dch }))
    }

    /// [`Attention::forward`] with an explicit path (benchmarks and variant tests).
    pub fn forward_with(&self, g: &mut Graph, name: &str, io: &AttentionIo<'_>, path: AttentionPath) -> Result<()> {
        let dev = g.device().clone();
        let side = self.check(&dev, io)?;
        if self.batch * self.heads * self.nq == 0 {
            return Ok(());
        }
        if let (true, Side::Guided(geo)) = (self.materialised(&dev, path, io, &side, None), &side) {
            let keys = geo.sample(g, self, self.header(), name, io)?;
            let plain = AttentionIo { k: &keys.k, v: &keys.v, keys: Keys::Plain { bias: Some(&keys.bias) }, ..*io };
            return self.forward_with(g, name, &plain, path);
        }
        let tq = path.tq_for(self.head_dim);
        let pairs = self.pairs(&dev, path, io, &side, None);
        let kern = self.kernel(&dev, "nn/attention_fwd", &side, path, Some(tq), pairs)?;
        let groups = [self.nq.div_ceil((path.sg * path.nsub * tq) as usize) as u32, (self.batch * self.heads) as u32, 1];
        let mut own = vec![("o", io.o.write()), ("lse", io.lse.write())];
        if !pairs {
            // The pair kernel reads Q by address.
            own.push(("q", io.q.read()));
        }
        self.dispatch(g, name, &kern, groups, io, &side, own, None, pairs.then_some(io.q))
    }

    /// Adds the backward: given the forward's `o`, `lse` and `grads.dout`, writes dQ, dK and
    /// dV. Nodes `{name}.delta`, `{name}.dq`, `{name}.dkdv`; guided keys add
    /// `{name}.dk.zero`, `{name}.dv.zero` (accumulators) and `{name}.dk.convert`,
    /// `{name}.dv.convert`.
    pub fn backward(&self, g: &mut Graph, name: &str, io: &AttentionIo<'_>, grads: AttentionGrads<'_>) -> Result<()> {
        let tier = g.device().kernel_tier();
        self.backward_tier(g, name, io, grads, tier)
    }

    /// [`Attention::backward`] in an explicit kernel tier.
    pub fn backward_tier(
        &self,
        g: &mut Graph,
        name: &str,
        io: &AttentionIo<'_>,
        grads: AttentionGrads<'_>,
        tier: KernelTier,
    ) -> Result<()> {
        let path = AttentionPath::for_device(g.device());
        self.backward_exec(g, name, io, grads, path, tier)
    }

    /// [`Attention::backward`] with an explicit path.
    pub fn backward_with(
        &self,
        g: &mut Graph,
        name: &str,
        io: &AttentionIo<'_>,
        grads: AttentionGrads<'_>,
        path: AttentionPath,
    ) -> Result<()> {
        self.backward_exec(g, name, io, grads, path, KernelTier::Portable)
    }

    /// The backward in `tier` (the portable one with `path`).
    fn backward_exec(
        &self,
        g: &mut Graph,
        name: &str,
        io: &AttentionIo<'_>,
        grads: AttentionGrads<'_>,
        path: AttentionPath,
        tier: KernelTier,
    ) -> Result<()> {
        let dev = g.device().clone();
        let side = self.check(&dev, io)?;
        let dt = io.q.dtype();
        let ks = self.kshape(&io.keys);
        expect(grads.dout, "dO", &self.qshape(), dt)?;
        expect(grads.dq, "dQ", &self.qshape(), dt)?;
        expect(grads.dk, "dK", &ks, dt)?;
        expect(grads.dv, "dV", &ks, dt)?;
        expect(grads.delta, "delta", &self.row_shape(), DType::F32)?;
        if let Side::Guided(geo) = &side {
            geo.check_backward(&dev, &grads)?;
            if tier == KernelTier::Portable && self.materialised(&dev, path, io, &side, Some(grads.dout)) {
                // The forward's sampling again (transient, cheap), the plain backward into
                // dK', dV', and their scatter.
                let keys = geo.sample(g, self, self.header(), name, io)?;
                let plain = AttentionIo { k: &keys.k, v: &keys.v, keys: Keys::Plain { bias: Some(&keys.bias) }, ..*io };
                let t = |w: &str| Tensor::transient(&dev, &format!("{name}.keys.{w}"), keys.k.shape(), DType::F32);
                let (dks, dvs) = (t("dk"), t("dv"));
                self.backward_exec(g, name, &plain, AttentionGrads { dk: &dks, dv: &dvs, ..grads }, path, tier)?;
                let acc = geo.accumulators(g, &dev, name, grads.dk)?;
                geo.scatter(g, self, self.header(), name, [&dks, &dvs], &acc)?;
                return guided::convert(g, &dev, name, &acc, grads.dk, grads.dv);
            }
        }
        let bh = (self.batch * self.heads) as u32;
        let lanes = (path.sg * path.nsub) as usize;
        let rows = self.batch * self.heads * self.nq;
        let pairs = tier == KernelTier::Portable && self.pairs(&dev, path, io, &side, Some(grads.dout));
        if rows > 0 {
            let variant = variant_for(&dev, io.q)?;
            let kd = dev.kernel("nn/attention_bwd_delta", variant, &[])?;
            g.dispatch(
                &format!("{name}.delta"),
                &kd,
                groups_1d(rows.div_ceil(64) as u64),
                &DeltaPush { rows: rows as u32, head_dim: self.head_dim as u32 },
                &[("o", io.o.read()), ("dout", grads.dout.read()), ("delta", grads.delta.write())],
            )?;
            // Guided keys: dQ with TQ queries per lane like the forward, so that every
            // sampled K/V element (a 4-tap gather) feeds TQ queries (on llvmpipe TQ = 1 made
            // their dQ 3× the forward); the pair kernels too (CPU devices, where every load
            // costs a gather). Other plain keys keep one query per lane.
            let tq = match side {
                Side::Plain { .. } if !pairs => 1,
                _ => path.tq_for(self.head_dim),
            };
            let (kq, groups, tail) = if tier == KernelTier::Portable {
                let kq = self.kernel(&dev, "nn/attention_bwd_dq", &side, path, Some(tq), pairs)?;
                (kq, [self.nq.div_ceil(lanes * tq as usize) as u32, bh, 1], None)
            } else {
                let (kq, chunks, tail) = self.tile_kernel(&dev, io, &side, tier, tiles::Pass::Dq)?;
                (kq, [self.nq.div_ceil(tiles::AT as usize) as u32, bh, chunks], Some(tail))
            };
            let mut own = vec![("lse", io.lse.read()), ("delta", grads.delta.read()), ("dq", grads.dq.write())];
            if !pairs {
                // The pair kernel reads Q and dO by address.
                own.extend([("q", io.q.read()), ("dout", grads.dout.read())]);
            }
            self.dispatch(g, &format!("{name}.dq"), &kq, groups, io, &side, own, tail, pairs.then_some(grads.dout))?;
        }
        if self.nq == 0 || self.nk == 0 {
            // No query sees any key: the key gradients are zero.
            if !grads.dk.is_empty() {
                crate::core::fill(g, &format!("{name}.dk.zero"), grads.dk, 0.0)?;
                crate::core::fill(g, &format!("{name}.dv.zero"), grads.dv, 0.0)?;
            }
            return Ok(());
        }
        if bh == 0 {
            return Ok(());
        }
        let (kk, groups, tail) = if tier == KernelTier::Portable {
            (self.kernel(&dev, "nn/attention_bwd_dkdv", &side, path, None, pairs)?, [self.nk.div_ceil(lanes) as u32, bh, 1], None)
        } else {
            let (kk, chunks, tail) = self.tile_kernel(&dev, io, &side, tier, tiles::Pass::Dkdv)?;
            (kk, [self.nk.div_ceil(tiles::AT as usize) as u32, bh, chunks], Some(tail))
        };
        let mut own = vec![("lse", io.lse.read()), ("delta", grads.delta.read())];
        if !pairs {
            // The pair kernel reads Q and dO by address.
            own.extend([("q", io.q.read()), ("dout", grads.dout.read())]);
        }
        match &side {
            Side::Plain { .. } => {
                let mut own = own;
                own.push(("dk", grads.dk.write()));
                own.push(("dv", grads.dv.write()));
                self.dispatch(g, &format!("{name}.dkdv"), &kk, groups, io, &side, own, tail, pairs.then_some(grads.dout))
            }
            Side::Guided(geo) => {
                let acc = geo.accumulators(g, &dev, name, grads.dk)?;
                let mut own = own;
                own.push(("dk_fixed", acc[0].write()));
                own.push(("dv_fixed", acc[1].write()));
                self.dispatch(g, &format!("{name}.dkdv"), &kk, groups, io, &side, own, tail, None)?;
                guided::convert(g, &dev, name, &acc, grads.dk, grads.dv)
            }
        }
    }
}
