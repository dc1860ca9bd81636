//! Batched strided GEMM (`glsl/core/gemm.comp`) with transposes, f32 or f16 storage
//! (f32 accumulation), in every kernel tier ([`KernelTier`]): `portable` (subgroup
//! register tiles, [`GemmPath`]), `tiled` (shared-memory tiles, [`TileCfg`]) and
//! `coopmat` (cooperative matrices, emulated where the device has none).
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{DType, Device, EngineError, Graph, KernelTier, Result, Spec, Tensor};

/// `C[b] = alpha · op(A[b]) · op(B[b]) + beta · C[b]` for `b < batch`, row-major.
#[derive(Debug, Clone, Copy)]
pub struct Gemm {
    /// Rows of op(A) and C.
    pub m: usize,
    /// Columns of op(B) and C.
    pub n: usize,
    /// Columns of op(A), rows of op(B).
    pub k: usize,
    /// Number of matrices.
    pub batch: usize,
    /// A is stored K × M.
    pub trans_a: bool,
    /// B is stored N × K.
    pub trans_b: bool,
    /// Leading dimension (row stride) of A as stored.
    pub lda: usize,
    /// Leading dimension of B as stored.
    pub ldb: usize,
    /// Leading dimension of C.
    pub ldc: usize,
    /// Elements between consecutive A matrices (0 broadcasts one A).
    pub stride_a: usize,
    /// Elements between consecutive B matrices (0 broadcasts one B).
    pub stride_b: usize,
    /// Elements between consecutive C matrices.
    pub stride_c: usize,
    /// Scale of the product.
    pub alpha: f32,
    /// Scale of the previous C (0: C is not read).
    pub beta: f32,
}

impl Gemm {
    /// A dense, non-transposed, single-matrix GEMM `C = A B`.
    pub fn new(m: usize, n: usize, k: usize) -> Gemm {
        Gemm {
            m,
            n,
            k,
            batch: 1,
            trans_a: false,
            trans_b: false,
            lda: k,
            ldb: n,
            ldc: n,
            stride_a: m * k,
            stride_b: k * n,
            stride_c: m * n,
            alpha: 1.0,
            beta: 0.0,
        }
    }
    /// Sets the transposes and the matching dense leading dimensions and strides.
    pub fn transposed(mut self, trans_a: bool, trans_b: bool) -> Gemm {
        self.trans_a = trans_a;
        self.trans_b = trans_b;
        self.lda = if trans_a { self.m } else { self.k };
        self.ldb = if trans_b { self.k } else { self.n };
        self
    }
    /// Sets a dense batch.
    pub fn batched(mut self, batch: usize) -> Gemm {
        self.batch = batch;
        self
    }
    /// Floating-point operations (2·M·N·K·batch).
    pub fn flops(&self) -> f64 {
        2.0 * self.m as f64 * self.n as f64 * self.k as f64 * self.batch as f64
    }
    fn check(&self, t: &Tensor, rows: usize, cols: usize, ld: usize, stride: usize, what: &str) -> Result<()> {
        if rows == 0 || cols == 0 || self.batch == 0 {
            return Ok(());
        }
        if ld < cols {
            return Err(EngineError::Tensor {
                tensor: t.name().into(),
                reason: format!("{what}: leading dimension {ld} < {cols} columns"),
            });
        }
        let need = (self.batch - 1) * stride + (rows - 1) * ld + cols;
        if need > t.len() {
            return Err(EngineError::Tensor {
                tensor: t.name().into(),
                reason: format!("{what} of {self:?} needs {need} elements, the tensor has {}", t.len()),
            });
        }
        Ok(())
    }
}

/// How the GEMM runs on a device. Chosen from the device's subgroup size; faster paths
/// for real GPUs are added as further variants here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GemmPath {
    /// Subgroup size (rows shared per broadcast step).
    pub sg: u32,
    /// Subgroups per workgroup.
    pub nsub: u32,
    /// Columns per lane.
    pub tn: u32,
    /// How A and B are read.
    pub loads: GemmLoads,
}

