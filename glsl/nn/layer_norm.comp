#version 450
// LayerNorm over the last dimension of [rows, c]:
//   y = (x - mean) * rstd * gamma + beta. One 64-invocation workgroup per row (rows are
// 320..1280 wide in SD1.5, 768 in CLIP); saves (mean, rstd) per row for the backward.
// @variant f16: STORAGE_F16
// @variant rows: LN_ROWS
#include "common.glsl"
#include "nn_common.glsl"
layout(local_size_x = 64) in;
#ifdef LN_ROWS
// LN_ROWS (`rows`, f32, even c; CPU devices): one subgroup per row and no barrier (the
// sums are subgroup sums), every operand by device address as aligned 64-bit pairs. On
// lavapipe each workgroup costs per invocation at every barrier and each load whose
// address differs across lanes is a gather costing about the same whatever it carries;
// the UNet's rows are 32..1280 wide, far fewer than a 64-invocation workgroup wants.
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 8) buffer Pairs { uint64_t v[]; };
layout(binding = 4) buffer Stats { float v[]; } stats;
layout(push_constant) uniform Push {
    uint64_t addr_x; uint64_t addr_gamma; uint64_t addr_beta; uint64_t addr_y;
    uint rows; uint c; uint row_base; float eps;
} p;
vec2 load2(uint64_t a, uint i) { return uintBitsToFloat(unpackUint2x32(Pairs(a).v[i])); }
void main() {
    uint r = linear_group() * gl_NumSubgroups + gl_SubgroupID;
    if (r >= p.rows) return;   // uniform over the subgroup
    uint lane = gl_SubgroupInvocationID;
    uint c2 = p.c / 2u, base = r * c2;
    float s = 0.0;
    for (uint i = lane; i < c2; i += gl_SubgroupSize) { vec2 v = load2(p.addr_x, base + i); s += v.x + v.y; }
    float mean = subgroupAdd(s) / float(p.c);
    float q = 0.0;
    for (uint i = lane; i < c2; i += gl_SubgroupSize) { vec2 d = load2(p.addr_x, base + i) - mean; q += dot(d, d); }
    float rstd = inversesqrt(subgroupAdd(q) / float(p.c) + p.eps);
    for (uint i = lane; i < c2; i += gl_SubgroupSize) {
        vec2 v = (load2(p.addr_x, base + i) - mean) * rstd * load2(p.addr_gamma, i) + load2(p.addr_beta, i);
        Pairs(p.addr_y).v[base + i] = packUint2x32(floatBitsToUint(v));
    }
    if (lane == 0u) { stats.v[2u * (p.row_base + r)] = mean; stats.v[2u * (p.row_base + r) + 1u] = rstd; }
}
#else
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
#endif
