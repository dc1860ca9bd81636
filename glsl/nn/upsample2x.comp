#version 450
// Nearest-neighbour 2x upsampling of [planes, h, w] to [planes, 2h, 2w].
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
layout(binding = 1) writeonly buffer Y { STORE_T v[]; } y;
layout(push_constant) uniform Push { uint n; uint h; uint w; } p;   // n = planes * 4hw
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    uint w2 = 2u * p.w;
    uint ox = i % w2, r = i / w2;
    uint oy = r % (2u * p.h), pl = r / (2u * p.h);
    y.v[i] = x.v[(pl * p.h + oy / 2u) * p.w + ox / 2u];
}
