// Key/value side of the flash-attention kernels (glsl/nn/attention_*.comp): where keys
// and values come from, their additive bias, and where their gradients go.
//
// ## Why this is an include
// Plain attention reads K and V rows from (batch, heads, keys, head_dim) tensors. The
// geometry-guided attention of docs/method.md §5 uses the same kernels, but its key j of
// reference view b is the key of source view src = j / tokens bilinearly sampled at
// grid[b][src][j % tokens], masked where that view does not see the token; its dK/dV are
// scattered back into every source view through the same bilinear weights. Nothing of that
// needs to change in the kernels: they only ever
//   1. resolve a key once        AttnKey key = attn_key(b, h, j);
//   2. read its elements         attn_k(key, d), attn_v(key, d)   (d < HEAD_DIM)
//   3. read its bias             key.masked / key.bias
//   4. hand back its gradients   attn_store_grads(key, dk_row, dv_row)
// The guided key side is a second include (attention_kv_guided.glsl) selected by
// `#ifdef ATTN_KEYS_GUIDED`, i.e. a `// @variant guided: ATTN_KEYS_GUIDED` line in each
// kernel's header, with its own AttnKey (four source rows and bilinear weights instead of
// one row), its own bindings and its own push-constant tail.
//
// ## Push constants and bindings
// Every kernel's push block `p` is the common header declared here (sizes, scale, causal
// flag: `AttnPushHeader` in kernels/src/nn/attention/mod.rs) followed by the key side's tail.
// No field and no binding changes meaning between variants: each binding name and number
// belongs to one tensor, and a binding a variant does not use is absent from it (the op
// binds by name). Numbers: kernel side 0..15; K and V 16 and 17 in both variants; plain
// bias, dK, dV 18..20; guided grid, visibility and dK/dV accumulators 21..24.
//
// ## Tiles
// The kernels hold keys in registers as subgroup-wide tiles: lane c of a subgroup holds
// key `key0 + c` of the tile (attn_load_k_row / attn_load_v_row below), and every lane
// gets element (c, d) by subgroupBroadcast. Each lane resolves only its own key, so the
// bilinear sampling of the guided keys is done once per key and element, vectorised over
// the lanes, and never materialised in memory.
//
// ## Contract with the including kernel
// Before including: `STORE_T` (common.glsl) and `HEAD_DIM` (spec constant). Define
// ATTN_KV_GRAD to get the dK/dV bindings (the key-side backward kernel). The tile kernels
// (attention_tile.glsl) define ATTN_PUSH_TAIL (fields appended to the push block) and
// ATTN_HEAD_DIM_DYNAMIC (HEAD_DIM is then a push constant: the register-row helpers,
// which need a constant size, are left out).
//
// ## Layout (plain keys)
// K, V, dK, dV: (batch, heads, keys, head_dim), contiguous. Bias: f32, element
// b·bias_batch_stride + j (stride 0 broadcasts one row over the batch); a bias ≤ −1e30
// (−∞ included) masks the key; −1e4 is an ordinary large negative logit.
#ifndef DSTYLE_ATTENTION_KV_GLSL
#define DSTYLE_ATTENTION_KV_GLSL

// Loops over head_dim in the portable kernels: unrolled (the per-lane rows stay in
// registers, statically indexed), or rolled in the `rolled` variants (ATTN_ROLLED: head
// dims above 128, see rolled_policy in kernels/src/nn/attention/mod.rs): the rows are then
// indexed dynamically, 3–5× slower on llvmpipe but a tenth of the cold JIT (8 s instead of
// 69 s for the head-dim-160 forward).
#ifdef ATTN_ROLLED
#define D_UNROLL [[dont_unroll]]
#else
#define D_UNROLL [[unroll]]
#endif

