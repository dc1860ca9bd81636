#version 450
// out[i] = value for i < n.
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) writeonly buffer Out { STORE_T v[]; } out_;
layout(push_constant) uniform Push { uint n; float value; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i < p.n) out_.v[i] = TO_STORE(p.value);
}