impl GemmLoads {
    /// The default for a device: [`GemmLoads::Address`] on CPU devices (lavapipe) whose
    /// buffers have device addresses, [`GemmLoads::Bound`] elsewhere.
    /// `DSTYLE_GEMM_LOADS=bound|addr|elems|rows` (read once) overrides it; all but `bound` only
    /// where buffers have device addresses.
    ///
    /// Why addresses on lavapipe (Mesa 25.0, `GALLIVM_DEBUG=asm`): a storage-buffer load
    /// whose index differs across the lanes is one scalar load per lane, each behind a
    /// test of the lane's execution mask and a bound check; a pointer load is one
    /// `vpgatherqd`. Side by side on 2 cores, 1024³ f32 (`examples/gemm_tune`): 8×4
    /// tiling 2.1 GFLOPS bound, 3.4 addressed, 5.2 addressed with the k loop in unrolled
    /// blocks of block-local sums (the variant kept). The one-subgroup-per-rows tiling
    /// (`rows`) reads A with the same address in every lane, which lavapipe also
    /// gathers (its loads are scalar only for addresses it proves uniform, never inside
    /// a loop): 0.6-1.2 GFLOPS.
    pub fn for_device(device: &Device) -> GemmLoads {
        Self::for_dtype(device, DType::F32)
    }

    /// [`GemmLoads::for_device`] for operands of `dtype`: by default f16 operands keep
    /// storage-buffer loads on every device (f16 is not lavapipe's default precision, and
    /// by address is untimed for it: see the README's lavapipe note);
    /// `DSTYLE_GEMM_LOADS` still applies to both.
    pub fn for_dtype(device: &Device, dtype: DType) -> GemmLoads {
        static ENV: std::sync::OnceLock<String> = std::sync::OnceLock::new();
        let env = ENV.get_or_init(|| std::env::var("DSTYLE_GEMM_LOADS").unwrap_or_default());
        if !device.addressable_buffers() {
            return GemmLoads::Bound;
        }
        match env.as_str() {
            "bound" => GemmLoads::Bound,
            "addr" => GemmLoads::Address,
            "rows" => GemmLoads::AddressRows(8),
            "elems" => GemmLoads::AddressElems,
            _ if dtype == DType::F32 && device.info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU => GemmLoads::Address,
            _ => GemmLoads::Bound,
        }
    }
}

/// How the portable GEMM reads A and B.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GemmLoads {
    /// Storage-buffer bindings (every device).
    Bound,
    /// Buffer device addresses, with the subgroup-broadcast tiling of `Bound`
    /// (variant `bda`): vector gathers on lavapipe. Where B's layout allows (f32, ldb and
    /// the batch stride even, 8-byte aligned, N even if B is stored K × N; `DSTYLE_PAIRS`
    /// not off), B is read as aligned 64-bit pairs, 8 adjacent columns per lane (variant
    /// `bda_pairs`): a quarter of the gathers per multiply-add.
    Address,
    /// [`GemmLoads::Address`] without the pairs (variant `bda` for every layout): for
    /// tests and side-by-side timings.
    AddressElems,
    /// Buffer device addresses, one subgroup per workgroup owning this many rows, every
    /// lane reading the same A element (variant `bda_rows`).
    AddressRows(u32),
}

impl GemmPath {
    /// [`GemmPath::for_device`] with the loads for operands of `dtype`
    /// ([`GemmLoads::for_dtype`]): the path [`Gemm::record`] takes in the portable tier.
    pub fn for_dtype(device: &Device, dtype: DType) -> GemmPath {
        GemmPath { loads: GemmLoads::for_dtype(device, dtype), ..GemmPath::for_device(device) }
    }

    /// The portable register-tiled path for this device.
    pub fn for_device(device: &Device) -> GemmPath {
        let sg = device.info().subgroup_size.clamp(4, 64);
        // Keep SG*TN accumulators per lane near 32..64 and workgroups near 64..128 lanes.
        let tn = match sg {
            0..=8 => 4,
            9..=16 => 4,
            17..=32 => 2,
            _ => 1,
        };
        let nsub = (128 / sg).clamp(1, 16).min(device.info().max_workgroup_invocations / sg);
        let nsub = if sg <= 8 { 8 } else { nsub };
        GemmPath { sg, nsub, tn, loads: GemmLoads::for_device(device) }
    }
}

