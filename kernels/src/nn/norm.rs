//! GroupNorm (optionally fused with SiLU) and LayerNorm, forward and input gradient
//! (`glsl/nn/{group,layer}_norm{,_bwd}.comp`). The forward saves per-group (or per-row)
//! `(mean, rstd)` in an f32 stats tensor that the backward reads; gamma and beta are
//! frozen, so only the input gradient is computed.
use super::{bound, dims4, expect_shape, max_elems};
use crate::autodiff::Net;
use crate::core::gemm::GemmLoads;
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, Access, Bound, DType, Device, EngineError, Graph, Result, Spec, Tensor};

/// Largest group (elements) that [`GroupNorm::workgroup`] gives 64 invocations.
pub const SMALL_GROUP: usize = 4096;

/// GroupNorm over NCHW activations (`torch.nn.GroupNorm` with affine weights).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupNorm {
    /// Number of groups (32 in SD1.5).
    pub groups: usize,
    /// Channels.
    pub channels: usize,
    /// Variance epsilon (1e-5 in the UNet's resnets, 1e-6 in the VAE and transformer norms).
    pub eps: f32,
    /// Apply SiLU to the output (the resnets' `norm → silu` pairs, fused).
    pub silu: bool,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GnPush {
    ngroups: u32,
    cpg: u32,
    hw: u32,
    groups: u32,
    g_base: u32,
    eps_or_acc: u32,
    /// 1: the fused SiLU (a push constant, so both forms share one pipeline).
    silu: u32,
    pad: u32,
}

/// [`GnPush`] after the addresses of x and y (variant `pairs`).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GnPairsPush {
    addr_x: u64,
    addr_y: u64,
    base: GnPush,
}

/// [`GnPush`] after the addresses of x, dy and dx (variant `pairs`).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GnPairsBwdPush {
    addr_x: u64,
    addr_dy: u64,
    addr_dx: u64,
    addr_prev: u64,
    base: GnPush,
}

