//! 2-D convolution (`glsl/nn/conv2d{,_bwd}.comp`): forward with bias and the gradient
//! with respect to the input, both implicit GEMMs (no im2col buffer, which at 512² would
//! be 9× the activation) in every kernel tier: `portable` in the register-tiled style of
//! `core/gemm`, `tiled` and `coopmat` on the shared tile multiply of
//! `glsl/include/tile_mma.glsl`.
use super::{bound, chunks, dims4, expect_shape, max_elems, Chunk};
use crate::autodiff::Net;
use crate::core::gemm::{pairs_rows_per_lane, tile_plan, GemmLoads, GemmPath, TileCfg};
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{Access, Device, EngineError, Graph, Kernel, KernelTier, Result, Spec, Tensor};
use std::sync::Arc;

/// Which kernel a convolution runs: the portable register tiling or a tile_mma tier.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvPlan {
    /// Portable tier with this register tiling.
    Portable(GemmPath),
    /// `tiled` tier with this tile.
    Tiled(TileCfg),
    /// `coopmat` tier (hardware or emulated backend, fixed 64 × 64 tile).
    Coopmat,
}

impl ConvPlan {
    /// [`ConvPlan::for_tier`] for activations of `dtype` (the portable loads follow
    /// [`GemmLoads::for_dtype`]).
    pub fn for_dtype(device: &Device, tier: KernelTier, dtype: dstyle_engine::DType) -> ConvPlan {
        match ConvPlan::for_tier(device, tier) {
            ConvPlan::Portable(p) => ConvPlan::Portable(GemmPath { loads: GemmLoads::for_dtype(device, dtype), ..p }),
            other => other,
        }
    }

    /// The plan of a tier on a device (its default register tiling or tile).
    pub fn for_tier(device: &Device, tier: KernelTier) -> ConvPlan {
        match tier {
            KernelTier::Portable => ConvPlan::Portable(GemmPath::for_device(device)),
            KernelTier::Tiled => ConvPlan::Tiled(TileCfg::for_device(device)),
            KernelTier::Coopmat => ConvPlan::Coopmat,
        }
    }
}

/// A convolution's fixed shape facts (weights `[cout, cin, kh, kw]`, NCHW activations).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2d {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Kernel height and width.
    pub k: [usize; 2],
    /// Stride (both directions).
    pub stride: usize,
    /// Zero padding `[top, bottom, left, right]`.
    pub pad: [usize; 4],
}

