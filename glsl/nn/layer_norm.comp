#version 450
// LayerNorm over the last dimension of [rows, c]:
//   y = (x - mean) * rstd * gamma + beta. One 64-invocation workgroup per row (rows are
// 320..1280 wide in SD1.5, 768 in CLIP); saves (mean, rstd) per row for the backward.
// @variant f16: STORAGE_F16
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x = 64) in;
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) readonly buffer Gamma { STORE_T v[]; } gamma;
layout(binding = 2) readonly buffer Beta { STORE_T v[]; } beta;
layout(binding = 3) writeonly buffer Y { STORE_T v[]; } y;
layout(binding = 4) buffer Stats { float v[]; } stats;
layout(push_constant) uniform Push { uint rows; uint c; uint row_base; float eps; } p;
void main() {
    uint r = linear_group();
    if (r >= p.rows) return;
    uint tid = gl_LocalInvocationID.x;
    uint base = r * p.c;
    float s = 0.0;
    for (uint i = tid; i < p.c; i += 64u) s += float(x.v[base + i]);
    float mean = wg_sum(s) / float(p.c);
    float q = 0.0;
    for (uint i = tid; i < p.c; i += 64u) { float d = float(x.v[base + i]) - mean; q += d * d; }
    float rstd = inversesqrt(wg_sum(q) / float(p.c) + p.eps);
    for (uint i = tid; i < p.c; i += 64u)
        y.v[base + i] = TO_STORE((float(x.v[base + i]) - mean) * rstd * float(gamma.v[i]) + float(beta.v[i]));
    if (tid == 0u) { stats.v[2u * (p.row_base + r)] = mean; stats.v[2u * (p.row_base + r) + 1u] = rstd; }
}
