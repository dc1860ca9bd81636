#version 450
// GroupNorm forward over NCHW, optionally fused with SiLU:
//   y = act((x - mean_g) * rstd_g * gamma[c] + beta[c]),  rstd = 1 / sqrt(var + eps)
// One workgroup of WG invocations per (image, group); a group is cpg*hw contiguous
// elements, walked as one flat range (so a group of many small channels keeps every
// invocation busy). WG follows the group size (`GroupNorm::workgroup`): on lavapipe a
// workgroup costs per invocation at every barrier, and the UNet's low-resolution groups
// have a few hundred elements. Two passes
// (mean, then the centred sum of squares) rather than E[x²]−E[x]², which cancels badly
// for groups of a million elements with a large mean. Saves (mean, rstd) per group for
// the backward. x and y bind a chunk of whole groups starting at global group g_base.
//
// GN_PAIRS (`pairs`, f32, even hw; CPU devices): x and y by device address as aligned
// 64-bit pairs of elements, and the normalising pass one channel at a time (gamma and beta
// loaded once per channel, no division per element). On lavapipe each load or store whose
// address differs across lanes is a gather (or a per-lane loop) costing about the same
// whatever it carries: pairs halve their count (see nn/conv2d.comp's CONV_PAIR3).
// @variant f16: STORAGE_F16
// @variant pairs: GN_PAIRS
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x_id = 1) in;
layout(constant_id = 0) const uint ACT = 3;   // 0: fused SiLU, 3: none
layout(constant_id = 1) const uint WG = 256;
#ifdef GN_PAIRS
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 8) buffer Pairs { uint64_t v[]; };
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
} p;
#ifdef GN_PAIRS
vec2 load_x(uint i) { return uintBitsToFloat(unpackUint2x32(Pairs(p.addr_x).v[i])); }
void main() {
    uint gi = linear_group();
    if (gi >= p.ngroups) return;      // uniform per workgroup
    uint tid = gl_LocalInvocationID.x;
    uint n = p.cpg * p.hw;
    uint hw2 = p.hw / 2u, n2 = n / 2u;
    uint base = gi * n2;              // in pairs
    float s = 0.0;
    for (uint i = tid; i < n2; i += WG) { vec2 v = load_x(base + i); s += v.x + v.y; }
    float mean = wg_sum(s) / float(n);
    float q = 0.0;
    for (uint i = tid; i < n2; i += WG) { vec2 d = load_x(base + i) - mean; q += dot(d, d); }
    float rstd = inversesqrt(wg_sum(q) / float(n) + p.eps);
    uint gg = p.g_base + gi;
    uint c0 = (gg % p.groups) * p.cpg;
    for (uint c = 0u; c < p.cpg; ++c) {
        float a = rstd * float(gamma.v[c0 + c]);
        float b = float(beta.v[c0 + c]) - mean * a;
        uint cb = base + c * hw2;
        for (uint j = tid; j < hw2; j += WG) {
            vec2 v = load_x(cb + j);
            vec2 r = vec2(act_f(ACT, v.x * a + b), act_f(ACT, v.y * a + b));
            Pairs(p.addr_y).v[cb + j] = packUint2x32(floatBitsToUint(r));
        }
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
        y.v[base + i] = TO_STORE(act_f(ACT, float(x.v[base + i]) * a + b));
    }
    if (tid == 0u) { stats.v[2u * gg] = mean; stats.v[2u * gg + 1u] = rstd; }
}
#endif
