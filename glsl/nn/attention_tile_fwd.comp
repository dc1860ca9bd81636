#version 450
// Variants: the base one (f16, guided) is the `tiled` tier; coopmat_emu* the emulated
// `coopmat` tier; coopmat* (TILE_MMA_KHR) the hardware one, built by glslang >= 13 only.
// Flash attention forward, `tiled` / `coopmat` tiers (same meaning as attention_fwd.comp:
//   O = softmax(scale · Q K'ᵀ + bias) V',  lse = row logsumexp, natural log, f32).
// A workgroup owns AT = 32 queries of one (batch, head) and DCH head-dim columns of their
// output (chunk gl_WorkGroupID.z). Per tile of 32 keys: S = (scale·Q) K'ᵀ (tile_mma, K =
// head_dim), the masks and bias applied in the store, the online softmax one query row per
// invocation (running max m and sum l in shared memory, O rescaled when m grows), then
// O += P V' (tile_mma, K = the tile's keys). See include/attention_tile.glsl.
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
layout(binding = 1) buffer O { STORE_T v[]; } o;
layout(binding = 2) buffer Lse { float v[]; } lse;

shared float sh_s[AT * AT];  // logits, then probabilities, of the key tile (row = query)
shared float sh_o[AT * DCH_MAX]; // unnormalised O of this chunk's columns
shared float sh_m[AT];       // running row max (ATTN_NEG: nothing unmasked seen yet)
shared float sh_l[AT];       // running Σ exp(S − m)

uint g_qrow0; // (batch·head) row index of the block's first query
uint g_q0;    // its query index
uint g_key0;  // first key of the tile
uint g_c0;    // first head-dim column of the chunk

const bool TILE_A_K_FAST = true;           // Q rows along d; P rows along keys
#define TILE_B_N_FAST (g_phase == 1u)      // K'ᵀ: along k = d; V': along n = d
float tile_load_a(uint m, uint k) {
    if (g_phase == 0u) return float(q.v[(g_qrow0 + m) * HEAD_DIM + k]) * p.scale;
    return sh_s[m * AT + k];
}
float tile_load_b(uint k, uint n) {
    if (g_phase == 0u) return attn_k(sh_key[n], k);
    return attn_v(sh_key[k], g_c0 + n);
}
void tile_store_c(uint m, uint n, float val) {
    if (g_phase == 0u) {
        AttnKey key = sh_key[n];
        bool dead = key.masked || (CAUSAL && g_key0 + n > g_q0 + m);
        sh_s[m * AT + n] = dead ? ATTN_NEG : val + key.bias;
    } else {
        sh_o[m * DCH + n] += val;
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
    for (uint i = tid; i < AT * DCH_MAX; i += nth) sh_o[i] = 0.0;
    for (uint r = tid; r < AT; r += nth) {
        sh_m[r] = ATTN_NEG;
        sh_l[r] = 0.0;
    }
    // Causal: keys past the block's last query are masked for all of its queries.
    uint kend = CAUSAL ? min(p.nk, g_q0 + mq) : p.nk;
    for (uint key0 = 0u; key0 < kend; key0 += AT) {
        uint nkt = min(AT, kend - key0);
        if (!attn_tile_keys(b, h, key0, nkt)) continue;
        g_key0 = key0;
        // Step 0: S = (scale·Q) K'ᵀ and the online softmax; steps 1..: O[:, n0 .. n0 + AT)
        // += P V'. One tile_mma call site (attention_tile.glsl).
        uint steps = 1u + (dch + AT - 1u) / AT;
        for (uint st = 0u; st < steps; ++st) {
            g_phase = min(st, 1u);
            uint n0 = st == 0u ? 0u : (st - 1u) * AT;
            tile_mma(0u, n0, mq, st == 0u ? nkt : dch, st == 0u ? HEAD_DIM : nkt);
            barrier();
            if (st != 0u) continue;
            for (uint r = tid; r < mq; r += nth) {
                float m_old = sh_m[r];
                float mt = m_old;
                for (uint c = 0u; c < nkt; ++c) mt = max(mt, sh_s[r * AT + c]);
                // m_old = ATTN_NEG, mt finite: alpha = 0 (l and O are 0 anyway); nothing
                // unmasked yet: mt = m_old, alpha = 1 and every p = 0.
                float alpha = exp(m_old - mt);
                float sum = 0.0;
                for (uint c = 0u; c < nkt; ++c) {
                    float sv = sh_s[r * AT + c];
                    float e = sv <= ATTN_NEG_HALF ? 0.0 : exp(sv - mt);
                    sh_s[r * AT + c] = e;
                    sum += e;
                }
                sh_l[r] = sh_l[r] * alpha + sum;
                sh_m[r] = mt;
                for (uint d = 0u; d < dch; ++d) sh_o[r * DCH + d] *= alpha;
            }
            barrier();
        }
    }
    barrier();
    for (uint i = tid; i < mq * dch; i += nth) {
        uint r = i / dch, d = i % dch;
        float l = sh_l[r];
        float inv = l > 0.0 ? 1.0 / l : 0.0;
        o.v[(g_qrow0 + r) * HEAD_DIM + g_c0 + d] = TO_STORE(sh_o[r * DCH + d] * inv);
    }
    if (gl_WorkGroupID.z == 0u) {
        for (uint r = tid; r < mq; r += nth) {
            float l = sh_l[r];
            lse.v[g_qrow0 + r] = l > 0.0 ? sh_m[r] + log(l) : uintBitsToFloat(0xff800000u);
        }
    }
}