impl GroupNorm {
    /// Whether the `pairs` variants apply (glsl/nn/group_norm.comp): [`crate::pair_loads`]
    /// for `ranges` (any number of pixels per channel: odd ends are read singly).
    fn pairs<'a>(dev: &Device, x: &Tensor, ranges: impl IntoIterator<Item = &'a Bound>) -> bool {
        let addressed = GemmLoads::for_dtype(dev, x.dtype()) == GemmLoads::Address;
        crate::pair_loads(addressed, x.dtype(), ranges.into_iter().map(|b| &b.range))
    }

    /// The f32 stats tensor `[n, groups, 2]` the forward writes and the backward reads.
    pub fn stats(&self, device: &Device, name: &str, n: usize) -> Result<Tensor> {
        Tensor::new(device, name, &[n, self.groups, 2], DType::F32)
    }

    fn check(&self, x: &Tensor, gamma: &Tensor, beta: &Tensor, stats: &Tensor) -> Result<[usize; 4]> {
        let s = dims4(x, "group norm input")?;
        if s[1] != self.channels || self.groups == 0 || self.channels / self.groups * self.groups != self.channels {
            return Err(EngineError::Tensor { tensor: x.name().into(), reason: format!("group norm {self:?} does not fit shape {s:?}") });
        }
        expect_shape(gamma, &[self.channels], "group norm weight")?;
        expect_shape(beta, &[self.channels], "group norm bias")?;
        expect_shape(stats, &[s[0], self.groups, 2], "group norm stats")?;
        if stats.dtype() != DType::F32 {
            return Err(EngineError::Tensor { tensor: stats.name().into(), reason: "stats must be f32".into() });
        }
        same_dtype(&[x, gamma, beta])?;
        Ok(s)
    }

    /// Invocations per workgroup for groups of `per` elements: 64 up to
    /// [`SMALL_GROUP`] elements, 256 above. On lavapipe every invocation of a workgroup
    /// costs at each barrier of the reductions, whatever its share of the work; the UNet's
    /// groups at a small latent have a few hundred elements. CPU devices take one subgroup
    /// per group instead ([`GroupNorm::one_subgroup`]).
    pub fn workgroup(per: usize) -> u32 {
        if per <= SMALL_GROUP {
            64
        } else {
            256
        }
    }

    /// The subgroup size where a group is one workgroup of one subgroup: on CPU devices
    /// (lavapipe), where a subgroup is one SIMD register, a workgroup of several is run
    /// subgroup after subgroup with a context switch at each barrier. One subgroup per
    /// group needs no barrier, and a dispatch has as many workgroups as groups, enough
    /// for every core (4 images × 32 groups at the least in SD1.5).
    /// `DSTYLE_GN_ONE_SG=0` turns it off (read once; side-by-side timings).
    pub fn one_subgroup(dev: &Device) -> Option<u32> {
        static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        let off = *OFF.get_or_init(|| std::env::var("DSTYLE_GN_ONE_SG").is_ok_and(|v| v == "0"));
        let sg = dev.info().subgroup_size;
        (!off && dev.info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU && (4..=128).contains(&sg)).then_some(sg)
    }

    /// The kernel's workgroup size, and the subgroup size it requires (one subgroup per
    /// group: the device's) or `None`.
    fn spec(dev: &Device, per: usize, one_subgroup: bool) -> ([(&'static str, Spec); 2], Option<u32>) {
        let one = one_subgroup.then(|| dev.info().subgroup_size);
        let wg = one.unwrap_or_else(|| Self::workgroup(per));
        ([("WG", Spec::U32(wg)), ("ONE_SG", Spec::Bool(one.is_some()))], one)
    }

    /// Whole groups per dispatch so that each binding fits one descriptor range.
    fn group_chunks(&self, dev: &Device, x: &Tensor, s: [usize; 4]) -> Result<Vec<(usize, usize)>> {
        let total = s[0] * self.groups;
        let per = (s[1] / self.groups) * s[2] * s[3];
        let max = max_elems(dev, x) / per.max(1);
        if max == 0 {
            return Err(EngineError::Tensor {
                tensor: x.name().into(),
                reason: format!("one group of {per} elements exceeds one binding's range"),
            });
        }
        Ok((0..total.max(1)).step_by(max).map(|g0| (g0, max.min(total - g0.min(total)))).collect())
    }

    /// `y = [silu](groupnorm(x) · gamma + beta)`; writes `stats`.
    pub fn forward(&self, g: &mut Graph, name: &str, x: &Tensor, gamma: &Tensor, beta: &Tensor, y: &Tensor, stats: &Tensor) -> Result<()> {
        let one = Self::one_subgroup(g.device()).is_some();
        self.forward_with(g, name, x, gamma, beta, y, stats, one)
    }

    /// [`GroupNorm::forward`] with the workgroup chosen: one subgroup per group
    /// (`one_subgroup`, the default on CPU devices; taken with the `pairs` kernels only,
    /// whose sums go through block sums for a lane's long runs) or
    /// [`GroupNorm::workgroup`]'s invocations (the default elsewhere). Tests run both.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_with(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        y: &Tensor,
        stats: &Tensor,
        one_subgroup: bool,
    ) -> Result<()> {
        let s = self.check(x, gamma, beta, stats)?;
        expect_shape(y, &s, "group norm output")?;
        same_dtype(&[x, y])?;
        let dev = g.device().clone();
        let per = (s[1] / self.groups) * s[2] * s[3];
        let parts = self.group_chunks(&dev, x, s)?;
        let mut ranges = vec![];
        for &(g0, ng) in &parts {
            ranges.push((bound(x, g0 * per, ng * per, Access::Read)?, bound(y, g0 * per, ng * per, Access::Write)?));
        }
        let pairs = Self::pairs(&dev, x, ranges.iter().flat_map(|(a, b)| [a, b]));
        let (spec, sg) = Self::spec(&dev, per, one_subgroup && pairs);
        let k = dev.kernel_with("nn/group_norm", if pairs { "pairs" } else { variant_for(&dev, x)? }, &spec, sg)?;
        for (i, (&(g0, ng), (xr, yr))) in parts.iter().zip(ranges).enumerate() {
            let push = GnPush {
                ngroups: ng as u32,
                cpg: (s[1] / self.groups) as u32,
                hw: (s[2] * s[3]) as u32,
                groups: self.groups as u32,
                g_base: g0 as u32,
                eps_or_acc: self.eps.to_bits(),
                silu: u32::from(self.silu),
                pad: 0,
            };
            let nm = if parts.len() > 1 { format!("{name}.{i}") } else { name.to_string() };
            let pp = GnPairsPush { addr_x: 0, addr_y: 0, base: push };
            let rest = [("gamma", gamma.read()), ("beta", beta.read()), ("stats", stats.write())];
            crate::dispatch_ops(g, &nm, &k, groups_1d(ng as u64), pairs.then_some(&pp), &push, &[("x", xr), ("y", yr)], &rest)?;
        }
        Ok(())
    }

    /// `dx (+)= ∂L/∂x` given `dy = ∂L/∂y`, the forward's input `x` and its `stats`.
    pub fn backward_input(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        dy: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        stats: &Tensor,
        dx: &Tensor,
        accumulate: bool,
    ) -> Result<()> {
        let one = Self::one_subgroup(g.device()).is_some();
        self.backward_input_with(g, name, x, dy, gamma, beta, stats, dx, accumulate, one)
    }

    /// [`GroupNorm::backward_input`] with the workgroup chosen (see
    /// [`GroupNorm::forward_with`]).
    #[allow(clippy::too_many_arguments)]
    pub fn backward_input_with(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        dy: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        stats: &Tensor,
        dx: &Tensor,
        accumulate: bool,
        one_subgroup: bool,
    ) -> Result<()> {
        let acc = if accumulate { GnAcc::Accumulate } else { GnAcc::Overwrite };
        self.backward_impl(g, name, x, dy, gamma, beta, stats, dx, acc, one_subgroup).map(|_| ())
    }

    /// `dx = ∂L/∂x + addend` in one pass where the kernels can read the addend (the `pairs`
    /// kernels, CPU devices: by address, with x's layout and dtype), so that a gradient
    /// with a second contribution (a resnet's input, also its shortcut's) needs no sum
    /// of its own. Returns whether it did; when it returns false nothing was recorded and
    /// the caller writes ∂L/∂x and adds.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_input_onto(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        dy: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        stats: &Tensor,
        dx: &Tensor,
        addend: &Tensor,
    ) -> Result<bool> {
        let one = Self::one_subgroup(g.device()).is_some();
        self.backward_impl(g, name, x, dy, gamma, beta, stats, dx, GnAcc::Onto(addend), one)
    }

    #[allow(clippy::too_many_arguments)]
    fn backward_impl(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        dy: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        stats: &Tensor,
        dx: &Tensor,
        acc: GnAcc<'_>,
        one_subgroup: bool,
    ) -> Result<bool> {
        let s = self.check(x, gamma, beta, stats)?;
        expect_shape(dy, &s, "group norm output gradient")?;
        expect_shape(dx, &s, "group norm input gradient")?;
        same_dtype(&[x, dy, dx])?;
        let addend = match acc {
            GnAcc::Onto(a) => {
                if a.dtype() != dx.dtype() || a.shape() != dx.shape() {
                    return Ok(false);
                }
                Some(a)
            }
            _ => None,
        };
        let dev = g.device().clone();
        let per = (s[1] / self.groups) * s[2] * s[3];
        let parts = self.group_chunks(&dev, x, s)?;
        let mut ranges = vec![];
        for &(g0, ng) in &parts {
            ranges.push([
                bound(x, g0 * per, ng * per, Access::Read)?,
                bound(dy, g0 * per, ng * per, Access::Read)?,
                bound(dx, g0 * per, ng * per, Access::Write)?,
                // The addend, or x again (not read) where there is none.
                bound(addend.unwrap_or(x), g0 * per, ng * per, Access::Read)?,
            ]);
        }
        let pairs = Self::pairs(&dev, x, ranges.iter().flatten());
        if addend.is_some() && !pairs {
            return Ok(false);
        }
        let mode = match acc {
            GnAcc::Overwrite => 0,
            GnAcc::Accumulate => 1,
            GnAcc::Onto(_) => 2,
        };
        let (spec, sg) = Self::spec(&dev, per, one_subgroup && pairs);
        let k = dev.kernel_with("nn/group_norm_bwd", if pairs { "pairs" } else { variant_for(&dev, x)? }, &spec, sg)?;
        for (i, (&(g0, ng), [xr, dyr, dxr, pr])) in parts.iter().zip(ranges).enumerate() {
            let push = GnPush {
                ngroups: ng as u32,
                cpg: (s[1] / self.groups) as u32,
                hw: (s[2] * s[3]) as u32,
                groups: self.groups as u32,
                g_base: g0 as u32,
                eps_or_acc: mode,
                silu: u32::from(self.silu),
                pad: 0,
            };
            let nm = if parts.len() > 1 { format!("{name}.{i}") } else { name.to_string() };
            let pp = GnPairsBwdPush { addr_x: 0, addr_dy: 0, addr_dx: 0, addr_prev: 0, base: push };
            let rest = [("gamma", gamma.read()), ("beta", beta.read()), ("stats", stats.read())];
            if pairs {
                let ops = [("x", xr), ("dy", dyr), ("dx", dxr), ("prev", pr)];
                crate::dispatch_ops(g, &nm, &k, groups_1d(ng as u64), Some(&pp), &push, &ops, &rest)?;
            } else {
                let ops = [("x", xr), ("dy", dyr), ("dx", dxr)];
                crate::dispatch_ops(g, &nm, &k, groups_1d(ng as u64), None::<&GnPairsBwdPush>, &push, &ops, &rest)?;
            }
        }
        Ok(true)
    }
}

