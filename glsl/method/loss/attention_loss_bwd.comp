#version 450
// Attention-Aware Loss, backward to the taps A_N (targets are detached):
//   g    = (2m/den)·[(n(a) − n(s)) + λ (n(a) − n(c))]      (dL/dn(a))
//   with centred x = a − mean a, r = ‖x‖, n = x / max(r, eps):
//   r > eps:  dx = (g − n (n·g)) / r      r ≤ eps: dx = g / eps
//   da = dx − mean(dx)
#include "common.glsl"
#include "loss_norm.glsl"
layout(local_size_x = 64) in;
layout(binding = 0) readonly buffer A { float v[]; } a;
layout(binding = 1) readonly buffer S { float v[]; } s;
layout(binding = 2) readonly buffer C { float v[]; } c;
layout(binding = 3) readonly buffer Mask { float v[]; } mask;
layout(binding = 4) readonly buffer Den { float v[]; } den;
layout(binding = 5) writeonly buffer DA { float v[]; } da;
layout(push_constant) uniform Push { uint rows; uint heads; uint tokens; uint d; float content_weight; float upstream; float style_weight; } p;

void main() {
    uint row = linear_group() * 64u + gl_LocalInvocationID.x;
    if (row >= p.rows) return;
    uint t = row % p.tokens;
    uint v = row / (p.tokens * p.heads);
    float m = mask.v[v * p.tokens + t];
    uint base = row * p.d;
    float fd = float(p.d);
    float ma = 0.0, ms = 0.0, mc = 0.0;
    for (uint k = 0u; k < p.d; ++k) { ma += a.v[base + k]; ms += s.v[base + k]; mc += c.v[base + k]; }
    ma /= fd; ms /= fd; mc /= fd;
    float ra = 0.0, rs = 0.0, rc = 0.0;
    for (uint k = 0u; k < p.d; ++k) {
        float xa = a.v[base + k] - ma, xs = s.v[base + k] - ms, xc = c.v[base + k] - mc;
        ra += xa * xa; rs += xs * xs; rc += xc * xc;
    }
    ra = sqrt(ra);
    float ia = 1.0 / max(ra, LOSS_NORM_EPS), is_ = 1.0 / max(sqrt(rs), LOSS_NORM_EPS), ic = 1.0 / max(sqrt(rc), LOSS_NORM_EPS);
    float scale = p.upstream * 2.0 * m / den.v[0];
    // n·g over the row.
    float ng = 0.0;
    for (uint k = 0u; k < p.d; ++k) {
        float na = (a.v[base + k] - ma) * ia;
        float g = scale * (p.style_weight * (na - (s.v[base + k] - ms) * is_) + p.content_weight * (na - (c.v[base + k] - mc) * ic));
        ng += na * g;
    }
    bool clamped = ra <= LOSS_NORM_EPS;
    float mean_dx = 0.0;
    for (uint pass = 0u; pass < 2u; ++pass) {
        for (uint k = 0u; k < p.d; ++k) {
            float na = (a.v[base + k] - ma) * ia;
            float g = scale * (p.style_weight * (na - (s.v[base + k] - ms) * is_) + p.content_weight * (na - (c.v[base + k] - mc) * ic));
            float dx = clamped ? g * ia : (g - na * ng) * ia;
            if (pass == 0u) mean_dx += dx;
            else da.v[base + k] = dx - mean_dx;
        }
        if (pass == 0u) mean_dx /= fd;
    }
}
