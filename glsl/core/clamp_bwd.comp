#version 450
// dx = dy where lo ≤ x ≤ hi, else 0 (the gradient of clamp; at the bounds it passes,
// as torch.clamp's does).
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) readonly buffer DY { STORE_T v[]; } dy;
layout(binding = 2) writeonly buffer DX { STORE_T v[]; } dx;
layout(push_constant) uniform Push { uint n; float lo; float hi; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    float v = float(x.v[i]);
    dx.v[i] = TO_STORE((v >= p.lo && v <= p.hi) ? float(dy.v[i]) : 0.0);
}
