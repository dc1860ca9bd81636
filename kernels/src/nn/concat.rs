//! Channel concatenation of NCHW tensors (the UNet's skip connections,
//! `torch.cat([h, skip], dim=1)`), as views where the layout allows it.
//!
//! With one image, channel ranges of the concatenation are contiguous: the parts are
//! views into the output, producers write straight into it, and neither the forward nor
//! the gradient split costs a node. With several images a part's channels are strided in
//! the output, so the parts are their own tensors and one strided copy per part joins
//! them (and splits the gradient). [`ChannelConcat::of_parts`] joins parts that already
//! exist (a skip connection produced long before), which always takes the copies;
//! [`Net::concat_channels`] is the differentiable form on top of it.
use super::dims4;
use crate::autodiff::Net;
use crate::core::{copy_strided, Strided4};
use dstyle_engine::{DType, Device, EngineError, Graph, Result, Tensor};

/// A channel concatenation `[n, Σ c_i, h, w]` and its parts `[n, c_i, h, w]`.
#[derive(Debug, Clone)]
pub struct ChannelConcat {
    /// The concatenated tensor.
    pub out: Tensor,
    parts: Vec<Tensor>,
    offsets: Vec<usize>,
    channels: Vec<usize>,
    n: usize,
    hw: usize,
    views: bool,
}

impl ChannelConcat {
    /// Allocates the concatenation of parts with `channels[i]` channels each.
    pub fn new(device: &Device, name: &str, n: usize, channels: &[usize], h: usize, w: usize, dtype: DType) -> Result<ChannelConcat> {
        let total: usize = channels.iter().sum();
        let out = Tensor::new(device, name, &[n, total, h, w], dtype)?;
        let mut parts = vec![];
        let mut offsets = vec![];
        let mut off = 0;
        for (i, &c) in channels.iter().enumerate() {
            let pname = format!("{name}.part{i}");
            parts.push(if n == 1 {
                out.view(&pname, off * h * w, &[1, c, h, w])?
            } else {
                Tensor::new(device, &pname, &[n, c, h, w], dtype)?
            });
            offsets.push(off);
            off += c;
        }
        Ok(ChannelConcat { out, parts, offsets, channels: channels.to_vec(), n, hw: h * w, views: n == 1 })
    }

    /// The concatenation of existing `parts` (`[n, c_i, h, w]`, one dtype) into `out`
    /// (`[n, Σ c_i, h, w]`, allocated by the caller, e.g. as a transient activation). The
    /// parts are not views of `out` (their producers have written them elsewhere), so
    /// [`ChannelConcat::record`] copies them in whatever the image count.
    pub fn of_parts(out: Tensor, parts: &[&Tensor]) -> Result<ChannelConcat> {
        let [n, total, h, w] = dims4(&out, "concatenation")?;
        let mut offsets = vec![];
        let mut channels = vec![];
        let mut off = 0;
        for p in parts {
            let [pn, c, ph, pw] = dims4(p, "concatenation part")?;
            if (pn, ph, pw) != (n, h, w) || p.dtype() != out.dtype() {
                return Err(EngineError::Tensor {
                    tensor: p.name().into(),
                    reason: format!(
                        "part {:?} ({:?}) does not fit the concatenation {:?} ({:?})",
                        p.shape(),
                        p.dtype(),
                        out.shape(),
                        out.dtype()
                    ),
                });
            }
            offsets.push(off);
            channels.push(c);
            off += c;
        }
        if off != total {
            return Err(EngineError::Tensor { tensor: out.name().into(), reason: format!("{total} channels, the parts have {off}") });
        }
        let parts = parts.iter().map(|&p| p.clone()).collect();
        Ok(ChannelConcat { out, parts, offsets, channels, n, hw: h * w, views: false })
    }

    /// Part `i`, for its producer to write.
    pub fn part(&self, i: usize) -> &Tensor {
        &self.parts[i]
    }

    /// Whether the parts are views into [`ChannelConcat::out`] (no copies).
    pub fn is_view(&self) -> bool {
        self.views
    }

    fn strided(&self, i: usize, into_out: bool) -> Strided4 {
        let (c, total) = (self.channels[i], self.out.shape()[1]);
        let part = [c * self.hw, self.hw, 1, 1];
        let whole = [total * self.hw, self.hw, 1, 1];
        let off = self.offsets[i] * self.hw;
        Strided4 {
            shape: [self.n, c, self.hw, 1],
            src_stride: if into_out { part } else { whole },
            dst_stride: if into_out { whole } else { part },
            src_offset: if into_out { 0 } else { off },
            dst_offset: if into_out { off } else { 0 },
        }
    }

