#version 450
// Flash attention backward, step 1: D_i = Σ_d dO[i,d] · O[i,d] (FlashAttention-2), one
// f32 per (batch, head, query) row, read by both gradient kernels. Rows are contiguous
// runs of HEAD_DIM elements in O and dO ((batch, heads, queries, head_dim)).
// @variant f16: STORAGE_F16
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"

layout(constant_id = 0) const uint HEAD_DIM = 40;
layout(local_size_x = 64) in;

layout(binding = 0) readonly buffer O { STORE_T v[]; } o;
layout(binding = 1) readonly buffer DOut { STORE_T v[]; } dout;
layout(binding = 2) buffer Delta { float v[]; } delta;

layout(push_constant) uniform Push { uint rows; } p;

void main() {
    uint r = linear_group() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (r >= p.rows) return;
    float s = 0.0;
    [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) s = fma(float(dout.v[r * HEAD_DIM + d]), float(o.v[r * HEAD_DIM + d]), s);
    delta.v[r] = s;
}
