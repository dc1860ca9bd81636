#version 450
// GroupNorm input gradient (gamma/beta frozen), optionally through a fused SiLU:
//   z = xhat * gamma + beta, dz = dy * act'(z), g = dz * gamma,
//   dx = rstd * (g - mean(g) - xhat * mean(g * xhat))      (means over the group)
// (+ the previous dx when accumulate is 1; + a separate addend, by address in GN_PAIRS, when
// it is 2: the sum of two gradients without a pass of its own). One workgroup of WG invocations per (image,
// group), walking it as one flat range (see group_norm.comp); mean and rstd come from
// the forward's stats.
//
// GN_PAIRS (`pairs`, f32; CPU devices): x, dy and dx by device address as aligned 64-bit
// pairs, one channel at a time, a channel's odd first or last element singly (see
// group_norm.comp).
// @variant f16: STORAGE_F16
// @variant pairs: GN_PAIRS
#include "common.glsl"
// True where the workgroup is one subgroup (WG = the subgroup size; CPU devices): the
// reductions need no barriers.
layout(constant_id = 2) const bool ONE_SG = false;
#define WG_ONE_SG ONE_SG
#include "nn_common.glsl"
layout(local_size_x_id = 1) in;
layout(constant_id = 1) const uint WG = 256;
#ifdef GN_PAIRS
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 8) buffer Pairs { uint64_t v[]; };
layout(buffer_reference, std430, buffer_reference_align = 4) buffer Elems { float v[]; };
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
    // addr_prev: the addend of accumulate == 2 (another tensor's gradient, read only).
    uint64_t addr_x; uint64_t addr_dy; uint64_t addr_dx; uint64_t addr_prev;
