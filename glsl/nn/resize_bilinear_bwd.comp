#version 450
// Gradient of resize_bilinear.comp with respect to its input, as a deterministic
// gather: input pixel (iy, ix) sums w_y(oy) w_x(ox) dy[oy, ox] over the outputs whose
// taps include it. The candidate output range per axis is derived from the scale and
// widened by one; each candidate's weight is recomputed exactly as the forward does, so
// nothing is missed or double counted. No atomics, bit-reproducible.
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer DY { STORE_T v[]; } dy;
layout(binding = 1) writeonly buffer DX { STORE_T v[]; } dx;
layout(push_constant) uniform Push { uint n; uint h; uint w; uint ho; uint wo; float sy; float sx; } p;

// Weight of input index i in output o along one axis (forward's arithmetic).
float tap_w(uint o, uint i, float s, uint len) {
    float f = float(o) * s;
    uint a = min(uint(f), len - 1u);
    uint b = min(a + 1u, len - 1u);
    float l = f - float(a);
    return (a == i ? 1.0 - l : 0.0) + (b == i ? l : 0.0);
}
void range_of(uint i, float s, uint olen, out uint lo, out uint hi) {
    // Scale 0 (an input or output of size 1): every output reads input 0.
    if (s <= 0.0) { lo = 0u; hi = olen - 1u; return; }
    float a = (float(i) - 1.0) / s, b = (float(i) + 1.0) / s;
    lo = uint(max(floor(a) - 1.0, 0.0));
    hi = uint(min(ceil(b) + 1.0, float(olen - 1u)));
}
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    uint ix = i % p.w, r = i / p.w;
    uint iy = r % p.h, pl = r / p.h;
    uint ylo, yhi, xlo, xhi;
    range_of(iy, p.sy, p.ho, ylo, yhi);
    range_of(ix, p.sx, p.wo, xlo, xhi);
    uint b = pl * p.ho * p.wo;
    float acc = 0.0;
    for (uint oy = ylo; oy <= yhi; ++oy) {
        float wy = tap_w(oy, iy, p.sy, p.h);
        if (wy == 0.0) continue;
        float row = 0.0;
        for (uint ox = xlo; ox <= xhi; ++ox) {
            float wx = tap_w(ox, ix, p.sx, p.w);
            if (wx != 0.0) row += wx * float(dy.v[b + oy * p.wo + ox]);
        }
        acc += wy * row;
    }
    dx.v[i] = TO_STORE(acc);
}
