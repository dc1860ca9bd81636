#version 450
// y = clamp(x, lo, hi) (the rendered branch's latent clamp to ±4, renders to [0, 1]).
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) writeonly buffer Y { STORE_T v[]; } y;
layout(push_constant) uniform Push { uint n; float lo; float hi; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    y.v[i] = TO_STORE(clamp(float(x.v[i]), p.lo, p.hi));
}
