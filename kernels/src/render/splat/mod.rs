//! Differentiable Gaussian splatting (docs/method.md §2), Inria-compatible, as graph nodes.
//!
//! Per view slot: preprocess → the Gaussians sorted by depth → inclusive scan of tiles
//! touched in that order → key duplication in that order → radix sort of the keys by
//! tile alone (stable, so each tile's keys stay in depth order: the order of a sort by
//! (tile << 32 | depth bits), in 2 passes of 4 bits for up to 256 tiles instead of 10) →
//! tile ranges → rasterisation per 16×16 tile. Backward: raster backward to dL/dcolour per view, then
//! one pass to every SH coefficient summed over the views.
//!
//! Static graph: kernels read camera parameters from a camera table tensor
//! (`[cameras, 32]`, rows of [`CameraRow`]) through a per-slot view index tensor
//! (`views`, u32 `[slots]`), so a replayed graph renders whatever cameras the host (or
//! an earlier node) writes there, without re-recording. The duplicated-key buffers have a
//! capacity fixed at build time; the number each view needed is written to `needed`, and
//! [`Splat::check_overflow`] turns a shortfall into an error naming the view, instead of
//! handing back a silently incomplete image.
//!
//! All views share one render size. Per-view state is laid out `[slots, n_pad, ...]`
//! (n rounded up to 64, so every slot starts at an aligned offset) and bound per slot.
//! The SH (n·(D+1)²·12 bytes: 192 MB for 10^6 degree-3 Gaussians) may exceed
//! `maxStorageBufferRange`; the kernels that touch them run in chunks of Gaussians, each
//! binding its own range of the SH.
mod camera;

pub use camera::{CameraRow, CAMERA_STRIDE, CAM_CENTRE, CAM_FOCAL, CAM_SIZE, CAM_TAN_FOV, CAM_VIEW};

use crate::render::sort::{RadixSort, ScanPlan};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, Device, EngineError, Graph, Result, Tensor};

/// Tile edge in pixels.
pub const TILE: usize = 16;
/// Slots of `count` per view (one u32 used; padded so views stay offset-aligned).
const COUNT_PAD: usize = 64;

/// Build-time settings of a [`Splat`].
#[derive(Debug, Clone)]
pub struct SplatConfig {
    /// Render width in pixels (every view).
    pub width: u32,
    /// Render height in pixels.
    pub height: u32,
    /// View slots rendered by one replay.
    pub slots: usize,
    /// Duplicated keys per view; `None`: `max(16·n, 2^20)`, capped at what one binding
    /// holds.
    pub capacity: Option<usize>,
    /// Background colour.
    pub background: [f32; 3],
    /// Mip-Splatting opacity compensation (Inria's 2024 `antialiasing` flag).
    pub antialias: bool,
    /// Deterministic gradient accumulation (fixed point, order-independent: replays
    /// give bit-identical gradients). On by default; off selects float atomics.
    pub deterministic: bool,
    /// With `deterministic` off: the compare-and-swap float accumulation even where
    /// float atomics exist.
    pub portable_atomics: bool,
    /// Gaussians per SH binding (rounded up to a multiple of 64); `None`: as many as one
    /// binding holds. Small values exercise the chunked path in tests.
    pub sh_chunk: Option<usize>,
    /// On CPU devices, the `bcast` raster kernels (`glsl/render/splat/raster.comp`,
    /// `raster_backward.comp` `fixed_bcast`): each subgroup reads a batch's Gaussians once
    /// per chunk of its size and hands them on by broadcast (the backward's fixed-point
    /// sums bit-equal to `fixed`). On by default (not with `DSTYLE_PAIRS=off`); GPUs and
    /// float-atomic backwards keep the per-pixel loads. Tests clear it to run those on the
    /// same device.
    pub cpu_forms: bool,
    /// The SH backward of every slot in one dispatch (`sh_backward.comp`'s `all`
    /// variants: one pass over the SH gradient, the same bits) where the per-slot state
    /// fits one binding; off: one dispatch per slot. On by default; tests clear it to
    /// compare.
    pub fused_sh_backward: bool,
}

impl SplatConfig {
    /// `width`×`height`, one slot, black background.
    pub fn new(width: u32, height: u32) -> SplatConfig {
        SplatConfig {
            width,
            height,
            slots: 1,
            capacity: None,
            background: [0.0; 3],
            antialias: false,
            deterministic: true,
            portable_atomics: false,
            sh_chunk: None,
            cpu_forms: true,
            fused_sh_backward: true,
        }
    }
}

