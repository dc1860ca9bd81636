#version 450
// Bilinear grid sampling, align_corners = True, zero padding (F.grid_sample semantics):
//   out[n, c, p] = sum over the 4 taps of w_tap * in[n, c, tap]   (taps outside read 0)
//   with ix = (gx + 1) / 2 * (W - 1), iy = (gy + 1) / 2 * (H - 1); grid: [n, ho*wo, 2] = (x, y).
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer In { STORE_T v[]; } in_;
layout(binding = 1) readonly buffer Grid { float v[]; } grid;
layout(binding = 2) writeonly buffer Out { STORE_T v[]; } out_;
layout(push_constant) uniform Push { uint n; uint c; uint h; uint w; uint npix; } p;  // n: images in the chunk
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
    float acc = 0.0;
    for (int dy = 0; dy < 2; ++dy) {
        for (int dx = 0; dx < 2; ++dx) {
            int xx = x0 + dx, yy = y0 + dy;
            if (xx < 0 || yy < 0 || xx >= int(p.w) || yy >= int(p.h)) continue;
            float wt = (dx == 1 ? lx : 1.0 - lx) * (dy == 1 ? ly : 1.0 - ly);
            acc += wt * float(in_.v[plane + uint(yy) * p.w + uint(xx)]);
        }
    }
    out_.v[i] = TO_STORE(acc);
}