/// Rows of A per lane of the `bda_pairs` GEMM (`RPL`): two at subgroup size 8, so that each
/// B pair, a gather on lavapipe, feeds twice the multiply-adds (16 rows per subgroup, 128
/// accumulators, spilled). On the AMD Zen 3 VM, 1024³ f32: 5.51 → 4.21 G instructions of
/// JIT code (callgrind, 1.31× fewer), 36–37 → 40–41 GFLOPS (best runs of six pairs; the
/// VM's timings are bimodal). At subgroup 16 (512-bit llvmpipe) the tile would be 256
/// accumulators of 16 lanes: one row per lane there. The pair convolutions take as many
/// channels per lane (`Conv2d`'s `bda_pair3`).
pub(crate) fn pairs_rows_per_lane(sg: u32) -> u32 {
    if sg <= 8 {
        2
    } else {
        1
    }
}

/// Columns per lane of the `bda_pairs` GEMM (4 pairs of B per k).
const PAIRS_TN: u32 = 8;

/// Workgroup tile of the `tiled` tier (`glsl/include/tile_mma.glsl`, SIMT backend): a
/// BM × BN tile of C per workgroup, K staged through shared memory BK at a time, each
/// invocation holding a TM × TN register micro-tile.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileCfg {
    /// Tile rows (M).
    pub bm: u32,
    /// Tile columns (N).
    pub bn: u32,
    /// K slice staged per step.
    pub bk: u32,
    /// Rows per invocation.
    pub tm: u32,
    /// Columns per invocation.
    pub tn: u32,
}

impl TileCfg {
    /// 128 × 128 tiles, 8 × 8 per invocation: for GPUs with ≥ 48 KiB of shared memory,
    /// where the larger tile halves the global loads per FMA of the 64 × 64 one.
    pub const LARGE: TileCfg = TileCfg { bm: 128, bn: 128, bk: 8, tm: 8, tn: 8 };
    /// 64 × 64 tiles, 4 × 4 per invocation (fits the 16 KiB every Vulkan device has).
    pub const SMALL: TileCfg = TileCfg { bm: 64, bn: 64, bk: 16, tm: 4, tn: 4 };

