#version 450
// Backward of the SH → colour step of preprocess.comp for one view slot:
// dL/dsh[k][c] (+)= basis_k(dir_view) · dL/dc (0 where channel c was clamped, or the
// Gaussian was culled — its dL/dc is 0 then). The first slot writes every coefficient,
// later ones add (`accumulate`), so the result is summed over the views. `d_sh` is bound
// for Gaussians [first, first + n) (chunks for scenes beyond one binding); the per-slot
// state (clamped, d_rgb) is bound per slot. Variant `fixed`: d_rgb holds the raster
// backward's deterministic fixed-point sums (two u32 words per value).
// @variant fixed: FIXED_ACCUM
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
} p;

void main() {
    uint il = linear_group() * 256u + gl_LocalInvocationID.x;
    if (il >= p.n) return;
    uint i = p.first + il;
    uint out0 = il * p.coeffs * 3u;
    vec3 g = vec3(d_rgb_at(3u * i), d_rgb_at(3u * i + 1u), d_rgb_at(3u * i + 2u));
    uint f = clamped.v[i];
    for (uint c = 0u; c < 3u; ++c) if ((f & (1u << c)) != 0u) g[c] = 0.0;
    float basis[16];
    for (uint k = 0u; k < 16u; ++k) basis[k] = 0.0;
    if (g != vec3(0.0)) {
        vec3 m = vec3(means.v[3u * i], means.v[3u * i + 1u], means.v[3u * i + 2u]);
        uint cam = min(views.v[p.slot], p.num_cameras - 1u) * CAM_STRIDE;
        uint cc = cam + CAM_CENTRE;
        vec3 campos = vec3(cameras.v[cc], cameras.v[cc + 1u], cameras.v[cc + 2u]);
        sh_basis(p.degree, normalize(m - campos), basis);
    }
    // Constant trip count with a guard, so basis[] is indexed by constants (see preprocess.comp).
    for (uint k = 0u; k < 16u; ++k)
        for (uint c = 0u; c < 3u; ++c) {
            if (k >= p.coeffs) continue;
            float v = basis[k] * g[c];
            uint j = out0 + k * 3u + c;
            d_sh.v[j] = p.accumulate != 0u ? d_sh.v[j] + v : v;
        }
}
