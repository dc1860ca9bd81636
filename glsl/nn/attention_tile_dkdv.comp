#version 450
// Variants: the base one (f16, guided) is the `tiled` tier; coopmat_emu* the emulated
// `coopmat` tier; coopmat* (TILE_MMA_KHR) the hardware one, built by glslang >= 13 only.
// Flash attention backward, key side, `tiled` / `coopmat` tiers (same meaning as
// attention_bwd_dkdv.comp). A workgroup owns AT = 32 keys of one (batch, head) and DCH
// head-dim columns of their gradients (chunk gl_WorkGroupID.z). Per tile of 32 queries:
// Pᵀ = exp(Sᵀ − lse) from Sᵀ = (scale·K') Qᵀ (tile_mma), dPᵀ = V' dOᵀ (tile_mma), dSᵀ =
// Pᵀ ∘ (dPᵀ − D), then dV += Pᵀ dO and dK += dSᵀ Q (tile_mma each); dK = scale · that.
// The finished rows go through attn_tile_store_grad (a store; guided keys: the bilinear
// fixed-point scatter). See include/attention_tile.glsl.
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

#define ATTN_KV_GRAD
#include "attention_tile.glsl"

layout(binding = 0) readonly buffer Q { STORE_T v[]; } q;
layout(binding = 1) readonly buffer DOut { STORE_T v[]; } dout;
layout(binding = 2) readonly buffer Lse { float v[]; } lse;
layout(binding = 3) readonly buffer Delta { float v[]; } delta;

shared float sh_p[AT * AT];  // Pᵀ of the query tile (row = key)
shared float sh_ds[AT * AT]; // dSᵀ
shared float sh_dk[AT * DCH_MAX];
shared float sh_dv[AT * DCH_MAX];
shared float sh_lse[AT];
shared float sh_delta[AT];

uint g_qrow0, g_q0, g_key0, g_c0;

const bool TILE_A_K_FAST = true;       // K', V' rows along d; Pᵀ, dSᵀ rows along queries
#define TILE_B_N_FAST (g_phase >= 2u)  // Qᵀ, dOᵀ: along k = d; dO, Q: along n = d
float tile_load_a(uint m, uint k) {
    if (g_phase == 0u) return attn_k(sh_key[m], k) * p.scale;
    if (g_phase == 1u) return attn_v(sh_key[m], k);
    if (g_phase == 2u) return sh_p[m * AT + k];
    return sh_ds[m * AT + k];
}
float tile_load_b(uint k, uint n) {
    if (g_phase == 0u) return float(q.v[(g_qrow0 + n) * HEAD_DIM + k]);
    if (g_phase == 1u) return float(dout.v[(g_qrow0 + n) * HEAD_DIM + k]);
    if (g_phase == 2u) return float(dout.v[(g_qrow0 + k) * HEAD_DIM + g_c0 + n]);
    return float(q.v[(g_qrow0 + k) * HEAD_DIM + g_c0 + n]);
}
void tile_store_c(uint m, uint n, float val) {
    if (g_phase == 0u) {
        AttnKey key = sh_key[m];
        float l = sh_lse[n];
        bool dead = !(l > ATTN_NEG_HALF) || key.masked || (CAUSAL && g_key0 + m > g_q0 + n);
        float e = exp(val + key.bias - l);
        sh_p[m * AT + n] = dead ? 0.0 : e;
    } else if (g_phase == 1u) {
        sh_ds[m * AT + n] = sh_p[m * AT + n] * (val - sh_delta[n]);
    } else if (g_phase == 2u) {
        sh_dv[m * DCH + n] += val;
    } else {
        sh_dk[m * DCH + n] += val;
    }
}
#include "tile_mma.glsl"

void main() {
    uint tid = gl_LocalInvocationIndex, nth = gl_WorkGroupSize.x;
    uint bh = gl_WorkGroupID.y;
    uint b = bh / p.heads, h = bh % p.heads;
    g_key0 = gl_WorkGroupID.x * AT;
    g_c0 = gl_WorkGroupID.z * DCH;
    uint mk = min(AT, p.nk - g_key0);
    uint dch = min(DCH, HEAD_DIM - g_c0);
    for (uint i = tid; i < AT * DCH_MAX; i += nth) {
        sh_dk[i] = 0.0;
        sh_dv[i] = 0.0;
    }
    // A block whose every key is masked only hands back its (zero) gradients. Causal:
    // query i sees key j iff j ≤ i, so the block needs queries ≥ its first key.
    bool live = attn_tile_keys(b, h, g_key0, mk);
    uint qstart = !live ? p.nq : (CAUSAL ? g_key0 : 0u);
    for (uint q0 = qstart; q0 < p.nq; q0 += AT) {
        uint nqt = min(AT, p.nq - q0);
        g_q0 = q0;
        g_qrow0 = bh * p.nq + q0;
        barrier(); // the previous tile's readers of sh_lse / sh_delta are done
        for (uint c = tid; c < nqt; c += nth) {
            sh_lse[c] = lse.v[g_qrow0 + c];
            sh_delta[c] = delta.v[g_qrow0 + c];
        }
        barrier();
        // Step 0: Pᵀ; step 1: dSᵀ; then dV[:, n0 ..] += Pᵀ dO and dK[:, n0 ..] += dSᵀ Q,
        // AT columns per step. One tile_mma call site (attention_tile.glsl).
        uint nn = (dch + AT - 1u) / AT;
        for (uint st = 0u; st < 2u + 2u * nn; ++st) {
            bool scores = st < 2u;
            g_phase = scores ? st : (st - 2u < nn ? 2u : 3u);
            uint n0 = scores ? 0u : ((st - 2u) % nn) * AT;
            tile_mma(0u, n0, mk, scores ? nqt : dch, scores ? HEAD_DIM : nqt);
            barrier();
        }
    }
    barrier();
    for (uint i = tid; i < mk * dch; i += nth) {
        uint r = i / dch, d = i % dch;
        attn_tile_store_grad(sh_key[r], g_c0 + d, sh_dk[r * DCH + d] * p.scale, sh_dv[r * DCH + d]);
    }
}