// A lane's row of HEAD_DIM values loaded or stored once per kernel (the query-side rows,
// the outputs). In the unrolled kernels the loop over d stays rolled, ATTN_RB elements a
// trip, the row moving down ATTN_RB places after each (common.glsl's TILE_SHIFT_BY): on
// lavapipe each element's storage-buffer access is a checked scalar access per lane, and
// unrolled they were most of a small kernel's code and JIT time at first use; the moves
// cost HEAD_DIM²/ATTN_RB register moves per row, once per kernel.
// ATTN_LOAD_ROW(row, ok, x): row[d] = ok ? x : 0, x an expression of d_.
// ATTN_STORE_ROW(buf, base, row): buf.v[base + d] = row[d]; the row is consumed.
#ifndef ATTN_HEAD_DIM_DYNAMIC
const uint ATTN_RB = HEAD_DIM % 4u == 0u ? 4u : (HEAD_DIM % 2u == 0u ? 2u : 1u);
#endif
#ifdef ATTN_ROLLED
#define ATTN_LOAD_ROW(row_, ok_, x_) \
    for (uint d_ = 0u; d_ < HEAD_DIM; ++d_) { float x__ = (x_); row_[d_] = (ok_) ? x__ : 0.0; }
#define ATTN_STORE_ROW(buf_, base_, row_) \
    for (uint d_ = 0u; d_ < HEAD_DIM; ++d_) buf_.v[(base_) + d_] = TO_STORE(row_[d_])
#else
#define ATTN_LOAD_ROW(row_, ok_, x_) \
    [[dont_unroll]] for (uint d0_ = 0u; d0_ < HEAD_DIM; d0_ += ATTN_RB) { \
        TILE_SHIFT_BY(row_, HEAD_DIM, ATTN_RB); \
        [[unroll]] for (uint j_ = 0u; j_ < ATTN_RB; ++j_) { \
            uint d_ = d0_ + j_; \
            float x__ = (x_); \
            row_[HEAD_DIM - ATTN_RB + j_] = (ok_) ? x__ : 0.0; \
        } \
    }
#define ATTN_STORE_ROW(buf_, base_, row_) \
    [[dont_unroll]] for (uint d0_ = 0u; d0_ < HEAD_DIM; d0_ += ATTN_RB) { \
        [[unroll]] for (uint j_ = 0u; j_ < ATTN_RB; ++j_) buf_.v[(base_) + d0_ + j_] = TO_STORE(row_[j_]); \
        TILE_SHIFT_BY(row_, HEAD_DIM, ATTN_RB); \
    }
#endif

// Logits of masked keys. Finite on purpose: llvmpipe compiles with fast-math flags in
// places, and exp(NEG − m) must be an ordinary 0, never exp(−∞ + ∞).
const float ATTN_NEG = -1.0e30;
// Anything at or below this is "no key seen yet" / "masked".
const float ATTN_NEG_HALF = -5.0e29;

// The common push-constant header (kernels/src/nn/attention/mod.rs: AttnPushHeader).
// causal: key j visible to query i iff j ≤ i (top-left aligned, as PyTorch). Masking
// options are push constants, not specialization constants: one pipeline per head_dim
// and dtype (llvmpipe JIT-compiles each pipeline for seconds).
#define ATTN_PUSH_HEADER \
    uint heads;  /* heads per batch */ \
    uint nq;     /* queries per (batch, head) */ \
    uint nk;     /* keys per (batch, head) */ \
    float scale; /* logit scale */ \
    uint causal; /* 1: key j hidden from query i when j > i */
#define CAUSAL (p.causal != 0u)

#ifdef ATTN_KEYS_GUIDED
#include "attention_kv_guided.glsl"
#else

