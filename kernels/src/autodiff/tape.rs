//! The tape: how models get input gradients without any weight gradients.
//!
//! Model code builds the forward nodes of a graph and, for each op whose input needs a
//! gradient, pushes a backward *builder* on the tape. [`Tape::backward`] runs the builders
//! in reverse at graph-construction time, so the backward nodes join the same static
//! graph (recorded once, replayed). Builders receive the gradients collected so far
//! ([`Grads`]) and add the gradients of their inputs; a builder whose output has no
//! gradient (nothing downstream needs it) adds nothing, so the backward only reaches as
//! far up as the losses need.
use crate::core;
use dstyle_engine::{Graph, Result, Tensor, TensorKey};
use std::collections::HashMap;

type Builder = Box<dyn FnOnce(&mut Graph, &mut Grads) -> Result<()>>;

/// Backward builders in forward order.
#[derive(Default)]
pub struct Tape {
    entries: Vec<(String, Builder)>,
}

impl std::fmt::Debug for Tape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tape({} entries)", self.entries.len())
    }
}

impl Tape {
    /// An empty tape.
    pub fn new() -> Tape {
        Tape::default()
    }
    /// Pushes the backward builder of the forward node `name`.
    pub fn push(&mut self, name: &str, builder: impl FnOnce(&mut Graph, &mut Grads) -> Result<()> + 'static) {
        self.entries.push((name.to_string(), Box::new(builder)));
    }
    /// Number of entries.
    pub fn len(&self) -> usize {
        self.entries.len()
    }
    /// Whether it is empty.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    /// Runs the builders in reverse order, adding the backward nodes to `g`.
    pub fn backward(self, g: &mut Graph, grads: &mut Grads) -> Result<()> {
        for (_, b) in self.entries.into_iter().rev() {
            b(g, grads)?;
        }
        Ok(())
    }
}

/// Gradients by forward tensor (f32, same shape as the tensor).
#[derive(Debug, Default)]
pub struct Grads {
    map: HashMap<TensorKey, Tensor>,
}

impl Grads {
    /// No gradients yet.
    pub fn new() -> Grads {
        Grads::default()
    }
    /// Seeds the gradient of `t` (usually dL/dloss or dL/dtap from a loss node). Seeds
    /// add up like any other contribution: seeding a tensor that already has a gradient
    /// (two losses reading the same tap) sums the two in a node `{t}.seed.sum`, since
    /// overwriting would silently drop the first loss.
    pub fn seed(&mut self, g: &mut Graph, t: &Tensor, grad: Tensor) -> Result<()> {
        self.accumulate(g, &format!("{}.seed.sum", t.name()), t, grad)
    }
    /// The gradient of `t`, if anything downstream produced one.
    pub fn get(&self, t: &Tensor) -> Option<Tensor> {
        self.map.get(&t.key()).cloned()
    }
    /// Whether `t` has a gradient.
    pub fn has(&self, t: &Tensor) -> bool {
        self.map.contains_key(&t.key())
    }
    /// Sets the gradient of `t` to `grad`, which the caller computed as `t`'s previous
    /// gradient plus its own contribution in one kernel (reading the previous tensor, which
    /// stays as it was: another input may share it).
    pub fn replace(&mut self, t: &Tensor, grad: Tensor) {
        self.map.insert(t.key(), grad);
    }
    /// Adds `grad` to the gradient of `t`. The first contribution is taken as is (no
    /// copy); later ones are summed out of place into a new transient named `name`, so
    /// a gradient tensor handed to several inputs (the two operands of an add) is never
    /// modified behind another input's back.
    pub fn accumulate(&mut self, g: &mut Graph, name: &str, t: &Tensor, grad: Tensor) -> Result<()> {
        let sum = match self.map.get(&t.key()) {
            None => grad,
            Some(existing) => {
                let sum = Tensor::transient(g.device(), name, existing.shape(), existing.dtype());
                core::add(g, name, existing, &grad, &sum)?;
                sum
            }
        };
        self.map.insert(t.key(), sum);
        Ok(())
    }
}
