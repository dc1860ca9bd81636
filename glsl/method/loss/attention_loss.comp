#version 450
// Attention-Aware Loss, forward, one invocation per (view, head, token) row:
//   part[row] = ( m·Σ_d (n(a) − n(s))², m·Σ_d (n(a) − n(c))² )
// with a = A_N (taps of the rendered branch), s = style target, c = content target,
// m = M_G of the row's (view, token). The sums over rows and the division by
// Σ mask (over views, heads, tokens and head_dim) follow in attention_loss_finish.
#include "common.glsl"
#include "loss_norm.glsl"
layout(local_size_x = 64) in;
layout(binding = 0) readonly buffer A { float v[]; } a;
layout(binding = 1) readonly buffer S { float v[]; } s;
layout(binding = 2) readonly buffer C { float v[]; } c;
layout(binding = 3) readonly buffer Mask { float v[]; } mask;   // [views, tokens]
layout(binding = 4) writeonly buffer Part { float v[]; } part;  // [rows, 2]
layout(push_constant) uniform Push { uint rows; uint heads; uint tokens; uint d; } p;

// Returns (mean, 1/max(norm, eps)) of one row.
vec2 stats(uint base, uint which) {
    float sum = 0.0;
    for (uint k = 0u; k < p.d; ++k) sum += (which == 0u) ? a.v[base + k] : (which == 1u ? s.v[base + k] : c.v[base + k]);
    float mean = sum / float(p.d);
    float ss = 0.0;
    for (uint k = 0u; k < p.d; ++k) {
        float x = ((which == 0u) ? a.v[base + k] : (which == 1u ? s.v[base + k] : c.v[base + k])) - mean;
        ss += x * x;
    }
    return vec2(mean, 1.0 / max(sqrt(ss), LOSS_NORM_EPS));
}

void main() {
    uint row = linear_group() * 64u + gl_LocalInvocationID.x;
    if (row >= p.rows) return;
    uint t = row % p.tokens;
    uint v = row / (p.tokens * p.heads);
    float m = mask.v[v * p.tokens + t];
    uint base = row * p.d;
    vec2 sa = stats(base, 0u), ss = stats(base, 1u), sc = stats(base, 2u);
    float es = 0.0, ec = 0.0;
    for (uint k = 0u; k < p.d; ++k) {
        float na = (a.v[base + k] - sa.x) * sa.y;
        float ds = na - (s.v[base + k] - ss.x) * ss.y;
        float dc = na - (c.v[base + k] - sc.x) * sc.y;
        es += ds * ds;
        ec += dc * dc;
    }
    part.v[2u * row] = m * es;
    part.v[2u * row + 1u] = m * ec;
}
