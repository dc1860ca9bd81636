#version 450
// GEGLU input gradient: da = dy * gelu(gate), dgate = dy * a * gelu'(gate); dh = [da | dgate].
// @variant f16: STORAGE_F16
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer H { STORE_T v[]; } h;
layout(binding = 1) readonly buffer DY { STORE_T v[]; } dy;
layout(binding = 2) writeonly buffer DH { STORE_T v[]; } dh;
// magic, shifts: division by d (div_magic in common.glsl).
layout(push_constant) uniform Push { uint n; uint d; uint magic; uint shifts; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    uint r = div_magic(i, p.magic, p.shifts), j = i - r * p.d;
    uint ai = r * 2u * p.d + j;
    float a = float(h.v[ai]), gt = float(h.v[ai + p.d]), g = float(dy.v[i]);
    dh.v[ai] = TO_STORE(g * gelu_erf(gt));
    dh.v[ai + p.d] = TO_STORE(g * a * gelu_erf_grad(gt));
}
