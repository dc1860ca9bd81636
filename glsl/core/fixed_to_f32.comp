#version 450
// out[i] = the value of the fixed-point accumulator (acc[2i], acc[2i+1]) (fixed_accum.glsl):
// the f32 result of a deterministic scatter, stored as f32 (or f16: the `f16` variant).
// @variant f16: STORAGE_F16
#include "common.glsl"
#include "fixed_accum.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer Acc { uint v[]; } acc;
layout(binding = 1) writeonly buffer Out { STORE_T v[]; } out_;
layout(push_constant) uniform Push { uint n; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    out_.v[i] = TO_STORE(fixed_value(acc.v[2u * i], acc.v[2u * i + 1u]));
}