    /// The tile for a device: [`TileCfg::LARGE`] on GPUs with ≥ 48 KiB of shared memory,
    /// else [`TileCfg::SMALL`]. Both are 256 invocations (8 subgroups of 32, 4 of 64).
    pub fn for_device(device: &Device) -> TileCfg {
        let info = device.info();
        let gpu = info.device_type != dstyle_engine::vk::PhysicalDeviceType::CPU;
        if gpu && info.max_shared_memory >= 48 * 1024 && info.max_workgroup_invocations >= 256 {
            TileCfg::LARGE
        } else {
            TileCfg::SMALL
        }
    }
    /// Invocations per workgroup.
    pub fn threads(&self) -> u32 {
        (self.bm / self.tm.max(1)) * (self.bn / self.tn.max(1))
    }
    /// Shared memory the tile needs (f32 A and B tiles with their row padding, see
    /// tile_mma.glsl).
    pub fn shared_bytes(&self) -> u32 {
        4 * (self.bm * (self.bk + 1) + self.bk * (self.bn + 4))
    }
    /// Fails unless the tile is consistent and fits the device.
    pub(crate) fn check(&self, device: &Device) -> Result<()> {
        let info = device.info();
        let ok = self.tm > 0
            && self.tn > 0
            && self.bk > 0
            && self.bm / self.tm * self.tm == self.bm
            && self.bn / self.tn * self.tn == self.bn
            && self.threads() <= info.max_workgroup_invocations
            && self.shared_bytes() <= info.max_shared_memory;
        if ok {
            Ok(())
        } else {
            Err(EngineError::MissingFeature {
                device: info.name.clone(),
                what: format!(
                    "room for GEMM tile {self:?} ({} invocations, {} bytes of shared memory; the device has {} and {})",
                    self.threads(),
                    self.shared_bytes(),
                    info.max_workgroup_invocations,
                    info.max_shared_memory
                ),
            })
        }
    }
    pub(crate) fn spec(&self) -> [(&'static str, Spec); 6] {
        [
            ("BM", Spec::U32(self.bm)),
            ("BN", Spec::U32(self.bn)),
            ("BK", Spec::U32(self.bk)),
            ("TM", Spec::U32(self.tm)),
            ("TN", Spec::U32(self.tn)),
            ("local_size_x", Spec::U32(self.threads())),
        ]
    }
}

/// Tile of the coopmat kernels: fixed 64 × 64 (four subgroups of 32 × 32, see tile_mma.glsl).
pub(crate) const COOP_TILE: u32 = 64;

/// A tier-variant kernel of a tile_mma shader: the shader variant, the workgroup size,
/// the tile (BM, BN) and the subgroup size to require.
pub(crate) struct TilePlan {
    pub variant: &'static str,
    pub spec: Vec<(&'static str, Spec)>,
    pub tile: (u32, u32),
    pub subgroup: Option<u32>,
}

/// Picks the `tiled` or `coopmat` variant of `shader` for a tensor's dtype. The coopmat
/// tier uses the hardware backend when the device has the f16 cooperative-matrix shape
/// and the variant was compiled, else the emulation (same tiling, plain FMAs).
pub(crate) fn tile_plan(device: &Device, shader: &str, t: &Tensor, tier: KernelTier, tiled: TileCfg) -> Result<TilePlan> {
    let f16 = variant_for(device, t)? == "f16";
    match tier {
        KernelTier::Tiled => {
            tiled.check(device)?;
            Ok(TilePlan {
                variant: if f16 { "tiled_f16" } else { "tiled" },
                spec: tiled.spec().to_vec(),
                tile: (tiled.bm, tiled.bn),
                subgroup: None,
            })
        }
        KernelTier::Coopmat => {
            let native = device.coopmat_native() && dstyle_glsl_has(shader, "coopmat");
            let variant = match (native, f16) {
                (true, false) => "coopmat",
                (true, true) => "coopmat_f16",
                (false, false) => "coopmat_emu",
                (false, true) => "coopmat_emu_f16",
            };
            // Shared memory of the emulated backend (f32 A, B and C tiles; the hardware
            // one needs less): 64·24 + 16·72 + 64·68 words.
            const COOP_SHARED: u32 = 4 * (64 * 24 + 16 * 72 + 64 * 68);
            let info = device.info();
            if info.max_shared_memory < COOP_SHARED || info.max_workgroup_invocations < 4 * info.subgroup_size {
                return Err(EngineError::MissingFeature {
                    device: info.name.clone(),
                    what: format!("{COOP_SHARED} bytes of shared memory and 4 subgroups per workgroup for the coopmat tier"),
                });
            }
            // Four subgroups, each owning a 32 × 32 fragment: the subgroup size must be
            // fixed (gl_SubgroupID indexes the fragments).
            let sg = info.subgroup_size;
            Ok(TilePlan { variant, spec: vec![("local_size_x", Spec::U32(4 * sg))], tile: (COOP_TILE, COOP_TILE), subgroup: Some(sg) })
        }
        KernelTier::Portable => {
            Err(EngineError::Tensor { tensor: t.name().into(), reason: "internal: the portable tier has no tile plan".into() })
        }
    }
}

/// Whether the shader's `variant` is embedded (the hardware coopmat variants are built
/// only by a compiler that knows GL_KHR_cooperative_matrix).
fn dstyle_glsl_has(shader: &str, variant: &str) -> bool {
    dstyle_engine::shaders::find(shader, variant).is_some()
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GemmPush {
    m: u32,
    n: u32,
    k: u32,
    lda: u32,
    ldb: u32,
    ldc: u32,
    stride_a: u32,
    stride_b: u32,
    stride_c: u32,
    alpha: f32,
    beta: f32,
}

/// [`GemmPush`] with the addresses of A and B first (variants `bda*`).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GemmAddrPush {
    addr_a: u64,
    addr_b: u64,
    base: GemmPush,
    // The transposes (push constants in these variants, specialisation constants in the
    // others: one by-address pipeline serves every layout).
    trans_a: u32,
    trans_b: u32,
    /// A bias per column of C, by address (`addr_bias`), added after the product.
    has_bias: u32,
    addr_bias: u64,
    /// An addend laid out as C, by address (`addr_res`), added last.
    has_res: u32,
    pad_res: u32,
    addr_res: u64,
}

impl Gemm {
    /// Adds the GEMM to the graph in the device's kernel tier ([`Device::kernel_tier`]).
    pub fn record(&self, g: &mut Graph, name: &str, a: &Tensor, b: &Tensor, c: &Tensor) -> Result<()> {
        let tier = g.device().kernel_tier();
        self.record_tier(g, name, a, b, c, tier)
    }