impl Conv2d {
    /// A `k`×`k` convolution with symmetric padding `pad`.
    pub fn new(cin: usize, cout: usize, k: usize, stride: usize, pad: usize) -> Conv2d {
        Conv2d { cin, cout, k: [k, k], stride, pad: [pad; 4] }
    }
    /// 3×3, stride 1, padding 1 (most SD convolutions).
    pub fn k3(cin: usize, cout: usize) -> Conv2d {
        Conv2d::new(cin, cout, 3, 1, 1)
    }
    /// 1×1 (shortcuts, attention projections in/out).
    pub fn k1(cin: usize, cout: usize) -> Conv2d {
        Conv2d::new(cin, cout, 1, 1, 0)
    }
    /// The VAE encoder's downsampler: 3×3 stride 2 after padding (left 0, right 1,
    /// top 0, bottom 1), as diffusers' `Downsample2D(padding=0)` applies `F.pad(x, (0,1,0,1))`.
    pub fn vae_down(c: usize) -> Conv2d {
        Conv2d { cin: c, cout: c, k: [3, 3], stride: 2, pad: [0, 1, 0, 1] }
    }
    /// Output height and width for an input of `h`×`w`.
    pub fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        let [pt, pb, pl, pr] = self.pad;
        let ho = (h + pt + pb).saturating_sub(self.k[0]) / self.stride + 1;
        let wo = (w + pl + pr).saturating_sub(self.k[1]) / self.stride + 1;
        (ho, wo)
    }
    /// Multiply-adds ×2 of the forward (and of the data backward) for `n` images of `h`×`w`.
    pub fn flops(&self, n: usize, h: usize, w: usize) -> f64 {
        let (ho, wo) = self.out_hw(h, w);
        2.0 * (n * self.cout * ho * wo) as f64 * (self.cin * self.k[0] * self.k[1]) as f64
    }
    fn weight_shape(&self) -> [usize; 4] {
        [self.cout, self.cin, self.k[0], self.k[1]]
    }
    fn check(&self, x_shape: [usize; 4], x: &Tensor, wt: &Tensor) -> Result<(usize, usize)> {
        expect_shape(wt, &self.weight_shape(), "conv2d weight")?;
        if x_shape[1] != self.cin {
            return Err(EngineError::Tensor {
                tensor: x.name().into(),
                reason: format!("conv2d expects {} input channels, shape is {x_shape:?}", self.cin),
            });
        }
        let [_, _, h, w] = x_shape;
        let [pt, pb, pl, pr] = self.pad;
        if self.stride == 0 || h + pt + pb < self.k[0] || w + pl + pr < self.k[1] {
            return Err(EngineError::Tensor {
                tensor: x.name().into(),
                reason: format!("conv2d {self:?} does not fit an input of {h}x{w}"),
            });
        }
        Ok(self.out_hw(h, w))
    }
    /// The kernel of `shader` for `plan` and the pixels × channels each workgroup covers.
    fn kernel(&self, dev: &Device, shader: &str, t: &Tensor, plan: ConvPlan, pair3: bool) -> Result<(Arc<Kernel>, (usize, usize))> {
        self.kernel_s2(dev, shader, t, plan, pair3, None)
    }

    /// [`Conv2d::kernel`]; `s2_x`: the stride-2 input gradient's pair kernel for the pixel
    /// phases with `px + pad_left == s2_x` (its spec constant `S2_X`).
    fn kernel_s2(
        &self,
        dev: &Device,
        shader: &str,
        t: &Tensor,
        plan: ConvPlan,
        pair3: bool,
        s2_x: Option<u32>,
    ) -> Result<(Arc<Kernel>, (usize, usize))> {
        // The tile tiers specialise on the kernel size and stride; the portable variants
        // read them from the push constants (one pipeline for every convolution shape).
        let shape = [("KH", Spec::U32(self.k[0] as u32)), ("KW", Spec::U32(self.k[1] as u32)), ("S", Spec::U32(self.stride as u32))];
        match plan {
            ConvPlan::Portable(path) => {
                let path = if pair3 { GemmPath { tn: PAIR3_TN, ..path } } else { path };
                let mut spec = vec![
                    ("SG", Spec::U32(path.sg)),
                    ("NSUB", Spec::U32(path.nsub)),
                    ("TN", Spec::U32(path.tn)),
                    ("local_size_x", Spec::U32(path.sg * path.nsub)),
                ];
                // The pair kernels' output (forward) or input (gradient) channels per lane:
                // the pair GEMM's rows per lane, for the same reason (each pixel pair, a
                // gather on lavapipe, feeds RPL times the multiply-adds). On the AMD Zen 3
                // VM, f32, best of two interleaved runs (`cargo bench --bench nn`,
                // `DSTYLE_BENCH_CONV`), RPL 1 → 2, forward / input gradient: 128→128 at 128²
                // 56.0 → 66.3 / 56.2 → 65.5 GFLOPS, 64→64 at 256² 54.1 → 63.3 / 54.2 → 63.1,
                // 512→512 at 32² 58.7 → 67.1 / 52.8 → 64.2, 320→320 at 64² even; the
                // forward's JIT 120 → 194 ms.
                let rpl = if pair3 { pairs_rows_per_lane(path.sg) } else { 1 };
                if rpl > 1 {
                    spec.push(("RPL", Spec::U32(rpl)));
                }
                // The pair kernels' stride-2 form (the downsamplers).
                if pair3 && self.stride == 2 {
                    spec.push(("PAIR_S2", Spec::Bool(true)));
                    if let Some(x) = s2_x {
                        spec.push(("S2_X", Spec::U32(x)));
                    }
                }
                let base = variant_for(dev, t)?;
                let variant = match (Self::addressed(path), base) {
                    (true, "f16") => "bda_f16",
                    (true, _) if pair3 => "bda_pair3",
                    (true, _) => "bda",
                    (false, v) => v,
                };
                let k = dev.kernel_with(shader, variant, &spec, Some(path.sg))?;
                Ok((k, ((path.sg * path.tn) as usize, (path.sg * path.nsub * rpl) as usize)))
            }
            ConvPlan::Tiled(cfg) => self.tile_kernel(dev, shader, t, KernelTier::Tiled, cfg, shape),
            ConvPlan::Coopmat => self.tile_kernel(dev, shader, t, KernelTier::Coopmat, TileCfg::SMALL, shape),
        }
    }

    /// Whether the `bda_pair3` variants apply (see glsl/nn/conv2d.comp): a 3×3, stride-1
    /// convolution with one column of padding on each side and an image width that
    /// [`PAIR3_TN`] divides, or a 3×3 stride-2 one with a left padding of 0 or 1 on an even
    /// width (`PAIR_S2`) whose output width `wo` [`PAIR3_TN`] divides (forward), or whose
    /// width 2 × [`PAIR3_TN`] divides with an even `wo` (input gradient, per phase); f32
    /// operands read by address, and every bound range of the pixel operand 8-byte aligned
    /// (the kernels read it as aligned pairs of elements; [`crate::pair_loads`]). `t` is that
    /// operand (x, or dy for the input gradient), of `c` channels of `plane` pixels, bound
    /// per chunk of `parts`. The weights `wt` are read as aligned pairs too (a kernel row's
    /// three from the two pairs that hold them): 8-byte aligned, with an even number of
    /// elements, so that no row's second pair reaches past the tensor.
    #[allow(clippy::too_many_arguments)]
    fn pair3(
        &self,
        plan: ConvPlan,
        t: &Tensor,
        wt: &Tensor,
        w: usize,
        wo: usize,
        forward: bool,
        parts: &[Chunk],
        c: usize,
        plane: usize,
    ) -> Result<bool> {
        let ConvPlan::Portable(path) = plan else { return Ok(false) };
        let mut ranges = vec![];
        for p in parts {
            ranges.push(bound_chunk(t, p.n0, p.nb, c, p.i0, p.ic, plane, Access::Read)?.range);
        }
        let tn = PAIR3_TN as usize;
        let s1 = self.stride == 1 && self.pad[2] == 1 && self.pad[3] == 1 && w % tn == 0;
        // Stride 2: the forward's lanes own TN output pixels (wo % TN); the input gradient's
        // own TN pixels of one phase (w % 2 TN: both phases' widths are w / 2) and read dy
        // rows as pairs (wo even).
        let s2 =
            self.stride == 2 && self.pad[2] <= 1 && w % 2 == 0 && if forward { wo % tn == 0 } else { w % (2 * tn) == 0 && wo % 2 == 0 };
        let wr = wt.read().range;
        ranges.push(wr.clone());
        let w_even = (wr.size / 4) % 2 == 0;
        Ok(crate::pair_loads(Self::addressed(path), t.dtype(), &ranges) && w_even && self.k == [3, 3] && (s1 || s2))
    }

    /// Whether the portable kernels read the input (or dy) and the weights by device
    /// address (`bda` variants; [`GemmLoads::AddressRows`] has no convolution tiling of
    /// its own and runs the `bda` one).
    fn addressed(path: GemmPath) -> bool {
        path.loads != GemmLoads::Bound
    }

    fn tile_kernel(
        &self,
        dev: &Device,
        shader: &str,
        t: &Tensor,
        tier: KernelTier,
        cfg: TileCfg,
        shape: [(&'static str, Spec); 3],
    ) -> Result<(Arc<Kernel>, (usize, usize))> {
        let plan = tile_plan(dev, shader, t, tier, cfg)?;
        let mut spec = plan.spec.clone();
        spec.extend(shape);
        let k = dev.kernel_with(shader, plan.variant, &spec, plan.subgroup)?;
        Ok((k, (plan.tile.1 as usize, plan.tile.0 as usize)))
    }

    /// `y = conv(x, w) + bias` (+ the previous `y` when `accumulate`, which fuses a
    /// residual add). `x: [n, cin, h, w]`, `y: [n, cout, ho, wo]`, `bias: [cout]`.
    pub fn forward(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        y: &Tensor,
        accumulate: bool,
    ) -> Result<()> {
        let plan = ConvPlan::for_dtype(g.device(), g.device().kernel_tier(), x.dtype());
        self.forward_plan(g, name, x, w, bias, y, accumulate, plan)
    }

    /// [`Conv2d::forward`] with an explicit register tiling (benchmarks and variant tests).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_with(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        y: &Tensor,
        accumulate: bool,
        path: GemmPath,
    ) -> Result<()> {
        self.forward_plan(g, name, x, w, bias, y, accumulate, ConvPlan::Portable(path))
    }

    /// [`Conv2d::forward`] with an explicit plan (tier tests and benchmarks).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_plan(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        y: &Tensor,
        accumulate: bool,
        plan: ConvPlan,
    ) -> Result<()> {
        self.forward_impl(g, name, x, w, bias, y, accumulate, None, plan).map(|_| ())
    }

    /// `y = conv(x, w) + bias + addend` with the addend added in the epilogue where the
    /// kernel can read it (the `bda_pair3` forms, CPU devices: by address, y's shape and
    /// dtype), so that a residual connection needs no pass of its own; the same sums in the
    /// same order as the forward and an add. Returns whether it did; when it returns false
    /// nothing was recorded and the caller runs the forward and adds.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_onto(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        y: &Tensor,
        addend: &Tensor,
    ) -> Result<bool> {
        if addend.dtype() != y.dtype() || addend.shape() != y.shape() {
            return Ok(false);
        }
        let plan = ConvPlan::for_dtype(g.device(), g.device().kernel_tier(), x.dtype());
        self.forward_impl(g, name, x, w, bias, y, false, Some(addend), plan)
    }

    #[allow(clippy::too_many_arguments)]
    fn forward_impl(
        &self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        y: &Tensor,
        accumulate: bool,
        addend: Option<&Tensor>,
        plan: ConvPlan,
    ) -> Result<bool> {
        let xs = dims4(x, "conv2d input")?;
        let (ho, wo) = self.check(xs, x, w)?;
        let [n, _, h, wd] = xs;
        expect_shape(y, &[n, self.cout, ho, wo], "conv2d output")?;
        same_dtype(&[x, w, y])?;
        if let Some(b) = bias {
            expect_shape(b, &[self.cout], "conv2d bias")?;
            same_dtype(&[x, b])?;
        }
        let dev = g.device().clone();
        let max = max_elems(&dev, x);
        let parts = chunks(n, self.cin, h * wd, self.cout, ho * wo, max, x.name())?;
        let pair3 = self.pair3(plan, x, w, wd, wo, true, &parts, self.cin, h * wd)?;
        if addend.is_some() && (!pair3 || !matches!(plan, ConvPlan::Portable(path) if Self::addressed(path))) {
            return Ok(false);
        }
        let (k, (tile_n, tile_m)) = self.kernel(&dev, "nn/conv2d", x, plan, pair3)?;
        for (i, c) in parts.iter().enumerate() {
            let first_in = c.i0 == 0;
            let last_in = c.i0 + c.ic == self.cin;
            let push = ConvPush {
                cin: c.ic as u32,
                h: h as u32,
                w: wd as u32,
                cout: c.oc as u32,
                ho: ho as u32,
                wo: wo as u32,
                pad_top: self.pad[0] as i32,
                pad_left: self.pad[2] as i32,
                cin_total: self.cin as u32,
                ci_base: c.i0 as u32,
                co_base: c.o0 as u32,
                x_img_stride: (self.cin * h * wd) as u32,
                y_img_stride: (self.cout * ho * wo) as u32,
                has_bias: u32::from(bias.is_some() && first_in),
                // Bit 0: y += (later input-channel chunks); bit 1: + the addend, in the last
                // chunk, after y's own (the adds of the forward and a separate add, in order).
                accumulate: u32::from(accumulate || !first_in) | (2 * u32::from(addend.is_some() && last_in)),
                kh: self.k[0] as u32,
                kw: self.k[1] as u32,
                s: self.stride as u32,
            };
            let xr = bound_chunk(x, c.n0, c.nb, self.cin, c.i0, c.ic, h * wd, Access::Read)?;
            let yr = bound_chunk(y, c.n0, c.nb, self.cout, c.o0, c.oc, ho * wo, Access::Write)?;
            let groups = [(ho * wo).div_ceil(tile_n) as u32, c.oc.div_ceil(tile_m) as u32, c.nb as u32];
            let nm = if parts.len() > 1 { format!("{name}.{i}") } else { name.to_string() };
            let bias_r = bias.unwrap_or(w).read();
            match plan {
                ConvPlan::Portable(path) if Self::addressed(path) => {
                    let push = ConvAddrPush { addr_x: 0, addr_w: 0, base: push, addr_res: 0 };
                    let mut addr = vec![(0, xr), (8, w.read())];
                    if let (Some(a), true) = (addend, last_in) {
                        let off = std::mem::offset_of!(ConvAddrPush, addr_res) as u32;
                        addr.push((off, bound_chunk(a, c.n0, c.nb, self.cout, c.o0, c.oc, ho * wo, Access::Read)?));
                    }
                    g.dispatch_addressed(&nm, &k, groups, &push, &[("bias", bias_r), ("y", yr)], &addr)?
                }
                _ => g.dispatch(&nm, &k, groups, &push, &[("x", xr), ("w", w.read()), ("bias", bias_r), ("y", yr)])?,
            }
        }
        Ok(true)
    }

    /// `dx = conv_transpose(dy, w)`: the gradient of [`Conv2d::forward`] with respect to
    /// its input (`dx += ...` when `accumulate`). `dy: [n, cout, ho, wo]`, `dx` the shape of x.
    pub fn backward_input(&self, g: &mut Graph, name: &str, dy: &Tensor, w: &Tensor, dx: &Tensor, accumulate: bool) -> Result<()> {
        let plan = ConvPlan::for_dtype(g.device(), g.device().kernel_tier(), dy.dtype());
        self.backward_input_plan(g, name, dy, w, dx, accumulate, plan)
    }

    /// [`Conv2d::backward_input`] with an explicit plan (tier tests and benchmarks).
    #[allow(clippy::too_many_arguments)]
    pub fn backward_input_plan(
        &self,
        g: &mut Graph,
        name: &str,
        dy: &Tensor,
        w: &Tensor,
        dx: &Tensor,
        accumulate: bool,
        plan: ConvPlan,
    ) -> Result<()> {
        let xs = dims4(dx, "conv2d input gradient")?;
        let (ho, wo) = self.check(xs, dx, w)?;
        let [n, _, h, wd] = xs;
        expect_shape(dy, &[n, self.cout, ho, wo], "conv2d output gradient")?;
        same_dtype(&[dy, w, dx])?;
        let dev = g.device().clone();
        let max = max_elems(&dev, dy);
        // Here the reduction runs over output channels and dx is written.
        let parts = chunks(n, self.cout, ho * wo, self.cin, h * wd, max, dy.name())?;
        let pair3 = self.pair3(plan, dy, w, wd, wo, false, &parts, self.cout, ho * wo)?;
        // The stride-2 pair kernel specialises on px + pad_left (see conv2d_bwd.comp).
        let s2 = pair3 && self.stride == 2;
        let (k, (tile_n, tile_m)) = self.kernel_s2(&dev, "nn/conv2d_bwd", dy, plan, pair3, s2.then_some(self.pad[2] as u32))?;
        let k_px1 = if s2 { Some(self.kernel_s2(&dev, "nn/conv2d_bwd", dy, plan, pair3, Some(self.pad[2] as u32 + 1))?.0) } else { None };
        for (i, c) in parts.iter().enumerate() {
            let push = ConvBwdPush {
                cin: c.oc as u32,
                h: h as u32,
                w: wd as u32,
                cout: c.ic as u32,
                ho: ho as u32,
                wo: wo as u32,
                pad_top: self.pad[0] as i32,
                pad_left: self.pad[2] as i32,
                cin_total: self.cin as u32,
                ci_base: c.o0 as u32,
                co_base: c.i0 as u32,
                dy_img_stride: (self.cout * ho * wo) as u32,
                dx_img_stride: (self.cin * h * wd) as u32,
                accumulate: u32::from(accumulate || c.i0 != 0),
                py: 0,
                px: 0,
                hc: 0,
                wc: 0,
                kh: self.k[0] as u32,
                kw: self.k[1] as u32,
                s: self.stride as u32,
            };
            // One dispatch per pixel phase (see conv2d_bwd.comp): each writes its own
            // pixels, so the phases never overlap.
            let st = self.stride;
            for py in 0..st.min(h) {
                for px in 0..st.min(wd) {
                    let (hc, wc) = ((h - py).div_ceil(st), (wd - px).div_ceil(st));
                    let push = ConvBwdPush { py: py as u32, px: px as u32, hc: hc as u32, wc: wc as u32, ..push };
                    let dyr = bound_chunk(dy, c.n0, c.nb, self.cout, c.i0, c.ic, ho * wo, Access::Read)?;
                    let dxr = bound_chunk(dx, c.n0, c.nb, self.cin, c.o0, c.oc, h * wd, Access::Write)?;
                    let groups = [(hc * wc).div_ceil(tile_n) as u32, c.oc.div_ceil(tile_m) as u32, c.nb as u32];
                    let mut nm = if parts.len() > 1 { format!("{name}.{i}") } else { name.to_string() };
                    if st > 1 {
                        nm = format!("{nm}.phase{py}{px}");
                    }
                    let k = if px == 1 { k_px1.as_ref().unwrap_or(&k) } else { &k };
                    match plan {
                        ConvPlan::Portable(path) if Self::addressed(path) => {
                            let push = ConvBwdAddrPush { addr_dy: 0, addr_w: 0, base: push, pad: 0 };
                            g.dispatch_addressed(&nm, k, groups, &push, &[("dx", dxr)], &[(0, dyr), (8, w.read())])?
                        }
                        _ => g.dispatch(&nm, k, groups, &push, &[("dy", dyr), ("w", w.read()), ("dx", dxr)])?,
                    }
                }
            }
        }
        Ok(())
    }
}

