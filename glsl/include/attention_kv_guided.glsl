// Key/value side of the geometry-guided attention (docs/method.md §5): the `guided`
// variant of the flash-attention kernels (glsl/nn/attention_*.comp), included by
// attention_kv.glsl when ATTN_KEYS_GUIDED is defined. It provides the same interface as
// the plain side (AttnKey, attn_key, attn_k, attn_v, attn_store_grads, the
// push block `p` = common header + this side's tail), so the kernels do not change.
//
// ## Semantics
// N views (the kernels' batch index b is the reference view), `heads` heads, nq = res²
// tokens per view (token t = y·res + x). K, V, dK, dV: (N, heads, nq, HEAD_DIM), i.e.
// view j's (res, res, HEAD_DIM) map of each head. Grid: f32 (N, N, res, res, 2), the
// align-corners normalised (gx, gy) ∈ [−1, 1]² position in view j of view b's token t;
// visibility: f32 (N, N, res, res), a key is visible iff the entry is > 0.5.
// View b sees nk = N·nq keys, j-major: key index kj = j·nq + t is the key of source view
// j sampled at grid[b][j][t]:
//   sx = clamp((gx + 1)/2 · (res − 1), 0, res − 1), x0 = floor(sx), x1 = min(x0 + 1, res − 1),
//   lx = sx − x0 (y likewise), weights (1−lx)(1−ly), lx(1−ly), (1−lx)ly, lx·ly,
// i.e. the 4 neighbours clamped to the token grid (for in-range grids this is exactly
// PyTorch's grid_sample(align_corners=True); the clamp only keeps out-of-range grids
// addressable). A key is masked (logit ATTN_NEG, exactly like a −∞ bias) where
// visible[b][j][t] ≤ 0.5. The own view j = b is read directly: key (b, t) is token t of
// K_b itself and always visible, grid[b][b] and visible[b][b] are not read (the producer,
// kernels/src/method/gga.rs, writes the identity and 1 there; reading them would only add the
// rounding of the identity grid).
//
// ## Gradients
// Each key lane of the key-side backward owns key (j, t) of view b; it computes dK'/dV' of
// that sampled key as the plain kernel does and scatters them with the same 4 bilinear
// weights into dK_j / dV_j (several keys of one view and every reference view touch one
// source texel). The scatter adds into deterministic fixed-point accumulators
// (fixed_accum.glsl: two u32 words per element, order-independent integer sums), so the
// gradients are bit-identical from run to run; the Rust op zeroes them first and
// converts them to the storage type afterwards (core/fixed_to_f32). Masked keys and
// zero-weight taps add nothing.
//
// ## Storage
// Q, K, V, O, dO, dQ, dK, dV are f32 or f16 (STORAGE_F16: the `guided_f16` variants); the
// 4-tap blend, the logits, the softmax and the fixed-point sums are f32 in both; grid and
// visibility are f32.
#ifndef DSTYLE_ATTENTION_KV_GUIDED_GLSL
#define DSTYLE_ATTENTION_KV_GUIDED_GLSL

#ifdef ATTN_KV_GRAD
#include "fixed_accum.glsl"
#endif

// Header nk = views · nq (keys per reference view); causal is always 0 here.
layout(push_constant) uniform Push {
    ATTN_PUSH_HEADER
    uint views; // N
    uint res;   // tokens per side (nq = res²)
#ifdef ATTN_PUSH_TAIL
    ATTN_PUSH_TAIL
#endif
} p;

layout(binding = 16) readonly buffer K { STORE_T v[]; } k;
layout(binding = 17) readonly buffer V { STORE_T v[]; } v;
layout(binding = 21) readonly buffer Grid { float v[]; } grid;
layout(binding = 22) readonly buffer Vis { float v[]; } vis;
#ifdef ATTN_KV_GRAD
// Fixed-point accumulators of dK and dV: element e is words (2e, 2e + 1).
layout(binding = 23) buffer DKFixed { uint v[]; } dk_fixed;
layout(binding = 24) buffer DVFixed { uint v[]; } dv_fixed;
#endif

// One resolved key: the element offsets of its 4 bilinear taps in K / V / dK / dV (rows
// of the source view's map of this head) and their weights.
struct AttnKey {
    uint r00, r01, r10, r11; // taps (x0,y0), (x1,y0), (x0,y1), (x1,y1)
    vec4 w;                  // their weights
    bool in_range;           // kj < nk
    bool masked;             // out of range or invisible
    float bias;              // always 0 (masking is the flag above)
};