    /// [`Gemm::record`] with `C[b][m, n] += bias[n]` after the product where the kernel
    /// can add it (the portable by-address variants, CPU devices; `bias` of C's dtype with
    /// N elements); returns whether it did. When it did not, only the GEMM was recorded
    /// and the caller adds the bias.
    pub fn record_bias(&self, g: &mut Graph, name: &str, a: &Tensor, b: &Tensor, c: &Tensor, bias: &Tensor) -> Result<bool> {
        let path = GemmPath::for_dtype(g.device(), a.dtype());
        let fuse = Self::epilogue_ops(g, path) && bias.dtype() == c.dtype() && bias.len() == self.n;
        if fuse {
            self.record_path(g, name, a, b, c, path, Some(bias), None)?;
        } else {
            self.record(g, name, a, b, c)?;
        }
        Ok(fuse)
    }

    /// Whether the kernel of `path` takes operands in its epilogue (the portable
    /// by-address variants, CPU devices).
    fn epilogue_ops(g: &Graph, path: GemmPath) -> bool {
        g.device().kernel_tier() == KernelTier::Portable && path.loads != GemmLoads::Bound
    }

    /// `C = op(A) op(B) (+ bias) + addend` in one kernel where its epilogue takes the
    /// addend (the portable by-address variants, CPU devices; `addend` of C's dtype and
    /// shape, C and the addend contiguous, beta 0), with the same f32 adds in the same
    /// order as the GEMM followed by an add, so the same bits; the addend is only read.
    /// Returns false, recording nothing, where it does not apply.
    #[allow(clippy::too_many_arguments)]
    pub fn record_onto(
        &self,
        g: &mut Graph,
        name: &str,
        a: &Tensor,
        b: &Tensor,
        c: &Tensor,
        bias: Option<&Tensor>,
        addend: &Tensor,
    ) -> Result<bool> {
        let fuse = self.takes_addend(g, a, c, bias, addend);
        if fuse {
            let path = GemmPath::for_dtype(g.device(), a.dtype());
            self.record_path(g, name, a, b, c, path, bias, Some(addend))?;
        }
        Ok(fuse)
    }

    /// Whether [`Gemm::record_onto`] applies to these operands (it records nothing
    /// otherwise): a caller splitting one product into several can ask before any part.
    pub fn takes_addend(&self, g: &Graph, a: &Tensor, c: &Tensor, bias: Option<&Tensor>, addend: &Tensor) -> bool {
        let path = GemmPath::for_dtype(g.device(), a.dtype());
        let contiguous = self.ldc == self.n && (self.batch == 1 || self.stride_c == self.m * self.n);
        Self::epilogue_ops(g, path)
            && contiguous
            && self.beta == 0.0
            && addend.dtype() == c.dtype()
            && addend.len() == c.len()
            && c.len() == self.batch * self.m * self.n
            && bias.iter().all(|bb| bb.dtype() == c.dtype() && bb.len() == self.n)
    }