/// Pixels per lane of the `bda_pair3` kernels (adjacent, in one row): 8 against 4 was
/// 1.2–1.3× faster for 3×3 convolutions of 32 channels at 128² and 128 at 64² on lavapipe
/// (`cargo bench --bench nn`, `DSTYLE_BENCH_CONV`).
pub const PAIR3_TN: u32 = 8;

/// A convolution with its frozen weights (what a model holds; [`Net::conv`] applies it).
#[derive(Debug, Clone)]
pub struct ConvW {
    /// Shape.
    pub conv: Conv2d,
    /// `[cout, cin, kh, kw]`.
    pub w: Tensor,
    /// `[cout]`.
    pub b: Option<Tensor>,
}

impl Net<'_> {
    /// `conv(x) + residual` (a resnet's output: its second convolution plus the
    /// shortcut), the residual added in the convolution's epilogue where it can
    /// ([`Conv2d::forward_onto`]), else by an add node `{res_name}`. Gradients: the
    /// convolution's input gradient to x, the output gradient itself to the residual.
    pub fn conv_add(&mut self, name: &str, c: &ConvW, x: &Tensor, residual: &Tensor, res_name: &str) -> Result<Tensor> {
        let [n, _, h, w] = dims4(x, "conv2d input")?;
        let (ho, wo) = c.conv.out_hw(h, w);
        let y = self.tensor(name, &[n, c.conv.cout, ho, wo]);
        if !c.conv.forward_onto(self.g, name, x, &c.w, c.b.as_ref(), &y, residual)? {
            let h = self.conv(name, c, x)?;
            return self.add(res_name, residual, &h);
        }
        // The residual's gradient is the output's (pushed last: it runs first), the
        // convolution's input gradient as in Net::conv.
        let cw = c.clone();
        self.unary_rule(
            name,
            x,
            &y,
            move |g, name, _x, dy, dx| cw.conv.backward_input(g, name, dy, &cw.w, dx, false),
            |_, _, _, _, _, _| Ok(false),
        );
        self.pass_through(res_name, &[residual], &y);
        Ok(y)
    }

    /// `y = conv(x)`; `x: [n, cin, h, w]`. Input gradient: [`Conv2d::backward_input`].
    pub fn conv(&mut self, name: &str, c: &ConvW, x: &Tensor) -> Result<Tensor> {
        let [n, _, h, w] = dims4(x, "conv2d input")?;
        let (ho, wo) = c.conv.out_hw(h, w);
        let cw = c.clone();
        self.unary(
            name,
            x,
            &[n, c.conv.cout, ho, wo],
            |g, y| c.conv.forward(g, name, x, &c.w, c.b.as_ref(), y, false),
            move |g, name, _x, dy, dx| cw.conv.backward_input(g, name, dy, &cw.w, dx, false),
        )
    }
}

