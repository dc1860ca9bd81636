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
// by broadcast. The online softmax rescales once per tile. The attention matrix only
// ever exists as one SG-wide row of logits per lane.
//
// Measured on llvmpipe (2 cores, 1×8×4096×4096×40): every loop over head_dim and the
// tile must be [[unroll]]ed, so that the per-lane arrays stay in registers: rolled d
// loops index them dynamically, which was 5–8× slower (0.5 GFLOPS). Reading K/V rows
// with uniform (same-address) loads instead of broadcasts was 6× slower (llvmpipe
// presumably gathers them). With one query per lane every FMA needs its own broadcast
// (~4 GFLOPS, 0.05× PyTorch's CPU SDPA); TQ = 4 queries per lane share each broadcast
// and were 4× faster at head_dim 40. Unrolling costs JIT time (seconds per pipeline),
// so TQ shrinks at larger head dims (kernels/src/attention.rs). Next: the same for the
// backward kernels, then a shared-memory / cooperative-matrix variant for real GPUs.
// @variant f16: STORAGE_F16
// @variant guided: ATTN_KEYS_GUIDED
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
        // The scale is folded into the query once instead of into every logit.
        [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) {
            qr[t][d] = ok ? float(q.v[qrow[t] + d]) * p.scale : 0.0;
            acc[t][d] = 0.0;
        }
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
        float bcs[SG];
        float s[TQ][SG];
        [[unroll]] for (uint c = 0u; c < SG; ++c) {
            bcs[c] = subgroupBroadcast(kbias, c);
            [[unroll]] for (uint t = 0u; t < TQ; ++t) s[t][c] = 0.0;
        }
        [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) {
            [[unroll]] for (uint c = 0u; c < SG; ++c) {
                float kc = subgroupBroadcast(kt[d], c);
                [[unroll]] for (uint t = 0u; t < TQ; ++t) s[t][c] = fma(qr[t][d], kc, s[t][c]);
            }
        }
        [[unroll]] for (uint t = 0u; t < TQ; ++t) {
            float mt = m[t];
            [[unroll]] for (uint c = 0u; c < SG; ++c) {
                bool dead = bcs[c] <= ATTN_NEG_HALF || (CAUSAL && key0 + c > qi[t]);
                s[t][c] = dead ? ATTN_NEG : s[t][c] + bcs[c];
                mt = max(mt, s[t][c]);
            }
            // m = ATTN_NEG and mt finite: alpha = exp(−1e30 − mt) = 0 (acc and l are 0 anyway).
            float alpha = exp(m[t] - mt);
            l[t] *= alpha;
            [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) acc[t][d] *= alpha;
            [[unroll]] for (uint c = 0u; c < SG; ++c) {
                s[t][c] = s[t][c] <= ATTN_NEG_HALF ? 0.0 : exp(s[t][c] - mt);
                l[t] += s[t][c];
            }
            m[t] = mt;
        }
        [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) {
            [[unroll]] for (uint c = 0u; c < SG; ++c) {
                float vc = subgroupBroadcast(vt[d], c);
                [[unroll]] for (uint t = 0u; t < TQ; ++t) acc[t][d] = fma(s[t][c], vc, acc[t][d]);
            }
        }
    }

    [[unroll]] for (uint t = 0u; t < TQ; ++t) {
        if (qi[t] < p.nq) {
            float inv = l[t] > 0.0 ? 1.0 / l[t] : 0.0;
            [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) o.v[qrow[t] + d] = TO_STORE(acc[t][d] * inv);
            lse.v[bh * p.nq + qi[t]] = l[t] > 0.0 ? m[t] + log(l[t]) : uintBitsToFloat(0xff800000u);
        }
    }
}
