#version 450
// Adam (PyTorch's formulation) on a flat f32 parameter tensor with two learning-rate
// groups: element i belongs to group 0 when (i % period) < first_len, else group 1
// (SH: period = 3·(D+1)², first_len = 3 puts DC in group 0, the rest in group 1).
// The step count is read from the device: t = step[0] + 1, so a replayed graph needs no
// new push constants; a node after this one increments step[0].
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) buffer Param { float v[]; } param;
layout(binding = 1) readonly buffer Grad { float v[]; } grad;
layout(binding = 2) buffer M { float v[]; } m1;
layout(binding = 3) buffer V { float v[]; } m2;
layout(binding = 4) readonly buffer Step { uint v[]; } step_;
layout(push_constant) uniform Push {
    uint n; uint period; uint first_len; float lr0; float lr1; float beta1; float beta2; float eps;
} p;

void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    float t = float(step_.v[0] + 1u);
    float g = grad.v[i];
    float m = p.beta1 * m1.v[i] + (1.0 - p.beta1) * g;
    float v = p.beta2 * m2.v[i] + (1.0 - p.beta2) * g * g;
    m1.v[i] = m;
    m2.v[i] = v;
    float bc1 = 1.0 - pow(p.beta1, t);
    float bc2 = 1.0 - pow(p.beta2, t);
    float lr = (i % p.period) < p.first_len ? p.lr0 : p.lr1;
    param.v[i] -= lr / bc1 * m / (sqrt(v) / sqrt(bc2) + p.eps);
}
