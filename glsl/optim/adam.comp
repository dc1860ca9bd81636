#version 450
// Adam (PyTorch's formulation) on a flat f32 parameter tensor with two learning-rate
// groups: element i belongs to group 0 when (i % period) < first_len, else group 1
// (SH: period = 3·(D+1)², first_len = 3 puts DC in group 0, the rest in group 1).
// The step count is read from the device: t = step[0] + 1, so a replayed graph needs no
// new push constants; a node after this one increments step[0].
//
// A grid-stride loop: each invocation takes elements i, i + stride, ... (stride = the
// dispatch's invocations), so the step's bias corrections (two pow) and the group of the
// first element (one modulo) are computed once per invocation, not per element, and the
// group follows by adding stride % period. On lavapipe a vector pow is two polynomial
// evaluations and a vector modulo eight scalar divisions; each workgroup also costs
// about a microsecond there, and a 4.8M-parameter SH tensor was 18,750 of them.
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) buffer Param { float v[]; } param;
layout(binding = 1) readonly buffer Grad { float v[]; } grad;
layout(binding = 2) buffer M { float v[]; } m1;
layout(binding = 3) buffer V { float v[]; } m2;
layout(binding = 4) readonly buffer Step { uint v[]; } step_;
layout(push_constant) uniform Push {
    uint n; uint period; uint first_len; float lr0; float lr1; float beta1; float beta2; float eps;
    uint stride;      // invocations in the dispatch
    uint stride_mod;  // stride % period
} p;

void main() {
    uint i = gl_WorkGroupID.x * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    float t = float(step_.v[0] + 1u);
    float bc1 = 1.0 - pow(p.beta1, t);
    float bc2 = 1.0 - pow(p.beta2, t);
    // lr / bc1 and sqrt(bc2): the values the per-element form computed, once.
    float s0 = p.lr0 / bc1, s1 = p.lr1 / bc1, sb = sqrt(bc2);
    uint r = i % p.period;
    for (; i < p.n; i += p.stride) {
        float g = grad.v[i];
        float m = p.beta1 * m1.v[i] + (1.0 - p.beta1) * g;
        float v = p.beta2 * m2.v[i] + (1.0 - p.beta2) * g * g;
        m1.v[i] = m;
        m2.v[i] = v;
        float step_size = r < p.first_len ? s0 : s1;
        param.v[i] -= step_size * m / (sqrt(v) / sb + p.eps);
        r += p.stride_mod;
        if (r >= p.period) r -= p.period;
    }
}
