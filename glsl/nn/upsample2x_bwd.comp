#version 450
// Gradient of nearest 2x upsampling: dx[y, x] = sum of the 2x2 block of dy it was copied to.
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer DY { STORE_T v[]; } dy;
layout(binding = 1) writeonly buffer DX { STORE_T v[]; } dx;
layout(push_constant) uniform Push { uint n; uint h; uint w; } p;   // n = planes * hw
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    uint ix = i % p.w, r = i / p.w;
    uint iy = r % p.h, pl = r / p.h;
    uint w2 = 2u * p.w;
    uint o = (pl * 2u * p.h + 2u * iy) * w2 + 2u * ix;
    float s = float(dy.v[o]) + float(dy.v[o + 1u]) + float(dy.v[o + w2]) + float(dy.v[o + w2 + 1u]);
    dx.v[i] = TO_STORE(s);
}