/// Binds images `n0..n0+nb` when they are whole (`cc == c`), else channels `c0..c0+cc`
/// of the single image `n0`.
fn bound_chunk(
    t: &Tensor,
    n0: usize,
    nb: usize,
    c: usize,
    c0: usize,
    cc: usize,
    plane: usize,
    access: Access,
) -> Result<dstyle_engine::Bound> {
    if cc == c {
        bound(t, n0 * c * plane, nb * c * plane, access)
    } else {
        bound(t, (n0 * c + c0) * plane, cc * plane, access)
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ConvPush {
    cin: u32,
    h: u32,
    w: u32,
    cout: u32,
    ho: u32,
    wo: u32,
    pad_top: i32,
    pad_left: i32,
    cin_total: u32,
    ci_base: u32,
    co_base: u32,
    x_img_stride: u32,
    y_img_stride: u32,
    has_bias: u32,
    accumulate: u32,
    // Kernel size and stride (read by the portable variants; the tile tiers specialise).
    kh: u32,
    kw: u32,
    s: u32,
}

/// [`ConvPush`] with the addresses of x and w first (variants `bda*`).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ConvAddrPush {
    addr_x: u64,
    addr_w: u64,
    base: ConvPush,
    /// The addend of the accumulate flags' bit 1 (`bda_pair3`; 0 otherwise).
    addr_res: u64,
}

/// [`ConvBwdPush`] with the addresses of dy and w first (variants `bda*`).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ConvBwdAddrPush {
    addr_dy: u64,
    addr_w: u64,
    base: ConvBwdPush,
    pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ConvBwdPush {
    cin: u32,
    h: u32,
    w: u32,
    cout: u32,
    ho: u32,
    wo: u32,
    pad_top: i32,
    pad_left: i32,
    cin_total: u32,
    ci_base: u32,
    co_base: u32,
    dy_img_stride: u32,
    dx_img_stride: u32,
    accumulate: u32,
    py: u32,
    px: u32,
    hc: u32,
    wc: u32,
    kh: u32,
    kw: u32,
    s: u32,
}
