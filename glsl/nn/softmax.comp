#version 450
// Row softmax in place-free form: p[r, :] = softmax(s[r, :]) over rows of length n.
// One workgroup per row: max, then Σ exp, with subgroup + shared-memory reductions.
// (The materialised attention path for head dims beyond the flash kernels, e.g. the
// VAE's single 512-wide head.)
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer S { float v[]; } s;
layout(binding = 1) writeonly buffer P { float v[]; } p_;
layout(push_constant) uniform Push { uint rows; uint n; } p;
shared float part[256];

float wg_reduce(float x, bool is_max) {
    x = is_max ? subgroupMax(x) : subgroupAdd(x);
    if (subgroupElect()) part[gl_SubgroupID] = x;
    barrier();
    float r = part[0];
    for (uint i = 1u; i < gl_NumSubgroups; ++i) r = is_max ? max(r, part[i]) : r + part[i];
    barrier();
    return r;
}

void main() {
    uint row = linear_group();
    if (row >= p.rows) return;
    uint base = row * p.n;
    float m = -3.0e38;
    for (uint i = gl_LocalInvocationID.x; i < p.n; i += 256u) m = max(m, s.v[base + i]);
    m = wg_reduce(m, true);
    float sum = 0.0;
    for (uint i = gl_LocalInvocationID.x; i < p.n; i += 256u) sum += exp(s.v[base + i] - m);
    sum = wg_reduce(sum, false);
    float inv = 1.0 / sum;
    for (uint i = gl_LocalInvocationID.x; i < p.n; i += 256u) p_.v[base + i] = exp(s.v[base + i] - m) * inv;
}
