//! Prefix sums and the LSD radix sort (`glsl/render/sort/`).
//!
//! Both are reduce-then-scan: a pass of per-block reductions, a scan of the (much
//! shorter) partials, and a pass that re-reads each block with its offset. No workgroup
//! waits on another, so they are correct on devices without forward-progress guarantees
//! between workgroups (lavapipe). Grids use [`groups_1d`], so any element count works,
//! including more than 65,535 workgroups.
//!
//! The sort takes 64-bit keys as two u32 tensors (`lo`, `hi`) plus u32 values. Keeping
//! the halves apart lets each array hold `maxStorageBufferRange / 4` elements (33.5 M on
//! lavapipe) in one binding. It is stable, 4 bits per pass, and sorts only the low
//! `key_bits` bits (the caller promises the rest are zero). The key count is read from
//! a device tensor, so a recorded graph can sort a count an earlier node computed.
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, Device, EngineError, Graph, Result, Spec, Tensor};

const SCAN_BLOCK: usize = 256;
/// Keys per workgroup of one radix pass (256 threads × CHUNKS).
const SORT_CHUNKS: u32 = 8;
const SORT_BLOCK: usize = 256 * SORT_CHUNKS as usize;
const DIGITS: usize = 16;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ReducePush {
    n: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct BlockPush {
    n: u32,
    inclusive: u32,
    has_offsets: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PassPush {
    capacity: u32,
    blocks: u32,
    word: u32,
    shift: u32,
}

fn tensor_err(t: &Tensor, reason: String) -> EngineError {
    EngineError::Tensor { tensor: t.name().into(), reason }
}

fn check_u32(t: &Tensor, n: usize) -> Result<()> {
    if t.dtype() != DType::U32 || t.len() < n {
        return Err(tensor_err(t, format!("must be u32 with at least {n} elements, is {:?} with {}", t.dtype(), t.len())));
    }
    Ok(())
}

fn check_fits(dev: &Device, t: &Tensor, n: usize) -> Result<()> {
    let max = dev.info().max_storage_buffer_range / 4;
    if n as u64 > max {
        return Err(tensor_err(t, format!("{n} elements exceed what one binding covers ({max})")));
    }
    Ok(())
}

/// A prefix sum over `n` u32 elements with its partial-sum buffers allocated once, so
/// that it can be recorded into a graph any number of times.
#[derive(Debug)]
pub struct ScanPlan {
    n: usize,
    /// Per level: (partials, scanned partials).
    levels: Vec<(Tensor, Tensor)>,
}

impl ScanPlan {
    /// Plans a scan of `n` elements.
    pub fn new(dev: &Device, name: &str, n: usize) -> Result<ScanPlan> {
        let mut levels = vec![];
        let mut len = n;
        while len > SCAN_BLOCK {
            let blocks = len.div_ceil(SCAN_BLOCK);
            let l = levels.len();
            levels.push((
                Tensor::new(dev, &format!("{name}.partial.{l}"), &[blocks], DType::U32)?,
                Tensor::new(dev, &format!("{name}.partial_scan.{l}"), &[blocks], DType::U32)?,
            ));
            len = blocks;
        }
        Ok(ScanPlan { n, levels })
    }

    /// Records `out[i] = Σ x[..=i]` (inclusive) or `Σ x[..i]` (exclusive), wrapping u32.
    /// `x` and `out` must not overlap.
    pub fn record(&self, g: &mut Graph, name: &str, x: &Tensor, out: &Tensor, inclusive: bool) -> Result<()> {
        check_u32(x, self.n)?;
        check_u32(out, self.n)?;
        if x.range().overlaps(&out.range()) && self.n > 0 {
            return Err(tensor_err(out, format!("scan output overlaps its input '{}'", x.name())));
        }
        let dev = g.device().clone();
        check_fits(&dev, x, self.n)?;
        if self.n == 0 {
            return Ok(());
        }
        let reduce = dev.kernel("render/sort/scan_reduce", "", &[])?;
        let block = dev.kernel("render/sort/scan_block", "", &[])?;
        // Down the levels: reduce each level into its partials.
        let mut src = x.clone();
        let mut len = self.n;
        for (l, (partial, _)) in self.levels.iter().enumerate() {
            g.dispatch(
                &format!("{name}.reduce.{l}"),
                &reduce,
                groups_1d(len.div_ceil(SCAN_BLOCK) as u64),
                &ReducePush { n: len as u32 },
                &[("x", src.read()), ("partial", partial.write())],
            )?;
            src = partial.clone();
            len = partial.len();
        }
        // Up the levels: the top one fits in one block; each lower one adds its offsets.
        for l in (0..=self.levels.len()).rev() {
            let (input, output, len) = if l == 0 {
                (x.clone(), out.clone(), self.n)
            } else {
                let (p, ps) = &self.levels[l - 1];
                (p.clone(), ps.clone(), p.len())
            };
            let offsets = self.levels.get(l).map(|(_, ps)| ps.clone());
            let push = BlockPush { n: len as u32, inclusive: u32::from(l == 0 && inclusive), has_offsets: u32::from(offsets.is_some()) };
            let off = offsets.unwrap_or_else(|| input.clone());
            g.dispatch(
                &format!("{name}.block.{l}"),
                &block,
                groups_1d(len.div_ceil(SCAN_BLOCK) as u64),
                &push,
                &[("x", input.read()), ("offsets", off.read()), ("out_", output.write())],
            )?;
        }
        Ok(())
    }
}

/// Records a one-off prefix sum of all of `x` into `out` (see [`ScanPlan::record`]).
pub fn scan_u32(g: &mut Graph, name: &str, x: &Tensor, out: &Tensor, inclusive: bool) -> Result<()> {
    let plan = ScanPlan::new(g.device(), name, x.len())?;
    plan.record(g, name, x, out, inclusive)
}

/// How the scatter pass ranks keys within a block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScatterVariant {
    /// Subgroup prefix sums over chunks of 256 keys (`sort/scatter`): for GPUs.
    Subgroup,
    /// One contiguous segment per thread, counted serially (`sort/scatter_serial`): for
    /// CPU Vulkan (lavapipe), where barriers and subgroup scans are costly.
    Serial,
}

impl ScatterVariant {
    /// The variant for a device: serial on CPU devices, subgroup scans elsewhere.
    pub fn for_device(dev: &Device) -> ScatterVariant {
        if dev.info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU {
            ScatterVariant::Serial
        } else {
            ScatterVariant::Subgroup
        }
    }
}

/// A radix sort of up to `capacity` key/value pairs, with its scratch (ping-pong arrays,
/// histograms, scan partials) allocated once. Recording it several times into one graph
/// reuses the scratch; the recorder orders the uses.
#[derive(Debug)]
pub struct RadixSort {
    capacity: usize,
    blocks: usize,
    lo: Tensor,
    hi: Tensor,
    vals: Tensor,
    hist: Tensor,
    hist_scan: Tensor,
    scan: ScanPlan,
    variant: ScatterVariant,
}

impl RadixSort {
    /// Scratch for sorting up to `capacity` pairs.
    pub fn new(dev: &Device, name: &str, capacity: usize) -> Result<RadixSort> {
        let blocks = capacity.div_ceil(SORT_BLOCK).max(1);
        let mk = |what: &str, n: usize| Tensor::new(dev, &format!("{name}.{what}"), &[n.max(1)], DType::U32);
        let lo = mk("scratch_lo", capacity)?;
        check_fits(dev, &lo, capacity)?;
        Ok(RadixSort {
            capacity,
            blocks,
            lo,
            hi: mk("scratch_hi", capacity)?,
            vals: mk("scratch_vals", capacity)?,
            hist: mk("hist", blocks * DIGITS)?,
            hist_scan: mk("hist_scan", blocks * DIGITS)?,
            scan: ScanPlan::new(dev, &format!("{name}.hist_scan"), blocks * DIGITS)?,
            variant: ScatterVariant::for_device(dev),
        })
    }

    /// Overrides the scatter variant (both are tested against each other).
    pub fn with_variant(mut self, variant: ScatterVariant) -> RadixSort {
        self.variant = variant;
        self
    }

    /// Capacity in pairs.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Records a stable ascending sort of the first `min(count[0], capacity)` pairs of
    /// (`hi << 32 | lo`, `vals`) in place, by the low `key_bits` bits of the key (1..=64;
    /// higher bits must be zero). Pairs past the count are left alone.
    pub fn record(&self, g: &mut Graph, name: &str, lo: &Tensor, hi: &Tensor, vals: &Tensor, count: &Tensor, key_bits: u32) -> Result<()> {
        self.record_bits(g, name, lo, hi, vals, count, 0, key_bits)
    }

    /// [`RadixSort::record`] by the key's bits `first_bit..key_bits` only (`first_bit` a
    /// multiple of 4): being stable, it keeps the pairs' order among equal such bits (the
    /// renderer sorts its instances by tile alone, having emitted them in depth order).
    #[allow(clippy::too_many_arguments)]
    pub fn record_bits(
        &self,
        g: &mut Graph,
        name: &str,
        lo: &Tensor,
        hi: &Tensor,
        vals: &Tensor,
        count: &Tensor,
        first_bit: u32,
        key_bits: u32,
    ) -> Result<()> {
        if !(1..=64).contains(&key_bits) || first_bit % 4 != 0 || first_bit >= key_bits {
            return Err(tensor_err(lo, format!("the sort handles key bits {first_bit}..{key_bits} within 0..64, from a multiple of 4")));
        }
        for t in [lo, hi, vals] {
            check_u32(t, self.capacity)?;
        }
        check_u32(count, 1)?;
        if self.capacity == 0 {
            return Ok(());
        }
        let dev = g.device().clone();
        let spec = [("CHUNKS", Spec::U32(SORT_CHUNKS))];
        let khist = dev.kernel("render/sort/histogram", "", &spec)?;
        let scatter_name = match self.variant {
            ScatterVariant::Subgroup => "render/sort/scatter",
            ScatterVariant::Serial => "render/sort/scatter_serial",
        };
        let kscatter = dev.kernel(scatter_name, "", &spec)?;
        let cap = self.capacity;
        let view = |t: &Tensor| t.view(t.name(), 0, &[cap.max(1)]);
        let user = [view(lo)?, view(hi)?, view(vals)?];
        let scratch = [self.lo.clone(), self.hi.clone(), self.vals.clone()];
        // An even number of passes ends in the caller's arrays. An odd count gets one
        // more pass over zero bits (an identity permutation, being stable) rather than a
        // copy back, which would have to cover the whole capacity (the count lives on
        // the device) and clobber pairs past the count.
        let passes = (key_bits - first_bit).div_ceil(4).next_multiple_of(2);
        if first_bit + 4 * passes > 64 {
            return Err(tensor_err(
                lo,
                format!("an odd number of digits in key bits {first_bit}..{key_bits} needs a zero digit above them"),
            ));
        }
        let groups = groups_1d(self.blocks as u64);
        for pass in 0..passes {
            let (src, dst) = if pass % 2 == 0 { (&user, &scratch) } else { (&scratch, &user) };
            let bit = first_bit + pass * 4;
            let push = PassPush { capacity: cap as u32, blocks: self.blocks as u32, word: bit / 32, shift: bit % 32 };
            let pn = format!("{name}.pass.{pass}");
            g.dispatch(
                &format!("{pn}.histogram"),
                &khist,
                groups,
                &push,
                &[("keys_lo", src[0].read()), ("keys_hi", src[1].read()), ("count", count.read()), ("hist", self.hist.write())],
            )?;
            self.scan.record(g, &format!("{pn}.scan"), &self.hist, &self.hist_scan, false)?;
            g.dispatch(
                &format!("{pn}.scatter"),
                &kscatter,
                groups,
                &push,
                &[
                    ("keys_lo_in", src[0].read()),
                    ("keys_hi_in", src[1].read()),
                    ("vals_in", src[2].read()),
                    ("count", count.read()),
                    ("offsets", self.hist_scan.read()),
                    ("keys_lo_out", dst[0].write()),
                    ("keys_hi_out", dst[1].write()),
                    ("vals_out", dst[2].write()),
                ],
            )?;
        }
        Ok(())
    }
}

/// Sorts `n = lo.len()` pairs once (allocates its own scratch and count tensor).
pub fn sort_pairs(g: &mut Graph, name: &str, lo: &Tensor, hi: &Tensor, vals: &Tensor, key_bits: u32) -> Result<()> {
    let dev = g.device().clone();
    let n = lo.len();
    let count = Tensor::new(&dev, &format!("{name}.count"), &[1], DType::U32)?;
    count.upload_u32(&dev, &[n as u32])?;
    let sort = RadixSort::new(&dev, name, n)?;
    sort.record(g, name, lo, hi, vals, &count, key_bits)
}
