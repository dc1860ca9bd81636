#version 450
// Flash attention backward, key side (FlashAttention-2): for each key j, recompute
// P_ij = exp(S_ij − lse_i) over query tiles from Q, K and the saved logsumexp, and
//   dV_j = Σ_i P_ij dO_i,   dS_ij = P_ij (dO_i·V_j − D_i),   dK_j = scale · Σ_i dS_ij Q_i.
// One key per lane (resolved once through attention_kv.glsl, which also takes the finished
// gradient: a plain store here, a bilinear atomic scatter in the guided variant); queries
// come in subgroup tiles, lane c holding query c, read by broadcast. Queries with
// lse = −∞ (every key masked) contribute nothing.
// @variant f16: STORAGE_F16
// @variant guided: ATTN_KEYS_GUIDED
// @variant rolled: ATTN_ROLLED
// @variant rolled_f16: ATTN_ROLLED STORAGE_F16
// @variant rolled_guided: ATTN_ROLLED ATTN_KEYS_GUIDED
// @variant guided_f16: ATTN_KEYS_GUIDED STORAGE_F16
// @variant rolled_guided_f16: ATTN_ROLLED ATTN_KEYS_GUIDED STORAGE_F16
// @variant pairs: ATTN_PAIRS
// @variant rolled_pairs: ATTN_ROLLED ATTN_PAIRS
// (pairs: K, V and the per-tile Q and dO rows by address as 64-bit pairs; attention_kv.glsl)
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_KHR_shader_subgroup_vote : require
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"

layout(constant_id = 0) const uint SG = 8;
layout(constant_id = 1) const uint NSUB = 4;
layout(constant_id = 2) const uint HEAD_DIM = 40;
layout(local_size_x_id = 5) in;

#define ATTN_KV_GRAD
#include "attention_kv.glsl" // push block p, K/V side, CAUSAL

#ifndef ATTN_PAIRS
layout(binding = 0) readonly buffer Q { STORE_T v[]; } q;
layout(binding = 1) readonly buffer DOut { STORE_T v[]; } dout;
#endif
layout(binding = 2) readonly buffer Lse { float v[]; } lse;
layout(binding = 3) readonly buffer Delta { float v[]; } delta;

void main() {
    uint lane = gl_SubgroupInvocationID;
    uint bh = gl_WorkGroupID.y;
    uint b = bh / p.heads, h = bh % p.heads;
    uint k_first = (gl_WorkGroupID.x * NSUB + gl_SubgroupID) * SG;
    uint kj = k_first + lane;

    AttnKey key = attn_key(b, h, p.heads, kj);
    float kbias = key.masked ? ATTN_NEG : key.bias;
    float kr[HEAD_DIM];
    float vr[HEAD_DIM];
    float dk_acc[HEAD_DIM];
    float dv_acc[HEAD_DIM];
#ifdef ATTN_PAIRS
    attn_load_k_row(key, kr);
    attn_load_v_row(key, vr);
    D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) {
        kr[d] *= p.scale;
        dk_acc[d] = 0.0;
        dv_acc[d] = 0.0;
    }
#else
    ATTN_LOAD_ROW(kr, true, attn_k(key, d_) * p.scale);
    ATTN_LOAD_ROW(vr, true, attn_v(key, d_));
    D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) {
        dk_acc[d] = 0.0;
        dv_acc[d] = 0.0;
    }
#endif

    // Causal: query i sees key j iff j ≤ i, so this subgroup's keys need queries ≥ k_first.
    uint qstart = CAUSAL ? (k_first / SG) * SG : 0u;
    // A subgroup whose every key is masked only stores its (zero) gradients.
    if (subgroupAll(key.masked)) qstart = p.nq;
    for (uint q0 = qstart; q0 < p.nq; q0 += SG) {
        uint qi = q0 + lane;
        bool q_ok = qi < p.nq;
        uint qrow = (bh * p.nq + (q_ok ? qi : 0u)) * HEAD_DIM;
        float qt[HEAD_DIM];
        float dot_[HEAD_DIM];
#ifdef ATTN_PAIRS
        D_UNROLL for (uint d = 0u; d < HEAD_DIM; d += 2u) {
            vec2 x = attn_pair(p.addr_q, qrow + d), g = attn_pair(p.addr_g, qrow + d);
            qt[d] = q_ok ? x.x : 0.0;
            qt[d + 1u] = q_ok ? x.y : 0.0;
            dot_[d] = q_ok ? g.x : 0.0;
            dot_[d + 1u] = q_ok ? g.y : 0.0;
        }
#else
        D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) {
            // Loads of a valid row, then selects (no branch per element: JIT time, see
            // attention_fwd.comp).
            float x = float(q.v[qrow + d]), g = float(dout.v[qrow + d]);
            qt[d] = q_ok ? x : 0.0;
            dot_[d] = q_ok ? g : 0.0;
        }
#endif
        uint ri = bh * p.nq + (q_ok ? qi : 0u);
        float lse_v = lse.v[ri], delta_v = delta.v[ri];
        float lse_c = q_ok ? lse_v : ATTN_NEG;
        float delta_c = q_ok ? delta_v : 0.0;
        // Rolled over the tile's queries (dynamic, subgroup-uniform broadcast lane),
        // unrolled over head_dim: the same JIT-size trade as attention_fwd.comp.
        [[dont_unroll]] for (uint c = 0u; c < SG; ++c) {
            float s = 0.0, dp = 0.0;
            D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) {
                s = fma(kr[d], subgroupBroadcast(qt[d], c), s);
                dp = fma(vr[d], subgroupBroadcast(dot_[d], c), dp);
            }
            float lc = subgroupBroadcast(lse_c, c);
            float dc = subgroupBroadcast(delta_c, c);
            bool dead = !(lc > ATTN_NEG_HALF) || kbias <= ATTN_NEG_HALF || (CAUSAL && kj > q0 + c);
            float e = exp(s + kbias - lc);
            float pc = dead ? 0.0 : e;
            float ds = pc * (dp - dc);
            D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) {
                dv_acc[d] = fma(pc, subgroupBroadcast(dot_[d], c), dv_acc[d]);
                dk_acc[d] = fma(ds, subgroupBroadcast(qt[d], c), dk_acc[d]);
            }
        }
    }
    D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) dk_acc[d] *= p.scale;
    attn_store_grads(key, dk_acc, dv_acc);
}
