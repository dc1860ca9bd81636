#version 450
// Bicubic resize, align_corners = True, matching F.interpolate(mode='bicubic',
// align_corners=True): cubic convolution with A = -0.75, src = dst * (in-1)/(out-1),
// taps floor(src)-1 .. floor(src)+2 clamped to the border; the result is not clamped.
// Forward only (the style image is not differentiated).
// @variant f16: STORAGE_F16
#include "common.glsl"
// One invocation per output pixel, in workgroups of 64 x 4 on a [wo / 64, ho / 4, planes]
// grid (as resize_bilinear.comp).
layout(local_size_x = 64, local_size_y = 4) in;
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) writeonly buffer Y { STORE_T v[]; } y;
layout(push_constant) uniform Push { uint h; uint w; uint ho; uint wo; float sy; float sx; } p;
const float A = -0.75;
float cc1(float t) { return ((A + 2.0) * t - (A + 3.0)) * t * t + 1.0; }          // |t| <= 1
float cc2(float t) { return ((A * t - 5.0 * A) * t + 8.0 * A) * t - 4.0 * A; }   // 1 < |t| < 2
void coeffs(float t, out float c[4]) {
    c[0] = cc2(t + 1.0); c[1] = cc1(t); c[2] = cc1(1.0 - t); c[3] = cc2(2.0 - t);
}
void main() {
    uint ox = gl_GlobalInvocationID.x, oy = gl_GlobalInvocationID.y, pl = gl_WorkGroupID.z;
    if (ox >= p.wo || oy >= p.ho) return;
    float fy = float(oy) * p.sy, fx = float(ox) * p.sx;
    float iy = floor(fy), ix = floor(fx);
    float cy[4], cx[4];
    coeffs(fy - iy, cy);
    coeffs(fx - ix, cx);
    uint b = pl * p.h * p.w;
    float acc = 0.0;
    for (int a = 0; a < 4; ++a) {
        uint yy = uint(clamp(int(iy) - 1 + a, 0, int(p.h) - 1));
        float row = 0.0;
        for (int c = 0; c < 4; ++c) {
            uint xx = uint(clamp(int(ix) - 1 + c, 0, int(p.w) - 1));
            row += cx[c] * float(x.v[b + yy * p.w + xx]);
        }
        acc += cy[a] * row;
    }
    y.v[(pl * p.ho + oy) * p.wo + ox] = TO_STORE(acc);
}
