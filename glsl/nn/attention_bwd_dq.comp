#version 450
// Flash attention backward, query side (FlashAttention-2): for each query i, recompute
// P_ij = exp(S_ij − lse_i) tile by tile from Q, K and the saved logsumexp, and
//   dP_ij = dO_i · V_j,   dS_ij = P_ij (dP_ij − D_i),   dQ_i = scale · Σ_j dS_ij K_j.
// Nothing of size queries × keys is stored. Same work split and tiles as
// attention_fwd.comp (one query per lane, keys in subgroup tiles from attention_kv.glsl).
// Rows with lse = −∞ (every key masked) get dQ = 0.
// @variant f16: STORAGE_F16
// @variant gga: ATTN_KV_GGA
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"

layout(constant_id = 0) const uint SG = 8;
layout(constant_id = 1) const uint NSUB = 4;
layout(constant_id = 2) const uint HEAD_DIM = 40;
layout(local_size_x_id = 5) in;

// causal: key j visible to query i iff j ≤ i (top-left aligned, as PyTorch). Masking
// options are push constants, not specialization constants: one pipeline per head_dim
// and dtype (llvmpipe JIT-compiles each unrolled pipeline for seconds).
#define ATTN_PUSH_FIELDS uint heads; uint nq; float scale; uint causal;
#include "attention_kv.glsl"
#define CAUSAL (p.causal != 0u)

layout(binding = 0) readonly buffer Q { STORE_T v[]; } q;
layout(binding = 1) readonly buffer DOut { STORE_T v[]; } dout;
layout(binding = 2) readonly buffer Lse { float v[]; } lse;
layout(binding = 3) readonly buffer Delta { float v[]; } delta;
layout(binding = 4) buffer DQ { STORE_T v[]; } dq;

void main() {
    uint lane = gl_SubgroupInvocationID;
    uint bh = gl_WorkGroupID.y;
    uint b = bh / p.heads, h = bh % p.heads;
    uint q_first = (gl_WorkGroupID.x * NSUB + gl_SubgroupID) * SG;
    uint qi = q_first + lane;
    bool q_ok = qi < p.nq;
    uint qrow = (bh * p.nq + (q_ok ? qi : 0u)) * HEAD_DIM;

    float qr[HEAD_DIM];
    float dor[HEAD_DIM];
    float acc[HEAD_DIM];
    [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) {
        qr[d] = q_ok ? float(q.v[qrow + d]) * p.scale : 0.0;
        dor[d] = q_ok ? float(dout.v[qrow + d]) : 0.0;
        acc[d] = 0.0;
    }
    float lse_i = q_ok ? lse.v[bh * p.nq + qi] : ATTN_NEG;
    bool row_dead = !(lse_i > ATTN_NEG_HALF); // also catches −∞ and NaN
    float delta_i = q_ok ? delta.v[bh * p.nq + qi] : 0.0;

    uint kend = CAUSAL ? min(p.nk, q_first + SG) : p.nk;
    for (uint key0 = 0u; key0 < kend; key0 += SG) {
        float kt[HEAD_DIM];
        float vt[HEAD_DIM];
        AttnKey key = attn_load_k_tile(b, h, p.heads, key0, lane, kt);
        attn_load_v_tile(key, vt);
        float kbias = key.masked ? ATTN_NEG : key.bias;
        [[unroll]] for (uint c = 0u; c < SG; ++c) {
            float s = 0.0, dp = 0.0;
            [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) {
                s = fma(qr[d], subgroupBroadcast(kt[d], c), s);
                dp = fma(dor[d], subgroupBroadcast(vt[d], c), dp);
            }
            float bc = subgroupBroadcast(kbias, c);
            bool dead = row_dead || bc <= ATTN_NEG_HALF || (CAUSAL && key0 + c > qi);
            float pc = dead ? 0.0 : exp(s + bc - lse_i);
            float ds = pc * (dp - delta_i);
            [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) acc[d] = fma(ds, subgroupBroadcast(kt[d], c), acc[d]);
        }
    }
    if (q_ok)
        [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) dq.v[qrow + d] = TO_STORE(acc[d] * p.scale);
}
