//! Rules of the attention op ([`crate::nn::attention`]): flash attention with plain or
//! geometry-guided keys (one rule, [`Net::flash`]), whose backwards recompute the probabilities
//! from the saved logsumexp, and the materialised path for head dims the flash kernels do
//! not take. Each has three inputs (Q, K, V), so they are written out rather than with
//! [`Net::unary`].
use super::{Attention, AttentionGrads, AttentionIo, Keys};
use crate::autodiff::Net;
use crate::core::gemm::Gemm;
use crate::nn::softmax::{softmax, softmax_backward};
use dstyle_engine::{DType, Result, Tensor};

/// Plain keys without a bias, or guided keys sampled at `grid` where `visible`.
fn keys_of<'a>(guided: Option<(&'a Tensor, &'a Tensor)>) -> Keys<'a> {
    match guided {
        None => Keys::Plain { bias: None },
        Some((grid, visible)) => Keys::Guided { grid, visible },
    }
}

impl Net<'_> {
    /// Softmax attention `o = softmax(q kᵀ/√d) v` on `[B, H, T, D]` tensors (flash
    /// kernels; the backward recomputes probabilities from the saved logsumexp).
    pub fn attention(&mut self, name: &str, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        if q.shape()[3] > crate::nn::attention::MAX_HEAD_DIM {
            return self.attention_materialised(name, q, k, v);
        }
        let [b, h, nq, d] = [q.shape()[0], q.shape()[1], q.shape()[2], q.shape()[3]];
        self.flash(name, Attention::new(b, h, nq, k.shape()[2], d), q, k, v, None)
    }

    /// Geometry-guided attention (docs/method.md §5) of N views on `[N, H, res², D]` f32
    /// tensors: view b attends to every view's K/V bilinearly sampled at `grid`
    /// (`[N, N, res, res, 2]`), keys masked where `visible` (`[N, N, res, res]`) is 0; see
    /// [`Keys::Guided`]. Fused flash kernels (warped K/V never stored); the backward
    /// recomputes probabilities from the saved logsumexp and scatters dK/dV through the
    /// bilinear weights. The grid and visibility get no gradient (frozen geometry). f32
    /// activations only (the dK/dV scatter accumulates with f32 atomics).
    pub fn gga_attention(&mut self, name: &str, q: &Tensor, k: &Tensor, v: &Tensor, grid: &Tensor, visible: &Tensor) -> Result<Tensor> {
        let [n, h, d] = [q.shape()[0], q.shape()[1], q.shape()[3]];
        // res from the grid; a Q of another token count is then a shape error naming Q.
        let res = grid.shape().get(2).copied().unwrap_or(0);
        self.flash(name, Attention::guided(n, h, res, d), q, k, v, Some((grid, visible)))
    }

    /// The flash kernels' forward node and input-gradient rule, for plain keys (`guided`
    /// None) or geometry-guided ones (`Some((grid, visible))`, which get no gradient).
    fn flash(
        &mut self,
        name: &str,
        att: Attention,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        guided: Option<(&Tensor, &Tensor)>,
    ) -> Result<Tensor> {
        let o = self.tensor(name, q.shape());
        let lse = self.tensor_f32(&format!("{name}.lse"), &att.row_shape());
        att.forward(self.g, name, &AttentionIo { q, k, v, keys: keys_of(guided), o: &o, lse: &lse })?;
        if self.differentiate {
            let (q, k, v, o2, nm) = (q.clone(), k.clone(), v.clone(), o.clone(), name.to_string());
            let guided = guided.map(|(g, vis)| (g.clone(), vis.clone()));
            self.tape.push(name, move |g, grads| {
                let Some(dout) = grads.get(&o2) else { return Ok(()) };
                let dev = g.device().clone();
                let dt = dout.dtype();
                let delta = Tensor::transient(&dev, &format!("{nm}.delta"), &att.row_shape(), DType::F32);
                let dq = Tensor::transient(&dev, &format!("{nm}.dq"), q.shape(), dt);
                let dk = Tensor::transient(&dev, &format!("{nm}.dk"), k.shape(), dt);
                let dv = Tensor::transient(&dev, &format!("{nm}.dv"), v.shape(), dt);
                let gr = AttentionGrads { dout: &dout, delta: &delta, dq: &dq, dk: &dk, dv: &dv };
                let keys = keys_of(guided.as_ref().map(|(g, vis)| (g, vis)));
                let io = AttentionIo { q: &q, k: &k, v: &v, keys, o: &o2, lse: &lse };
                att.backward(g, &format!("{nm}.backward"), &io, gr)?;
                grads.accumulate(g, &format!("{nm}.dq.sum"), &q, dq)?;
                grads.accumulate(g, &format!("{nm}.dk.sum"), &k, dk)?;
                grads.accumulate(g, &format!("{nm}.dv.sum"), &v, dv)
            });
        }
        Ok(o)
    }

    /// Softmax attention with the probabilities materialised (`[B·H, Tq, Tk]` f32, kept
    /// for the backward): the path for head dims the flash kernels do not take (SD1.5's
    /// VAE's single 512-wide head), and the one every VAE's mid-block attention takes
    /// (its GEMM pipelines are shared with the rest of the model). GEMMs and a row
    /// softmax, split over batch·heads so that each binding fits one descriptor range.
    pub fn attention_materialised(&mut self, name: &str, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        let [b, h, nq, d] = [q.shape()[0], q.shape()[1], q.shape()[2], q.shape()[3]];
        let nk = k.shape()[2];
        let bh = b * h;
        let scale = 1.0 / (d as f32).sqrt();
        let o = self.tensor(name, q.shape());
        let p = self.tensor_f32(&format!("{name}.probs"), &[bh, nq, nk]);
        let per = ((self.g.device().info().max_storage_buffer_range as usize / (4 * nq * nk).max(1)).max(1)).min(bh);
        let chunks: Vec<(usize, usize)> = (0..bh).step_by(per).map(|s0| (s0, per.min(bh - s0))).collect();
        let view = |t: &Tensor, s0: usize, n: usize, r: usize, c: usize| t.view(t.name(), s0 * r * c, &[n, r, c]);
        for (ci, &(s0, n)) in chunks.iter().enumerate() {
            let nm = |what: &str| if chunks.len() > 1 { format!("{name}.{what}.{ci}") } else { format!("{name}.{what}") };
            let (qv, kv, vv, ov, pv) =
                (view(q, s0, n, nq, d)?, view(k, s0, n, nk, d)?, view(v, s0, n, nk, d)?, view(&o, s0, n, nq, d)?, view(&p, s0, n, nq, nk)?);
            let sc = self.tensor_f32(&nm("scores"), &[n, nq, nk]);
            let mut g1 = Gemm::new(nq, nk, d).transposed(false, true).batched(n);
            g1.alpha = scale;
            g1.record(self.g, &nm("scores"), &qv, &kv, &sc)?;
            softmax(self.g, &nm("softmax"), &sc, &pv, nk)?;
            Gemm::new(nq, d, nk).batched(n).record(self.g, &nm("pv"), &pv, &vv, &ov)?;
        }
        if self.differentiate {
            let (q, k, v, o2, nm0) = (q.clone(), k.clone(), v.clone(), o.clone(), name.to_string());
            self.tape.push(name, move |g, grads| {
                let Some(dout) = grads.get(&o2) else { return Ok(()) };
                let dev = g.device().clone();
                let tr = |n: &str, s: &[usize]| Tensor::transient(&dev, n, s, DType::F32);
                let (dq, dk, dv) =
                    (tr(&format!("{nm0}.dq"), q.shape()), tr(&format!("{nm0}.dk"), k.shape()), tr(&format!("{nm0}.dv"), v.shape()));
                for (ci, &(s0, n)) in chunks.iter().enumerate() {
                    let nm = |what: &str| {
                        if chunks.len() > 1 {
                            format!("{nm0}.backward.{what}.{ci}")
                        } else {
                            format!("{nm0}.backward.{what}")
                        }
                    };
                    let (qv, kv, vv, pv, dov) = (
                        view(&q, s0, n, nq, d)?,
                        view(&k, s0, n, nk, d)?,
                        view(&v, s0, n, nk, d)?,
                        view(&p, s0, n, nq, nk)?,
                        view(&dout, s0, n, nq, d)?,
                    );
                    let (dqv, dkv, dvv) = (view(&dq, s0, n, nq, d)?, view(&dk, s0, n, nk, d)?, view(&dv, s0, n, nk, d)?);
                    let dp = tr(&nm("dp"), &[n, nq, nk]);
                    Gemm::new(nq, nk, d).transposed(false, true).batched(n).record(g, &nm("dp"), &dov, &vv, &dp)?;
                    Gemm::new(nk, d, nq).transposed(true, false).batched(n).record(g, &nm("dv"), &pv, &dov, &dvv)?;
                    let ds = tr(&nm("ds"), &[n, nq, nk]);
                    softmax_backward(g, &nm("softmax"), &pv, &dp, &ds, nk)?;
                    let mut gq = Gemm::new(nq, d, nk).batched(n);
                    gq.alpha = scale;
                    gq.record(g, &nm("dq"), &ds, &kv, &dqv)?;
                    let mut gk = Gemm::new(nk, d, nq).transposed(true, false).batched(n);
                    gk.alpha = scale;
                    gk.record(g, &nm("dk"), &ds, &qv, &dkv)?;
                }
                grads.accumulate(g, &format!("{nm0}.dq.sum"), &q, dq)?;
                grads.accumulate(g, &format!("{nm0}.dk.sum"), &k, dk)?;
                grads.accumulate(g, &format!("{nm0}.dv.sum"), &v, dv)
            });
        }
        Ok(o)
    }
}
