#version 450
// Flash attention, forward (portable path):
//   O[b,h,i] = Σ_j P_ij V[b,h,j],  P_ij = exp(S_ij − lse_i),
//   S_ij = scale · Q[b,h,i]·K[b,h,j] + bias_j   (−∞ for masked keys; causal: j > i masked),
//   lse_i = log Σ_j exp(S_ij)   (saved for the backward, natural log, f32).
// Q, O: (batch, heads, queries, head_dim); K, V: see attention_kv.glsl. LSE: (batch,
// heads, queries) f32. A row whose every key is masked gets O = 0 and lse = −∞ (the
// backward gives it zero gradients); a −1e4 bias is an ordinary logit, not a mask.
//
// Work split: TQ queries per lane, SG·TQ per subgroup, NSUB independent subgroups per
// workgroup (no shared memory: on llvmpipe a subgroup is one SIMD register and shared
// tiles are scalarised, while subgroupBroadcast is a register shuffle). Keys come in
// tiles of SG, lane c holding key c (attention_kv.glsl); every lane reads element (c, d)
// by broadcast, one key c of the tile after the other. The online softmax rescales when
// a row's maximum grows. The attention matrix only ever exists as one logit per lane and
// query.
//
// Measured on llvmpipe (2 cores, 1×8×4096×4096×40): every loop over head_dim must be
// [[unroll]]ed, so that the per-lane arrays stay in registers: rolled d loops index them
// dynamically, which was 5–8× slower (0.5 GFLOPS). The loop over a tile's keys is not
// unrolled (JIT time, see below). Reading K/V rows
// with uniform (same-address) loads instead of broadcasts was 6× slower (llvmpipe
// presumably gathers them). With one query per lane every FMA needs its own broadcast
// (~4 GFLOPS, 0.05× PyTorch's CPU SDPA); TQ = 4 queries per lane share each broadcast
// and were 4× faster at head_dim 40. Unrolling costs JIT time (seconds per pipeline),
// so TQ shrinks at larger head dims (kernels/src/nn/attention/mod.rs) and the tile loop stays
// rolled; above head_dim 128 the `rolled` variants keep the head_dim loops rolled too
// (D_UNROLL, attention_kv.glsl; rolled_policy in kernels/src/nn/attention/mod.rs). Next: a shared-memory / cooperative-matrix variant for real GPUs.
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

layout(constant_id = 0) const uint SG = 8;        // subgroup size = keys per tile
layout(constant_id = 1) const uint NSUB = 4;      // subgroups per workgroup
layout(constant_id = 2) const uint HEAD_DIM = 40;
layout(local_size_x_id = 5) in;                   // = SG * NSUB
layout(constant_id = 6) const uint TQ = 1;        // queries per lane: one broadcast feeds TQ FMAs

#include "attention_kv.glsl" // push block p, K/V side, CAUSAL

layout(binding = 0) readonly buffer Q { STORE_T v[]; } q;
layout(binding = 1) buffer O { STORE_T v[]; } o;
layout(binding = 2) buffer Lse { float v[]; } lse;

