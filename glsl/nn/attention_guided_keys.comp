#version 450
// Geometry-guided keys materialised (kernels/src/nn/attention/guided.rs, `Materialised`):
// on CPU devices the guided attention runs as plain attention over sampled keys, because
// there every load of the fused kernels' 4 bilinear taps per key element and tile is a
// gather or a per-lane loop (attention_kv_guided.glsl); sampled once here, a key tile
// costs one row per lane, read as pairs (ATTN_PAIRS in attention_kv.glsl).
//
// Base variant, the sampling: one lane per (reference view b, head h, key kj) writes
//   K'[b,h,kj,:] = the 4-tap blend of K (attn_k), V' likewise (attn_v),
//   bias[b,kj]   = ATTN_NEG where the key is masked (invisible), else 0 (head 0 writes it),
// with exactly the sampling of the fused kernels (attn_key of attention_kv_guided.glsl).
// K', V': f32 (batch, heads, nk, head_dim), nk = views·nq; bias: f32 (batch, nk).
//
// `scatter`, the transpose: one lane per (b, h, kj) adds dK'[b,h,kj,:] and dV'[b,h,kj,:]
// (the plain backward's key gradients of the sampled keys) with the same 4 bilinear
// weights into the fixed-point accumulators of dK and dV (fixed_accum.glsl: deterministic,
// order-independent sums; masked keys add nothing), as the fused dK/dV kernel does.
// @variant scatter: ATTN_GUIDED_SCATTER
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"
layout(local_size_x = 64) in;

#define ATTN_KEYS_GUIDED
#define ATTN_PUSH_TAIL uint head_dim;
#define ATTN_HEAD_DIM_DYNAMIC
#define HEAD_DIM (p.head_dim)
#ifdef ATTN_GUIDED_SCATTER
#define ATTN_KV_GRAD
#endif
#include "attention_kv.glsl" // push block p, K/V, grid, visibility, attn_key

#ifdef ATTN_GUIDED_SCATTER
layout(binding = 0) readonly buffer DKs { float v[]; } dks;
layout(binding = 1) readonly buffer DVs { float v[]; } dvs;
#else
layout(binding = 0) writeonly buffer Ks { float v[]; } ks;
layout(binding = 1) writeonly buffer Vs { float v[]; } vs;
layout(binding = 2) writeonly buffer Bias { float v[]; } bias;
#endif

void main() {
    uint kj = gl_GlobalInvocationID.x;
    uint bh = gl_WorkGroupID.y;
    if (kj >= p.nk) return;
    uint b = bh / p.heads, h = bh % p.heads;
    AttnKey key = attn_key(b, h, p.heads, kj);
    uint row = (bh * p.nk + kj) * HEAD_DIM;
#ifdef ATTN_GUIDED_SCATTER
    if (key.masked) return;
    [[dont_unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) attn_scatter_element(key, d, dks.v[row + d], dvs.v[row + d]);
#else
    [[dont_unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) {
        ks.v[row + d] = attn_k(key, d);
        vs.v[row + d] = attn_v(key, d);
    }
    if (h == 0u) bias.v[b * p.nk + kj] = key.masked ? ATTN_NEG : 0.0;
#endif
}
