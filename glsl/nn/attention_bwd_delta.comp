#version 450
// Flash attention backward, step 1: D_i = Σ_d dO[i,d] · O[i,d] (FlashAttention-2), one
// f32 per (batch, head, query) row, read by both gradient kernels. Rows are contiguous
// runs of head_dim elements in O and dO ((batch, heads, queries, head_dim)).
// head_dim is a push constant and the loop stays rolled: the kernel streams two rows per
// invocation, nothing indexes registers, and one pipeline per dtype serves every head dim
// (unrolled with a specialization constant, lavapipe's cold JIT took 3 s at head_dim 40
// and 8.6 s at 80, per head dim and dtype).
// @variant f16: STORAGE_F16
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"

layout(local_size_x = 64) in;

layout(binding = 0) readonly buffer O { STORE_T v[]; } o;
layout(binding = 1) readonly buffer DOut { STORE_T v[]; } dout;
layout(binding = 2) buffer Delta { float v[]; } delta;

layout(push_constant) uniform Push { uint rows; uint head_dim; } p;

void main() {
    uint r = linear_group() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (r >= p.rows) return;
    float s = 0.0;
    uint row = r * p.head_dim;
    [[dont_unroll]] for (uint d = 0u; d < p.head_dim; ++d) s = fma(float(dout.v[row + d]), float(o.v[row + d]), s);
    delta.v[r] = s;
}
