#version 450
// GEGLU (diffusers): h = [a | gate] along the last dimension of [rows, 2d];
//   y[r, j] = a[r, j] * gelu_erf(gate[r, j]),  y: [rows, d]. Exact erf GELU, not tanh.
// @variant f16: STORAGE_F16
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer H { STORE_T v[]; } h;
layout(binding = 1) writeonly buffer Y { STORE_T v[]; } y;
// magic, shifts: division by d (div_magic in common.glsl).
layout(push_constant) uniform Push { uint n; uint d; uint magic; uint shifts; } p;   // n = rows * d
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    uint r = div_magic(i, p.magic, p.shifts), j = i - r * p.d;
    uint ai = r * 2u * p.d + j;
    y.v[i] = TO_STORE(float(h.v[ai]) * gelu_erf(float(h.v[ai + p.d])));
}