AttnKey attn_key(uint b, uint h, uint heads, uint kj) {
    AttnKey key;
    uint nq = p.res * p.res;
    key.in_range = kj < p.nk;
    uint jj = key.in_range ? kj : 0u;
    uint src = jj / nq, t = jj % nq;
    uint base = (src * heads + h) * nq;
    key.bias = 0.0;
    if (src == b) {
        key.r00 = (base + t) * HEAD_DIM;
        key.r01 = key.r00;
        key.r10 = key.r00;
        key.r11 = key.r00;
        key.w = vec4(1.0, 0.0, 0.0, 0.0);
        key.masked = !key.in_range;
        return key;
    }
    uint gi = (b * p.views + src) * nq + t;
    bool visible = vis.v[gi] > 0.5;
    // Invisible entries may hold anything (NaN included): sample a valid texel instead.
    vec2 g = visible ? vec2(grid.v[2u * gi], grid.v[2u * gi + 1u]) : vec2(-1.0);
    float rm1 = float(p.res - 1u);
    float sx = clamp((g.x + 1.0) * 0.5 * rm1, 0.0, rm1);
    float sy = clamp((g.y + 1.0) * 0.5 * rm1, 0.0, rm1);
    float fx = floor(sx), fy = floor(sy);
    uint x0 = uint(fx), y0 = uint(fy);
    uint x1 = min(x0 + 1u, p.res - 1u), y1 = min(y0 + 1u, p.res - 1u);
    float lx = sx - fx, ly = sy - fy;
    key.r00 = (base + y0 * p.res + x0) * HEAD_DIM;
    key.r01 = (base + y0 * p.res + x1) * HEAD_DIM;
    key.r10 = (base + y1 * p.res + x0) * HEAD_DIM;
    key.r11 = (base + y1 * p.res + x1) * HEAD_DIM;
    key.w = vec4((1.0 - lx) * (1.0 - ly), lx * (1.0 - ly), (1.0 - lx) * ly, lx * ly);
    key.masked = !key.in_range || !visible;
    return key;
}

// The sampled key / value element: the bilinear blend of the 4 taps (computed on the fly,
// never stored). Masked keys read valid texels; their values never count.
float attn_k(AttnKey key, uint d) {
    return key.w.x * float(k.v[key.r00 + d]) + key.w.y * float(k.v[key.r01 + d]) + key.w.z * float(k.v[key.r10 + d])
        + key.w.w * float(k.v[key.r11 + d]);
}
float attn_v(AttnKey key, uint d) {
    return key.w.x * float(v.v[key.r00 + d]) + key.w.y * float(v.v[key.r01 + d]) + key.w.z * float(v.v[key.r10 + d])
        + key.w.w * float(v.v[key.r11 + d]);
}

#ifdef ATTN_KV_GRAD
// Adds w·(a, b) to element e of dK / dV (a zero-weight tap adds nothing). Used by the tile
// kernels (attention_tile.glsl), which hand back one element at a time.
void attn_scatter_tap(uint e, float w, float a, float b) {
    if (w != 0.0) {
        FIXED_ADD(dk_fixed, 2u * e, w * a);
        FIXED_ADD(dv_fixed, 2u * e, w * b);
    }
}

// Scatters element d of a sampled key's gradients (a of dK', b of dV') into its 4 taps.
void attn_scatter_element(AttnKey key, uint d, float a, float b) {
    attn_scatter_tap(key.r00 + d, key.w.x, a, b);
    attn_scatter_tap(key.r01 + d, key.w.y, a, b);
    attn_scatter_tap(key.r10 + d, key.w.z, a, b);
    attn_scatter_tap(key.r11 + d, key.w.w, a, b);
}
#endif

#if defined(ATTN_KV_GRAD) && !defined(ATTN_HEAD_DIM_DYNAMIC)
// Scatters the gradients of this sampled key's row into the source view's taps. The loop
// over head_dim stays rolled: each element is 4 taps × 2 fixed-point atomic adds with
// branches, and unrolled over head_dim that made this kernel lavapipe's slowest JIT of
// all (minutes at head_dim 160). Indexing gk / gv dynamically puts these copies of the
// rows in scratch memory, read once per key, while the kernel's register rows stay put.
void attn_store_grads(AttnKey key, float gk[HEAD_DIM], float gv[HEAD_DIM]) {
    if (key.masked) return;
    // Written out rather than through attn_scatter_element so that this kernel's SPIR-V
    // stays as it was measured (the helper compiles to different, if equivalent, code).
    [[dont_unroll]] for (uint d = 0u; d < HEAD_DIM; ++d) {
        float a = gk[d], b = gv[d];
        if (key.w.x != 0.0) {
            FIXED_ADD(dk_fixed, 2u * (key.r00 + d), key.w.x * a);
            FIXED_ADD(dv_fixed, 2u * (key.r00 + d), key.w.x * b);
        }
        if (key.w.y != 0.0) {
            FIXED_ADD(dk_fixed, 2u * (key.r01 + d), key.w.y * a);
            FIXED_ADD(dv_fixed, 2u * (key.r01 + d), key.w.y * b);
        }
        if (key.w.z != 0.0) {
            FIXED_ADD(dk_fixed, 2u * (key.r10 + d), key.w.z * a);
            FIXED_ADD(dv_fixed, 2u * (key.r10 + d), key.w.z * b);
        }
        if (key.w.w != 0.0) {
            FIXED_ADD(dk_fixed, 2u * (key.r11 + d), key.w.w * a);
            FIXED_ADD(dv_fixed, 2u * (key.r11 + d), key.w.w * b);
        }
    }
}
#endif

#endif
