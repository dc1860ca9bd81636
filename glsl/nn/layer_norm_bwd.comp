#version 450
// LayerNorm input gradient (gamma/beta frozen): g = dy * gamma,
//   dx = rstd * (g - mean(g) - xhat * mean(g * xhat)) (+ previous dx when accumulate).
// @variant f16: STORAGE_F16
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x = 64) in;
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