/// The scene's parameters on the device (pre-activation, as stored in the PLY).
#[derive(Debug, Clone)]
pub struct SplatScene {
    /// Means `[n, 3]`.
    pub means: Tensor,
    /// Opacity logits `[n]`.
    pub opacity: Tensor,
    /// Log scales `[n, 3]`.
    pub scales: Tensor,
    /// Quaternions w, x, y, z `[n, 4]`.
    pub rotations: Tensor,
    /// SH coefficients `[n, (D+1)², 3]` (the optimised parameter).
    pub sh: Tensor,
    /// SH degree D.
    pub degree: u32,
}

impl SplatScene {
    /// Uploads host arrays (lengths: 3n, n, 3n, 4n, n·(D+1)²·3).
    pub fn upload(
        dev: &Device,
        name: &str,
        degree: u32,
        means: &[f32],
        opacity: &[f32],
        scales: &[f32],
        rotations: &[f32],
        sh: &[f32],
    ) -> Result<SplatScene> {
        let n = opacity.len();
        let k = ((degree + 1) * (degree + 1)) as usize;
        let up = |what: &str, shape: &[usize], data: &[f32]| -> Result<Tensor> {
            let t = Tensor::new(dev, &format!("{name}.{what}"), shape, DType::F32)?;
            t.upload_f32(dev, data)?;
            Ok(t)
        };
        Ok(SplatScene {
            means: up("means", &[n, 3], means)?,
            opacity: up("opacity", &[n], opacity)?,
            scales: up("scales", &[n, 3], scales)?,
            rotations: up("rotations", &[n, 4], rotations)?,
            sh: up("sh", &[n, k, 3], sh)?,
            degree,
        })
    }
    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.opacity.len()
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.opacity.is_empty()
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PreprocessPush {
    n: u32,
    first: u32,
    coeffs: u32,
    degree: u32,
    width: u32,
    height: u32,
    tiles_x: u32,
    tiles_y: u32,
    slot: u32,
    antialias: u32,
    num_cameras: u32,
}

/// [`PreprocessPush`] after the addresses of the means, opacities, scales, rotations, the
/// SH chunk and the camera table (variant `bda`).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PreprocessBdaPush {
    addr: [u64; 6],
    base: PreprocessPush,
    pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct OrderPush {
    n: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct DuplicatePush {
    n: u32,
    capacity: u32,
    tiles_x: u32,
    tiles_y: u32,
    slot: u32,
}

/// Workgroups of the tile-ranges kernel (256 invocations each, a grid-stride loop over the
/// view's keys): enough for a GPU's cores at the key capacity, and few on CPU devices,
/// where each workgroup is a run of its subgroups whatever the key count.
fn ranges_groups(dev: &Device, capacity: usize) -> u32 {
    let most = if dev.info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU { 32 } else { 1024 };
    (capacity.div_ceil(256) as u32).clamp(1, most)
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RangesPush {
    capacity: u32,
    tiles: u32,
    slot: u32,
    /// Invocations in the grid (the kernel's grid-stride loop).
    stride: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RasterPush {
    n: u32,
    width: u32,
    height: u32,
    tiles_x: u32,
    slot: u32,
    bg: [f32; 3],
}

/// [`RasterPush`] after the addresses of the ranges, and of the slot's vals, xy,
/// conic_opacity, rgb and depth (variant `bcast`).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RasterBcastPush {
    addr: [u64; 6],
    base: RasterPush,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RasterBackwardPush {
    n: u32,
    width: u32,
    height: u32,
    tiles_x: u32,
    slot: u32,
}

/// [`RasterBackwardPush`] after the addresses of the ranges, and of the slot's vals, xy and
/// conic_opacity (variant `fixed_bcast`).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RasterBackwardBcastPush {
    addr: [u64; 4],
    base: RasterBackwardPush,
    pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ShBackwardPush {
    n: u32,
    first: u32,
    coeffs: u32,
    degree: u32,
    slot: u32,
    accumulate: u32,
    num_cameras: u32,
    /// The `all` variants: the slots, and the elements per slot of the per-slot state.
    slots: u32,
    n_pad: u32,
}

/// The renderer's device state for one scene, size and slot count.
#[derive(Debug)]
pub struct Splat {
    name: String,
    cfg: SplatConfig,
    scene: SplatScene,
    n: usize,
    n_pad: usize,
    /// Gaussians per SH binding (a multiple of 64).
    sh_chunk: usize,
    coeffs: usize,
    tiles_x: usize,
    tiles_y: usize,
    capacity: usize,
    /// Camera table `[cameras, 32]` (rows of [`CameraRow`]).
    pub cameras: Tensor,
    /// Camera index per slot, u32 `[slots]`.
    pub views: Tensor,
    xy: Tensor,
    conic: Tensor,
    rgb: Tensor,
    depth: Tensor,
    radii: Tensor,
    tiles: Tensor,
    clamped: Tensor,
    offsets: Tensor,
    /// The depth order of one view's Gaussians: sort keys (`order_lo` depth bits,
    /// `order_hi` zero), the permutation `order`, the tiles touched in that order, and the
    /// count to sort (n).
    order_lo: Tensor,
    order_hi: Tensor,
    order: Tensor,
    tiles_sorted: Tensor,
    order_count: Tensor,
    depth_sort: RadixSort,
    keys_lo: Tensor,
    keys_hi: Tensor,
    vals: Tensor,
    count: Tensor,
    /// Keys each slot needed in the last replay, u32 `[slots]`.
    pub needed: Tensor,
    ranges: Tensor,
    scan: ScanPlan,
    sort: RadixSort,
    /// Colour `[slots, 3, H, W]` (background included).
    pub image: Tensor,
    /// Final transmittance `[slots, H, W]`.
    pub final_t: Tensor,
    /// Last contributor per pixel, u32 `[slots, H, W]`.
    pub n_contrib: Tensor,
    /// Expected z-depth `[slots, H, W]`, 0 where 1 − T < 0.5 (invalid; valid depths are
    /// > 0.2, the near plane). Not NaN: fast-math shader compilers may fold NaN tests.
    pub depth_map: Tensor,
    /// dL/dcolour per slot and Gaussian (filled by the backward): `[slots, n_pad, 6]` u32
    /// fixed-point accumulators (`glsl/include/fixed_accum.glsl`) when deterministic,
    /// else `[slots, n_pad, 3]` f32.
    pub d_rgb: Tensor,
}

impl Splat {
    /// Allocates the state for `scene` rendered at `cfg`'s size into `cfg.slots` slots,
    /// from a camera table of `num_cameras` rows.
    pub fn new(dev: &Device, name: &str, scene: &SplatScene, num_cameras: usize, cfg: SplatConfig) -> Result<Splat> {
        let n = scene.len();
        let bad = |t: &Tensor, r: String| EngineError::Tensor { tensor: t.name().into(), reason: r };
        if n == 0 {
            return Err(bad(&scene.opacity, "a scene without Gaussians".into()));
        }
        if scene.degree > 3 {
            return Err(bad(&scene.sh, format!("SH degree {} > 3", scene.degree)));
        }
        let coeffs = ((scene.degree + 1) * (scene.degree + 1)) as usize;
        for (t, len) in [(&scene.means, 3 * n), (&scene.scales, 3 * n), (&scene.rotations, 4 * n), (&scene.sh, 3 * coeffs * n)] {
            if t.len() != len || t.dtype() != DType::F32 {
                return Err(bad(t, format!("must be f32 with {len} elements for {n} Gaussians of degree {}", scene.degree)));
            }
        }
        if cfg.width == 0 || cfg.height == 0 || cfg.slots == 0 || num_cameras == 0 {
            return Err(bad(
                &scene.means,
                format!("render size {}×{}, {} slots, {num_cameras} cameras: all must be positive", cfg.width, cfg.height, cfg.slots),
            ));
        }
        let (tiles_x, tiles_y) = ((cfg.width as usize).div_ceil(TILE), (cfg.height as usize).div_ceil(TILE));
        let max_keys = (dev.info().max_storage_buffer_range / 4) as usize / cfg.slots;
        let capacity = cfg.capacity.unwrap_or((16 * n).max(1 << 20)).min(max_keys).next_multiple_of(64).max(64);
        let s = cfg.slots;
        let np = n.next_multiple_of(64);
        let max_bytes = dev.info().max_storage_buffer_range as usize;
        let sh_chunk = cfg.sh_chunk.map_or(usize::MAX, |c| c.max(1).next_multiple_of(64)).min((max_bytes / (coeffs * 12)) / 64 * 64);
        if np * 16 > max_bytes {
            return Err(bad(
                &scene.means,
                format!("{n} Gaussians: per-view state of 16 bytes each exceeds one binding ({max_bytes} bytes)"),
            ));
        }
        let (w, h) = (cfg.width as usize, cfg.height as usize);
        let mk = |what: &str, shape: &[usize], dt: DType| Tensor::new(dev, &format!("{name}.{what}"), shape, dt);
        Ok(Splat {
            name: name.into(),
            n,
            n_pad: np,
            sh_chunk,
            coeffs,
            tiles_x,
            tiles_y,
            capacity,
            cameras: mk("cameras", &[num_cameras, CAMERA_STRIDE], DType::F32)?,
            views: mk("views", &[s], DType::U32)?,
            xy: mk("xy", &[s, np, 2], DType::F32)?,
            conic: mk("conic_opacity", &[s, np, 4], DType::F32)?,
            rgb: mk("rgb", &[s, np, 3], DType::F32)?,
            depth: mk("depth", &[s, np], DType::F32)?,
            radii: mk("radii", &[s, np], DType::U32)?,
            tiles: mk("tiles_touched", &[n], DType::U32)?,
            clamped: mk("clamped", &[s, np], DType::U32)?,
            offsets: mk("tile_offsets", &[n], DType::U32)?,
            order_lo: mk("order_keys_lo", &[n], DType::U32)?,
            order_hi: mk("order_keys_hi", &[n], DType::U32)?,
            order: mk("order", &[n], DType::U32)?,
            tiles_sorted: mk("tiles_sorted", &[n], DType::U32)?,
            order_count: {
                let t = mk("order_count", &[1], DType::U32)?;
                t.upload_u32(dev, &[n as u32])?;
                t
            },
            depth_sort: RadixSort::new(dev, &format!("{name}.depth_sort"), n)?,
            keys_lo: mk("keys_lo", &[s, capacity], DType::U32)?,
            keys_hi: mk("keys_hi", &[s, capacity], DType::U32)?,
            vals: mk("vals", &[s, capacity], DType::U32)?,
            count: mk("count", &[s, COUNT_PAD], DType::U32)?,
            needed: mk("needed", &[s], DType::U32)?,
            ranges: mk("ranges", &[s, tiles_x * tiles_y, 2], DType::U32)?,
            scan: ScanPlan::new(dev, &format!("{name}.scan"), n)?,
            sort: RadixSort::new(dev, &format!("{name}.sort"), capacity)?,
            image: mk("image", &[s, 3, h, w], DType::F32)?,
            final_t: mk("final_t", &[s, h, w], DType::F32)?,
            n_contrib: mk("n_contrib", &[s, h, w], DType::U32)?,
            depth_map: mk("depth_map", &[s, h, w], DType::F32)?,
            // Fixed-point accumulators (two u32 words per value) or f32.
            d_rgb: if cfg.deterministic { mk("d_rgb", &[s, np, 6], DType::U32)? } else { mk("d_rgb", &[s, np, 3], DType::F32)? },
            scene: scene.clone(),
            cfg,
        })
    }

    /// Keys per view the duplication buffers hold.
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    /// The configuration.
    pub fn config(&self) -> &SplatConfig {
        &self.cfg
    }
    /// Tiles along x and y.
    pub fn tiles(&self) -> (usize, usize) {
        (self.tiles_x, self.tiles_y)
    }

    fn slot_view(&self, t: &Tensor, slot: usize, len: usize) -> Result<Tensor> {
        t.view(&format!("{}.{slot}", t.name()), slot * len, &[len])
    }

    /// A per-view state tensor's slot (`[n_pad, c]`).
    fn state(&self, t: &Tensor, slot: usize) -> Result<Tensor> {
        let c = t.len() / (self.cfg.slots * self.n_pad);
        self.slot_view(t, slot, self.n_pad * c)
    }

    /// Gaussian chunks `(first, count)` whose SH fit one binding.
    fn sh_chunks(&self) -> Vec<(usize, usize)> {
        (0..self.n).step_by(self.sh_chunk).map(|f| (f, self.sh_chunk.min(self.n - f))).collect()
    }

    /// Records the forward pass of every slot.
    pub fn record_forward(&self, g: &mut Graph) -> Result<()> {
        let dev = g.device().clone();
        let bcast = self.cfg.cpu_forms && crate::cpu_forms(&dev) && dev.addressable_buffers();
        // The preprocess reads its inputs by address where the raster takes its CPU form.
        let pre_bda = bcast;
        let pre = dev.kernel("render/splat/preprocess", if pre_bda { "bda" } else { "" }, &[])?;
        let dup = dev.kernel("render/splat/duplicate", "", &[])?;
        let rng = dev.kernel("render/splat/ranges", "", &[])?;
        let ord = dev.kernel("render/splat/depth_order", "", &[])?;
        let gat = dev.kernel("render/splat/depth_order", "gather", &[])?;
        let ras = dev.kernel("render/splat/raster", if bcast { "bcast" } else { "" }, &[])?;
        let n = self.n as u32;
        let tiles = self.tiles_x * self.tiles_y;
        let tile_bits = 32 - (tiles.max(2) as u32 - 1).leading_zeros();
        let sc = &self.scene;
        for slot in 0..self.cfg.slots {
            let nm = format!("{}.view.{slot}", self.name);
            let st = |t: &Tensor| self.state(t, slot);
            let (xy, conic, rgb, depth, radii, clamped) =
                (st(&self.xy)?, st(&self.conic)?, st(&self.rgb)?, st(&self.depth)?, st(&self.radii)?, st(&self.clamped)?);
            let chunks = self.sh_chunks();
            for (ci, &(first, count)) in chunks.iter().enumerate() {
                let push = PreprocessPush {
                    n: count as u32,
                    first: first as u32,
                    coeffs: self.coeffs as u32,
                    degree: sc.degree,
                    width: self.cfg.width,
                    height: self.cfg.height,
                    tiles_x: self.tiles_x as u32,
                    tiles_y: self.tiles_y as u32,
                    slot: slot as u32,
                    antialias: u32::from(self.cfg.antialias),
                    num_cameras: self.cameras.shape()[0] as u32,
                };
                let k3 = self.coeffs * 3;
                let sh = dstyle_engine::Bound { range: sc.sh.elem_range(first * k3, count * k3)?, access: dstyle_engine::Access::Read };
                let node = if chunks.len() > 1 { format!("{nm}.preprocess.{ci}") } else { format!("{nm}.preprocess") };
                let groups = groups_1d(count.div_ceil(256) as u64);
                let inputs = [
                    ("means", sc.means.read()),
                    ("opacity", sc.opacity.read()),
                    ("scales", sc.scales.read()),
                    ("rots", sc.rotations.read()),
                    ("sh", sh),
                    ("cameras", self.cameras.read()),
                ];
                let rest = [
                    ("views", self.views.read()),
                    ("xy", xy.write()),
                    ("conic_opacity", conic.write()),
                    ("rgb", rgb.write()),
                    ("depth", depth.write()),
                    ("radii", radii.write()),
                    ("tiles", self.tiles.write()),
                    ("clamped", clamped.write()),
                ];
                let bp = PreprocessBdaPush { addr: [0; 6], base: push, pad: 0 };
                crate::dispatch_ops(g, &node, &pre, groups, pre_bda.then_some(&bp), &push, &inputs, &rest)?;
            }
            let n_groups = groups_1d(self.n.div_ceil(256) as u64);
            g.dispatch(
                &format!("{nm}.order.keys"),
                &ord,
                n_groups,
                &OrderPush { n },
                &[
                    ("depth", depth.read()),
                    ("radii", radii.read()),
                    ("keys_lo", self.order_lo.write()),
                    ("keys_hi", self.order_hi.write()),
                    ("vals", self.order.write()),
                ],
            )?;
            self.depth_sort.record(g, &format!("{nm}.order.sort"), &self.order_lo, &self.order_hi, &self.order, &self.order_count, 32)?;
            g.dispatch(
                &format!("{nm}.order.gather"),
                &gat,
                n_groups,
                &OrderPush { n },
                &[("order", self.order.read()), ("tiles", self.tiles.read()), ("sorted", self.tiles_sorted.write())],
            )?;
            self.scan.record(g, &format!("{nm}.scan"), &self.tiles_sorted, &self.offsets, true)?;
            let lo = self.slot_view(&self.keys_lo, slot, self.capacity)?;
            let hi = self.slot_view(&self.keys_hi, slot, self.capacity)?;
            let vals = self.slot_view(&self.vals, slot, self.capacity)?;
            let count = self.slot_view(&self.count, slot, COUNT_PAD)?;
            g.dispatch(
                &format!("{nm}.duplicate"),
                &dup,
                groups_1d(self.n.div_ceil(256) as u64),
                &DuplicatePush {
                    n,
                    capacity: self.capacity as u32,
                    tiles_x: self.tiles_x as u32,
                    tiles_y: self.tiles_y as u32,
                    slot: slot as u32,
                },
                &[
                    ("xy", xy.read()),
                    ("radii", radii.read()),
                    ("depth", depth.read()),
                    ("offsets", self.offsets.read()),
                    ("keys_lo", lo.write()),
                    ("keys_hi", hi.write()),
                    ("vals", vals.write()),
                    ("count", count.write()),
                    ("needed", self.needed.write()),
                    ("order", self.order.read()),
                ],
            )?;
            // By tile alone: the keys were emitted in depth order (see the module docs).
            self.sort.record_bits(g, &format!("{nm}.sort"), &lo, &hi, &vals, &count, 32, 32 + tile_bits)?;
            let ranges = self.slot_view(&self.ranges, slot, tiles * 2)?;
            g.fill(&format!("{nm}.ranges.clear"), ranges.range(), 0)?;
            let rg = ranges_groups(&dev, self.capacity);
            g.dispatch(
                &format!("{nm}.ranges"),
                &rng,
                [rg, 1, 1],
                &RangesPush { capacity: self.capacity as u32, tiles: tiles as u32, slot: slot as u32, stride: rg * 256 },
                &[("keys_hi", hi.read()), ("count", count.read()), ("ranges", self.ranges.write())],
            )?;
            let bg = self.cfg.background;
            let push =
                RasterPush { n, width: self.cfg.width, height: self.cfg.height, tiles_x: self.tiles_x as u32, slot: slot as u32, bg };
            let groups = [self.tiles_x as u32, self.tiles_y as u32, 1];
            let ins = [
                ("ranges", self.ranges.read()),
                ("vals", vals.read()),
                ("xy", xy.read()),
                ("conic_opacity", conic.read()),
                ("rgb", rgb.read()),
                ("depth", depth.read()),
            ];
            let rest = [
                ("image", self.image.write()),
                ("final_t", self.final_t.write()),
                ("n_contrib", self.n_contrib.write()),
                ("depth_out", self.depth_map.write()),
            ];
            let bp = RasterBcastPush { addr: [0; 6], base: push };
            crate::dispatch_ops(g, &format!("{nm}.raster"), &ras, groups, bcast.then_some(&bp), &push, &ins, &rest)?;
        }
        Ok(())
    }

    /// Records the backward pass: from `d_image` (`[slots, 3, H, W]`, dL/d colour) to
    /// `d_sh` (`[n, (D+1)², 3]`, overwritten; summed over the slots). Reads the state of
    /// the forward recorded earlier in the same graph (or a previous replay).
    pub fn record_backward(&self, g: &mut Graph, d_image: &Tensor, d_sh: &Tensor) -> Result<()> {
        if d_image.len() != self.image.len() || d_image.dtype() != DType::F32 {
            return Err(EngineError::Tensor {
                tensor: d_image.name().into(),
                reason: format!("must be f32 shaped like the image {:?}", self.image.shape()),
            });
        }
        if d_sh.len() != self.scene.sh.len() || d_sh.dtype() != DType::F32 {
            return Err(EngineError::Tensor {
                tensor: d_sh.name().into(),
                reason: format!("must be f32 shaped like the SH {:?}", self.scene.sh.shape()),
            });
        }
        let dev = g.device().clone();
        if self.cfg.deterministic && !dev.features().shader_int64 {
            return Err(EngineError::MissingFeature {
                device: dev.info().name.clone(),
                what: "64-bit integers in shaders (deterministic gradient sums; set SplatConfig::deterministic = false)".into(),
            });
        }
        let bcast = self.cfg.deterministic && self.cfg.cpu_forms && crate::cpu_forms(&dev) && dev.addressable_buffers();
        let variant = if bcast {
            "fixed_bcast"
        } else if self.cfg.deterministic {
            "fixed"
        } else if dev.features().atomic_float_add && !self.cfg.portable_atomics {
            "atomic_float"
        } else {
            ""
        };
        let rb = dev.kernel("render/splat/raster_backward", variant, &[])?;
        // The SH backward of every slot at once where the whole per-slot state fits one
        // binding (slot s's clamped flags and d_rgb at element s·n_pad).
        let max_bytes = dev.info().max_storage_buffer_range;
        let fused =
            self.cfg.fused_sh_backward && self.cfg.slots > 1 && self.clamped.bytes() <= max_bytes && self.d_rgb.bytes() <= max_bytes;
        let shb_variant = match (self.cfg.deterministic, fused) {
            (true, true) => "fixed_all",
            (true, false) => "fixed",
            (false, true) => "all",
            (false, false) => "",
        };
        let shb = dev.kernel("render/splat/sh_backward", shb_variant, &[])?;
        let n = self.n as u32;
        g.fill(&format!("{}.backward.d_rgb.clear", self.name), self.d_rgb.range(), 0)?;
        for slot in 0..self.cfg.slots {
            let vals = self.slot_view(&self.vals, slot, self.capacity)?;
            let node = format!("{}.view.{slot}.raster_backward", self.name);
            let groups = [self.tiles_x as u32, self.tiles_y as u32, 1];
            let push =
                RasterBackwardPush { n, width: self.cfg.width, height: self.cfg.height, tiles_x: self.tiles_x as u32, slot: slot as u32 };
            let ins = [
                ("ranges", self.ranges.read()),
                ("vals", vals.read()),
                ("xy", self.state(&self.xy, slot)?.read()),
                ("conic_opacity", self.state(&self.conic, slot)?.read()),
            ];
            let rest = [
                ("final_t", self.final_t.read()),
                ("n_contrib", self.n_contrib.read()),
                ("d_image", d_image.read()),
                ("d_rgb", self.state(&self.d_rgb, slot)?.write()),
            ];
            let bp = RasterBackwardBcastPush { addr: [0; 4], base: push, pad: 0 };
            crate::dispatch_ops(g, &node, &rb, groups, bcast.then_some(&bp), &push, &ins, &rest)?;
        }
        let chunks = self.sh_chunks();
        for slot in 0..if fused { 1 } else { self.cfg.slots } {
            let (clamped, d_rgb) = if fused {
                (self.clamped.clone(), self.d_rgb.clone())
            } else {
                (self.state(&self.clamped, slot)?, self.state(&self.d_rgb, slot)?)
            };
            for (ci, &(first, count)) in chunks.iter().enumerate() {
                let k3 = self.coeffs * 3;
                let out = dstyle_engine::Bound { range: d_sh.elem_range(first * k3, count * k3)?, access: dstyle_engine::Access::Write };
                let push = ShBackwardPush {
                    n: count as u32,
                    first: first as u32,
                    coeffs: self.coeffs as u32,
                    degree: self.scene.degree,
                    slot: slot as u32,
                    accumulate: u32::from(slot > 0),
                    num_cameras: self.cameras.shape()[0] as u32,
                    slots: self.cfg.slots as u32,
                    n_pad: self.n_pad as u32,
                };
                let views = if fused { "views".to_string() } else { format!("view.{slot}") };
                let node = if chunks.len() > 1 {
                    format!("{}.{views}.sh_backward.{ci}", self.name)
                } else {
                    format!("{}.{views}.sh_backward", self.name)
                };
                g.dispatch(
                    &node,
                    &shb,
                    groups_1d(count.div_ceil(256) as u64),
                    &push,
                    &[
                        ("means", self.scene.means.read()),
                        ("cameras", self.cameras.read()),
                        ("views", self.views.read()),
                        ("clamped", clamped.read()),
                        ("d_rgb", d_rgb.read()),
                        ("d_sh", out),
                    ],
                )?;
            }
        }
        Ok(())
    }

    /// After a replay: an error naming the first slot whose keys exceeded the capacity
    /// (its image is incomplete and must not be used).
    pub fn check_overflow(&self, dev: &Device) -> Result<()> {
        let needed = self.needed.download_u32(dev)?;
        for (slot, &k) in needed.iter().enumerate() {
            if k as usize > self.capacity {
                return Err(EngineError::Tensor {
                    tensor: self.needed.name().into(),
                    reason: format!(
                        "view slot {slot} needed {k} tile keys but the buffers hold {}; its render is incomplete (raise the key capacity)",
                        self.capacity
                    ),
                });
            }
        }
        Ok(())
    }
}
