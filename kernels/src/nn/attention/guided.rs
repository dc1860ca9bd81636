//! The geometry-guided key side of [`Attention`] (docs/method.md §5; module doc of
//! [`super`]): its checks, push tail and bindings (`glsl/include/attention_kv_guided.glsl`),
//! and the deterministic dK/dV scatter.
//!
//! ## Why fixed point
//! Several sampled keys of one view, and every reference view, touch one source texel, so
//! dK/dV are sums scattered from many lanes. The scatter adds into fixed-point
//! accumulators with 32-bit integer atomics (`glsl/include/fixed_accum.glsl`: 2^-44
//! resolution, exact order-independent sums), zeroed first and converted to f32 after
//! (`core/fixed_to_f32`), so dK/dV are bit-identical from run to run: resumed runs and
//! farm jobs reproduce (float atomics would not). Needs `shaderInt64`.
use super::{expect, terr, Attention, AttentionGrads, AttentionIo, AttnPushHeader};
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, Bound, DType, Device, EngineError, Graph, Result, Tensor};

/// The shader variant of the guided key side (`// @variant guided: ATTN_KEYS_GUIDED`,
/// `guided_f16` with f16 storage).
pub(super) fn variant(f16: bool) -> &'static str {
    if f16 {
        "guided_f16"
    } else {
        "guided"
    }
}

/// Push constants with guided keys: the common header (its nk = views·nq) and the view
/// geometry.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(super) struct GuidedPush {
    header: AttnPushHeader,
    views: u32,
    res: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct FixedPush {
    n: u32,
}

/// A checked guided key side: the geometry tensors and the view layout.
pub(super) struct Geometry<'a> {
    grid: &'a Tensor,
    visible: &'a Tensor,
    views: usize,
    res: usize,
    /// f16 storage (Q, K, V and their gradients).
    pub(super) f16: bool,
}

impl<'a> Geometry<'a> {
    /// Checks what only guided keys require of `a` and `io`: f32 or f16 storage (one for
    /// Q, K and V), a square token grid, nk = batch·nq, no causal mask, 32-bit key indices
    /// and the geometry's shapes.
    pub(super) fn check(dev: &Device, a: &Attention, io: &AttentionIo<'a>, grid: &'a Tensor, visible: &'a Tensor) -> Result<Geometry<'a>> {
        same_dtype(&[io.q, io.k, io.v])?;
        let f16 = variant_for(dev, io.q)? == "f16";
        let res = (a.nq as f64).sqrt().round() as usize;
        if res * res != a.nq {
            return Err(terr(io.q, format!("geometry-guided attention needs res² queries per view, {} is not a square", a.nq)));
        }
        if a.nk != a.batch * a.nq {
            return Err(terr(
                io.k,
                format!("geometry-guided attention sees views·nq = {} keys per view, the shape says nk = {}", a.batch * a.nq, a.nk),
            ));
        }
        if a.causal {
            return Err(terr(io.q, "geometry-guided attention has no causal mode".into()));
        }
        if a.nk > u32::MAX as usize / 2 {
            return Err(terr(io.q, format!("{} keys per view do not fit 32-bit indices", a.nk)));
        }
        let views = a.batch;
        expect(grid, "grid", &[views, views, res, res, 2], DType::F32)?;
        expect(visible, "visibility", &[views, views, res, res], DType::F32)?;
        Ok(Geometry { grid, visible, views, res, f16 })
    }

    /// Fails where the device cannot run the deterministic scatter.
    pub(super) fn check_backward(&self, dev: &Device, grads: &AttentionGrads<'_>) -> Result<()> {
        if dev.features().shader_int64 {
            return Ok(());
        }
        Err(EngineError::MissingFeature {
            device: dev.info().name.clone(),
            what: format!(
                "64-bit integers in shaders, which the geometry-guided attention backward needs for its deterministic dK/dV \
                 scatter ('{}', '{}')",
                grads.dk.name(),
                grads.dv.name()
            ),
        })
    }

    /// The push block for a header.
    pub(super) fn push(&self, header: AttnPushHeader) -> GuidedPush {
        GuidedPush { header, views: self.views as u32, res: self.res as u32 }
    }

    /// The key-side bindings besides K and V.
    pub(super) fn bindings(&self) -> [(&'static str, Bound); 2] {
        [("grid", self.grid.read()), ("vis", self.visible.read())]
    }

    /// Zeroed fixed-point accumulators for dK and dV (two u32 words per element).
    pub(super) fn accumulators(&self, g: &mut Graph, dev: &Device, name: &str, dk: &Tensor) -> Result<[Tensor; 2]> {
        let mut shape = dk.shape().to_vec();
        shape.push(2);
        let acc = ["dk", "dv"].map(|w| Tensor::transient(dev, &format!("{name}.{w}.fixed"), &shape, DType::U32));
        for (a, w) in acc.iter().zip(["dk", "dv"]) {
            g.fill(&format!("{name}.{w}.zero"), a.range(), 0)?;
        }
        Ok(acc)
    }
}

/// The materialised form of guided keys (`glsl/nn/attention_guided_keys.comp`): on CPU
/// devices a guided call runs as plain attention over sampled keys K', V' (batch, heads,
/// nk, head_dim) with a bias that masks the invisible ones, then scatters the plain
/// backward's dK', dV' into dK, dV. The fused kernels read 4 bilinear taps per key element
/// for every tile of queries, and on lavapipe each of those loads is a gather or a per-lane
/// loop; sampled once, a tile is one row per lane, read as pairs by the plain `pairs`
/// kernels. The same sampling, masks, deterministic scatter and results (the blend is the
/// same expression); N times K's memory for K', V' and their gradients (transient).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct KeysPush {
    base: GuidedPush,
    head_dim: u32,
}

/// The sampling's push block: [`KeysPush`] and the addresses of K, V, K', V' (filled in
/// by the graph; u32 words, so that the struct has the shader block's size).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SamplePush {
    keys: KeysPush,
    addr: [u32; 8],
}

