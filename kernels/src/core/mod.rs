//! Fill, copy and elementwise ops (`glsl/core/{fill,copy,unary,binary}.comp`).
pub mod clamp;
pub mod gemm;
pub mod reduce;

use crate::{max_binding_elems, same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, EngineError, Graph, Result, Spec, Tensor};

const WG: u64 = 256;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct FillPush {
    n: u32,
    value: f32,
}

/// `out[..] = value`.
pub fn fill(g: &mut Graph, name: &str, out: &Tensor, value: f32) -> Result<()> {
    let dev = g.device().clone();
    let k = dev.kernel("core/fill", variant_for(&dev, out)?, &[])?;
    let n = out.len();
    let max = max_binding_elems(&dev, out.dtype(), 1);
    for (ci, start) in (0..n.max(1)).step_by(max).enumerate() {
        let len = max.min(n - start.min(n));
        let nm = if n > max { format!("{name}.{ci}") } else { name.to_string() };
        g.dispatch(
            &nm,
            &k,
            groups_1d((len as u64).div_ceil(WG)),
            &FillPush { n: len as u32, value },
            &[("out_", bound_w(out, start, len)?)],
        )?;
    }
    Ok(())
}

fn bound_r(t: &Tensor, start: usize, len: usize) -> Result<dstyle_engine::Bound> {
    Ok(dstyle_engine::Bound { range: t.elem_range(start, len)?, access: dstyle_engine::Access::Read })
}
fn bound_w(t: &Tensor, start: usize, len: usize) -> Result<dstyle_engine::Bound> {
    Ok(dstyle_engine::Bound { range: t.elem_range(start, len)?, access: dstyle_engine::Access::Write })
}

/// `dst = src` (same dtype and element count): a transfer node.
pub fn copy(g: &mut Graph, name: &str, src: &Tensor, dst: &Tensor) -> Result<()> {
    same_dtype(&[src, dst])?;
    if src.len() != dst.len() {
        return Err(EngineError::Tensor {
            tensor: dst.name().into(),
            reason: format!("copy of {} elements from '{}' into {}", src.len(), src.name(), dst.len()),
        });
    }
    g.copy(name, src.range(), dst.range())
}

/// A 4-D strided view for [`copy_strided`] (element units).
#[derive(Debug, Clone, Copy)]
pub struct Strided4 {
    /// Extent of each of the 4 dimensions (use 1 for unused leading ones).
    pub shape: [usize; 4],
    /// Source strides.
    pub src_stride: [usize; 4],
    /// Destination strides.
    pub dst_stride: [usize; 4],
    /// Source start element.
    pub src_offset: usize,
    /// Destination start element.
    pub dst_offset: usize,
}

impl Strided4 {
    /// Contiguous row-major strides of a shape.
    pub fn contiguous(shape: [usize; 4]) -> [usize; 4] {
        [shape[1] * shape[2] * shape[3], shape[2] * shape[3], shape[3], 1]
    }
    fn extent(&self, stride: &[usize; 4], offset: usize) -> usize {
        if self.shape.contains(&0) {
            return 0;
        }
        offset + self.shape.iter().zip(stride).map(|(s, st)| (s - 1) * st).sum::<usize>() + 1
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CopyPush {
    shape: [u32; 4],
    src_stride: [u32; 4],
    dst_stride: [u32; 4],
    src_offset: u32,
    dst_offset: u32,
    n: u32,
    pad: u32,
    magic: [u32; 4],
    shifts: [u32; 4],
}

/// Unsigned 32-bit division by an invariant divisor as a multiply-high and two shifts (the
/// round-down method with an add, exact for every u32 dividend): with l = ⌈log2 d⌉,
/// m = ⌊2^32 (2^l − d) / d⌋ + 1 and t = ⌊n m / 2^32⌋, n / d = (t + ((n − t) >> s1)) >> s2
/// with s1 = min(l, 1), s2 = max(l − 1, 0). Used by the kernels that decode a flat index
/// into coordinates (`div_magic` in `glsl/include/common.glsl`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct DivMagic {
    /// m.
    pub magic: u32,
    /// s1 | s2 << 8.
    pub shifts: u32,
}

impl DivMagic {
    /// The constants for divisor `d` (> 0; 0 is taken as 1).
    pub(crate) fn new(d: u32) -> DivMagic {
        let d = d.max(1) as u64;
        let l = 64 - (d - 1).leading_zeros(); // ⌈log2 d⌉ (0 for d = 1)
        let magic = ((1u64 << 32) * ((1u64 << l) - d) / d + 1) as u32;
        DivMagic { magic, shifts: l.min(1) | (l.saturating_sub(1) << 8) }
    }

