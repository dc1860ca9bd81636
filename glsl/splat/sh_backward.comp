#version 450
// Backward of the SH → colour step of preprocess.comp, summed over the view slots:
// dL/dsh[k][c] = Σ_views basis_k(dir_view) · dL/dc (0 where channel c was clamped, or
// the Gaussian was culled — its dL/dc is 0 then). Writes every coefficient.
#include "common.glsl"
#include "splat_common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer Means { float v[]; } means;
layout(binding = 1) readonly buffer Cameras { float v[]; } cameras;
layout(binding = 2) readonly buffer Views { uint v[]; } views;
layout(binding = 3) readonly buffer Clamped { uint v[]; } clamped;
layout(binding = 4) readonly buffer DRgb { float v[]; } d_rgb;
layout(binding = 5) writeonly buffer DSh { float v[]; } d_sh;
layout(push_constant) uniform Push { uint n; uint coeffs; uint degree; uint slots; uint num_cameras; } p;

void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    vec3 m = vec3(means.v[3u * i], means.v[3u * i + 1u], means.v[3u * i + 2u]);
    float acc[48];
    for (uint j = 0u; j < 48u; ++j) acc[j] = 0.0;
    for (uint s = 0u; s < p.slots; ++s) {
        uint o = s * p.n + i;
        vec3 g = vec3(d_rgb.v[3u * o], d_rgb.v[3u * o + 1u], d_rgb.v[3u * o + 2u]);
        uint f = clamped.v[o];
        for (uint c = 0u; c < 3u; ++c) if ((f & (1u << c)) != 0u) g[c] = 0.0;
        if (g == vec3(0.0)) continue;
        uint cam = min(views.v[s], p.num_cameras - 1u) * CAM_STRIDE;
        vec3 campos = vec3(cameras.v[cam + 12u], cameras.v[cam + 13u], cameras.v[cam + 14u]);
        float basis[16];
        sh_basis(p.degree, normalize(m - campos), basis);
        for (uint k = 0u; k < p.coeffs; ++k)
            for (uint c = 0u; c < 3u; ++c) acc[k * 3u + c] += basis[k] * g[c];
    }
    for (uint j = 0u; j < p.coeffs * 3u; ++j) d_sh.v[i * p.coeffs * 3u + j] = acc[j];
}
