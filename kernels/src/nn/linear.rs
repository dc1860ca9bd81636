//! Linear layers `y = x Wᵀ + b` on `[rows, in]` activations with PyTorch's `[out, in]`
//! weights, and their input gradient `dx = dy W`: both are `core/gemm` calls (the
//! register-tiled GEMM), the bias a broadcast add. Weights are frozen: no dW, no db.
use super::expect_shape;
use crate::autodiff::Net;
use crate::core::gemm::Gemm;
use crate::core::{binary, BinaryOp, Broadcast};
use crate::same_dtype;
use dstyle_engine::{EngineError, Graph, Result, Tensor};

/// A linear layer's shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Linear {
    /// Input features.
    pub inp: usize,
    /// Output features.
    pub out: usize,
}

impl Linear {
    /// `inp → out` features.
    pub fn new(inp: usize, out: usize) -> Linear {
        Linear { inp, out }
    }

    fn rows(&self, t: &Tensor, width: usize, what: &str) -> Result<usize> {
        if t.shape().last() != Some(&width) {
            return Err(EngineError::Tensor {
                tensor: t.name().into(),
                reason: format!("{what}: last dimension must be {width}, shape {:?}", t.shape()),
            });
        }
        Ok(t.len() / width)
    }

    /// `y = x Wᵀ + b` (`y += ...` when `accumulate`, which fuses a residual add; the bias
    /// is then added once as well).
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
        let (rows, ldw) = self.check(x, w, bias, y)?;
        // The bias goes into the GEMM's epilogue where the kernel takes one (the portable
        // by-address GEMM of CPU devices), else into one broadcast add over y.
        let mut fused = true;
        for c in self.chunks(g, name, x, y, rows, ldw)? {
            let ChunkGemm { mut gm, nm, xv, yv, .. } = c;
            gm.beta = if accumulate { 1.0 } else { 0.0 };
            match bias {
                Some(b) => fused &= gm.record_bias(g, &nm, &xv, w, &yv, b)?,
                None => gm.record(g, &nm, &xv, w, &yv)?,
            }
        }
        if let (Some(b), false) = (bias, fused) {
            binary(g, &format!("{name}.bias"), BinaryOp::AddScaled, y, b, y, 1.0, 1.0, Some(Broadcast { len: self.out, div: 1 }))?;
        }
        Ok(())
    }

    /// The rows of `x` and the weight's row stride, after checking the shapes and dtypes.
    fn check(&self, x: &Tensor, w: &Tensor, bias: Option<&Tensor>, y: &Tensor) -> Result<(usize, usize)> {
        let rows = self.rows(x, self.inp, "linear input")?;
        if self.rows(y, self.out, "linear output")? != rows {
            return Err(EngineError::Tensor {
                tensor: y.name().into(),
                reason: format!("{} rows, the input '{}' has {rows}", y.len() / self.out, x.name()),
            });
        }
        let ldw = self.weight_stride(w)?;
        same_dtype(&[x, w, y])?;
        if let Some(b) = bias {
            expect_shape(b, &[self.out], "linear bias")?;
            same_dtype(&[x, b])?;
        }
        Ok((rows, ldw))
    }

    /// `y = x Wᵀ + b + addend` with the addend added in the GEMM's epilogue
    /// ([`Gemm::record_onto`]: the portable by-address kernels of CPU devices), the same
    /// f32 adds in the same order as [`Linear::forward`] and an add, so the same bits; the
    /// addend (y's shape and dtype) is only read. Returns false, recording nothing, where
    /// the epilogue does not take it.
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
        let (rows, ldw) = self.check(x, w, bias, y)?;
        if addend.dtype() != y.dtype() || addend.shape() != y.shape() {
            return Ok(false);
        }
        let chunks = self.chunks(g, name, x, y, rows, ldw)?;
        let addends = chunks.iter().map(|c| addend.view(addend.name(), c.r0 * self.out, &[c.nr, self.out])).collect::<Result<Vec<_>>>()?;
        // Every chunk or none: asked of each before any is recorded.
        if !chunks.iter().zip(&addends).all(|(c, av)| c.gm.takes_addend(g, &c.xv, &c.yv, bias, av)) {
            return Ok(false);
        }
        for (c, av) in chunks.iter().zip(&addends) {
            let applied = c.gm.record_onto(g, &c.nm, &c.xv, w, &c.yv, bias, av)?;
            debug_assert!(applied, "takes_addend and record_onto disagree on {}", c.nm);
        }
        Ok(true)
    }

    /// The row chunks of one product `y = x Wᵀ` whose slices fit one binding: each with
    /// its GEMM (beta 0), node name, first row, rows and views of x and y.
    fn chunks(&self, g: &Graph, name: &str, x: &Tensor, y: &Tensor, rows: usize, ldw: usize) -> Result<Vec<ChunkGemm>> {
        row_chunks(g, x, rows, self.inp.max(self.out))
            .into_iter()
            .enumerate()
            .map(|(i, (r0, nr))| {
                let mut gm = Gemm::new(nr, self.out, self.inp).transposed(false, true);
                gm.ldb = ldw;
                Ok(ChunkGemm {
                    gm,
                    nm: chunk_name(name, i, rows, nr),
                    r0,
                    nr,
                    xv: x.view(x.name(), r0 * self.inp, &[nr, self.inp])?,
                    yv: y.view(y.name(), r0 * self.out, &[nr, self.out])?,
                })
            })
            .collect()
    }

    /// `dx (+)= dy W`: the gradient of [`Linear::forward`] with respect to `x`.
    pub fn backward_input(&self, g: &mut Graph, name: &str, dy: &Tensor, w: &Tensor, dx: &Tensor, accumulate: bool) -> Result<()> {
        let rows = self.rows(dy, self.out, "linear output gradient")?;
        if self.rows(dx, self.inp, "linear input gradient")? != rows {
            return Err(EngineError::Tensor {
                tensor: dx.name().into(),
                reason: format!("{} rows, the gradient '{}' has {rows}", dx.len() / self.inp, dy.name()),
            });
        }
        let ldw = self.weight_stride(w)?;
        same_dtype(&[dy, w, dx])?;
        for (i, (r0, nr)) in row_chunks(g, dy, rows, self.inp.max(self.out)).into_iter().enumerate() {
            let mut gm = Gemm::new(nr, self.inp, self.out);
            gm.ldb = ldw;
            gm.beta = if accumulate { 1.0 } else { 0.0 };
            let dyv = dy.view(dy.name(), r0 * self.out, &[nr, self.out])?;
            let dxv = dx.view(dx.name(), r0 * self.inp, &[nr, self.inp])?;
            gm.record(g, &chunk_name(name, i, rows, nr), &dyv, w, &dxv)?;
        }
        Ok(())
    }

    /// The row stride of a weight `[out, ldw]`: `in`, or more where the rows are padded
    /// ([`LinearW::padded`]).
    fn weight_stride(&self, w: &Tensor) -> Result<usize> {
        match w.shape() {
            &[o, ld] if o == self.out && ld >= self.inp => Ok(ld),
            s => Err(EngineError::Tensor {
                tensor: w.name().into(),
                reason: format!("linear weight: expected shape [{}, {}] (or rows padded past {}), got {s:?}", self.out, self.inp, self.inp),
            }),
        }
    }

    /// The row stride [`LinearW::padded`] gives a weight of `inp` columns on a device:
    /// `inp + 16` where `inp` rows of f32 would put many rows in one cache set, else
    /// `inp`. On CPU devices the by-address GEMM reads, at each k, one element of each of
    /// 64 rows of the weight (a subgroup's 64 output columns): with a row of `inp` floats
    /// = `s` cache lines, those rows fall into 64 / gcd(s, 64) of the 64 sets of a 32 KiB
    /// 8-way L1, so from gcd(s, 64) = 8 (`inp` a multiple of 128) they evict each other
    /// before the next k reuses the line. On the 2-core AMD VM (`examples/gemm_tune`,
    /// `DSTYLE_TUNE_TRANS=nt`, 4096×256×K, interleaved runs): K = 1024 23.3–23.6 GFLOPS,
    /// K = 1040 48.6–49.0; K = 256 22–35, K = 272 31–44. GPUs keep `inp`.
    pub fn padded_stride(device: &dstyle_engine::Device, inp: usize) -> usize {
        let cpu = device.info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU;
        if cpu && device.addressable_buffers() {
            conflict_free_stride(inp)
        } else {
            inp
        }
    }

    /// Forward floating-point operations for `rows` rows.
    pub fn flops(&self, rows: usize) -> f64 {
        2.0 * (rows * self.inp * self.out) as f64
    }
}

