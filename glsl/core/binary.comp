#version 450
// Elementwise binary ops with a broadcastable second operand:
//   j = (i / b_div) % b_len
//   OP 0 (add / axpy): out[i] = alpha * a[i] + beta * b[j]
//   OP 1 (mul):        out[i] = alpha * a[i] * b[j]
// `out` may alias `b` only when b is not broadcast (axpy: y = alpha*x + y).
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const uint OP = 0;
layout(binding = 0) readonly buffer A { STORE_T v[]; } a;
layout(binding = 1) readonly buffer B { STORE_T v[]; } b;
layout(binding = 2) buffer Out { STORE_T v[]; } out_;
layout(push_constant) uniform Push { uint n; uint b_len; uint b_div; float alpha; float beta; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    uint j = (i / p.b_div) % p.b_len;
    float x = float(a.v[i]);
    float y = float(b.v[j]);
    float r = (OP == 0u) ? (p.alpha * x + p.beta * y) : (p.alpha * x * y);
    out_.v[i] = TO_STORE(r);
}
