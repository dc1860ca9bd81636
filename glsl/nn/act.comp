#version 450
// Elementwise activation y = act(x): 0 SiLU, 1 exact (erf) GELU, 2 quick GELU (CLIP).
// @variant f16: STORAGE_F16
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const uint ACT = 0;
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) writeonly buffer Y { STORE_T v[]; } y;
layout(push_constant) uniform Push { uint n; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    y.v[i] = TO_STORE(act_f(ACT, float(x.v[i])));
}
