#version 450
// Variants: the base one (f16, guided) is the `tiled` tier; coopmat_emu* the emulated
// `coopmat` tier; coopmat* (TILE_MMA_KHR) the hardware one, built by glslang >= 13 only.
// Flash attention backward, query side, `tiled` / `coopmat` tiers (same meaning as
// attention_bwd_dq.comp): per tile of 32 keys, recompute P = exp(S − lse) from S =
// (scale·Q) K'ᵀ (tile_mma), dP = dO V'ᵀ (tile_mma), dS = P ∘ (dP − D) in shared memory, and
// dQ += dS K' (tile_mma; DCH head-dim columns per workgroup, chunk gl_WorkGroupID.z);
// dQ = scale · that at the end. Rows with lse = −∞ get dQ = 0. See
// include/attention_tile.glsl.
// @variant f16: STORAGE_F16
// @variant guided: ATTN_KEYS_GUIDED
// @variant guided_f16: ATTN_KEYS_GUIDED STORAGE_F16
// @variant coopmat_emu: TILE_COOPMAT
// @variant coopmat_emu_f16: TILE_COOPMAT STORAGE_F16
// @variant coopmat_emu_guided: TILE_COOPMAT ATTN_KEYS_GUIDED
// @variant coopmat_emu_guided_f16: TILE_COOPMAT ATTN_KEYS_GUIDED STORAGE_F16
// @variant coopmat: TILE_COOPMAT TILE_MMA_KHR
// @variant coopmat_f16: TILE_COOPMAT TILE_MMA_KHR STORAGE_F16
// @variant coopmat_guided: TILE_COOPMAT TILE_MMA_KHR ATTN_KEYS_GUIDED
// @variant coopmat_guided_f16: TILE_COOPMAT TILE_MMA_KHR ATTN_KEYS_GUIDED STORAGE_F16
#include "common.glsl"

layout(local_size_x_id = 5) in;

#include "attention_tile.glsl"

layout(binding = 0) readonly buffer Q { STORE_T v[]; } q;
layout(binding = 1) readonly buffer DOut { STORE_T v[]; } dout;
layout(binding = 2) readonly buffer Lse { float v[]; } lse;
layout(binding = 3) readonly buffer Delta { float v[]; } delta;
layout(binding = 4) buffer DQ { STORE_T v[]; } dq;

shared float sh_s[AT * AT];   // P, then dS, of the key tile (row = query)
shared float sh_acc[AT * DCH_MAX];
shared float sh_lse[AT];
shared float sh_delta[AT];

uint g_qrow0, g_q0, g_key0, g_c0;

const bool TILE_A_K_FAST = true;       // Q, dO rows along d; dS rows along keys
#define TILE_B_N_FAST (g_phase == 2u)  // K'ᵀ, V'ᵀ: along k = d; K': along n = d
float tile_load_a(uint m, uint k) {
    if (g_phase == 0u) return float(q.v[(g_qrow0 + m) * HEAD_DIM + k]) * p.scale;
    if (g_phase == 1u) return float(dout.v[(g_qrow0 + m) * HEAD_DIM + k]);
    return sh_s[m * AT + k];
}
float tile_load_b(uint k, uint n) {
    if (g_phase == 0u) return attn_k(sh_key[n], k);
    if (g_phase == 1u) return attn_v(sh_key[n], k);
    return attn_k(sh_key[k], g_c0 + n);
}
void tile_store_c(uint m, uint n, float val) {
    if (g_phase == 0u) {
        AttnKey key = sh_key[n];
        float l = sh_lse[m];
        bool dead = !(l > ATTN_NEG_HALF) || key.masked || (CAUSAL && g_key0 + n > g_q0 + m);
        float e = exp(val + key.bias - l);
        sh_s[m * AT + n] = dead ? 0.0 : e;
    } else if (g_phase == 1u) {
        sh_s[m * AT + n] *= val - sh_delta[m];
    } else {
        sh_acc[m * DCH + n] += val;
    }
}
#include "tile_mma.glsl"

void main() {
    uint tid = gl_LocalInvocationIndex, nth = gl_WorkGroupSize.x;
    uint bh = gl_WorkGroupID.y;
    uint b = bh / p.heads, h = bh % p.heads;
    g_q0 = gl_WorkGroupID.x * AT;
    g_qrow0 = bh * p.nq + g_q0;
    g_c0 = gl_WorkGroupID.z * DCH;
    uint mq = min(AT, p.nq - g_q0);
    uint dch = min(DCH, HEAD_DIM - g_c0);
    for (uint i = tid; i < AT * DCH_MAX; i += nth) sh_acc[i] = 0.0;
    for (uint r = tid; r < mq; r += nth) {
        sh_lse[r] = lse.v[g_qrow0 + r];
        sh_delta[r] = delta.v[g_qrow0 + r];
    }
    uint kend = CAUSAL ? min(p.nk, g_q0 + mq) : p.nk;
    for (uint key0 = 0u; key0 < kend; key0 += AT) {
        uint nkt = min(AT, kend - key0);
        if (!attn_tile_keys(b, h, key0, nkt)) continue;
        g_key0 = key0;
        // Step 0: P; step 1: dS; steps 2..: dQ[:, n0 .. n0 + AT) += dS K'.
        uint steps = 2u + (dch + AT - 1u) / AT;
        for (uint st = 0u; st < steps; ++st) {
            g_phase = min(st, 2u);
            bool scores = st < 2u;
            tile_mma(0u, scores ? 0u : (st - 2u) * AT, mq, scores ? nkt : dch, scores ? HEAD_DIM : nkt);
            barrier();
        }
    }
    barrier();
    for (uint i = tid; i < mq * dch; i += nth) {
        uint r = i / dch, d = i % dch;
        dq.v[(g_qrow0 + r) * HEAD_DIM + g_c0 + d] = TO_STORE(sh_acc[r * DCH + d] * p.scale);
    }
}