/// How the GroupNorm input gradient meets dx.
#[derive(Clone, Copy)]
enum GnAcc<'a> {
    /// dx = ∂L/∂x.
    Overwrite,
    /// dx += ∂L/∂x.
    Accumulate,
    /// dx = ∂L/∂x + the tensor (read only).
    Onto(&'a Tensor),
}

/// A GroupNorm (optionally with a fused SiLU) with its frozen affine weights.
#[derive(Debug, Clone)]
pub struct GroupNormW {
    /// Shape and epsilon.
    pub gn: GroupNorm,
    /// γ.
    pub w: Tensor,
    /// β.
    pub b: Tensor,
}

impl Net<'_> {
    /// `y = [silu](groupnorm(x))`. Input gradient: [`GroupNorm::backward_input`], reading
    /// the stats the forward saved.
    pub fn group_norm(&mut self, name: &str, n: &GroupNormW, x: &Tensor) -> Result<Tensor> {
        let [batch, ..] = dims4(x, "group norm input")?;
        let stats = self.tensor_f32(&format!("{name}.stats"), &[batch, n.gn.groups, 2]);
        let y = self.tensor(name, x.shape());
        n.gn.forward(self.g, name, x, &n.w, &n.b, &y, &stats)?;
        // A gradient x already has (a resnet's input gets its shortcut's first) is added by
        // the kernel as it writes dx (GroupNorm::backward_input_onto) where it can.
        let (nw, st, nw2, st2) = (n.clone(), stats.clone(), n.clone(), stats);
        self.unary_rule(
            name,
            x,
            &y,
            move |g, name, x, dy, dx| nw.gn.backward_input(g, name, x, dy, &nw.w, &nw.b, &st, dx, false),
            move |g, name, x, dy, dx, prev| nw2.gn.backward_input_onto(g, name, x, dy, &nw2.w, &nw2.b, &st2, dx, prev),
        );
        Ok(y)
    }
}

