//! Geometry-guided flash attention (SPEC.md §5), forward and backward: the `gga` variant
//! of the flash-attention kernels (`glsl/nn/attention_{fwd,bwd_dq,bwd_dkdv}.comp` with the
//! key/value side `glsl/include/attention_kv_gga.glsl`; `attention_bwd_delta.comp` as is).
//!
//! ## Semantics
//! N views (the batch), `heads` heads, nq = res² tokens per view (token t = y·res + x),
//! head_dim d. Q, K, V, O and their gradients: f32 `[N, heads, nq, d]`.
//! `grid`: f32 `[N, N, res, res, 2]`, grid[b][j][t] the align-corners normalised
//! (gx, gy) ∈ [−1, 1]² position in view j of view b's token t; `visible`: f32
//! `[N, N, res, res]`, 0/1 (an entry > 0.5 is visible). Both come from
//! [`crate::gga::Correspondences`].
//!
//! For view b the keys are the N·nq pairs (j, t), j-major (key index j·nq + t): K'(j, t)
//! is K_j's `[res, res, d]` map of the head bilinearly sampled at grid[b][j][t]
//! (align-corners, `sx = (gx+1)/2·(res−1)` clamped to `[0, res−1]`, the 4 neighbours
//! clamped to the token grid: for in-range grids exactly `grid_sample(align_corners=True)`),
//! V' likewise, and the key is masked (as by a −∞ bias) where visible[b][j][t] = 0. The
//! own view is read directly: key (b, t) is token t of K_b, always visible (grid[b][b]
//! and visible[b][b], the identity and 1, are not read). Then
//! `O_b = softmax(scale · Q_b K'ᵀ) V'` with scale 1/√d and the row logsumexp saved in
//! `lse` (f32 `[N, heads, nq]`) exactly as [`crate::attention::Attention`] does. Every
//! row sees at least its own view, so no row is fully masked.
//!
//! K'/V' are never materialised: each key lane samples its key once per tile.
//!
//! ## Backward
//! dQ as in the plain path (on the sampled keys), with TQ queries per lane as in the
//! forward. dK/dV: each key lane owns key (j, t) of
//! view b, computes the gradient of that sampled key as the plain kernel does, and
//! scatters it with the same 4 bilinear weights into dK_j / dV_j. The scatter adds into
//! fixed-point accumulators with 32-bit integer atomics (`glsl/include/fixed_accum.glsl`:
//! 2^-44 resolution, exact order-independent sums), zeroed by the op first and converted
//! to f32 after (`core/fixed_to_f32`), so dK/dV are bit-identical from run to run —
//! resumed runs and farm jobs reproduce (float atomics would not). Needs `shaderInt64`
//! ([`EngineError::MissingFeature`] otherwise). The grid and visibility get no gradient
//! (frozen geometry).
//!
//! ## Limits
//! f32 storage only (f16 would need f32 inputs to the accumulators). One
//! pipeline per kernel and head_dim (`gga` variant; N, res, heads and the scale are push
//! constants). Each tensor is bound whole (`maxStorageBufferRange`), N·heads ≤ 65,535
//! and head_dim ≤ [`MAX_HEAD_DIM`], as for the plain path.
use crate::attention::{AttentionGrads, AttentionPath, MAX_HEAD_DIM};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, Device, EngineError, Graph, Result, Spec, Tensor};

