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
        let rows = self.rows(x, self.inp, "linear input")?;
        if self.rows(y, self.out, "linear output")? != rows {
            return Err(EngineError::Tensor {
                tensor: y.name().into(),
                reason: format!("{} rows, the input '{}' has {rows}", y.len() / self.out, x.name()),
            });
        }
        expect_shape(w, &[self.out, self.inp], "linear weight")?;
        same_dtype(&[x, w, y])?;
        if let Some(b) = bias {
            expect_shape(b, &[self.out], "linear bias")?;
            same_dtype(&[x, b])?;
        }
        // The bias goes into the GEMM's epilogue where the kernel takes one (the portable
        // by-address GEMM of CPU devices), else into one broadcast add over y.
        let mut fused = true;
        for (i, (r0, nr)) in row_chunks(g, x, rows, self.inp.max(self.out)).into_iter().enumerate() {
            let mut gm = Gemm::new(nr, self.out, self.inp).transposed(false, true);
            gm.beta = if accumulate { 1.0 } else { 0.0 };
            let xv = x.view(x.name(), r0 * self.inp, &[nr, self.inp])?;
            let yv = y.view(y.name(), r0 * self.out, &[nr, self.out])?;
            let nm = chunk_name(name, i, rows, nr);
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

    /// `dx (+)= dy W`: the gradient of [`Linear::forward`] with respect to `x`.
    pub fn backward_input(&self, g: &mut Graph, name: &str, dy: &Tensor, w: &Tensor, dx: &Tensor, accumulate: bool) -> Result<()> {
        let rows = self.rows(dy, self.out, "linear output gradient")?;
        if self.rows(dx, self.inp, "linear input gradient")? != rows {
            return Err(EngineError::Tensor {
                tensor: dx.name().into(),
                reason: format!("{} rows, the gradient '{}' has {rows}", dx.len() / self.inp, dy.name()),
            });
        }
        expect_shape(w, &[self.out, self.inp], "linear weight")?;
        same_dtype(&[dy, w, dx])?;
        for (i, (r0, nr)) in row_chunks(g, dy, rows, self.inp.max(self.out)).into_iter().enumerate() {
            let mut gm = Gemm::new(nr, self.inp, self.out);
            gm.beta = if accumulate { 1.0 } else { 0.0 };
            let dyv = dy.view(dy.name(), r0 * self.out, &[nr, self.out])?;
            let dxv = dx.view(dx.name(), r0 * self.inp, &[nr, self.inp])?;
            gm.record(g, &chunk_name(name, i, rows, nr), &dyv, w, &dxv)?;
        }
        Ok(())
    }

    /// Forward floating-point operations for `rows` rows.
    pub fn flops(&self, rows: usize) -> f64 {
        2.0 * (rows * self.inp * self.out) as f64
    }
}

/// A linear layer with its frozen weights.
#[derive(Debug, Clone)]
pub struct LinearW {
    /// Shape.
    pub lin: Linear,
    /// `[out, in]`.
    pub w: Tensor,
    /// `[out]`.
    pub b: Option<Tensor>,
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