/// Sampled keys of one call: K', V' and the mask bias.
pub(super) struct Sampled {
    pub(super) k: Tensor,
    pub(super) v: Tensor,
    pub(super) bias: Tensor,
}

impl Geometry<'_> {
    /// Whether K' fits one binding (the sampling writes it, the scatter reads dK', both
    /// through bindings).
    pub(super) fn fits(&self, dev: &Device, a: &Attention) -> bool {
        let bytes = (a.batch * a.heads * a.nk * a.head_dim * 4) as u64;
        bytes <= dev.info().max_storage_buffer_range
    }

    /// One dispatch of `nn/attention_guided_keys` (`variant`): a lane per (view, head,
    /// key), the geometry bound besides `own`; `addressed`: the sampling's K, V, K', V'.
    #[allow(clippy::too_many_arguments)]
    fn keys_dispatch(
        &self,
        g: &mut Graph,
        a: &Attention,
        header: AttnPushHeader,
        node: &str,
        variant: &str,
        own: &[(&str, Bound)],
        addressed: Option<[Bound; 4]>,
    ) -> Result<()> {
        let kern = g.device().kernel("nn/attention_guided_keys", variant, &[])?;
        let mut bindings = self.bindings().to_vec();
        bindings.extend_from_slice(own);
        let push = KeysPush { base: self.push(header), head_dim: a.head_dim as u32 };
        let groups = [a.nk.div_ceil(64) as u32, (a.batch * a.heads) as u32, 1];
        match addressed {
            None => g.dispatch(node, &kern, groups, &push, &bindings),
            Some(ops) => {
                let at: Vec<(u32, Bound)> = ops.into_iter().enumerate().map(|(i, b)| (32 + 8 * i as u32, b)).collect();
                g.dispatch_addressed(node, &kern, groups, &SamplePush { keys: push, addr: [0; 8] }, &bindings, &at)
            }
        }
    }

    /// Adds node `{name}.keys`: samples K', V' and the bias from `io`'s K and V.
    pub(super) fn sample(&self, g: &mut Graph, a: &Attention, header: AttnPushHeader, name: &str, io: &AttentionIo<'_>) -> Result<Sampled> {
        let shape = [a.batch, a.heads, a.nk, a.head_dim];
        let dev = g.device().clone();
        let t = |w: &str, s: &[usize]| Tensor::transient(&dev, &format!("{name}.keys.{w}"), s, DType::F32);
        let out = Sampled { k: t("k", &shape), v: t("v", &shape), bias: t("bias", &[a.batch, a.nk]) };
        let addressed = [io.k.read(), io.v.read(), out.k.write(), out.v.write()];
        self.keys_dispatch(g, a, header, &format!("{name}.keys"), "", &[("bias", out.bias.write())], Some(addressed))?;
        Ok(out)
    }

    /// Adds node `{name}.scatter`: dK', dV' of the sampled keys into the accumulators of
    /// dK, dV (zeroed by [`Geometry::accumulators`]), through this geometry.
    pub(super) fn scatter(
        &self,
        g: &mut Graph,
        a: &Attention,
        header: AttnPushHeader,
        name: &str,
        d: [&Tensor; 2],
        acc: &[Tensor; 2],
    ) -> Result<()> {
        let own = [("dks", d[0].read()), ("dvs", d[1].read()), ("dk_fixed", acc[0].write()), ("dv_fixed", acc[1].write())];
        self.keys_dispatch(g, a, header, &format!("{name}.scatter"), "scatter", &own, None)
    }
}

/// Converts the filled accumulators into the gradients (f32, or f16 storage).
pub(super) fn convert(g: &mut Graph, dev: &Device, name: &str, acc: &[Tensor; 2], dk: &Tensor, dv: &Tensor) -> Result<()> {
    let kc = dev.kernel("core/fixed_to_f32", variant_for(dev, dk)?, &[])?;
    let n = dk.len();
    for (acc, out, what) in [(&acc[0], dk, "dk"), (&acc[1], dv, "dv")] {
        g.dispatch(
            &format!("{name}.{what}.convert"),
            &kc,
            groups_1d(n.div_ceil(256) as u64),
            &FixedPush { n: n as u32 },
            &[("acc", acc.read()), ("out_", out.write())],
        )?;
    }
    Ok(())
}