#endif
    uint ngroups; uint cpg; uint hw; uint groups; uint g_base; uint accumulate;
    uint silu; uint pad_;  // 1: through a fused SiLU (a push constant: see group_norm.comp)
} p;
#ifdef GN_PAIRS
const uint GN_BLOCK = 64u;  // loop trips per block sum (see main)
vec2 load2(uint64_t a, uint i) { return uintBitsToFloat(unpackUint2x32(Pairs(a).v[i])); }
// As gn_span in group_norm.comp: [e, e + len) as a head element, pairs, a tail element.
struct GnSpan { bool head; uint p0; uint np; bool tail; };
GnSpan gn_span(uint e, uint len) {
    GnSpan s;
    uint h = e & 1u;
    s.head = h != 0u && len > 0u;
    s.p0 = (e + h) / 2u;
    s.np = (len - min(h, len)) / 2u;
    s.tail = ((len - min(h, len)) & 1u) != 0u;
    return s;
}
// Element e's scaled gradient gd (through the SiLU) and normalised input xh.
void gn_elem(uint e, float mean, float rstd, float ga, float be, out float gd, out float xh) {
    xh = (Elems(p.addr_x).v[e] - mean) * rstd;
    gd = Elems(p.addr_dy).v[e] * ga;
    if (p.silu != 0u) gd *= act_grad(0u, xh * ga + be);
}
// Pair q's scaled gradient and normalised input, as gn_elem.
void gn_pair(uint q, float mean, float rstd, float ga, float be, out vec2 gd, out vec2 xh) {
    xh = (load2(p.addr_x, q) - mean) * rstd;
    gd = load2(p.addr_dy, q) * ga;
    if (p.silu != 0u) gd *= vec2(act_grad(0u, xh.x * ga + be), act_grad(0u, xh.y * ga + be));
}
// Adds pair q to the sums of g and g * xhat.
void gn_sums(uint q, float mean, float rstd, float ga, float be, inout float s1, inout float s2) {
    vec2 gd, xh;
    gn_pair(q, mean, rstd, ga, be, gd, xh);
    s1 += gd.x + gd.y;
    s2 += dot(gd, xh);
}
// Writes (or adds) pair q of dx.
void gn_dx(uint q, float mean, float rstd, float ga, float be, float m1, float m2) {
    vec2 gd, xh;
    gn_pair(q, mean, rstd, ga, be, gd, xh);
    vec2 r = rstd * (gd - m1 - xh * m2);
    if (p.accumulate != 0u) r += load2(p.accumulate == 2u ? p.addr_prev : p.addr_dx, q);
    Pairs(p.addr_dx).v[q] = packUint2x32(floatBitsToUint(r));
}
void main() {
    uint gi = linear_group();
    if (gi >= p.ngroups) return;
    uint tid = gl_LocalInvocationID.x;
    uint n = p.cpg * p.hw;
    uint e0 = gi * n;                 // the group's first element
    uint gg = p.g_base + gi;
    float mean = stats.v[2u * gg], rstd = stats.v[2u * gg + 1u];
    uint c0 = (gg % p.groups) * p.cpg;
    float s1 = 0.0, s2 = 0.0;
    for (uint c = 0u; c < p.cpg; ++c) {
        float ga = float(gamma.v[c0 + c]), be = float(beta.v[c0 + c]);
        uint ce = e0 + c * p.hw;
        GnSpan cs = gn_span(ce, p.hw);
        // Two pairs per trip (on lavapipe each loop-carried value is blended with the
        // loop's execution mask once per trip), then the lane's odd last pair. Block sums
        // of GN_BLOCK trips, as the forward's statistics (group_norm.comp).
        uint j = tid;
        while (j + WG < cs.np) {
            float b1 = 0.0, b2 = 0.0;
            for (uint t = 0u; t < GN_BLOCK && j + WG < cs.np; ++t, j += 2u * WG) {
                gn_sums(cs.p0 + j, mean, rstd, ga, be, b1, b2);
                gn_sums(cs.p0 + j + WG, mean, rstd, ga, be, b1, b2);
            }
            s1 += b1;
            s2 += b2;
        }
        if (j < cs.np) gn_sums(cs.p0 + j, mean, rstd, ga, be, s1, s2);
        float gd1, xh1;
        if (tid == 0u && cs.head) { gn_elem(ce, mean, rstd, ga, be, gd1, xh1); s1 += gd1; s2 += gd1 * xh1; }
        if (tid == 1u && cs.tail) { gn_elem(ce + p.hw - 1u, mean, rstd, ga, be, gd1, xh1); s1 += gd1; s2 += gd1 * xh1; }
    }
    float m1 = wg_sum(s1) / float(n);
    float m2 = wg_sum(s2) / float(n);
    for (uint c = 0u; c < p.cpg; ++c) {
        float ga = float(gamma.v[c0 + c]), be = float(beta.v[c0 + c]);
        uint ce = e0 + c * p.hw;
        GnSpan cs = gn_span(ce, p.hw);
        uint j = tid;
        for (; j + WG < cs.np; j += 2u * WG) {
            gn_dx(cs.p0 + j, mean, rstd, ga, be, m1, m2);
            gn_dx(cs.p0 + j + WG, mean, rstd, ga, be, m1, m2);
        }
        if (j < cs.np) gn_dx(cs.p0 + j, mean, rstd, ga, be, m1, m2);
        for (uint k = 0u; k < 2u; ++k) {  // the single head (lane 0) and tail (lane 1) elements
            bool mine = k == 0u ? cs.head : cs.tail;
            if (tid == k && mine) {
                uint e = k == 0u ? ce : ce + p.hw - 1u;
                float gd1, xh1;
                gn_elem(e, mean, rstd, ga, be, gd1, xh1);
                float r = rstd * (gd1 - m1 - xh1 * m2);
                if (p.accumulate != 0u) r += Elems(p.accumulate == 2u ? p.addr_prev : p.addr_dx).v[e];
                Elems(p.addr_dx).v[e] = r;
            }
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
        if (p.silu != 0u) gd *= act_grad(0u, xh * ga + be);
        s1 += gd; s2 += gd * xh;
    }
    float m1 = wg_sum(s1) / float(n);
    float m2 = wg_sum(s2) / float(n);
    for (uint i = tid; i < n; i += WG) {
        uint c = c0 + i / p.hw;
        float ga = float(gamma.v[c]), be = float(beta.v[c]);
        float xh = (float(x.v[base + i]) - mean) * rstd;
        float gd = float(dy.v[base + i]) * ga;
        if (p.silu != 0u) gd *= act_grad(0u, xh * ga + be);
        float r = rstd * (gd - m1 - xh * m2);
        if (p.accumulate != 0u) r += float(dx.v[base + i]);
        dx.v[base + i] = TO_STORE(r);
    }
}
#endif
