//! [`Net`]: what model code builds with — the graph, the tape, the activation dtype and
//! whether the branch is differentiated — and the two helpers every rule is written with
//! ([`Net::unary`] for one-input ops, [`Net::pass_through`] for sums).
use super::tape::Tape;
use dstyle_engine::{DType, Graph, Result, Tensor};

/// The graph being built, the tape, and whether this branch is differentiated.
///
/// Each differentiable op is a `Net` method that records its forward nodes and, when
/// [`Net::differentiate`] is set, pushes its input-gradient rule on the tape. The methods
/// live beside their ops (`Net::conv` in `nn::conv`, `Net::group_norm` in `nn::norm`, …);
/// see the [module table](crate::autodiff).
pub struct Net<'a> {
    /// The graph.
    pub g: &'a mut Graph,
    /// Backward builders of the differentiated branch.
    pub tape: &'a mut Tape,
    /// Activation dtype.
    pub dtype: DType,
    /// Push backward builders (false for branches whose outputs are detached targets,
    /// such as the style and content branches of a stylisation).
    pub differentiate: bool,
}

impl std::fmt::Debug for Net<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Net({:?}, differentiate: {}, {:?})", self.dtype, self.differentiate, self.tape)
    }
}

impl<'a> Net<'a> {
    /// A net recording into `g`, with rules on `tape` when `differentiate`.
    pub fn new(g: &'a mut Graph, tape: &'a mut Tape, dtype: DType, differentiate: bool) -> Net<'a> {
        Net { g, tape, dtype, differentiate }
    }
}

impl Net<'_> {
    /// A transient activation.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Tensor {
        Tensor::transient(self.g.device(), name, shape, self.dtype)
    }

    /// A transient f32 tensor.
    pub fn tensor_f32(&self, name: &str, shape: &[usize]) -> Tensor {
        Tensor::transient(self.g.device(), name, shape, DType::F32)
    }

    /// Runs `f` with differentiation off, for constants of the run (the time embedding,
    /// the text's cross-attention keys): no rule is pushed for what `f` records. The
    /// previous setting comes back afterwards, also when `f` fails.
    pub fn detached<T, E>(&mut self, f: impl FnOnce(&mut Self) -> std::result::Result<T, E>) -> std::result::Result<T, E> {
        let was = std::mem::replace(&mut self.differentiate, false);
        let out = f(self);
        self.differentiate = was;
        out
    }

    /// The common one-input op: allocates the activation `y` of `shape`, records
    /// `forward(g, y)`, and, when differentiating, pushes the rule that — once `y` has a
    /// gradient `dy` — makes a transient `dx` shaped like `x` (in `dy`'s dtype), records
    /// `input_grad(g, "{name}.backward", x, dy, dx)` and accumulates `dx` into the
    /// gradient of `x`. A `y` nothing downstream differentiates adds no node.
    pub fn unary(
        &mut self,
        name: &str,
        x: &Tensor,
        shape: &[usize],
        forward: impl FnOnce(&mut Graph, &Tensor) -> Result<()>,
        input_grad: impl FnOnce(&mut Graph, &str, &Tensor, &Tensor, &Tensor) -> Result<()> + 'static,
    ) -> Result<Tensor> {
        let y = self.tensor(name, shape);
        forward(self.g, &y)?;
        self.unary_rule(name, x, &y, input_grad, |_, _, _, _, _, _| Ok(false));
        Ok(y)
    }

    /// Pushes [`Net::unary`]'s rule for `y = f(x)` recorded by the caller (nothing when not
    /// differentiating). Where `x` already has a gradient `prev` (from a consumer whose
    /// rule ran first), `onto(g, name, x, dy, dx, prev)` may write `dx = ∂L/∂x + prev` in
    /// one kernel and return true: `dx` then replaces `prev` as x's gradient, with no sum
    /// node (`prev` is only read: another input may share it). When it returns false it
    /// must have recorded nothing, and the rule runs `input_grad` and sums as usual.
    pub fn unary_rule(
        &mut self,
        name: &str,
        x: &Tensor,
        y: &Tensor,
        input_grad: impl FnOnce(&mut Graph, &str, &Tensor, &Tensor, &Tensor) -> Result<()> + 'static,
        onto: impl FnOnce(&mut Graph, &str, &Tensor, &Tensor, &Tensor, &Tensor) -> Result<bool> + 'static,
    ) {
        if !self.differentiate {
            return;
        }
        let (x, y, nm) = (x.clone(), y.clone(), name.to_string());
        self.tape.push(name, move |g, grads| {
            let Some(dy) = grads.get(&y) else { return Ok(()) };
            let dx = Tensor::transient(g.device(), &format!("{nm}.dx"), x.shape(), dy.dtype());
            let bw = format!("{nm}.backward");
            if let Some(prev) = grads.get(&x) {
                if onto(g, &bw, &x, &dy, &dx, &prev)? {
                    grads.replace(&x, dx);
                    return Ok(());
                }
            }
            input_grad(g, &bw, &x, &dy, &dx)?;
            grads.accumulate(g, &format!("{nm}.dx.sum"), &x, dx)
        });
    }

    /// The rule of an op whose output gradient IS the gradient of each of `inputs` (sums,
    /// bias adds): it hands `y`'s gradient on unchanged, without a copy.
    pub fn pass_through(&mut self, name: &str, inputs: &[&Tensor], y: &Tensor) {
        if !self.differentiate {
            return;
        }
        let (inputs, y, nm): (Vec<Tensor>, _, _) = (inputs.iter().map(|&t| t.clone()).collect(), y.clone(), name.to_string());
        self.tape.push(name, move |g, grads| {
            let Some(dy) = grads.get(&y) else { return Ok(()) };
            for (i, t) in inputs.iter().enumerate() {
                grads.accumulate(g, &format!("{nm}.d{i}.sum"), t, dy.clone())?;
            }
            Ok(())
        });
    }
}
