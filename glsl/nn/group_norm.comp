#version 450
// GroupNorm forward over NCHW, optionally fused with SiLU:
//   y = act((x - mean_g) * rstd_g * gamma[c] + beta[c]),  rstd = 1 / sqrt(var + eps)
// One workgroup of WG invocations per (image, group); a group is cpg*hw contiguous
// elements, walked as one flat range (so a group of many small channels keeps every
// invocation busy). WG follows the group size (`GroupNorm::workgroup`): on lavapipe a
// workgroup costs per invocation at every barrier, and the UNet's low-resolution groups
// have a few hundred elements. CPU devices run the `pairs` kernel with WG = the subgroup
// size and ONE_SG (`GroupNorm::one_subgroup`): no barriers at all, 2-4x faster there. Two passes for the statistics
// (mean, then the centred sum of squares; one shifted pass in GN_PAIRS, below) rather than
// E[x²]−E[x]², which cancels badly for groups of a million elements with a large mean.
// Saves (mean, rstd) per group for
// the backward. x and y bind a chunk of whole groups starting at global group g_base.
//
// GN_PAIRS (`pairs`, f32; CPU devices): x and y by device address as aligned 64-bit pairs
// of elements, and the normalising pass one channel at a time (gamma and beta loaded once
// per channel, no division per element). On lavapipe each load or store whose address
// differs across lanes is a gather (or a per-lane loop) costing about the same whatever it
// carries: pairs halve their count (see nn/conv2d.comp's CONV_PAIR3). A range that starts
// or ends between the elements of a pair (an odd hw: the UNet's 1x1 level) takes its first
// and last element singly (gn_span), so one pipeline serves every shape.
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
layout(binding = 3) writeonly buffer Y { STORE_T v[]; } y;
#endif
layout(binding = 1) readonly buffer Gamma { STORE_T v[]; } gamma;
layout(binding = 2) readonly buffer Beta { STORE_T v[]; } beta;
layout(binding = 4) buffer Stats { float v[]; } stats;   // [2 * groups overall]
layout(push_constant) uniform Push {
#ifdef GN_PAIRS
    uint64_t addr_x; uint64_t addr_y;
#endif
    uint ngroups; uint cpg; uint hw; uint groups; uint g_base; float eps;
    // 1: fused SiLU. A push constant, not a specialisation: one pipeline for both (on
    // lavapipe each is JIT-compiled at first use, ~0.2 s for this kernel).
    uint silu; uint pad_;
} p;
float gn_act(float v) { return p.silu != 0u ? act_f(0u, v) : v; }
#ifdef GN_PAIRS
// Loop trips per block sum of the statistics (see main).
const uint GN_BLOCK = 64u;
vec2 load_x(uint i) { return uintBitsToFloat(unpackUint2x32(Pairs(p.addr_x).v[i])); }
float load_x1(uint e) { return Elems(p.addr_x).v[e]; }
// Elements [e, e + len) as a single head element (e odd), pairs [p0, p0 + np), and a
// single tail element.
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
// Pair q of y: act(x * a + b).
void gn_norm_pair(uint q, float a, float b) {
    vec2 v = load_x(q);
    vec2 r = vec2(gn_act(v.x * a + b), gn_act(v.y * a + b));
    Pairs(p.addr_y).v[q] = packUint2x32(floatBitsToUint(r));
}
void main() {
    uint gi = linear_group();
    if (gi >= p.ngroups) return;      // uniform per workgroup
    uint tid = gl_LocalInvocationID.x;
    uint n = p.cpg * p.hw;
    uint e0 = gi * n;                 // the group's first element
    GnSpan gs = gn_span(e0, n);
    // The statistics in one pass over x: each lane sums its elements shifted by one of
    // them (k, its first pair's first element), d = x - k, as s1 = sum d and s2 = sum d^2;
    // its count c, mean m = k + s1 / c and centred sum of squares M2 = s2 - s1^2 / c are
    // then merged exactly across the lanes: mean = sum(c m) / n, M2 = sum(M2 + c (m -
    // mean)^2). The shift is one of the data, so the cancellation in a lane's M2 is bounded
    // by (k - m)^2, which the group's own M2 holds (no E[x^2] - E[x]^2 blow-up for a large
    // mean or an outlying k).
    float k = tid < gs.np ? load_x(gs.p0 + tid).x : (gs.head ? load_x1(e0) : 0.0);
    float c = 0.0, s1 = 0.0, s2 = 0.0;
    // Two pairs per trip: on lavapipe every loop-carried value is blended with the loop's
    // execution mask once per trip. The sums go through block sums of GN_BLOCK trips, so
    // that a lane's long run (a group of a million elements is 131072 per lane where the
    // workgroup is one subgroup of 8) adds short sums to short sums.
    uint i = tid;
    while (i + WG < gs.np) {
        float b1 = 0.0, b2 = 0.0, bc = 0.0;
        for (uint t = 0u; t < GN_BLOCK && i + WG < gs.np; ++t, i += 2u * WG) {
            vec2 d0 = load_x(gs.p0 + i) - k, d1 = load_x(gs.p0 + i + WG) - k;
            b1 += (d0.x + d0.y) + (d1.x + d1.y);
            b2 += dot(d0, d0) + dot(d1, d1);
            bc += 4.0;
        }
        s1 += b1;
        s2 += b2;
        c += bc;
    }
    if (i < gs.np) {
        vec2 d = load_x(gs.p0 + i) - k;
        s1 += d.x + d.y;
        s2 += dot(d, d);
        c += 2.0;
    }
    if (tid == 0u && gs.head) { float d = load_x1(e0) - k; s1 += d; s2 += d * d; c += 1.0; }
    if (tid == 1u && gs.tail) { float d = load_x1(e0 + n - 1u) - k; s1 += d; s2 += d * d; c += 1.0; }
    float ml = c > 0.0 ? k + s1 / c : 0.0;
    float m2l = c > 0.0 ? max(s2 - s1 * (s1 / c), 0.0) : 0.0;
    float mean = wg_sum(c * ml) / float(n);
    float dm = ml - mean;
    float rstd = inversesqrt(wg_sum(m2l + c * dm * dm) / float(n) + p.eps);
    uint gg = p.g_base + gi;
    uint c0 = (gg % p.groups) * p.cpg;
    for (uint c = 0u; c < p.cpg; ++c) {
        float a = rstd * float(gamma.v[c0 + c]);
        float b = float(beta.v[c0 + c]) - mean * a;
        uint ce = e0 + c * p.hw;
        GnSpan cs = gn_span(ce, p.hw);
        uint j = tid;
        for (; j + WG < cs.np; j += 2u * WG) {
            gn_norm_pair(cs.p0 + j, a, b);
            gn_norm_pair(cs.p0 + j + WG, a, b);
        }
        if (j < cs.np) gn_norm_pair(cs.p0 + j, a, b);
        if (tid == 0u && cs.head) Elems(p.addr_y).v[ce] = gn_act(load_x1(ce) * a + b);
        if (tid == 1u && cs.tail) Elems(p.addr_y).v[ce + p.hw - 1u] = gn_act(load_x1(ce + p.hw - 1u) * a + b);
    }
    if (tid == 0u) { stats.v[2u * gg] = mean; stats.v[2u * gg + 1u] = rstd; }
}
#else
void main() {
    uint gi = linear_group();
    if (gi >= p.ngroups) return;      // uniform per workgroup
    uint tid = gl_LocalInvocationID.x;
    uint n = p.cpg * p.hw;
    uint base = gi * n;
    float s = 0.0;
    for (uint i = tid; i < n; i += WG) s += float(x.v[base + i]);
    float mean = wg_sum(s) / float(n);
    float q = 0.0;
    for (uint i = tid; i < n; i += WG) { float d = float(x.v[base + i]) - mean; q += d * d; }
    float rstd = inversesqrt(wg_sum(q) / float(n) + p.eps);
    uint gg = p.g_base + gi;
    uint c0 = (gg % p.groups) * p.cpg;
    for (uint i = tid; i < n; i += WG) {
        uint c = c0 + i / p.hw;
        float a = rstd * float(gamma.v[c]);
        float b = float(beta.v[c]) - mean * a;
        y.v[base + i] = TO_STORE(gn_act(float(x.v[base + i]) * a + b));
    }
    if (tid == 0u) { stats.v[2u * gg] = mean; stats.v[2u * gg + 1u] = rstd; }
}
#endif