    /// Adds the GEMM in an explicit tier (tests, benchmarks; `tiled` with the device's
    /// [`TileCfg`]).
    pub fn record_tier(&self, g: &mut Graph, name: &str, a: &Tensor, b: &Tensor, c: &Tensor, tier: KernelTier) -> Result<()> {
        match tier {
            KernelTier::Portable => {
                let path = GemmPath::for_dtype(g.device(), a.dtype());
                self.record_with(g, name, a, b, c, path)
            }
            _ => {
                let cfg = TileCfg::for_device(g.device());
                self.record_tiles(g, name, a, b, c, tier, cfg)
            }
        }
    }

    /// Adds the GEMM in the `tiled` tier with an explicit tile, or in the `coopmat` tier
    /// (`cfg` unused there: its tile is fixed).
    #[allow(clippy::too_many_arguments)]
    pub fn record_tiles(
        &self,
        g: &mut Graph,
        name: &str,
        a: &Tensor,
        b: &Tensor,
        c: &Tensor,
        tier: KernelTier,
        cfg: TileCfg,
    ) -> Result<()> {
        self.validate(g.device(), a, b, c)?;
        let dev = g.device().clone();
        let plan = tile_plan(&dev, "core/gemm", a, tier, cfg)?;
        let mut spec = plan.spec.clone();
        spec.push(("TRANS_A", Spec::Bool(self.trans_a)));
        spec.push(("TRANS_B", Spec::Bool(self.trans_b)));
        let k = dev.kernel_with("core/gemm", plan.variant, &spec, plan.subgroup)?;
        let gx = self.n.div_ceil(plan.tile.1 as usize) as u32;
        let gy = self.m.div_ceil(plan.tile.0 as usize) as u32;
        g.dispatch(name, &k, [gx, gy, self.batch as u32], &self.push(), &[("a", a.read()), ("b", b.read()), ("c", c.write())])
    }

    fn validate(&self, dev: &Device, a: &Tensor, b: &Tensor, c: &Tensor) -> Result<()> {
        same_dtype(&[a, b, c])?;
        let (ar, ac) = if self.trans_a { (self.k, self.m) } else { (self.m, self.k) };
        let (br, bcn) = if self.trans_b { (self.n, self.k) } else { (self.k, self.n) };
        self.check(a, ar, ac, self.lda, self.stride_a, "A")?;
        self.check(b, br, bcn, self.ldb, self.stride_b, "B")?;
        self.check(c, self.m, self.n, self.ldc, self.stride_c, "C")?;
        if self.batch > dev.info().max_workgroup_count[2] as usize {
            return Err(EngineError::Tensor {
                tensor: c.name().into(),
                reason: format!("batch {} exceeds the device's z workgroup limit", self.batch),
            });
        }
        Ok(())
    }

    fn push(&self) -> GemmPush {
        GemmPush {
            m: self.m as u32,
            n: self.n as u32,
            k: self.k as u32,
            lda: self.lda as u32,
            ldb: self.ldb as u32,
            ldc: self.ldc as u32,
            stride_a: self.stride_a as u32,
            stride_b: self.stride_b as u32,
            stride_c: self.stride_c as u32,
            alpha: self.alpha,
            beta: self.beta,
        }
    }

    /// Adds the GEMM in the portable tier with an explicit register tiling (benchmarks
    /// and variant tests).
    pub fn record_with(&self, g: &mut Graph, name: &str, a: &Tensor, b: &Tensor, c: &Tensor, path: GemmPath) -> Result<()> {
        self.record_path(g, name, a, b, c, path, None, None)
    }

