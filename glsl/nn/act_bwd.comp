#version 450
// Activation input gradient dx = dy * act'(x) (x: the forward's input).
// @variant f16: STORAGE_F16
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const uint ACT = 0;
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) readonly buffer DY { STORE_T v[]; } dy;
layout(binding = 2) writeonly buffer DX { STORE_T v[]; } dx;
layout(push_constant) uniform Push { uint n; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    dx.v[i] = TO_STORE(float(dy.v[i]) * act_grad(ACT, float(x.v[i])));
}
