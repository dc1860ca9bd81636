#version 450
// GroupNorm input gradient (gamma/beta frozen), optionally through a fused SiLU:
//   z = xhat * gamma + beta, dz = dy * act'(z), g = dz * gamma,
//   dx = rstd * (g - mean(g) - xhat * mean(g * xhat))      (means over the group)
// (+ the previous dx when accumulate). One workgroup per (image, group); mean and rstd
// come from the forward's stats.
// @variant f16: STORAGE_F16
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const uint ACT = 3;
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) readonly buffer DY { STORE_T v[]; } dy;
layout(binding = 2) readonly buffer Gamma { STORE_T v[]; } gamma;
layout(binding = 3) readonly buffer Beta { STORE_T v[]; } beta;
layout(binding = 4) readonly buffer Stats { float v[]; } stats;
layout(binding = 5) buffer DX { STORE_T v[]; } dx;
layout(push_constant) uniform Push {
    uint ngroups; uint cpg; uint hw; uint groups; uint g_base; uint accumulate;
} p;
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
    for (uint c = 0u; c < p.cpg; ++c) {
        float ga = float(gamma.v[c0 + c]), be = float(beta.v[c0 + c]);
        uint o = base + c * p.hw;
        for (uint i = tid; i < p.hw; i += 256u) {
            float xh = (float(x.v[o + i]) - mean) * rstd;
            float gd = float(dy.v[o + i]) * ga;
            if (ACT != 3u) gd *= act_grad(ACT, xh * ga + be);
            s1 += gd; s2 += gd * xh;
        }
    }
    float m1 = wg_sum(s1) / float(n);
    float m2 = wg_sum(s2) / float(n);
    for (uint c = 0u; c < p.cpg; ++c) {
        float ga = float(gamma.v[c0 + c]), be = float(beta.v[c0 + c]);
        uint o = base + c * p.hw;
        for (uint i = tid; i < p.hw; i += 256u) {
            float xh = (float(x.v[o + i]) - mean) * rstd;
            float gd = float(dy.v[o + i]) * ga;
            if (ACT != 3u) gd *= act_grad(ACT, xh * ga + be);
            float r = rstd * (gd - m1 - xh * m2);
            if (p.accumulate != 0u) r += float(dx.v[o + i]);
            dx.v[o + i] = TO_STORE(r);
        }
    }
}
