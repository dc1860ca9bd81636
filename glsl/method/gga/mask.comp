#version 450
// Geometry-aware mask M_G (docs/method.md §5, fix): on view b's own r×r grid,
//   M_G[b](p) = 1 if v_{b←j}(p) = 0 for every j < b, else 0   (view 0 keeps every pixel).
layout(local_size_x = 64) in;
#include "common.glsl"
layout(binding = 0) readonly buffer Visible { float v[]; } vis;  // [N, N, r, r]
layout(binding = 1) writeonly buffer Mask { float v[]; } mask;   // [N, r, r]
layout(push_constant) uniform Push { uint n_views; uint res; } p;
void main() {
    uint i = linear_group() * 64u + gl_LocalInvocationID.x;
    uint rr = p.res * p.res;
    if (i >= p.n_views * rr) return;
    uint tok = i % rr;
    uint b = i / rr;
    float m = 1.0;
    for (uint j = 0u; j < b; ++j) {
        if (vis.v[(b * p.n_views + j) * rr + tok] != 0.0) m = 0.0;
    }
    mask.v[i] = m;
}