#ifdef ATTN_PAIRS
// Pairs (plain keys, f32, even head_dim; CPU devices, see `pairs` in
// kernels/src/nn/attention/mod.rs): K, V (and Q, dO where a kernel reads them per tile)
// by device address as aligned 64-bit pairs of elements. On lavapipe every load whose
// address differs across lanes is a gather or a per-lane loop costing about the same
// whatever it carries, so pairs halve the loads of every key tile (nn/conv2d.comp's
// CONV_PAIR3 has the measurements). The addresses lead the push block: k, v, q, dO (a
// kernel without dO gets Q's address there and never reads it).
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 8) readonly buffer AttnPairs { uint64_t v[]; };
// Elements e, e + 1 (e even) of the f32 tensor at `base`.
vec2 attn_pair(uint64_t base, uint e) { return uintBitsToFloat(unpackUint2x32(AttnPairs(base).v[e >> 1u])); }
// row[d] = ok ? scale * t[e + d] : 0 for the f32 tensor t at `base` (a query-side row, by
// address: gathers, where its storage-buffer loads would be scalar loads per lane).
#define ATTN_LOAD_PAIRS(row_, ok_, base_, e_, scale_) \
    D_UNROLL for (uint d_ = 0u; d_ < HEAD_DIM; d_ += 2u) { \
        vec2 x__ = attn_pair((base_), (e_) + d_) * (scale_); \
        row_[d_] = (ok_) ? x__.x : 0.0; \
        row_[d_ + 1u] = (ok_) ? x__.y : 0.0; \
    }
#endif

layout(push_constant) uniform Push {
#ifdef ATTN_PAIRS
    uint64_t addr_k; uint64_t addr_v; uint64_t addr_q; uint64_t addr_g;
#endif
    ATTN_PUSH_HEADER
    uint bias_batch_stride; // elements between the bias rows of consecutive batches
    uint has_bias;          // 0: no bias tensor (the binding is bound to a stand-in, never read)
#ifdef ATTN_PUSH_TAIL
    ATTN_PUSH_TAIL
#endif
} p;
#define HAS_BIAS (p.has_bias != 0u)

#ifndef ATTN_PAIRS
layout(binding = 16) readonly buffer K { STORE_T v[]; } k;
layout(binding = 17) readonly buffer V { STORE_T v[]; } v;
#endif
// Bound to a stand-in buffer when has_bias is 0 (never read then).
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
#ifndef ATTN_PAIRS
float attn_k(AttnKey key, uint d) { return float(k.v[key.row + d]); }
float attn_v(AttnKey key, uint d) { return float(v.v[key.row + d]); }
#endif

#if defined(ATTN_KV_GRAD) && !defined(ATTN_HEAD_DIM_DYNAMIC)
// The complete gradients of this key's row (each key is owned by one lane of the
// key-side backward kernel, so a plain store suffices here; the guided side accumulates
// atomically).
void attn_store_grads(AttnKey key, float gk[HEAD_DIM], float gv[HEAD_DIM]) {
    if (!key.in_range) return;
    ATTN_STORE_ROW(dk, key.row, gk);
    ATTN_STORE_ROW(dv, key.row, gv);
}
#endif

#endif // ATTN_KEYS_GUIDED

#ifndef ATTN_HEAD_DIM_DYNAMIC
// Loads this lane's resolved key of a tile (key key0 + lane): its key row into `kt`, its
// value row into `vt`. Out-of-range keys are masked and their values never count. The
// kernels then read element (c, d) of the tile with subgroupBroadcast(kt[d], c).
#ifdef ATTN_PAIRS
void attn_load_k_row(AttnKey key, out float kt[HEAD_DIM]) {
    D_UNROLL for (uint d = 0u; d < HEAD_DIM; d += 2u) {
        vec2 x = attn_pair(p.addr_k, key.row + d);
        kt[d] = x.x;
        kt[d + 1u] = x.y;
    }
}
void attn_load_v_row(AttnKey key, out float vt[HEAD_DIM]) {
    D_UNROLL for (uint d = 0u; d < HEAD_DIM; d += 2u) {
        vec2 x = attn_pair(p.addr_v, key.row + d);
        vt[d] = x.x;
        vt[d + 1u] = x.y;
    }
}
#else
void attn_load_k_row(AttnKey key, out float kt[HEAD_DIM]) {
    D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) kt[d] = attn_k(key, d);
}
void attn_load_v_row(AttnKey key, out float vt[HEAD_DIM]) {
    D_UNROLL for (uint d = 0u; d < HEAD_DIM; ++d) vt[d] = attn_v(key, d);
}
#endif
#endif

#endif