/// LayerNorm over the last dimension (`torch.nn.LayerNorm` with affine weights).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayerNorm {
    /// Width of the normalised (last) dimension.
    pub channels: usize,
    /// Variance epsilon (1e-5 in SD1.5's transformers and CLIP).
    pub eps: f32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct LnPush {
    rows: u32,
    c: u32,
    row_base: u32,
    eps_or_acc: u32,
}

/// [`LnPush`] after four addresses (variant `rows`: x, gamma, beta, y forward; x, dy,
/// gamma, dx backward).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct LnRowsPush {
    addr: [u64; 4],
    base: LnPush,
}

impl LayerNorm {
    /// The subgroup size of the `rows` variants (glsl/nn/layer_norm.comp: one subgroup per
    /// row) when they apply: [`crate::pair_loads`] for `ranges` and an even width.
    fn rows_variant<'a>(&self, dev: &Device, x: &Tensor, ranges: impl IntoIterator<Item = &'a Bound>) -> Option<u32> {
        let sg = dev.info().subgroup_size;
        let addressed = GemmLoads::for_dtype(dev, x.dtype()) == GemmLoads::Address;
        (self.channels % 2 == 0 && (1..=64).contains(&sg) && crate::pair_loads(addressed, x.dtype(), ranges.into_iter().map(|b| &b.range)))
            .then_some(sg)
    }

    /// Workgroups for `nr` rows: one per row, or `64 / sg` rows each in the `rows` variants.
    fn groups(nr: usize, sg: Option<u32>) -> [u32; 3] {
        groups_1d(match sg {
            Some(sg) => (nr as u64).div_ceil(64 / sg as u64),
            None => nr as u64,
        })
    }

    /// The f32 stats tensor `[rows, 2]` for an input of `rows` rows.
    pub fn stats(&self, device: &Device, name: &str, rows: usize) -> Result<Tensor> {
        Tensor::new(device, name, &[rows, 2], DType::F32)
    }

    fn check(&self, x: &Tensor, gamma: &Tensor, stats: &Tensor) -> Result<usize> {
        if x.shape().last() != Some(&self.channels) || self.channels == 0 {
            return Err(EngineError::Tensor {
                tensor: x.name().into(),
                reason: format!("layer norm over {} channels, shape {:?}", self.channels, x.shape()),
            });
        }
        let rows = x.len() / self.channels;
        expect_shape(gamma, &[self.channels], "layer norm weight")?;
        expect_shape(stats, &[rows, 2], "layer norm stats")?;
        if stats.dtype() != DType::F32 {
            return Err(EngineError::Tensor { tensor: stats.name().into(), reason: "stats must be f32".into() });
        }
        same_dtype(&[x, gamma])?;
        Ok(rows)
    }

    fn row_chunks(&self, dev: &Device, x: &Tensor, rows: usize) -> Vec<(usize, usize)> {
        let max = (max_elems(dev, x) / self.channels).max(1);
        (0..rows.max(1)).step_by(max).map(|r0| (r0, max.min(rows - r0.min(rows)))).collect()
    }

    /// `y = layernorm(x) · gamma + beta`; writes `stats`.
    pub fn forward(&self, g: &mut Graph, name: &str, x: &Tensor, gamma: &Tensor, beta: &Tensor, y: &Tensor, stats: &Tensor) -> Result<()> {
        let rows = self.check(x, gamma, stats)?;
        expect_shape(beta, &[self.channels], "layer norm bias")?;
        expect_shape(y, x.shape(), "layer norm output")?;
        same_dtype(&[x, beta, y])?;
        let dev = g.device().clone();
        let c = self.channels;
        let parts = self.row_chunks(&dev, x, rows);
        let mut ranges = vec![];
        for &(r0, nr) in &parts {
            ranges.push((bound(x, r0 * c, nr * c, Access::Read)?, bound(y, r0 * c, nr * c, Access::Write)?));
        }
        let weights = [gamma.read(), beta.read()];
        let sg = self.rows_variant(&dev, x, ranges.iter().flat_map(|(a, b)| [a, b]).chain(&weights));
        let k = match sg {
            Some(sg) => dev.kernel_with("nn/layer_norm", "rows", &[], Some(sg))?,
            None => dev.kernel("nn/layer_norm", variant_for(&dev, x)?, &[])?,
        };
        for (i, (&(r0, nr), (xr, yr))) in parts.iter().zip(ranges).enumerate() {
            let push = LnPush { rows: nr as u32, c: c as u32, row_base: r0 as u32, eps_or_acc: self.eps.to_bits() };
            let nm = if parts.len() > 1 { format!("{name}.{i}") } else { name.to_string() };
            let pp = LnRowsPush { addr: [0; 4], base: push };
            let ops = [("x", xr), ("gamma", gamma.read()), ("beta", beta.read()), ("y", yr)];
            crate::dispatch_ops(g, &nm, &k, Self::groups(nr, sg), sg.map(|_| &pp), &push, &ops, &[("stats", stats.write())])?;
        }
        Ok(())
    }

    /// `dx (+)= ∂L/∂x` given `dy`, the forward's input and its stats.
    pub fn backward_input(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        dy: &Tensor,
        gamma: &Tensor,
        stats: &Tensor,
        dx: &Tensor,
        accumulate: bool,
    ) -> Result<()> {
        let rows = self.check(x, gamma, stats)?;
        expect_shape(dy, x.shape(), "layer norm output gradient")?;
        expect_shape(dx, x.shape(), "layer norm input gradient")?;
        same_dtype(&[x, dy, dx])?;
        let dev = g.device().clone();
        let c = self.channels;
        let parts = self.row_chunks(&dev, x, rows);
        let mut ranges = vec![];
        for &(r0, nr) in &parts {
            ranges.push([
                bound(x, r0 * c, nr * c, Access::Read)?,
                bound(dy, r0 * c, nr * c, Access::Read)?,
                bound(dx, r0 * c, nr * c, Access::Write)?,
            ]);
        }
        let weights = [gamma.read()];
        let sg = self.rows_variant(&dev, x, ranges.iter().flatten().chain(&weights));
        let k = match sg {
            Some(sg) => dev.kernel_with("nn/layer_norm_bwd", "rows", &[], Some(sg))?,
            None => dev.kernel("nn/layer_norm_bwd", variant_for(&dev, x)?, &[])?,
        };
        for (i, (&(r0, nr), [xr, dyr, dxr])) in parts.iter().zip(ranges).enumerate() {
            let push = LnPush { rows: nr as u32, c: c as u32, row_base: r0 as u32, eps_or_acc: u32::from(accumulate) };
            let nm = if parts.len() > 1 { format!("{name}.{i}") } else { name.to_string() };
            let pp = LnRowsPush { addr: [0; 4], base: push };
            let ops = [("x", xr), ("dy", dyr), ("gamma", gamma.read()), ("dx", dxr)];
            crate::dispatch_ops(g, &nm, &k, Self::groups(nr, sg), sg.map(|_| &pp), &push, &ops, &[("stats", stats.read())])?;
        }
        Ok(())
    }
}

/// A LayerNorm with its frozen affine weights.
#[derive(Debug, Clone)]
pub struct LayerNormW {
    /// Width and epsilon.
    pub ln: LayerNorm,
    /// γ.
    pub w: Tensor,
    /// β.
    pub b: Tensor,
}

impl Net<'_> {
    /// `y = layernorm(x)` over the last dimension. Input gradient:
    /// [`LayerNorm::backward_input`], reading the stats the forward saved.
    pub fn layer_norm(&mut self, name: &str, n: &LayerNormW, x: &Tensor) -> Result<Tensor> {
        // A zero width is refused by the forward's check; max(1) only keeps this division sound.
        let rows = x.len() / n.ln.channels.max(1);
        let stats = self.tensor_f32(&format!("{name}.stats"), &[rows, 2]);
        let (nw, st) = (n.clone(), stats.clone());
        self.unary(
            name,
            x,
            x.shape(),
            |g, y| n.ln.forward(g, name, x, &n.w, &n.b, y, &stats),
            move |g, name, x, dy, dx| nw.ln.backward_input(g, name, x, dy, &nw.w, &st, dx, false),
        )
    }
}
