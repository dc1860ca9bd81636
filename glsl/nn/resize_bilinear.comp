#version 450
// Bilinear resize with align_corners = True of [planes, h, w] to [planes, ho, wo]
// (F.interpolate(mode='bilinear', align_corners=True)): src = dst * (in - 1) / (out - 1)
// (0 when out = 1), taps y0 = floor(src), y1 = min(y0 + 1, in - 1).
// @variant f16: STORAGE_F16
#include "common.glsl"
// One invocation per output pixel, in workgroups of 64 x 4 on a [wo / 64, ho / 4, planes]
// grid: no integer division per pixel (lavapipe scalarises a vector division).
layout(local_size_x = 64, local_size_y = 4) in;
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) writeonly buffer Y { STORE_T v[]; } y;
layout(push_constant) uniform Push { uint h; uint w; uint ho; uint wo; float sy; float sx; } p;
void main() {
    uint ox = gl_GlobalInvocationID.x, oy = gl_GlobalInvocationID.y, pl = gl_WorkGroupID.z;
    if (ox >= p.wo || oy >= p.ho) return;
    float fy = float(oy) * p.sy, fx = float(ox) * p.sx;
    uint y0 = min(uint(fy), p.h - 1u), x0 = min(uint(fx), p.w - 1u);
    uint y1 = min(y0 + 1u, p.h - 1u), x1 = min(x0 + 1u, p.w - 1u);
    float ly = fy - float(y0), lx = fx - float(x0);
    uint b = pl * p.h * p.w;
    float v00 = float(x.v[b + y0 * p.w + x0]), v01 = float(x.v[b + y0 * p.w + x1]);
    float v10 = float(x.v[b + y1 * p.w + x0]), v11 = float(x.v[b + y1 * p.w + x1]);
    float v = (1.0 - ly) * ((1.0 - lx) * v00 + lx * v01) + ly * ((1.0 - lx) * v10 + lx * v11);
    y.v[(pl * p.ho + oy) * p.wo + ox] = TO_STORE(v);
}
