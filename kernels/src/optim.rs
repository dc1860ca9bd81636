//! Adam for the SH parameters (`glsl/optim/adam.comp`), docs/method.md §6: β = (0.9, 0.999),
//! ε = 1e-15, a learning rate per parameter group, the step count on the device.
use bytemuck::{Pod, Zeroable};
use dstyle_engine::{groups_1d, DType, EngineError, Graph, Result, Tensor};

/// Adam hyper-parameters with two learning-rate groups.
#[derive(Debug, Clone, Copy)]
pub struct AdamConfig {
    /// Learning rate of group 0 (SH DC: 0.02).
    pub lr0: f32,
    /// Learning rate of group 1 (SH rest: 0.02 / 120).
    pub lr1: f32,
    /// β₁.
    pub beta1: f32,
    /// β₂.
    pub beta2: f32,
    /// ε.
    pub eps: f32,
    /// Element i is in group 0 when `i % period < first_len`.
    pub period: u32,
    /// See `period`.
    pub first_len: u32,
}

impl AdamConfig {
    /// docs/method.md §6 for SH `[n, coeffs, 3]`: DC at lr 0.02, the rest at 0.02 / 120.
    pub fn sh(coeffs: usize) -> AdamConfig {
        AdamConfig { lr0: 0.02, lr1: 0.02 / 120.0, beta1: 0.9, beta2: 0.999, eps: 1e-15, period: 3 * coeffs as u32, first_len: 3 }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct AdamPush {
    n: u32,
    period: u32,
    first_len: u32,
    lr0: f32,
    lr1: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
}

/// Records one Adam step on `param` with gradient `grad` and moments `m`, `v` (all f32,
/// same length), reading the number of steps taken from `step` (u32 `[1]`) and
/// incrementing it afterwards.
pub fn adam_step(
    g: &mut Graph,
    name: &str,
    param: &Tensor,
    grad: &Tensor,
    m: &Tensor,
    v: &Tensor,
    step: &Tensor,
    cfg: &AdamConfig,
) -> Result<()> {
    for t in [grad, m, v] {
        if t.len() != param.len() || t.dtype() != DType::F32 || param.dtype() != DType::F32 {
            return Err(EngineError::Tensor {
                tensor: t.name().into(),
                reason: format!("Adam needs f32 tensors of {} elements like '{}'", param.len(), param.name()),
            });
        }
    }
    if step.dtype() != DType::U32 || step.len() != 1 || cfg.period == 0 {
        return Err(EngineError::Tensor {
            tensor: step.name().into(),
            reason: "the step count must be u32 [1] (and the group period positive)".into(),
        });
    }
    let dev = g.device().clone();
    let k = dev.kernel("optim/adam", "", &[])?;
    let push = AdamPush {
        n: param.len() as u32,
        period: cfg.period,
        first_len: cfg.first_len,
        lr0: cfg.lr0,
        lr1: cfg.lr1,
        beta1: cfg.beta1,
        beta2: cfg.beta2,
        eps: cfg.eps,
    };
    g.dispatch(
        name,
        &k,
        groups_1d(param.len().div_ceil(256) as u64),
        &push,
        &[("param", param.write()), ("grad", grad.read()), ("m1", m.write()), ("m2", v.write()), ("step_", step.read())],
    )?;
    let inc = dev.kernel("engine/counter_increment", "", &[])?;
    g.dispatch(&format!("{name}.step_increment"), &inc, [1, 1, 1], &(), &[("counter", step.write())])
}
