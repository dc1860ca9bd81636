#version 450
// Row softmax in place-free form: p[r, :] = softmax(s[r, :]) over rows of length n.
// One workgroup per row: max, then Σ exp, with subgroup + shared-memory reductions.
// (The materialised attention path for head dims beyond the flash kernels, e.g. the
// VAE's single 512-wide head.)
// @variant rows: SM_ROWS
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"
#ifdef SM_ROWS
// SM_ROWS (`rows`, even n; CPU devices): one subgroup per row and no barrier (subgroup
// max and sum), s and p by device address as aligned 64-bit pairs (see
// layer_norm.comp's LN_ROWS). The VAE's mid-block attention has rows of a few hundred
// keys: a 256-invocation workgroup with barriers per row cost about 60 µs each on lavapipe.
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(local_size_x = 64) in;
layout(buffer_reference, std430, buffer_reference_align = 8) buffer Pairs { uint64_t v[]; };
layout(push_constant) uniform Push { uint64_t addr_s; uint64_t addr_p; uint64_t unused_; uint rows; uint n; } p;
vec2 load2(uint64_t a, uint i) { return uintBitsToFloat(unpackUint2x32(Pairs(a).v[i])); }
void main() {
    uint r = linear_group() * gl_NumSubgroups + gl_SubgroupID;
    if (r >= p.rows) return;  // uniform over the subgroup
    uint lane = gl_SubgroupInvocationID;
    uint n2 = p.n / 2u, base = r * n2;
    float m = -3.0e38;
    for (uint i = lane; i < n2; i += gl_SubgroupSize) { vec2 v = load2(p.addr_s, base + i); m = max(m, max(v.x, v.y)); }
    m = subgroupMax(m);
    float sum = 0.0;
    for (uint i = lane; i < n2; i += gl_SubgroupSize) { vec2 e = exp(load2(p.addr_s, base + i) - m); sum += e.x + e.y; }
    float inv = 1.0 / subgroupAdd(sum);
    for (uint i = lane; i < n2; i += gl_SubgroupSize)
        Pairs(p.addr_p).v[base + i] = packUint2x32(floatBitsToUint(exp(load2(p.addr_s, base + i) - m) * inv));
}
#else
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
#endif
