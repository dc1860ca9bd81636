#version 450
// GroupNorm input gradient (gamma/beta frozen), optionally through a fused SiLU:
//   z = xhat * gamma + beta, dz = dy * act'(z), g = dz * gamma,
//   dx = rstd * (g - mean(g) - xhat * mean(g * xhat))      (means over the group)
// (+ the previous dx when accumulate). One workgroup of WG invocations per (image,
// group), walking it as one flat range (see group_norm.comp); mean and rstd come from
// the forward's stats.
// @variant f16: STORAGE_F16
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x_id = 1) in;
layout(constant_id = 0) const uint ACT = 3;
layout(constant_id = 1) const uint WG = 256;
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