    /// Joins the parts into `out` (nothing to record when they are views).
    pub fn record(&self, g: &mut Graph, name: &str) -> Result<()> {
        if self.is_view() {
            return Ok(());
        }
        for (i, p) in self.parts.iter().enumerate() {
            copy_strided(g, &format!("{name}.{i}"), p, &self.out, &self.strided(i, true))?;
        }
        Ok(())
    }

    /// Splits the gradient of `out` into gradients of the parts: views of `dout` when the
    /// parts are views, else strided copies into new tensors named `{name}.{i}`.
    pub fn split_grad(&self, g: &mut Graph, name: &str, dout: &Tensor) -> Result<Vec<Tensor>> {
        self.check_grad(dout)?;
        if self.is_view() {
            return self
                .parts
                .iter()
                .enumerate()
                .map(|(i, p)| dout.view(&format!("{name}.{i}"), self.offsets[i] * self.hw, p.shape()))
                .collect();
        }
        let mut grads = vec![];
        for (i, p) in self.parts.iter().enumerate() {
            grads.push(Tensor::new(g.device(), &format!("{name}.{i}"), p.shape(), dout.dtype())?);
        }
        self.split_grad_into(g, name, dout, &grads)?;
        Ok(grads)
    }

    /// Splits the gradient of `out` into `grads` (one tensor per part, shaped like it, in
    /// `dout`'s dtype) by strided copies named `{name}.{i}`.
    pub fn split_grad_into(&self, g: &mut Graph, name: &str, dout: &Tensor, grads: &[Tensor]) -> Result<()> {
        self.check_grad(dout)?;
        if grads.len() != self.parts.len() {
            return Err(EngineError::Tensor {
                tensor: dout.name().into(),
                reason: format!("{} gradient tensors for {} parts", grads.len(), self.parts.len()),
            });
        }
        for (i, (p, t)) in self.parts.iter().zip(grads).enumerate() {
            if t.shape() != p.shape() {
                return Err(EngineError::Tensor {
                    tensor: t.name().into(),
                    reason: format!("gradient of shape {:?} for part {:?}", t.shape(), p.shape()),
                });
            }
            copy_strided(g, &format!("{name}.{i}"), dout, t, &self.strided(i, false))?;
        }
        Ok(())
    }

    fn check_grad(&self, dout: &Tensor) -> Result<()> {
        if dout.shape() != self.out.shape() {
            return Err(EngineError::Tensor {
                tensor: dout.name().into(),
                reason: format!("gradient of shape {:?} for a concatenation of {:?}", dout.shape(), self.out.shape()),
            });
        }
        Ok(())
    }
}

impl Net<'_> {
    /// Channel concatenation `[n, ca, h, w] ‖ [n, cb, h, w]` → `[n, ca+cb, h, w]`
    /// ([`ChannelConcat::of_parts`]: one strided copy per part); the rule slices the
    /// gradient back ([`ChannelConcat::split_grad_into`]).
    pub fn concat_channels(&mut self, name: &str, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        let ([n, ca, h, w], [_, cb, ..]) = (dims4(a, "concatenation part")?, dims4(b, "concatenation part")?);
        let cat = ChannelConcat::of_parts(self.tensor(name, &[n, ca + cb, h, w]), &[a, b])?;
        cat.record(self.g, name)?;
        let y = cat.out.clone();
        if self.differentiate {
            let nm = name.to_string();
            self.tape.push(name, move |g, grads| {
                let Some(dy) = grads.get(&cat.out) else { return Ok(()) };
                let dx: Vec<Tensor> = cat
                    .parts
                    .iter()
                    .enumerate()
                    .map(|(i, p)| Tensor::transient(g.device(), &format!("{nm}.d{i}"), p.shape(), dy.dtype()))
                    .collect();
                cat.split_grad_into(g, &format!("{nm}.backward"), &dy, &dx)?;
                for (i, (p, d)) in cat.parts.iter().zip(dx).enumerate() {
                    grads.accumulate(g, &format!("{nm}.d{i}.sum"), p, d)?;
                }
                Ok(())
            });
        }
        Ok(y)
    }
}