/// `inp`, or `inp + 16` when rows of `inp` f32 are a multiple of 8 cache lines of 64
/// bytes (see [`Linear::padded_stride`]). `inp + 16` keeps the row a multiple of 16
/// elements (8-byte pairs, 16-byte vectors stay aligned) and makes it an odd number of
/// lines, so 64 consecutive rows fall into 64 different sets.
fn conflict_free_stride(inp: usize) -> usize {
    fn gcd(a: usize, b: usize) -> usize {
        if b == 0 {
            a
        } else {
            gcd(b, a % b)
        }
    }
    if inp % 16 == 0 && gcd(inp / 16, 64) >= 8 {
        inp + 16
    } else {
        inp
    }
}

/// A linear layer with its frozen weights.
#[derive(Debug, Clone)]
pub struct LinearW {
    /// Shape.
    pub lin: Linear,
    /// `[out, in]`, or `[out, ldw]` with rows padded past `in` ([`LinearW::padded`]).
    pub w: Tensor,
    /// `[out]`.
    pub b: Option<Tensor>,
}

impl LinearW {
    /// The layer with its weight rows padded to [`Linear::padded_stride`] (a copy on the
    /// device, the padding zero; the layer itself when no padding applies): what model
    /// loaders hold on CPU devices. The results are the same; only the weight's row
    /// stride differs.
    pub fn padded(self, dev: &dstyle_engine::Device) -> Result<LinearW> {
        let (inp, out) = (self.lin.inp, self.lin.out);
        let ld = Linear::padded_stride(dev, inp);
        if ld == inp || self.w.shape() != [out, inp] {
            return Ok(self);
        }
        let wp = Tensor::new(dev, self.w.name(), &[out, ld], self.w.dtype())?;
        let mut g = Graph::new(dev, &format!("{}.pad", self.w.name()));
        crate::core::fill(&mut g, &format!("{}.pad.zero", self.w.name()), &wp, 0.0)?;
        let st = crate::core::Strided4 {
            shape: [1, 1, out, inp],
            src_stride: [0, 0, inp, 1],
            dst_stride: [0, 0, ld, 1],
            src_offset: 0,
            dst_offset: 0,
        };
        crate::core::copy_strided(&mut g, &format!("{}.pad.rows", self.w.name()), &self.w, &wp, &st)?;
        g.build()?.run()?;
        Ok(LinearW { w: wp, ..self })
    }
}

