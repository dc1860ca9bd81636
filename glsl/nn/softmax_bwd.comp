#version 450
// Gradient of the row softmax: ds = p ⊙ (dp − Σ_j dp_j p_j).
// @variant rows: SM_ROWS
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"
#ifdef SM_ROWS
// SM_ROWS (`rows`, even n; CPU devices): one subgroup per row, operands as pairs by
// device address (see softmax.comp).
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(local_size_x = 64) in;
layout(buffer_reference, std430, buffer_reference_align = 8) buffer Pairs { uint64_t v[]; };
layout(push_constant) uniform Push { uint64_t addr_p; uint64_t addr_dp; uint64_t addr_ds; uint rows; uint n; } p;
vec2 load2(uint64_t a, uint i) { return uintBitsToFloat(unpackUint2x32(Pairs(a).v[i])); }
void main() {
    uint r = linear_group() * gl_NumSubgroups + gl_SubgroupID;
    if (r >= p.rows) return;  // uniform over the subgroup
    uint lane = gl_SubgroupInvocationID;
    uint n2 = p.n / 2u, base = r * n2;
    float d = 0.0;
    for (uint i = lane; i < n2; i += gl_SubgroupSize) d += dot(load2(p.addr_dp, base + i), load2(p.addr_p, base + i));
    d = subgroupAdd(d);
    for (uint i = lane; i < n2; i += gl_SubgroupSize) {
        vec2 pv = load2(p.addr_p, base + i);
        Pairs(p.addr_ds).v[base + i] = packUint2x32(floatBitsToUint(pv * (load2(p.addr_dp, base + i) - d)));
    }
}
#else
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
#endif
