#version 450
// Gradient of grid_sample with respect to its input (the grid is not differentiated:
// it comes from frozen geometry). Each output element scatters w_tap * dout into its 4
// taps with atomic adds; dx (f32) must be zeroed (or hold a gradient to add to).
// Portable path: a compare-and-swap loop on the float's bits (32-bit integer atomics
// exist everywhere); variant atomic_float: native float atomic add where the device has it.
// Summation order varies between runs, so results are equal only to rounding.
// @variant atomic_float: ATOMIC_FLOAT
#include "common.glsl"
#ifdef ATOMIC_FLOAT
#extension GL_EXT_shader_atomic_float : require
#endif
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer DOut { float v[]; } dout;
layout(binding = 1) readonly buffer Grid { float v[]; } grid;
#ifdef ATOMIC_FLOAT
layout(binding = 2) buffer DIn { float v[]; } din;
void add_at(uint i, float v) { atomicAdd(din.v[i], v); }
#else
layout(binding = 2) buffer DIn { uint v[]; } din;
void add_at(uint i, float v) {
    uint old = din.v[i];
    for (;;) {
        uint seen = atomicCompSwap(din.v[i], old, floatBitsToUint(uintBitsToFloat(old) + v));
        if (seen == old) break;
        old = seen;
    }
}
#endif
layout(push_constant) uniform Push { uint n; uint c; uint h; uint w; uint npix; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n * p.c * p.npix) return;
    uint q = i % p.npix, r = i / p.npix;
    uint c = r % p.c, b = r / p.c;
    uint gi = 2u * (b * p.npix + q);
    float ix = (grid.v[gi] + 1.0) * 0.5 * float(p.w - 1u);
    float iy = (grid.v[gi + 1u] + 1.0) * 0.5 * float(p.h - 1u);
    float fx = floor(ix), fy = floor(iy);
    int x0 = int(fx), y0 = int(fy);
    float lx = ix - fx, ly = iy - fy;
    uint plane = (b * p.c + c) * p.h * p.w;
    float g = dout.v[i];
    if (g == 0.0) return;
    for (int dy = 0; dy < 2; ++dy) {
        for (int dx = 0; dx < 2; ++dx) {
            int xx = x0 + dx, yy = y0 + dy;
            if (xx < 0 || yy < 0 || xx >= int(p.w) || yy >= int(p.h)) continue;
            float wt = (dx == 1 ? lx : 1.0 - lx) * (dy == 1 ? ly : 1.0 - ly);
            if (wt != 0.0) add_at(plane + uint(yy) * p.w + uint(xx), wt * g);
        }
    }
}
