#version 450
// Gradient of the row softmax: ds = p ⊙ (dp − Σ_j dp_j p_j).
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer P { float v[]; } p_;
layout(binding = 1) readonly buffer DP { float v[]; } dp;
layout(binding = 2) writeonly buffer DS { float v[]; } ds;
layout(push_constant) uniform Push { uint rows; uint n; } p;
shared float part[256];
void main() {
    uint row = linear_group();
    if (row >= p.rows) return;
    uint base = row * p.n;
    float d = 0.0;
    for (uint i = gl_LocalInvocationID.x; i < p.n; i += 256u) d += dp.v[base + i] * p_.v[base + i];
    d = subgroupAdd(d);
    if (subgroupElect()) part[gl_SubgroupID] = d;
    barrier();
    float dot_ = part[0];
    for (uint i = 1u; i < gl_NumSubgroups; ++i) dot_ += part[i];
    for (uint i = gl_LocalInvocationID.x; i < p.n; i += 256u) ds.v[base + i] = p_.v[base + i] * (dp.v[base + i] - dot_);
}
