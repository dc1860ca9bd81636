#version 450
// Elementwise affine map (scale): out[i] = alpha * a[i] + beta.
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer A { STORE_T v[]; } a;
layout(binding = 1) writeonly buffer Out { STORE_T v[]; } out_;
layout(push_constant) uniform Push { uint n; float alpha; float beta; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    out_.v[i] = TO_STORE(p.alpha * float(a.v[i]) + p.beta);
}
