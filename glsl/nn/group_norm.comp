#version 450
// GroupNorm forward over NCHW, optionally fused with SiLU:
//   y = act((x - mean_g) * rstd_g * gamma[c] + beta[c]),  rstd = 1 / sqrt(var + eps)
// One workgroup per (image, group); a group is cpg*hw contiguous elements. Two passes
// (mean, then the centred sum of squares) rather than E[x²]−E[x]², which cancels badly
// for groups of a million elements with a large mean. Saves (mean, rstd) per group for
// the backward. x and y bind a chunk of whole groups starting at global group g_base.
// @variant f16: STORAGE_F16
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const uint ACT = 3;   // 0: fused SiLU, 3: none
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) readonly buffer Gamma { STORE_T v[]; } gamma;
layout(binding = 2) readonly buffer Beta { STORE_T v[]; } beta;
layout(binding = 3) writeonly buffer Y { STORE_T v[]; } y;
layout(binding = 4) buffer Stats { float v[]; } stats;   // [2 * groups overall]
layout(push_constant) uniform Push {
    uint ngroups; uint cpg; uint hw; uint groups; uint g_base; float eps;
} p;
void main() {
    uint gi = linear_group();
    if (gi >= p.ngroups) return;      // uniform per workgroup
    uint tid = gl_LocalInvocationID.x;
    uint n = p.cpg * p.hw;
    uint base = gi * n;
    float s = 0.0;
    for (uint i = tid; i < n; i += 256u) s += float(x.v[base + i]);
    float mean = wg_sum(s) / float(n);
    float q = 0.0;
    for (uint i = tid; i < n; i += 256u) { float d = float(x.v[base + i]) - mean; q += d * d; }
    float rstd = inversesqrt(wg_sum(q) / float(n) + p.eps);
    uint gg = p.g_base + gi;
    uint c0 = (gg % p.groups) * p.cpg;
    for (uint c = 0u; c < p.cpg; ++c) {
        float a = rstd * float(gamma.v[c0 + c]);
        float b = float(beta.v[c0 + c]) - mean * a;
        uint o = base + c * p.hw;
        for (uint i = tid; i < p.hw; i += 256u) y.v[o + i] = TO_STORE(act_f(ACT, float(x.v[o + i]) * a + b));
    }
    if (tid == 0u) { stats.v[2u * gg] = mean; stats.v[2u * gg + 1u] = rstd; }
}