    /// n / d the way the kernels compute it.
    #[cfg(test)]
    fn apply(self, n: u32) -> u32 {
        let t = ((n as u64 * self.magic as u64) >> 32) as u32;
        (t + ((n - t) >> (self.shifts & 255))) >> (self.shifts >> 8)
    }
}

/// Strided copy (layout conversions, slices): `dst[o_d + Σ i·sd] = src[o_s + Σ i·ss]`.
pub fn copy_strided(g: &mut Graph, name: &str, src: &Tensor, dst: &Tensor, s: &Strided4) -> Result<()> {
    same_dtype(&[src, dst])?;
    let dev = g.device().clone();
    if s.extent(&s.src_stride, s.src_offset) > src.len() {
        return Err(EngineError::Tensor {
            tensor: src.name().into(),
            reason: format!("strided read {s:?} exceeds {} elements", src.len()),
        });
    }
    if s.extent(&s.dst_stride, s.dst_offset) > dst.len() {
        return Err(EngineError::Tensor {
            tensor: dst.name().into(),
            reason: format!("strided write {s:?} exceeds {} elements", dst.len()),
        });
    }
    let k = dev.kernel("core/copy", variant_for(&dev, src)?, &[])?;
    let n: usize = s.shape.iter().product();
    let u = |a: [usize; 4]| a.map(|v| v as u32);
    // Divisions by the inner three extents (glsl/core/copy.comp decodes the flat index).
    let mg = [3, 2, 1].map(|a| DivMagic::new(s.shape[a] as u32));
    let push = CopyPush {
        shape: u(s.shape),
        src_stride: u(s.src_stride),
        dst_stride: u(s.dst_stride),
        src_offset: s.src_offset as u32,
        dst_offset: s.dst_offset as u32,
        n: n as u32,
        pad: 0,
        magic: [mg[0].magic, mg[1].magic, mg[2].magic, 0],
        shifts: [mg[0].shifts, mg[1].shifts, mg[2].shifts, 0],
    };
    g.dispatch(name, &k, groups_1d((n as u64).div_ceil(WG)), &push, &[("in_", src.read()), ("out_", dst.write())])
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct UnaryPush {
    n: u32,
    alpha: f32,
    beta: f32,
}

/// `out = alpha * a + beta` (scale and shift).
pub fn scale(g: &mut Graph, name: &str, a: &Tensor, out: &Tensor, alpha: f32, beta: f32) -> Result<()> {
    same_dtype(&[a, out])?;
    same_len(a, out)?;
    let dev = g.device().clone();
    let k = dev.kernel("core/unary", variant_for(&dev, a)?, &[])?;
    let n = a.len();
    let max = max_binding_elems(&dev, a.dtype(), 1);
    for (ci, start) in (0..n.max(1)).step_by(max).enumerate() {
        let len = max.min(n - start.min(n));
        let nm = if n > max { format!("{name}.{ci}") } else { name.to_string() };
        g.dispatch(
            &nm,
            &k,
            groups_1d((len as u64).div_ceil(WG)),
            &UnaryPush { n: len as u32, alpha, beta },
            &[("a", bound_r(a, start, len)?), ("out_", bound_w(out, start, len)?)],
        )?;
    }
    Ok(())
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CastPush {
    n: u32,
    alpha: f32,
}

/// `out = alpha * a` converted between f32 and f16 storage (`glsl/core/cast.comp`; the
/// product is formed in f32, then rounded to `out`'s type): the precision boundaries of
/// an f16 network (renders into the VAE, taps out to the loss, gradients back). Same
/// dtypes on both sides are a plain [`scale`]. An f32 value beyond ±65504 becomes ±inf
/// in f16 (IEEE rounding).
pub fn cast(g: &mut Graph, name: &str, a: &Tensor, out: &Tensor, alpha: f32) -> Result<()> {
    same_len(a, out)?;
    let variant = match (a.dtype(), out.dtype()) {
        (x, y) if x == y => return scale(g, name, a, out, alpha, 0.0),
        (DType::F32, DType::F16) => "",
        (DType::F16, DType::F32) => "to_f32",
        (x, y) => {
            return Err(EngineError::Tensor {
                tensor: out.name().into(),
                reason: format!("cast from {x:?} ('{}') to {y:?}: only f32 <-> f16", a.name()),
            })
        }
    };
    let dev = g.device().clone();
    // Both sides are 16-bit storage on one of them: the device must have it.
    variant_for(&dev, if a.dtype() == DType::F16 { a } else { out })?;
    let k = dev.kernel("core/cast", variant, &[])?;
    let n = a.len();
    let max = max_binding_elems(&dev, DType::F32, 2);
    for (ci, start) in (0..n.max(1)).step_by(max).enumerate() {
        let len = max.min(n - start.min(n));
        let nm = if n > max { format!("{name}.{ci}") } else { name.to_string() };
        g.dispatch(
            &nm,
            &k,
            groups_1d((len as u64).div_ceil(WG)),
            &CastPush { n: len as u32, alpha },
            &[("a", bound_r(a, start, len)?), ("out_", bound_w(out, start, len)?)],
        )?;
    }
    Ok(())
}

fn same_len(a: &Tensor, b: &Tensor) -> Result<()> {
    if a.len() != b.len() {
        return Err(EngineError::Tensor {
            tensor: b.name().into(),
            reason: format!("{} elements, '{}' has {}", b.len(), a.name(), a.len()),
        });
    }
    Ok(())
}

/// Binary elementwise operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BinaryOp {
    /// `alpha * a + beta * b`.
    AddScaled,
    /// `alpha * a * b`.
    Mul,
}

/// How `b` is broadcast against `a`: `b[(i / div) % len]`. For a per-channel bias of
/// an NCHW tensor: `len = C`, `div = H*W`.
#[derive(Debug, Clone, Copy)]
pub struct Broadcast {
    /// Elements of b.
    pub len: usize,
    /// Consecutive elements of a that share one element of b.
    pub div: usize,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct BinaryPush {
    n: u32,
    b_len: u32,
    b_div: u32,
    alpha: f32,
    beta: f32,
}

/// [`BinaryPush`] after the addresses of a, b and out (variant `pairs`), padded to 8 bytes.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct BinaryPairsPush {
    addr_a: u64,
    addr_b: u64,
    addr_out: u64,
    base: BinaryPush,
    pad: u32,
}

/// General binary op with broadcasting of `b` (`None`: same shape as `a`).
pub fn binary(
    g: &mut Graph,
    name: &str,
    op: BinaryOp,
    a: &Tensor,
    b: &Tensor,
    out: &Tensor,
    alpha: f32,
    beta: f32,
    bc: Option<Broadcast>,
) -> Result<()> {
    same_dtype(&[a, b, out])?;
    same_len(a, out)?;
    let bc = bc.unwrap_or(Broadcast { len: a.len(), div: 1 });
    if bc.len != b.len() || bc.len == 0 && a.len() > 0 || bc.div == 0 {
        return Err(EngineError::Tensor {
            tensor: b.name().into(),
            reason: format!("broadcast {bc:?} does not fit its {} elements", b.len()),
        });
    }
    let broadcast = bc.len != a.len() || bc.div != 1;
    if broadcast && b.range().overlaps(&out.range()) {
        return Err(EngineError::Tensor {
            tensor: out.name().into(),
            reason: format!("output aliases the broadcast operand '{}'", b.name()),
        });
    }
    let dev = g.device().clone();
    let opc = match op {
        BinaryOp::AddScaled => 0,
        BinaryOp::Mul => 1,
    };
    let n = a.len();
    let period = if broadcast { bc.len * bc.div } else { 1 };
    // The `pairs` variant (see glsl/core/binary.comp): an even size, and a broadcast (if
    // any) of an even length (b is read as whole pairs) that maps each pair of elements
    // to a pair of b (b_div 1) or to one element of it (b_div even).
    let addressed = gemm::GemmLoads::for_dtype(&dev, a.dtype()) == gemm::GemmLoads::Address;
    let pairs_bc = !broadcast || (bc.len % 2 == 0 && (bc.div == 1 || bc.div % 2 == 0));
    let pairs = pairs_bc && n % 2 == 0 && crate::pair_loads(addressed, a.dtype(), &[a.range(), b.range(), out.range()]);
    // Chunks start at even elements in the `pairs` variant.
    let max = max_binding_elems(&dev, a.dtype(), period) & if pairs { !1 } else { !0 };
    if max == 0 {
        return Err(EngineError::Tensor { tensor: b.name().into(), reason: "broadcast period exceeds one binding's range".into() });
    }
    let k = dev.kernel("core/binary", if pairs { "pairs" } else { variant_for(&dev, a)? }, &[("OP", Spec::U32(opc))])?;
    for (ci, start) in (0..n.max(1)).step_by(max).enumerate() {
        let len = max.min(n - start.min(n));
        let nm = if n > max { format!("{name}.{ci}") } else { name.to_string() };
        let bb = if broadcast { b.read() } else { bound_r(b, start, len)? };
        let push = BinaryPush {
            n: len as u32,
            b_len: if broadcast { bc.len as u32 } else { len.max(1) as u32 },
            b_div: bc.div as u32,
            alpha,
            beta,
        };
        let ops = [("a", bound_r(a, start, len)?), ("b", bb), ("out_", bound_w(out, start, len)?)];
        // The pair kernel takes b_len 0 for "no broadcast" (no modulo per pair then).
        let pbase = if broadcast { push } else { BinaryPush { b_len: 0, ..push } };
        let pp = BinaryPairsPush { addr_a: 0, addr_b: 0, addr_out: 0, base: pbase, pad: 0 };
        let groups = groups_1d((if pairs { len / 2 } else { len } as u64).div_ceil(WG));
        crate::dispatch_ops(g, &nm, &k, groups, pairs.then_some(&pp), &push, &ops, &[])?;
    }
    Ok(())
}

/// `out = a + b`.
pub fn add(g: &mut Graph, name: &str, a: &Tensor, b: &Tensor, out: &Tensor) -> Result<()> {
    binary(g, name, BinaryOp::AddScaled, a, b, out, 1.0, 1.0, None)
}

/// `out = a * b`.
pub fn mul(g: &mut Graph, name: &str, a: &Tensor, b: &Tensor, out: &Tensor) -> Result<()> {
    binary(g, name, BinaryOp::Mul, a, b, out, 1.0, 1.0, None)
}

/// `y = alpha * x + y`.
pub fn axpy(g: &mut Graph, name: &str, alpha: f32, x: &Tensor, y: &Tensor) -> Result<()> {
    binary(g, name, BinaryOp::AddScaled, x, y, y, alpha, 1.0, None)
}

#[cfg(test)]
mod div_magic_tests {
    use super::DivMagic;

    #[test]
    fn div_magic_equals_division() {
        let mut ds: Vec<u32> = (1..=1100).collect();
        ds.extend([4095, 4096, 4097, 65535, 65536, 65537, 1 << 20, (1 << 24) + 1, 0x7fff_ffff, 0x8000_0000, 0xffff_fffe, u32::MAX]);
        let mut ns: Vec<u32> = (0..=5000).collect();
        ns.extend([1 << 20, (1 << 25) - 1, 0x7fff_ffff, 0x8000_0000, 0xffff_0000, u32::MAX - 1, u32::MAX]);
        let mut x: u64 = 0x2545_f491_4f6c_dd1d;
        for _ in 0..20000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            ns.push(x as u32);
        }
        for &d in &ds {
            let m = DivMagic::new(d);
            for &n in &ns {
                assert_eq!(m.apply(n), n / d, "{n} / {d}");
            }
        }
    }
}
