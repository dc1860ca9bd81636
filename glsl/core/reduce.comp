#version 450
// Reduction along the middle axis of [outer, axis, inner], in chunks:
//   out[o, c, k] = OP over a in [c*chunk, min((c+1)*chunk, axis)) of x[o, a, k]
// OP 0: sum, OP 1: max (NaN propagates). One workgroup per output element; a second
// pass over the chunks finishes long axes (reduce-then-reduce, no inter-workgroup waits).
// @variant f16: STORAGE_F16
#extension GL_KHR_shader_subgroup_arithmetic : require
#extension GL_KHR_shader_subgroup_vote : require
#include "common.glsl"
layout(constant_id = 0) const uint OP = 0;
layout(local_size_x_id = 1) in;
layout(constant_id = 1) const uint WG = 256;
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) writeonly buffer Out { float v[]; } out_;
layout(push_constant) uniform Push { uint outer; uint axis; uint inner; uint chunk; uint chunks; } p;
shared float partial[WG];

float combine(float a, float b) {
    if (OP == 0u) return a + b;
    if (isnan(a) || isnan(b)) return a + b;
    return max(a, b);
}

void main() {
    uint g = linear_group();
    uint total = p.outer * p.chunks * p.inner;
    if (g >= total) return;  // whole workgroup leaves together
    uint k = g % p.inner;
    uint c = (g / p.inner) % p.chunks;
    uint o = g / (p.inner * p.chunks);
    uint a0 = c * p.chunk;
    uint a1 = min(a0 + p.chunk, p.axis);
    float acc = (OP == 0u) ? 0.0 : uintBitsToFloat(0xff800000u);
    for (uint a = a0 + gl_LocalInvocationID.x; a < a1; a += WG) {
        acc = combine(acc, float(x.v[(o * p.axis + a) * p.inner + k]));
    }
    // subgroupMax may drop NaN; propagate it explicitly.
    bool any_nan = subgroupAny(isnan(acc));
    acc = (OP == 0u) ? subgroupAdd(acc) : subgroupMax(acc);
    if (OP == 1u && any_nan) acc = uintBitsToFloat(0x7fc00000u);
    if (subgroupElect()) partial[gl_SubgroupID] = acc;
    barrier();
    if (gl_LocalInvocationID.x == 0u) {
        float r = partial[0];
        for (uint s = 1u; s < gl_NumSubgroups; ++s) r = combine(r, partial[s]);
        out_.v[(o * p.chunks + c) * p.inner + k] = r;
    }
}
