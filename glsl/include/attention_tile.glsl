// Common part of the tiled / coopmat flash-attention kernels (glsl/nn/attention_tile_*.comp):
// the `tiled` and `coopmat` kernel tiers of the one attention op (kernels/src/nn/attention).
//
// ## Shape
// Every product of a kernel (S = Q·K'ᵀ, dP = dO·V'ᵀ, O += P·V', ...) is one call of the
// workgroup tile multiply of tile_mma.glsl on an AT × AT tile (32 queries × 32 keys):
// TILE_SIMT (tier `tiled`) or TILE_COOPMAT (tier `coopmat`: f16 × f16 + f32 with
// GL_KHR_cooperative_matrix under TILE_MMA_KHR, else its portable emulation). Which
// product the tile callbacks (tile_load_a / tile_load_b / tile_store_c) serve is the
// workgroup-uniform global `g_phase`; each kernel has one tile_mma call site, stepping
// through its products in a loop (every inlined copy of tile_mma costs lavapipe JIT time,
// and a barrier is an LLVM coroutine suspend point there). Scores, probabilities and the
// output / gradient accumulators live in shared memory; the accumulators hold DCH
// head-dim columns, so large head dims split over gl_WorkGroupID.z (each chunk recomputes
// the scores: the price of fitting 32 KiB of shared memory at head dim 160).
//
// ## Keys
// The key side is attention_kv.glsl / attention_kv_guided.glsl unchanged: each key of a
// tile is resolved once (attn_key) into shared memory `sh_key`, and the tile loads read
// its elements with attn_k / attn_v (the guided side blends its 4 bilinear taps there,
// so a sampled K'/V' element is computed once per workgroup and tile, never stored).
// The masking, bias and causal rules and the online softmax are those of the portable
// kernels (attention_fwd.comp): masked logits are ATTN_NEG, a row whose every key is
// masked has O = 0 and lse = −∞ and gets zero gradients.
//
// ## Contract with the including kernel
// Before including: common.glsl, `ATTN_KV_GRAD` for the key-side backward. The kernel then declares its own shared tiles, defines the tile
// callbacks and includes tile_mma.glsl. Every tile_mma call is followed by a barrier
// (tile_mma's coopmat backend reuses its shared C tile from the first instruction of the
// next call).
#ifndef DSTYLE_ATTENTION_TILE_GLSL
#define DSTYLE_ATTENTION_TILE_GLSL

// The base variant of each kernel is the `tiled` tier.
#if !defined(TILE_SIMT) && !defined(TILE_COOPMAT)
#define TILE_SIMT
#endif

#extension GL_KHR_shader_subgroup_basic : require
#extension GL_EXT_control_flow_attributes : require

// The coopmat tile: 32 x 32, one subgroup (tile_mma.glsl's default is 64 x 64).
#define TILE_COOP_BM 32u
#define TILE_COOP_BN 32u

// Queries per workgroup and keys per tile (the query-side kernels), or keys per
// workgroup and queries per tile (the key-side kernel). The `tiled` tier sets the SIMT
// tile's BM = BN to this (kernels/src/nn/attention/tiles.rs).
const uint AT = 32u;

// Head dim and chunk width are push constants (one pipeline per variant serves every head
// dim: lavapipe JIT-compiles each pipeline for seconds); the accumulators are sized by the
// specialisation constant DCH_MAX (constant_id 7, from the device's shared memory).
#define ATTN_PUSH_TAIL \
    uint head_dim; /* HEAD_DIM */ \
    uint dch;      /* head-dim columns of the accumulators per workgroup (≤ DCH_MAX) */
#define ATTN_HEAD_DIM_DYNAMIC
#define HEAD_DIM (p.head_dim)
#define DCH (p.dch)
layout(constant_id = 7) const uint DCH_MAX = 64;

#include "attention_kv.glsl" // push block p, K/V side, CAUSAL

// Which product the tile callbacks serve (workgroup-uniform).
uint g_phase;

shared AttnKey sh_key[AT];

// Resolves keys key0 .. key0 + AT − 1 into sh_key and returns whether any of the first
// `count` takes part (the same answer in every invocation: a tile of masked keys changes
// nothing and is skipped, exactly as in the portable kernels). Starts and ends with a
// barrier.
bool attn_tile_keys(uint b, uint h, uint key0, uint count) {
    barrier();
    for (uint c = gl_LocalInvocationIndex; c < AT; c += gl_WorkGroupSize.x) sh_key[c] = attn_key(b, h, p.heads, key0 + c);
    barrier();
    bool live = false;
    for (uint c = 0u; c < count; ++c) live = live || !sh_key[c].masked;
    return live;
}

#ifdef ATTN_KV_GRAD
// Hands back element d of the finished gradients of a resolved key (plain: a store of
// its own row; guided: the bilinear scatter into the fixed-point accumulators, as
// attn_store_grads does for a whole row).
void attn_tile_store_grad(AttnKey key, uint d, float gk, float gv) {
#ifdef ATTN_KEYS_GUIDED
    if (!key.masked) attn_scatter_element(key, d, gk, gv);
#else
    if (!key.in_range) return;
    dk.v[key.row + d] = TO_STORE(gk);
    dv.v[key.row + d] = TO_STORE(gv);
#endif
}
#endif

#endif
