// Key/value side of the flash-attention kernels (glsl/nn/attention_*.comp): where keys
// and values come from, their additive bias, and where their gradients go.
//
// ## Why this is an include
// Plain attention reads K and V rows from (batch, heads, keys, head_dim) tensors. The
// geometry-guided attention of SPEC.md §5 (issue 6) uses the same kernels, but its key
// j of reference view b is the key of source view v = j / tokens at the bilinear sample
// g_{b←v}(p), p = j % tokens, with bias −∞ where v_{b←v}(p) = 0; its dK/dV are scattered
// back into every source view through the same bilinear weights (float atomics, because
// several keys and several reference views touch one source texel). Nothing of that
// needs to change in the kernels: they only ever
//   1. resolve a key once        AttnKey key = attn_key(b, h, j);
//   2. read its elements         attn_k(key, d), attn_v(key, d)   (d < HEAD_DIM)
//   3. read its bias             key.masked / key.bias
//   4. hand back its gradient    attn_store_dk(key, d, g), attn_store_dv(key, d, g)
// and every K/V-side binding and push-constant field is declared here. A GGA variant is
// a second include (attention_kv_gga.glsl) selected by `#ifdef ATTN_KV_GGA` below, i.e.
// a `// @variant gga: ATTN_KV_GGA` line in each kernel's header, with its own AttnKey
// (four source rows and bilinear weights instead of one row), its own bindings (source
// K/V of all views, grids, visibility) and its own push fields.
//
// ## Tiles
// The kernels hold keys in registers as subgroup-wide tiles: lane c of a subgroup holds
// key `key0 + c` of the tile (attn_load_k_tile / attn_load_v_tile below), and every lane
// gets element (c, d) by subgroupBroadcast. Each lane resolves only its own key, so the
// bilinear sampling of GGA is done once per key and element, vectorised over the lanes,
// and never materialised in memory.
//
// ## Contract with the including kernel
// Before including: `STORE_T` (common.glsl), `HEAD_DIM` (spec constant), and
// `ATTN_PUSH_FIELDS`, the kernel's own push-constant fields; this file declares the
// push-constant block `p` as ATTN_PUSH_FIELDS followed by the K/V fields.
// Define ATTN_KV_GRAD to get the dK/dV bindings (the key-side backward kernel).
//
// ## Layout (plain variant)
// K, V, dK, dV: (batch, heads, keys, head_dim), contiguous. Bias: f32, element
// b·bias_batch_stride + j (stride 0 broadcasts one row over the batch); a bias ≤ −1e30
// (−∞ included) masks the key; −1e4 is an ordinary large negative logit.
#ifndef DSTYLE_ATTENTION_KV_GLSL
#define DSTYLE_ATTENTION_KV_GLSL

// Logits of masked keys. Finite on purpose: llvmpipe compiles with fast-math flags in
// places, and exp(NEG − m) must be an ordinary 0, never exp(−∞ + ∞).
const float ATTN_NEG = -1.0e30;
// Anything at or below this is "no key seen yet" / "masked".
const float ATTN_NEG_HALF = -5.0e29;

#ifdef ATTN_KV_GGA
#include "attention_kv_gga.glsl"
#else

layout(push_constant) uniform Push {
    ATTN_PUSH_FIELDS
    uint nk;                // keys per (batch, head)
    uint bias_batch_stride; // elements between the bias rows of consecutive batches
    uint has_bias;          // 0: no bias tensor (the binding is not read)
} p;
#define HAS_BIAS (p.has_bias != 0u)

layout(binding = 16) readonly buffer K { STORE_T v[]; } k;
layout(binding = 17) readonly buffer V { STORE_T v[]; } v;
// Bound to any buffer when has_bias is 0 (never read then).
layout(binding = 18) readonly buffer Bias { float v[]; } bias;
#ifdef ATTN_KV_GRAD
layout(binding = 19) buffer DK { STORE_T v[]; } dk;
layout(binding = 20) buffer DV { STORE_T v[]; } dv;
#endif

// One resolved key: its row, whether it takes part, and its additive bias.
struct AttnKey {
    uint row;     // element offset of the key's row in K / V / dK / dV
    bool in_range;// j < nk (out-of-range lanes of a partial tile read nothing)
    bool masked;  // out of range, or bias ≤ −1e30
    float bias;   // additive logit bias (0 without a bias tensor)
};

AttnKey attn_key(uint b, uint h, uint heads, uint j) {
    AttnKey key;
    key.in_range = j < p.nk;
    uint jj = key.in_range ? j : 0u;
    key.row = ((b * heads + h) * p.nk + jj) * HEAD_DIM;
    key.bias = 0.0;
    if (HAS_BIAS && key.in_range) key.bias = bias.v[b * p.bias_batch_stride + jj];
    key.masked = !key.in_range || key.bias <= ATTN_NEG_HALF;
    return key;
}

// Out-of-range keys read row 0 of their (batch, head): always a valid address, so the
// loads need no branch; such keys are masked, so the values never count.
float attn_k(AttnKey key, uint d) { return float(k.v[key.row + d]); }
float attn_v(AttnKey key, uint d) { return float(v.v[key.row + d]); }

#ifdef ATTN_KV_GRAD
// The complete gradient of this key's element (each key is owned by one lane of the
// key-side backward kernel, so a plain store suffices here; GGA accumulates atomically).
void attn_store_dk(AttnKey key, uint d, float g) { if (key.in_range) dk.v[key.row + d] = TO_STORE(g); }
void attn_store_dv(AttnKey key, uint d, float g) { if (key.in_range) dv.v[key.row + d] = TO_STORE(g); }
#endif

#endif // ATTN_KV_GGA

// Loads this lane's key of the tile key0 .. key0+SG−1 (key key0 + lane): its row in
// `kt`, its value row in `vt`. Out-of-range keys read as zero rows and are masked. The
// kernels then read element (c, d) of the tile with subgroupBroadcast(kt[d], c).
AttnKey attn_load_k_tile(uint b, uint h, uint heads, uint key0, uint lane, out float kt[HEAD_DIM]) {
    AttnKey key = attn_key(b, h, heads, key0 + lane);
    [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) kt[d] = attn_k(key, d);
    return key;
}
// The same for a key already resolved (the kernels resolve first, to skip tiles whose
// every key is masked before loading anything).
void attn_load_k_row(AttnKey key, out float kt[HEAD_DIM]) {
    [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) kt[d] = attn_k(key, d);
}
void attn_load_v_tile(AttnKey key, out float vt[HEAD_DIM]) {
    [[unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) vt[d] = attn_v(key, d);
}

#endif