    #[allow(clippy::too_many_arguments)]
    fn record_path(
        &self,
        g: &mut Graph,
        name: &str,
        a: &Tensor,
        b: &Tensor,
        c: &Tensor,
        path: GemmPath,
        bias: Option<&Tensor>,
        addend: Option<&Tensor>,
    ) -> Result<()> {
        self.validate(g.device(), a, b, c)?;
        let dev = g.device().clone();
        let f16 = variant_for(&dev, a)? == "f16";
        let mut spec = vec![("SG", Spec::U32(path.sg)), ("TN", Spec::U32(path.tn))];
        if path.loads == GemmLoads::Bound {
            spec.push(("TRANS_A", Spec::Bool(self.trans_a)));
            spec.push(("TRANS_B", Spec::Bool(self.trans_b)));
        }
        let pairs = path.loads == GemmLoads::Address
            && (self.trans_b || self.n % 2 == 0)
            && self.ldb % 2 == 0
            && (self.stride_b % 2 == 0 || self.batch == 1)
            && crate::pair_loads(true, a.dtype(), [&b.read().range]);
        // A read as (k, k + 1) pairs too where it is stored M x K with even strides.
        let pair_a = pairs
            && !self.trans_a
            && self.lda % 2 == 0
            && (self.stride_a % 2 == 0 || self.batch == 1)
            && crate::pair_loads(true, a.dtype(), [&a.read().range]);
        let path = if pairs { GemmPath { tn: PAIRS_TN, ..path } } else { path };
        spec[1] = ("TN", Spec::U32(path.tn));
        let (variant, rows_per_group) = match path.loads {
            GemmLoads::Bound => (if f16 { "f16" } else { "" }, path.sg * path.nsub),
            _ if pairs => ("bda_pairs", path.sg * path.nsub * pairs_rows_per_lane(path.sg)),
            GemmLoads::Address | GemmLoads::AddressElems => (if f16 { "bda_f16" } else { "bda" }, path.sg * path.nsub),
            GemmLoads::AddressRows(rows) => (if f16 { "bda_rows_f16" } else { "bda_rows" }, rows),
        };
        match path.loads {
            GemmLoads::AddressRows(rows) => {
                spec.push(("ROWS", Spec::U32(rows)));
                spec.push(("local_size_x", Spec::U32(path.sg)));
            }
            _ if pairs => {
                spec.push(("NSUB", Spec::U32(path.nsub)));
                spec.push(("local_size_x", Spec::U32(path.sg * path.nsub)));
                spec.push(("RPL", Spec::U32(pairs_rows_per_lane(path.sg))));
                spec.push(("PAIR_A", Spec::Bool(pair_a)));
                spec.push(("PAIR_TB", Spec::Bool(self.trans_b)));
            }
            _ => {
                spec.push(("NSUB", Spec::U32(path.nsub)));
                spec.push(("local_size_x", Spec::U32(path.sg * path.nsub)));
            }
        }
        let k = dev.kernel_with("core/gemm", variant, &spec, Some(path.sg))?;
        let push = self.push();
        let gx = self.n.div_ceil((path.sg * path.tn) as usize) as u32;
        let gy = self.m.div_ceil(rows_per_group as usize) as u32;
        let groups = [gx, gy, self.batch as u32];
        match path.loads {
            GemmLoads::Bound => g.dispatch(name, &k, groups, &push, &[("a", a.read()), ("b", b.read()), ("c", c.write())]),
            _ => {
                let (trans_a, trans_b) = (u32::from(self.trans_a), u32::from(self.trans_b));
                let (has_bias, has_res) = (u32::from(bias.is_some()), u32::from(addend.is_some()));
                let push = GemmAddrPush {
                    addr_a: 0,
                    addr_b: 0,
                    base: push,
                    trans_a,
                    trans_b,
                    has_bias,
                    addr_bias: 0,
                    has_res,
                    pad_res: 0,
                    addr_res: 0,
                };
                let mut addr = vec![(0, a.read()), (8, b.read())];
                if let Some(bias) = bias {
                    addr.push((std::mem::offset_of!(GemmAddrPush, addr_bias) as u32, bias.read()));
                }
                if let Some(r) = addend {
                    addr.push((std::mem::offset_of!(GemmAddrPush, addr_res) as u32, r.read()));
                }
                g.dispatch_addressed(name, &k, groups, &push, &[("c", c.write())], &addr)
            }
        }
    }
}
