#version 450
// LayerNorm input gradient (gamma/beta frozen): g = dy * gamma,
//   dx = rstd * (g - mean(g) - xhat * mean(g * xhat)) (+ previous dx when accumulate).
// @variant f16: STORAGE_F16
// @variant rows: LN_ROWS
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x = 64) in;
#ifdef LN_ROWS
// LN_ROWS (`rows`, f32, even c; CPU devices): one subgroup per row, no barrier, x, dy,
// gamma and dx by device address as aligned 64-bit pairs (see layer_norm.comp).
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 8) buffer Pairs { uint64_t v[]; };
layout(binding = 3) readonly buffer Stats { float v[]; } stats;
layout(push_constant) uniform Push {
    uint64_t addr_x; uint64_t addr_dy; uint64_t addr_gamma; uint64_t addr_dx;
    uint rows; uint c; uint row_base; uint accumulate;
} p;
vec2 load2(uint64_t a, uint i) { return uintBitsToFloat(unpackUint2x32(Pairs(a).v[i])); }
void main() {
    uint r = linear_group() * gl_NumSubgroups + gl_SubgroupID;
    if (r >= p.rows) return;   // uniform over the subgroup
    uint lane = gl_SubgroupInvocationID;
    uint c2 = p.c / 2u, base = r * c2;
    float mean = stats.v[2u * (p.row_base + r)], rstd = stats.v[2u * (p.row_base + r) + 1u];
    float s1 = 0.0, s2 = 0.0;
    for (uint i = lane; i < c2; i += gl_SubgroupSize) {
        vec2 xh = (load2(p.addr_x, base + i) - mean) * rstd;
        vec2 gd = load2(p.addr_dy, base + i) * load2(p.addr_gamma, i);
        s1 += gd.x + gd.y; s2 += dot(gd, xh);
    }
    float m1 = subgroupAdd(s1) / float(p.c);
    float m2 = subgroupAdd(s2) / float(p.c);
    for (uint i = lane; i < c2; i += gl_SubgroupSize) {
        vec2 xh = (load2(p.addr_x, base + i) - mean) * rstd;
        vec2 gd = load2(p.addr_dy, base + i) * load2(p.addr_gamma, i);
        vec2 v = rstd * (gd - m1 - xh * m2);
        if (p.accumulate != 0u) v += load2(p.addr_dx, base + i);
        Pairs(p.addr_dx).v[base + i] = packUint2x32(floatBitsToUint(v));
    }
}
#else
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) readonly buffer DY { STORE_T v[]; } dy;
layout(binding = 2) readonly buffer Gamma { STORE_T v[]; } gamma;
layout(binding = 3) readonly buffer Stats { float v[]; } stats;
layout(binding = 4) buffer DX { STORE_T v[]; } dx;
layout(push_constant) uniform Push { uint rows; uint c; uint row_base; uint accumulate; } p;
void main() {
    uint r = linear_group();
    if (r >= p.rows) return;
    uint tid = gl_LocalInvocationID.x;
    uint base = r * p.c;
    float mean = stats.v[2u * (p.row_base + r)], rstd = stats.v[2u * (p.row_base + r) + 1u];
    float s1 = 0.0, s2 = 0.0;
    for (uint i = tid; i < p.c; i += 64u) {
        float xh = (float(x.v[base + i]) - mean) * rstd;
        float gd = float(dy.v[base + i]) * float(gamma.v[i]);
        s1 += gd; s2 += gd * xh;
    }
    float m1 = wg_sum(s1) / float(p.c);
    float m2 = wg_sum(s2) / float(p.c);
    for (uint i = tid; i < p.c; i += 64u) {
        float xh = (float(x.v[base + i]) - mean) * rstd;
        float gd = float(dy.v[base + i]) * float(gamma.v[i]);
        float v = rstd * (gd - m1 - xh * m2);
        if (p.accumulate != 0u) v += float(dx.v[base + i]);
        dx.v[base + i] = TO_STORE(v);
    }
}
#endif
