#version 450
// Backward of the SH → colour step of preprocess.comp for one view slot:
// dL/dsh[k][c] (+)= basis_k(dir_view) · dL/dc (0 where channel c was clamped, or the
// Gaussian was culled — its dL/dc is 0 then). The first slot writes every coefficient,
// later ones add (`accumulate`), so the result is summed over the views. `d_sh` is bound
// for Gaussians [first, first + n) (chunks for scenes beyond one binding); the per-slot
// state (clamped, d_rgb) is bound per slot. Variant `fixed`: d_rgb holds the raster
// backward's deterministic fixed-point sums (two u32 words per value).
// @variant fixed: FIXED_ACCUM
// @variant all: SH_ALL_SLOTS
// @variant fixed_all: FIXED_ACCUM SH_ALL_SLOTS
//
// SH_ALL_SLOTS (`all`, `fixed_all`): one dispatch for every slot. Each invocation sums its
// Gaussian's terms over the slots in slot order (the first assigns, later ones add, as
// the per-slot dispatches do through d_sh, so the same bits) and writes d_sh once: one
// pass over the SH gradient instead of one read-modify-write pass per view. The per-slot
// state (clamped, d_rgb) is bound whole, slot s at element s·n_pad (the op checks that
// it fits one binding).
#include "common.glsl"
#include "splat_common.glsl"
#ifdef FIXED_ACCUM
#include "fixed_accum.glsl"
#endif
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer Means { float v[]; } means;
layout(binding = 1) readonly buffer Cameras { float v[]; } cameras;
layout(binding = 2) readonly buffer Views { uint v[]; } views;
layout(binding = 3) readonly buffer Clamped { uint v[]; } clamped;
#ifdef FIXED_ACCUM
layout(binding = 4) readonly buffer DRgb { uint v[]; } d_rgb;
float d_rgb_at(uint j) { return fixed_value(d_rgb.v[2u * j], d_rgb.v[2u * j + 1u]); }
#else
layout(binding = 4) readonly buffer DRgb { float v[]; } d_rgb;
float d_rgb_at(uint j) { return d_rgb.v[j]; }
#endif
layout(binding = 5) buffer DSh { float v[]; } d_sh;
layout(push_constant) uniform Push {
    uint n; uint first; uint coeffs; uint degree; uint slot; uint accumulate; uint num_cameras;
    uint slots; uint n_pad;  // SH_ALL_SLOTS: the slots, and the Gaussians per slot's state
} p;

// Slot s's colour gradient of Gaussian i (0 where clamped) and its SH basis for the
// slot's camera; `sbase` is the slot's first element of the per-slot state.
void slot_terms(uint i, uint slot, uint sbase, out vec3 g, out float basis[16]) {
    g = vec3(d_rgb_at(3u * (sbase + i)), d_rgb_at(3u * (sbase + i) + 1u), d_rgb_at(3u * (sbase + i) + 2u));
    uint f = clamped.v[sbase + i];
    for (uint c = 0u; c < 3u; ++c) if ((f & (1u << c)) != 0u) g[c] = 0.0;
    for (uint k = 0u; k < 16u; ++k) basis[k] = 0.0;
    if (g != vec3(0.0)) {
        vec3 m = vec3(means.v[3u * i], means.v[3u * i + 1u], means.v[3u * i + 2u]);
        uint cam = min(views.v[slot], p.num_cameras - 1u) * CAM_STRIDE;
        uint cc = cam + CAM_CENTRE;
        vec3 campos = vec3(cameras.v[cc], cameras.v[cc + 1u], cameras.v[cc + 2u]);
        sh_basis(p.degree, normalize(m - campos), basis);
    }
}

void main() {
    uint il = linear_group() * 256u + gl_LocalInvocationID.x;
    if (il >= p.n) return;
    uint i = p.first + il;
    uint out0 = il * p.coeffs * 3u;
    vec3 g;
    float basis[16];
#ifdef SH_ALL_SLOTS
    slot_terms(i, 0u, 0u, g, basis);
    float acc[48];
    // Constant trip counts, so basis[] and acc[] are indexed by constants.
    for (uint k = 0u; k < 16u; ++k)
        for (uint c = 0u; c < 3u; ++c) acc[3u * k + c] = basis[k] * g[c];
    for (uint s = 1u; s < p.slots; ++s) {
        slot_terms(i, s, s * p.n_pad, g, basis);
        for (uint k = 0u; k < 16u; ++k)
            for (uint c = 0u; c < 3u; ++c) acc[3u * k + c] = acc[3u * k + c] + basis[k] * g[c];
    }
    for (uint k = 0u; k < 16u; ++k)
        for (uint c = 0u; c < 3u; ++c) {
            if (k >= p.coeffs) continue;
            d_sh.v[out0 + k * 3u + c] = acc[3u * k + c];
        }
#else
    slot_terms(i, p.slot, 0u, g, basis);
    // Constant trip count with a guard, so basis[] is indexed by constants (see preprocess.comp).
    for (uint k = 0u; k < 16u; ++k)
        for (uint c = 0u; c < 3u; ++c) {
            if (k >= p.coeffs) continue;
            float v = basis[k] * g[c];
            uint j = out0 + k * 3u + c;
            d_sh.v[j] = p.accumulate != 0u ? d_sh.v[j] + v : v;
        }
#endif
}
