#version 450
// Flash attention backward, query side (FlashAttention-2): for each query i, recompute
// P_ij = exp(S_ij − lse_i) tile by tile from Q, K and the saved logsumexp, and
//   dP_ij = dO_i · V_j,   dS_ij = P_ij (dP_ij − D_i),   dQ_i = scale · Σ_j dS_ij K_j.
// Nothing of size queries × keys is stored. Same work split and tiles as
// attention_fwd.comp (TQ queries per lane, keys in subgroup tiles from attention_kv.glsl,
// tiles whose every key is masked skipped). Rows with lse = −∞ (every key masked) get
// dQ = 0. TQ > 1 makes each K/V element load and broadcast feed TQ queries: the guided
// variant uses it (each of its key elements is a 4-tap bilinear gather, 3× slower than
// the forward at TQ = 1 on llvmpipe); the plain path keeps the default 1.
// @variant f16: STORAGE_F16
// @variant guided: ATTN_KEYS_GUIDED
// @variant rolled: ATTN_ROLLED
// @variant rolled_f16: ATTN_ROLLED STORAGE_F16
// @variant rolled_guided: ATTN_ROLLED ATTN_KEYS_GUIDED
// @variant guided_f16: ATTN_KEYS_GUIDED STORAGE_F16
// @variant rolled_guided_f16: ATTN_ROLLED ATTN_KEYS_GUIDED STORAGE_F16
// @variant pairs: ATTN_PAIRS
// @variant rolled_pairs: ATTN_ROLLED ATTN_PAIRS
// (pairs: the key tiles' K and V rows by address as 64-bit pairs; attention_kv.glsl)
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_KHR_shader_subgroup_vote : require
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"

layout(constant_id = 0) const uint SG = 8;
layout(constant_id = 1) const uint NSUB = 4;
layout(constant_id = 2) const uint HEAD_DIM = 40;
layout(local_size_x_id = 5) in;
layout(constant_id = 6) const uint TQ = 1;        // queries per lane

#include "attention_kv.glsl" // push block p, K/V side, CAUSAL

layout(binding = 0) readonly buffer Q { STORE_T v[]; } q;
layout(binding = 1) readonly buffer DOut { STORE_T v[]; } dout;
layout(binding = 2) readonly buffer Lse { float v[]; } lse;
layout(binding = 3) readonly buffer Delta { float v[]; } delta;
layout(binding = 4) buffer DQ { STORE_T v[]; } dq;

void main() {
    uint lane = gl_SubgroupInvocationID;
    uint bh = gl_WorkGroupID.y;
    uint b = bh / p.heads, h = bh % p.heads;
    // This subgroup's SG·TQ queries: query t·SG + lane of the block is this lane's t-th.
    uint q_first = (gl_WorkGroupID.x * NSUB + gl_SubgroupID) * SG * TQ;
    uint qi[TQ];
    uint qrow[TQ];
    bool q_ok[TQ];
    float qr[TQ][HEAD_DIM];
    float dor[TQ][HEAD_DIM];
    float acc[TQ][HEAD_DIM];
    float lse_i[TQ];
    float delta_i[TQ];
    bool row_dead[TQ];
    [[unroll]] for (uint t = 0u; t < TQ; ++t) {
        qi[t] = q_first + t * SG + lane;
        q_ok[t] = qi[t] < p.nq;
        qrow[t] = (bh * p.nq + (q_ok[t] ? qi[t] : 0u)) * HEAD_DIM;
        // Loads of a valid row, then selects (no branch per element: JIT time, see
        // attention_fwd.comp).
#ifdef ATTN_PAIRS
        ATTN_LOAD_PAIRS(qr[t], q_ok[t], p.addr_q, qrow[t], p.scale);
        ATTN_LOAD_PAIRS(dor[t], q_ok[t], p.addr_g, qrow[t], 1.0);
#else
        ATTN_LOAD_ROW(qr[t], q_ok[t], float(q.v[qrow[t] + d_]) * p.scale);
        ATTN_LOAD_ROW(dor[t], q_ok[t], float(dout.v[qrow[t] + d_]));
#endif
        D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) acc[t][d] = 0.0;
        uint ri = bh * p.nq + (q_ok[t] ? qi[t] : 0u);
        float lse_v = lse.v[ri], delta_v = delta.v[ri];
        lse_i[t] = q_ok[t] ? lse_v : ATTN_NEG;
        row_dead[t] = !(lse_i[t] > ATTN_NEG_HALF); // also catches −∞ and NaN
        delta_i[t] = q_ok[t] ? delta_v : 0.0;
    }

    uint kend = CAUSAL ? min(p.nk, q_first + SG * TQ) : p.nk;
    for (uint key0 = 0u; key0 < kend; key0 += SG) {
        AttnKey key = attn_key(b, h, p.heads, key0 + lane);
        if (subgroupAll(key.masked)) continue; // contributes nothing
        float kt[HEAD_DIM];
        float vt[HEAD_DIM];
        attn_load_k_row(key, kt);
        attn_load_v_row(key, vt);
        float kbias = key.masked ? ATTN_NEG : key.bias;
        // Rolled over the tile's keys (dynamic, subgroup-uniform broadcast lane), unrolled
        // over head_dim and TQ: the same JIT-size trade as attention_fwd.comp.
        [[dont_unroll]] for (uint c = 0u; c < SG; ++c) {
            float s[TQ];
            float dp[TQ];
            [[unroll]] for (uint t = 0u; t < TQ; ++t) {
                s[t] = 0.0;
                dp[t] = 0.0;
            }
            D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) {
                float kc = subgroupBroadcast(kt[d], c);
                float vc = subgroupBroadcast(vt[d], c);
                [[unroll]] for (uint t = 0u; t < TQ; ++t) {
                    s[t] = fma(qr[t][d], kc, s[t]);
                    dp[t] = fma(dor[t][d], vc, dp[t]);
                }
            }
            float bc = subgroupBroadcast(kbias, c);
            float ds[TQ];
            [[unroll]] for (uint t = 0u; t < TQ; ++t) {
                bool dead = row_dead[t] || bc <= ATTN_NEG_HALF || (CAUSAL && key0 + c > qi[t]);
                float e = exp(s[t] + bc - lse_i[t]);
                float pc = dead ? 0.0 : e;
                ds[t] = pc * (dp[t] - delta_i[t]);
            }
            D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) {
                float kc = subgroupBroadcast(kt[d], c);
                [[unroll]] for (uint t = 0u; t < TQ; ++t) acc[t][d] = fma(ds[t], kc, acc[t][d]);
            }
        }
    }
    [[unroll]] for (uint t = 0u; t < TQ; ++t) {
        if (q_ok[t]) {
            D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) acc[t][d] *= p.scale;
            ATTN_STORE_ROW(dq, qrow[t], acc[t]);
        }
    }
}
