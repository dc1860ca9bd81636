#version 450
// GroupNorm input gradient (gamma/beta frozen), optionally through a fused SiLU:
//   z = xhat * gamma + beta, dz = dy * act'(z), g = dz * gamma,
//   dx = rstd * (g - mean(g) - xhat * mean(g * xhat))      (means over the group)
// (+ the previous dx when accumulate). One workgroup of WG invocations per (image,
// group), walking it as one flat range (see group_norm.comp); mean and rstd come from
// the forward's stats.
//
// GN_PAIRS (`pairs`, f32, even hw; CPU devices): x, dy and dx by device address as
// aligned 64-bit pairs, one channel at a time (see group_norm.comp).
// @variant f16: STORAGE_F16
// @variant pairs: GN_PAIRS
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x_id = 1) in;
layout(constant_id = 0) const uint ACT = 3;
layout(constant_id = 1) const uint WG = 256;
#ifdef GN_PAIRS
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 8) buffer Pairs { uint64_t v[]; };
#else
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) readonly buffer DY { STORE_T v[]; } dy;
layout(binding = 5) buffer DX { STORE_T v[]; } dx;
#endif
layout(binding = 2) readonly buffer Gamma { STORE_T v[]; } gamma;
layout(binding = 3) readonly buffer Beta { STORE_T v[]; } beta;
layout(binding = 4) readonly buffer Stats { float v[]; } stats;
layout(push_constant) uniform Push {
#ifdef GN_PAIRS
    uint64_t addr_x; uint64_t addr_dy; uint64_t addr_dx;
#endif
    uint ngroups; uint cpg; uint hw; uint groups; uint g_base; uint accumulate;
} p;
#ifdef GN_PAIRS
vec2 load2(uint64_t a, uint i) { return uintBitsToFloat(unpackUint2x32(Pairs(a).v[i])); }
void main() {
    uint gi = linear_group();
    if (gi >= p.ngroups) return;
    uint tid = gl_LocalInvocationID.x;
    uint n = p.cpg * p.hw;
    uint hw2 = p.hw / 2u;
    uint base = gi * (n / 2u);        // in pairs
    uint gg = p.g_base + gi;
    float mean = stats.v[2u * gg], rstd = stats.v[2u * gg + 1u];
    uint c0 = (gg % p.groups) * p.cpg;
    float s1 = 0.0, s2 = 0.0;
    for (uint c = 0u; c < p.cpg; ++c) {
        float ga = float(gamma.v[c0 + c]), be = float(beta.v[c0 + c]);
        uint cb = base + c * hw2;
        for (uint j = tid; j < hw2; j += WG) {
            vec2 xh = (load2(p.addr_x, cb + j) - mean) * rstd;
            vec2 gd = load2(p.addr_dy, cb + j) * ga;
            if (ACT != 3u) gd *= vec2(act_grad(ACT, xh.x * ga + be), act_grad(ACT, xh.y * ga + be));
            s1 += gd.x + gd.y; s2 += dot(gd, xh);
        }
    }
    float m1 = wg_sum(s1) / float(n);
    float m2 = wg_sum(s2) / float(n);
    for (uint c = 0u; c < p.cpg; ++c) {
        float ga = float(gamma.v[c0 + c]), be = float(beta.v[c0 + c]);
        uint cb = base + c * hw2;
        for (uint j = tid; j < hw2; j += WG) {
            vec2 xh = (load2(p.addr_x, cb + j) - mean) * rstd;
            vec2 gd = load2(p.addr_dy, cb + j) * ga;
            if (ACT != 3u) gd *= vec2(act_grad(ACT, xh.x * ga + be), act_grad(ACT, xh.y * ga + be));
            vec2 r = rstd * (gd - m1 - xh * m2);
            if (p.accumulate != 0u) r += load2(p.addr_dx, cb + j);
            Pairs(p.addr_dx).v[cb + j] = packUint2x32(floatBitsToUint(r));
        }
    }
}
#else
void main() {
    uint gi = linear_group();
    if (gi >= p.ngroups) return;
    uint tid = gl_LocalInvocationID.x;
    uint n = p.cpg * p.hw;
    uint base = gi * n;
    uint gg = p.g_base + gi;
    float mean = stats.v[2u * gg], rstd = stats.v[2u * gg + 1u];
    uint c0 = (gg % p.groups) * p.cpg;
    float s1 = 0.0, s2 = 0.0;
    for (uint i = tid; i < n; i += WG) {
        uint c = c0 + i / p.hw;
        float ga = float(gamma.v[c]), be = float(beta.v[c]);
        float xh = (float(x.v[base + i]) - mean) * rstd;
        float gd = float(dy.v[base + i]) * ga;
        if (ACT != 3u) gd *= act_grad(ACT, xh * ga + be);
        s1 += gd; s2 += gd * xh;
    }
    float m1 = wg_sum(s1) / float(n);
    float m2 = wg_sum(s2) / float(n);
    for (uint i = tid; i < n; i += WG) {
        uint c = c0 + i / p.hw;
        float ga = float(gamma.v[c]), be = float(beta.v[c]);
        float xh = (float(x.v[base + i]) - mean) * rstd;
        float gd = float(dy.v[base + i]) * ga;
        if (ACT != 3u) gd *= act_grad(ACT, xh * ga + be);
        float r = rstd * (gd - m1 - xh * m2);
        if (p.accumulate != 0u) r += float(dx.v[base + i]);
        dx.v[base + i] = TO_STORE(r);
    }
}
#endif
