#version 450
// Geometry-guided keys materialised (kernels/src/nn/attention/guided.rs, `Materialised`):
// on CPU devices the guided attention runs as plain attention over sampled keys, because
// there every load of the fused kernels' 4 bilinear taps per key element and tile is a
// gather or a per-lane loop (attention_kv_guided.glsl); sampled once here, a key tile
// costs one row per lane, read as pairs (ATTN_PAIRS in attention_kv.glsl).
//
// Base variant, the sampling (K, V, K', V' by address as pairs): one lane per (reference
// view b, head h, key kj) writes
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
#ifdef ATTN_GUIDED_SCATTER
#define ATTN_PUSH_TAIL uint head_dim;
#else
// The sampling reads K, V and writes K', V' by device address as aligned 64-bit pairs
// (the op runs it only where the pair kernels apply: f32, even head dims, aligned).
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
#define ATTN_PUSH_TAIL uint head_dim; uint64_t addr_k; uint64_t addr_v; uint64_t addr_ks; uint64_t addr_vs;
#endif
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
layout(binding = 2) writeonly buffer Bias { float v[]; } bias;
layout(buffer_reference, std430, buffer_reference_align = 8) buffer KeyPairs { uint64_t v[]; };
// Elements e, e + 1 (e even) at `base`.
vec2 pair_at(uint64_t base, uint e) { return uintBitsToFloat(unpackUint2x32(KeyPairs(base).v[e >> 1u])); }
// The 4-tap blend of elements e, e + 1 of the key's row, as attn_k / attn_v compute it.
vec2 blend(AttnKey key, uint64_t base, uint d) {
    return key.w.x * pair_at(base, key.r00 + d) + key.w.y * pair_at(base, key.r01 + d) + key.w.z * pair_at(base, key.r10 + d)
        + key.w.w * pair_at(base, key.r11 + d);
}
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
    [[dont_unroll]] for (uint d = 0u; d < HEAD_DIM; d += 2u) {
        KeyPairs(p.addr_ks).v[(row + d) >> 1u] = packUint2x32(floatBitsToUint(blend(key, p.addr_k, d)));
        KeyPairs(p.addr_vs).v[(row + d) >> 1u] = packUint2x32(floatBitsToUint(blend(key, p.addr_v, d)));
    }
    if (h == 0u) bias.v[b * p.nk + kj] = key.masked ? ATTN_NEG : 0.0;
#endif
}
