//! Batched strided GEMM (`glsl/core/gemm.comp`) with transposes, f32 or f16 storage
//! (f32 accumulation).
use crate::{same_dtype, variant_for};
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{Device, EngineError, Graph, Result, Spec, Tensor};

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
}

impl GemmPath {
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
        GemmPath { sg, nsub, tn }
    }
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

impl Gemm {
    /// Adds the GEMM to the graph.
    pub fn record(&self, g: &mut Graph, name: &str, a: &Tensor, b: &Tensor, c: &Tensor) -> Result<()> {
        let path = GemmPath::for_device(g.device());
        self.record_with(g, name, a, b, c, path)
    }

    /// Adds the GEMM with an explicit path (benchmarks and variant tests).
    pub fn record_with(&self, g: &mut Graph, name: &str, a: &Tensor, b: &Tensor, c: &Tensor, path: GemmPath) -> Result<()> {
        same_dtype(&[a, b, c])?;
        let (ar, ac) = if self.trans_a { (self.k, self.m) } else { (self.m, self.k) };
        let (br, bcn) = if self.trans_b { (self.n, self.k) } else { (self.k, self.n) };
        self.check(a, ar, ac, self.lda, self.stride_a, "A")?;
        self.check(b, br, bcn, self.ldb, self.stride_b, "B")?;
        self.check(c, self.m, self.n, self.ldc, self.stride_c, "C")?;
        let dev = g.device().clone();
        if self.batch > dev.info().max_workgroup_count[2] as usize {
            return Err(EngineError::Tensor {
                tensor: c.name().into(),
                reason: format!("batch {} exceeds the device's z workgroup limit", self.batch),
            });
        }
        let spec = [
            ("SG", Spec::U32(path.sg)),
            ("NSUB", Spec::U32(path.nsub)),
            ("TN", Spec::U32(path.tn)),
            ("TRANS_A", Spec::Bool(self.trans_a)),
            ("TRANS_B", Spec::Bool(self.trans_b)),
            ("local_size_x", Spec::U32(path.sg * path.nsub)),
        ];
        let k = dev.kernel_with("core/gemm", variant_for(&dev, a)?, &spec, Some(path.sg))?;
        let push = GemmPush {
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
        };
        let gx = self.n.div_ceil((path.sg * path.tn) as usize) as u32;
        let gy = self.m.div_ceil((path.sg * path.nsub) as usize) as u32;
        g.dispatch(name, &k, [gx, gy, self.batch as u32], &push, &[("a", a.read()), ("b", b.read()), ("c", c.write())])
    }
}