impl Net<'_> {
    /// `y = x Wᵀ + b` on `[rows, in]` (any leading shape). Input gradient:
    /// [`Linear::backward_input`].
    pub fn linear(&mut self, name: &str, l: &LinearW, x: &Tensor) -> Result<Tensor> {
        l.lin.rows(x, l.lin.inp, "linear input")?;
        let mut shape = x.shape().to_vec();
        if let Some(last) = shape.last_mut() {
            *last = l.lin.out;
        }
        let lw = l.clone();
        self.unary(
            name,
            x,
            &shape,
            |g, y| l.lin.forward(g, name, x, &l.w, l.b.as_ref(), y, false),
            move |g, name, _x, dy, dx| lw.lin.backward_input(g, name, dy, &lw.w, dx, false),
        )
    }

    /// `y = linear(x) + residual` (a transformer block's residual connection), the add
    /// in the GEMM's epilogue where it takes one ([`Linear::forward_onto`]), else by an
    /// add node `{res_name}`. Gradients: the linear layer's input gradient to x, the
    /// output gradient itself to the residual.
    pub fn linear_add(&mut self, name: &str, l: &LinearW, x: &Tensor, residual: &Tensor, res_name: &str) -> Result<Tensor> {
        l.lin.rows(x, l.lin.inp, "linear input")?;
        let mut shape = x.shape().to_vec();
        if let Some(last) = shape.last_mut() {
            *last = l.lin.out;
        }
        let y = self.tensor(name, &shape);
        if !l.lin.forward_onto(self.g, name, x, &l.w, l.b.as_ref(), &y, residual)? {
            let h = self.linear(name, l, x)?;
            return self.add(res_name, &h, residual);
        }
        let lw = l.clone();
        self.unary_rule(
            name,
            x,
            &y,
            move |g, name, _x, dy, dx| lw.lin.backward_input(g, name, dy, &lw.w, dx, false),
            |_, _, _, _, _, _| Ok(false),
        );
        self.pass_through(res_name, &[residual], &y);
        Ok(y)
    }
}

/// One row chunk of a linear layer's product ([`Linear::chunks`]).
struct ChunkGemm {
    gm: Gemm,
    nm: String,
    r0: usize,
    nr: usize,
    xv: Tensor,
    yv: Tensor,
}

/// Row ranges whose `width`-wide slices fit one binding (`core/gemm` binds whole tensors).
fn row_chunks(g: &Graph, t: &Tensor, rows: usize, width: usize) -> Vec<(usize, usize)> {
    let max = (super::max_elems(g.device(), t) / width.max(1)).max(1);
    (0..rows.max(1)).step_by(max).map(|r0| (r0, max.min(rows - r0.min(rows)))).collect()
}

fn chunk_name(name: &str, i: usize, rows: usize, nr: usize) -> String {
    if nr < rows {
        format!("{name}.{i}")
    } else {
        name.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::conflict_free_stride;

    #[test]
    fn rows_that_share_cache_sets_are_padded() {
        // Multiples of 128 floats (8 lines) get 16 more; others stay.
        for (inp, want) in [(1024, 1040), (256, 272), (128, 144), (640, 656), (1280, 1296), (768, 784)] {
            assert_eq!(conflict_free_stride(inp), want, "{inp}");
        }
        for inp in [64, 320, 2880, 40, 33, 1000] {
            assert_eq!(conflict_free_stride(inp), inp, "{inp}");
        }
    }
}
