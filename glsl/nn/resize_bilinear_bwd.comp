#version 450
// Gradient of resize_bilinear.comp with respect to its input, one axis per dispatch (the
// interpolation is separable: dx = Wyᵀ · dy · Wx per plane). Element (outer, i, inner) of
// the result sums w(o, i) · src[outer, o, inner] over the outputs o of this axis whose taps
// include input index i: the x pass turns dy [planes, ho, wo] into [planes, ho, w], the y
// pass that into dx [planes, h, w]. A deterministic gather: the candidate range per index
// is derived from the scale and widened by one, each candidate's weight recomputed exactly
// as the forward does, so nothing is missed or double counted. No atomics,
// bit-reproducible.
// @variant f16: STORAGE_F16
#include "common.glsl"
// One invocation per element, in workgroups of 64 x 4 on a [fast / 64, rows / 4, planes]
// grid: no integer division per element (lavapipe scalarises a vector division), and
// workgroups large enough that lavapipe's cost per workgroup stays small.
layout(local_size_x = 64, local_size_y = 4) in;
layout(binding = 0) readonly buffer Src { STORE_T v[]; } src;
layout(binding = 1) writeonly buffer Dst { STORE_T v[]; } dst;
// The result is [planes, rows, fast]; `axis` 0 sums along fast (the x pass: i = the fast
// index), 1 along rows (the y pass: i = the row). `len` is the forward's input length
// along the axis, `olen` its output length, `s` its scale.
layout(push_constant) uniform Push { uint fast; uint rows; uint axis; uint len; uint olen; float s; } p;

// Weight of input index i in output o (forward's arithmetic).
float tap_w(uint o, uint i) {
    float f = float(o) * p.s;
    uint a = min(uint(f), p.len - 1u);
    uint b = min(a + 1u, p.len - 1u);
    float l = f - float(a);
    return (a == i ? 1.0 - l : 0.0) + (b == i ? l : 0.0);
}
void main() {
    uint f = gl_GlobalInvocationID.x, row = gl_GlobalInvocationID.y, pl = gl_WorkGroupID.z;
    if (f >= p.fast || row >= p.rows) return;
    bool ax = p.axis != 0u;
    uint i = ax ? row : f;
    // Outputs whose taps may include i: o * s in [i - 1, i + 1], widened by one. Scale 0
    // (an input or output of size 1): every output reads input 0.
    uint lo = 0u, hi = p.olen - 1u;
    if (p.s > 0.0) {
        lo = uint(max(floor((float(i) - 1.0) / p.s) - 1.0, 0.0));
        hi = uint(min(ceil((float(i) + 1.0) / p.s) + 1.0, float(p.olen - 1u)));
    }
    // Candidate o's source element: x pass src[plane, row, o], y pass src[plane, o, f].
    uint base = ax ? pl * p.olen * p.fast + f : (pl * p.rows + row) * p.olen;
    uint step = ax ? p.fast : 1u;
    float acc = 0.0;
    for (uint o = lo; o <= hi; ++o) {
        float wt = tap_w(o, i);
        // Only candidates of nonzero weight load (on lavapipe a load is per lane, and
        // lanes outside the branch skip theirs).
        if (wt != 0.0) acc += wt * float(src.v[base + o * step]);
    }
    dst.v[(pl * p.rows + row) * p.fast + f] = TO_STORE(acc);
}