/// Shape and scale of one geometry-guided attention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GgaAttention {
    /// Views N (the batch).
    pub views: usize,
    /// Heads.
    pub heads: usize,
    /// Tokens per side (nq = res²).
    pub res: usize,
    /// Head dimension.
    pub head_dim: usize,
    /// Logit scale (default 1/√head_dim).
    pub scale: f32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct FixedPush {
    n: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GgaPush {
    heads: u32,
    nq: u32,
    scale: f32,
    causal: u32,
    nk: u32,
    views: u32,
    res: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct DeltaPush {
    rows: u32,
}

fn terr(t: &Tensor, reason: String) -> EngineError {
    EngineError::Tensor { tensor: t.name().into(), reason }
}

fn expect(t: &Tensor, what: &str, want: &[usize]) -> Result<()> {
    if t.dtype() != DType::F32 {
        return Err(terr(t, format!("geometry-guided attention {what} must be f32, it is {:?}", t.dtype())));
    }
    if t.shape() != want {
        return Err(terr(t, format!("geometry-guided attention {what} must have shape {want:?}, it has {:?}", t.shape())));
    }
    Ok(())
}

impl GgaAttention {
    /// N views of res×res tokens, `heads` heads of `head_dim`, scale 1/√head_dim.
    pub fn new(views: usize, heads: usize, res: usize, head_dim: usize) -> GgaAttention {
        GgaAttention { views, heads, res, head_dim, scale: 1.0 / (head_dim as f32).sqrt() }
    }

    /// Tokens (queries) per view, res².
    pub fn nq(&self) -> usize {
        self.res * self.res
    }

    /// Keys each view attends to, N·res².
    pub fn nk(&self) -> usize {
        self.views * self.nq()
    }

    /// Shape of Q, K, V, O and their gradients: `[N, heads, nq, head_dim]`.
    pub fn qshape(&self) -> [usize; 4] {
        [self.views, self.heads, self.nq(), self.head_dim]
    }

    /// Shape of the LSE and delta tensors: `[N, heads, nq]`.
    pub fn row_shape(&self) -> [usize; 3] {
        [self.views, self.heads, self.nq()]
    }

    /// Shape of the sampling grid: `[N, N, res, res, 2]`.
    pub fn grid_shape(&self) -> [usize; 5] {
        [self.views, self.views, self.res, self.res, 2]
    }

    /// Shape of the visibility: `[N, N, res, res]`.
    pub fn visible_shape(&self) -> [usize; 4] {
        [self.views, self.views, self.res, self.res]
    }

    /// Forward floating-point operations (QK'ᵀ and PV over all N·nq keys, masked or not;
    /// the bilinear sampling not counted).
    pub fn flops_forward(&self) -> f64 {
        4.0 * (self.views * self.heads) as f64 * self.nq() as f64 * self.nk() as f64 * self.head_dim as f64
    }

    /// Backward floating-point operations, 2.5× the forward (FlashAttention-2's count).
    pub fn flops_backward(&self) -> f64 {
        2.5 * self.flops_forward()
    }

    fn check(&self, dev: &Device, q: &Tensor, k: &Tensor, v: &Tensor, grid: &Tensor, visible: &Tensor) -> Result<()> {
        if self.head_dim == 0 || self.head_dim > MAX_HEAD_DIM {
            return Err(terr(q, format!("head_dim {} outside 1..={MAX_HEAD_DIM}", self.head_dim)));
        }
        if self.views * self.heads > dev.info().max_workgroup_count[1] as usize {
            return Err(terr(q, format!("views·heads = {} exceeds the device's y workgroup limit", self.views * self.heads)));
        }
        if self.nk() > u32::MAX as usize / 2 {
            return Err(terr(q, format!("{} keys per view do not fit 32-bit indices", self.nk())));
        }
        let qs = self.qshape();
        expect(q, "Q", &qs)?;
        expect(k, "K", &qs)?;
        expect(v, "V", &qs)?;
        expect(grid, "grid", &self.grid_shape())?;
        expect(visible, "visibility", &self.visible_shape())?;
        Ok(())
    }

    fn spec(&self, path: AttentionPath) -> Vec<(&'static str, Spec)> {
        vec![
            ("SG", Spec::U32(path.sg)),
            ("NSUB", Spec::U32(path.nsub)),
            ("HEAD_DIM", Spec::U32(self.head_dim as u32)),
            ("local_size_x", Spec::U32(path.sg * path.nsub)),
        ]
    }

    fn push(&self) -> GgaPush {
        GgaPush {
            heads: self.heads as u32,
            nq: self.nq() as u32,
            scale: self.scale,
            causal: 0,
            nk: self.nk() as u32,
            views: self.views as u32,
            res: self.res as u32,
        }
    }

    /// Adds the forward: `o` and the row logsumexp `lse` (see the module doc).
    pub fn forward(
        &self,
        g: &mut Graph,
        name: &str,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        grid: &Tensor,
        visible: &Tensor,
        o: &Tensor,
        lse: &Tensor,
    ) -> Result<()> {
        let path = AttentionPath::for_device(g.device());
        self.forward_with(g, name, q, k, v, grid, visible, o, lse, path)
    }

    /// [`GgaAttention::forward`] with an explicit path.
    pub fn forward_with(
        &self,
        g: &mut Graph,
        name: &str,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        grid: &Tensor,
        visible: &Tensor,
        o: &Tensor,
        lse: &Tensor,
        path: AttentionPath,
    ) -> Result<()> {
        let dev = g.device().clone();
        self.check(&dev, q, k, v, grid, visible)?;
        expect(o, "O", &self.qshape())?;
        expect(lse, "LSE", &self.row_shape())?;
        if self.views * self.heads * self.nq() == 0 {
            return Ok(());
        }
        let tq = path.tq_for(self.head_dim);
        let mut spec = self.spec(path);
        spec.push(("TQ", Spec::U32(tq)));
        let kern = dev.kernel_with("nn/attention_fwd", "gga", &spec, Some(path.sg))?;
        let groups = [self.nq().div_ceil((path.sg * path.nsub * tq) as usize) as u32, (self.views * self.heads) as u32, 1];
        g.dispatch(
            name,
            &kern,
            groups,
            &self.push(),
            &[
                ("q", q.read()),
                ("k", k.read()),
                ("v", v.read()),
                ("grid", grid.read()),
                ("vis", visible.read()),
                ("o", o.write()),
                ("lse", lse.write()),
            ],
        )
    }

    /// Adds the backward: given the forward's `o`, `lse` and `grads.dout`, writes dQ and
    /// (zero-filled, then scattered) dK and dV. Nodes `{name}.delta`, `{name}.dq`,
    /// `{name}.dk.zero`, `{name}.dv.zero`, `{name}.dkdv`.
    pub fn backward(
        &self,
        g: &mut Graph,
        name: &str,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        grid: &Tensor,
        visible: &Tensor,
        o: &Tensor,
        lse: &Tensor,
        grads: AttentionGrads<'_>,
    ) -> Result<()> {
        let path = AttentionPath::for_device(g.device());
        self.backward_with(g, name, q, k, v, grid, visible, o, lse, grads, path)
    }

    /// [`GgaAttention::backward`] with an explicit path.
    pub fn backward_with(
        &self,
        g: &mut Graph,
        name: &str,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        grid: &Tensor,
        visible: &Tensor,
        o: &Tensor,
        lse: &Tensor,
        grads: AttentionGrads<'_>,
        path: AttentionPath,
    ) -> Result<()> {
        let dev = g.device().clone();
        self.check(&dev, q, k, v, grid, visible)?;
        let qs = self.qshape();
        expect(o, "O", &qs)?;
        expect(grads.dout, "dO", &qs)?;
        expect(grads.dq, "dQ", &qs)?;
        expect(grads.dk, "dK", &qs)?;
        expect(grads.dv, "dV", &qs)?;
        expect(lse, "LSE", &self.row_shape())?;
        expect(grads.delta, "delta", &self.row_shape())?;
        if !dev.features().shader_int64 {
            return Err(EngineError::MissingFeature {
                device: dev.info().name.clone(),
                what: format!(
                    "64-bit integers in shaders, which the geometry-guided attention backward needs for its deterministic \
                     dK/dV scatter ('{}', '{}')",
                    grads.dk.name(),
                    grads.dv.name()
                ),
            });
        }
        let rows = self.views * self.heads * self.nq();
        if rows == 0 {
            return Ok(());
        }
        let spec = self.spec(path);
        let push = self.push();
        let bh = (self.views * self.heads) as u32;
        let lanes = (path.sg * path.nsub) as usize;
        let kd = dev.kernel("nn/attention_bwd_delta", "", &[("HEAD_DIM", Spec::U32(self.head_dim as u32))])?;
        g.dispatch(
            &format!("{name}.delta"),
            &kd,
            groups_1d(rows.div_ceil(64) as u64),
            &DeltaPush { rows: rows as u32 },
            &[("o", o.read()), ("dout", grads.dout.read()), ("delta", grads.delta.write())],
        )?;
        // dQ with TQ queries per lane like the forward: every sampled K/V element (a 4-tap
        // gather) then feeds TQ queries (on llvmpipe TQ = 1 made dQ 3× the forward).
        let tq = path.tq_for(self.head_dim);
        let mut qspec = spec.clone();
        qspec.push(("TQ", Spec::U32(tq)));
        let kq = dev.kernel_with("nn/attention_bwd_dq", "gga", &qspec, Some(path.sg))?;
        g.dispatch(
            &format!("{name}.dq"),
            &kq,
            [self.nq().div_ceil(lanes * tq as usize) as u32, bh, 1],
            &push,
            &[
                ("q", q.read()),
                ("k", k.read()),
                ("v", v.read()),
                ("grid", grid.read()),
                ("vis", visible.read()),
                ("dout", grads.dout.read()),
                ("lse", lse.read()),
                ("delta", grads.delta.read()),
                ("dq", grads.dq.write()),
            ],
        )?;
        // Deterministic scatter: fixed-point accumulators (two u32 words per element),
        // zeroed, scattered into, then converted to f32 (glsl/include/fixed_accum.glsl).
        let mut acc_shape = qs.to_vec();
        acc_shape.push(2);
        let acc_k = Tensor::transient(&dev, &format!("{name}.dk.fixed"), &acc_shape, DType::U32);
        let acc_v = Tensor::transient(&dev, &format!("{name}.dv.fixed"), &acc_shape, DType::U32);
        g.fill(&format!("{name}.dk.zero"), acc_k.range(), 0)?;
        g.fill(&format!("{name}.dv.zero"), acc_v.range(), 0)?;
        let kk = dev.kernel_with("nn/attention_bwd_dkdv", "gga", &spec, Some(path.sg))?;
        g.dispatch(
            &format!("{name}.dkdv"),
            &kk,
            [self.nk().div_ceil(lanes) as u32, bh, 1],
            &push,
            &[
                ("q", q.read()),
                ("k", k.read()),
                ("v", v.read()),
                ("grid", grid.read()),
                ("vis", visible.read()),
                ("dout", grads.dout.read()),
                ("lse", lse.read()),
                ("delta", grads.delta.read()),
                ("dk", acc_k.write()),
                ("dv", acc_v.write()),
            ],
        )?;
        let kc = dev.kernel("core/fixed_to_f32", "", &[])?;
        let n = grads.dk.len();
        for (acc, out, what) in [(&acc_k, grads.dk, "dk"), (&acc_v, grads.dv, "dv")] {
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
}