void main() {
    uint lane = gl_SubgroupInvocationID;
    uint bh = gl_WorkGroupID.y;
    uint b = bh / p.heads, h = bh % p.heads;
    // This subgroup's SG·TQ queries: query t·SG + lane of the block is this lane's t-th.
    uint q_first = (gl_WorkGroupID.x * NSUB + gl_SubgroupID) * SG * TQ;
    uint qi[TQ];
    uint qrow[TQ];
    float qr[TQ][HEAD_DIM];
    float acc[TQ][HEAD_DIM];
    float m[TQ];   // running max of the logits seen (ATTN_NEG: none unmasked yet)
    float l[TQ];   // running Σ exp(S − m)
    [[unroll]] for (uint t = 0u; t < TQ; ++t) {
        qi[t] = q_first + t * SG + lane;
        bool ok = qi[t] < p.nq;
        qrow[t] = (bh * p.nq + (ok ? qi[t] : 0u)) * HEAD_DIM;
        // The scale is folded into the query once instead of into every logit. Rows past
        // nq load row 0 (a valid address) and select 0: a select, where a conditional load
        // would be one branch per element, and lavapipe's JIT time grows with the square
        // of the basic blocks (LLVM's coroutine split of every compute shader).
#ifdef ATTN_PAIRS
        ATTN_LOAD_PAIRS(qr[t], ok, p.addr_q, qrow[t], p.scale);
#else
        ATTN_LOAD_ROW(qr[t], ok, float(q.v[qrow[t] + d_]) * p.scale);
#endif
        D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) acc[t][d] = 0.0;
        m[t] = ATTN_NEG;
        l[t] = 0.0;
    }

    // Subgroup-uniform bound: causal tiles entirely right of the last query are skipped.
    uint kend = CAUSAL ? min(p.nk, q_first + SG * TQ) : p.nk;
    for (uint key0 = 0u; key0 < kend; key0 += SG) {
        // A tile whose every key is masked changes nothing (exact skip; guided: keys of
        // views that do not see this region).
        AttnKey key = attn_key(b, h, p.heads, key0 + lane);
        if (subgroupAll(key.masked)) continue;
        float kt[HEAD_DIM];
        float vt[HEAD_DIM];
        attn_load_k_row(key, kt);
        attn_load_v_row(key, vt);
        float kbias = key.masked ? ATTN_NEG : key.bias;
        // One key of the tile per iteration, the loop kept rolled: the broadcast lane c is
        // subgroup-uniform (SPIR-V 1.5 allows a dynamic id), and only the loops over
        // head_dim and TQ, which index the per-lane register rows, are unrolled. That
        // keeps the pipeline SG× smaller than a fully unrolled tile (lavapipe's cold JIT
        // of the head-dim 160 kernels took minutes) at the same arithmetic per key.
        [[dont_unroll]] for (uint c = 0u; c < SG; ++c) {
            float bc = subgroupBroadcast(kbias, c);
            float s[TQ];
            [[unroll]] for (uint t = 0u; t < TQ; ++t) s[t] = 0.0;
            D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) {
                float kc = subgroupBroadcast(kt[d], c);
                [[unroll]] for (uint t = 0u; t < TQ; ++t) s[t] = fma(qr[t][d], kc, s[t]);
            }
            bool grows = false;
            [[unroll]] for (uint t = 0u; t < TQ; ++t) {
                bool dead = bc <= ATTN_NEG_HALF || (CAUSAL && key0 + c > qi[t]);
                float sv = s[t] + bc;
                s[t] = dead ? ATTN_NEG : sv;
                grows = grows || s[t] > m[t];
            }
            // Online softmax, rescaling only when some row's running max grows (a
            // subgroup-uniform branch: after the first keys of a row it rarely does).
            // m = ATTN_NEG and s finite: alpha = exp(−1e30 − s) = 0 (acc and l are 0 anyway).
            if (subgroupAny(grows)) {
                [[unroll]] for (uint t = 0u; t < TQ; ++t) {
                    float mt = max(m[t], s[t]);
                    float alpha = exp(m[t] - mt);
                    l[t] *= alpha;
                    D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) acc[t][d] *= alpha;
                    m[t] = mt;
                }
            }
            float pr[TQ];
            [[unroll]] for (uint t = 0u; t < TQ; ++t) {
                float e = exp(s[t] - m[t]);
                pr[t] = s[t] <= ATTN_NEG_HALF ? 0.0 : e;
                l[t] += pr[t];
            }
            D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) {
                float vc = subgroupBroadcast(vt[d], c);
                [[unroll]] for (uint t = 0u; t < TQ; ++t) acc[t][d] = fma(pr[t], vc, acc[t][d]);
            }
        }
    }

    [[unroll]] for (uint t = 0u; t < TQ; ++t) {
        if (qi[t] < p.nq) {
            float inv = l[t] > 0.0 ? 1.0 / l[t] : 0.0;
            D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) acc[t][d] *= inv;
            ATTN_STORE_ROW(o, qrow[t], acc[t]);
            lse.v[bh * p.nq + qi[t]] = l[t] > 0.0 ? m[t] + log(l[t]) : uintBitsToFloat(0xff800000u);
        }
    }
}
