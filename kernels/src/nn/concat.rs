//! Channel concatenation of NCHW tensors (the UNet's skip connections,
//! `torch.cat([h, skip], dim=1)`), as views where the layout allows it.
//!
//! With one image, channel ranges of the concatenation are contiguous: the parts are
//! views into the output, producers write straight into it, and neither the forward nor
//! the gradient split costs a node. With several images a part's channels are strided in
//! the output, so the parts are their own tensors and one strided copy per part joins
//! them (and splits the gradient).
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
        Ok(ChannelConcat { out, parts, offsets, channels: channels.to_vec(), n, hw: h * w })
    }

    /// Part `i`, for its producer to write.
    pub fn part(&self, i: usize) -> &Tensor {
        &self.parts[i]
    }

    /// Whether the parts are views into [`ChannelConcat::out`] (no copies).
    pub fn is_view(&self) -> bool {
        self.n == 1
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

    /// Splits the gradient of `out` into gradients of the parts: views of `dout` with one
    /// image, else strided copies into new tensors named `{name}.{i}`.
    pub fn split_grad(&self, g: &mut Graph, name: &str, dout: &Tensor) -> Result<Vec<Tensor>> {
        if dout.shape() != self.out.shape() {
            return Err(EngineError::Tensor {
                tensor: dout.name().into(),
                reason: format!("gradient of shape {:?} for a concatenation of {:?}", dout.shape(), self.out.shape()),
            });
        }
        let mut grads = vec![];
        for (i, p) in self.parts.iter().enumerate() {
            let gname = format!("{name}.{i}");
            if self.is_view() {
                grads.push(dout.view(&gname, self.offsets[i] * self.hw, p.shape())?);
            } else {
                let t = Tensor::new(g.device(), &gname, p.shape(), dout.dtype())?;
                copy_strided(g, &gname, dout, &t, &self.strided(i, false))?;
                grads.push(t);
            }
        }
        Ok(grads)
    }
}
