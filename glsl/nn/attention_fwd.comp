#version 450
// Flash attention, forward (portable path):
//   O[b,h,i] = Σ_j P_ij V[b,h,j],  P_ij = exp(S_ij − lse_i),
//   S_ij = scale · Q[b,h,i]·K[b,h,j] + bias_j   (−∞ for masked keys; causal: j > i masked),
//   lse_i = log Σ_j exp(S_ij)   (saved for the backward, natural log, f32).
// Q, O: (batch, heads, queries, head_dim); K, V: see attention_kv.glsl. LSE: (batch,
// heads, queries) f32. A row whose every key is masked gets O = 0 and lse = −∞ (the
// backward gives it zero gradients); a −1e4 bias is an ordinary logit, not a mask.
//
// Work split: one query per lane, SG queries per subgroup, NSUB independent subgroups per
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
// presumably gathers them). This path reaches ~4 GFLOPS there, ~0.05× PyTorch's CPU
// SDPA: each FMA still needs its own broadcast. Unrolling costs JIT time: seconds per
// pipeline at head_dim 40, minutes at 160 on a loaded 2-core machine. The next step is
// holding several queries per lane (one broadcast feeding TQ FMAs, as core/gemm does
// with TN columns), then a shared-memory / cooperative-matrix variant for real GPUs.
// @variant f16: STORAGE_F16
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"

layout(constant_id = 0) const uint SG = 8;        // subgroup size = queries and keys per tile
layout(constant_id = 1) const uint NSUB = 4;      // subgroups per workgroup
layout(constant_id = 2) const uint HEAD_DIM = 40;
layout(local_size_x_id = 5) in;                   // = SG * NSUB

// causal: key j visible to query i iff j ≤ i (top-left aligned, as PyTorch). Masking
// options are push constants, not specialization constants: one pipeline per head_dim
// and dtype (llvmpipe JIT-compiles each unrolled pipeline for seconds).
#define ATTN_PUSH_FIELDS uint heads; uint nq; float scale; uint causal;
#include "attention_kv.glsl"
#define CAUSAL (p.causal != 0u)

layout(binding = 0) readonly buffer Q { STORE_T v[]; } q;
layout(binding = 1) buffer O { STORE_T v[]; } o;
layout(binding = 2) buffer Lse { float v[]; } lse;

void main() {
    uint lane = gl_SubgroupInvocationID;
    uint bh = gl_WorkGroupID.y;
    uint b = bh / p.heads, h = bh % p.heads;
    uint q_first = (gl_WorkGroupID.x * NSUB + gl_SubgroupID) * SG;
    uint qi = q_first + lane;
    bool q_ok = qi < p.nq;
    uint qrow = (bh * p.nq + (q_ok ? qi : 0u)) * HEAD_DIM;

    // The scale is folded into the query once instead of into every logit.
    float qr[HEAD_DIM];
    float acc[HEAD_DIM];
    [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) {
        qr[d] = q_ok ? float(q.v[qrow + d]) * p.scale : 0.0;
        acc[d] = 0.0;
    }
    float m = ATTN_NEG; // running max of the logits seen (ATTN_NEG: none unmasked yet)
    float l = 0.0;      // running Σ exp(S − m)

    // Subgroup-uniform bound: causal tiles entirely right of the last query are skipped.
    uint kend = CAUSAL ? min(p.nk, q_first + SG) : p.nk;
    for (uint key0 = 0u; key0 < kend; key0 += SG) {
        float kt[HEAD_DIM];
        float vt[HEAD_DIM];
        AttnKey key = attn_load_k_tile(b, h, p.heads, key0, lane, kt);
        attn_load_v_tile(key, vt);
        float kbias = key.masked ? ATTN_NEG : key.bias;

        float s[SG];
        float mt = m;
        [[unroll]] for (uint c = 0u; c < SG; ++c) {
            float dot_qk = 0.0;
            [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) dot_qk = fma(qr[d], subgroupBroadcast(kt[d], c), dot_qk);
            float bc = subgroupBroadcast(kbias, c);
            bool dead = bc <= ATTN_NEG_HALF || (CAUSAL && key0 + c > qi);
            s[c] = dead ? ATTN_NEG : dot_qk + bc;
            mt = max(mt, s[c]);
        }
        // m = ATTN_NEG and mt finite: alpha = exp(−1e30 − mt) = 0 (acc and l are 0 anyway).
        float alpha = exp(m - mt);
        l *= alpha;
        [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) acc[d] *= alpha;
        [[unroll]] for (uint c = 0u; c < SG; ++c) {
            float pc = s[c] <= ATTN_NEG_HALF ? 0.0 : exp(s[c] - mt);
            l += pc;
            [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) acc[d] = fma(pc, subgroupBroadcast(vt[d], c), acc[d]);
        }
        m = mt;
    }

    if (q_ok) {
        float inv = l > 0.0 ? 1.0 / l : 0.0;
        [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) o.v[qrow + d] = TO_STORE(acc[d] * inv);
        lse.v[bh * p.nq + qi] = l > 0.0 ? m + log(l) : uintBitsToFloat(0xff800000u);
    }
}
