#version 450
// Elementwise binary ops with a broadcastable second operand:
//   j = (i / b_div) % b_len
//   OP 0 (add / axpy): out[i] = alpha * a[i] + beta * b[j]
//   OP 1 (mul):        out[i] = alpha * a[i] * b[j]
// `out` may alias `b` only when b is not broadcast (axpy: y = alpha*x + y).
// BIN_PAIRS (`pairs`, f32, even n; CPU devices): a, b and out by device address as
// aligned 64-bit pairs, one pair per invocation: on lavapipe a load or store whose address
// differs across lanes costs about the same whatever it carries (see nn/conv2d.comp's
// CONV_PAIR3). Broadcasts of an even b_len whose pair of elements maps to a pair of b
// (b_div 1: a linear layer's bias) or to one element of b (b_div even: a per-channel value
// over even planes) take it too, with one modulo per pair.
// @variant f16: STORAGE_F16
// @variant pairs: BIN_PAIRS
#include "common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const uint OP = 0;
#ifdef BIN_PAIRS
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 8) buffer Pairs { uint64_t v[]; };
layout(push_constant) uniform Push {
    uint64_t addr_a; uint64_t addr_b; uint64_t addr_out;
    uint n; uint b_len; uint b_div; float alpha; float beta; uint pad_;
} p;
vec2 load2(uint64_t addr, uint i) { return uintBitsToFloat(unpackUint2x32(Pairs(addr).v[i])); }
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;   // pair index
    if (i >= p.n / 2u) return;
    vec2 x = load2(p.addr_a, i), y;
    if (p.b_len == 0u) {
        y = load2(p.addr_b, i);  // no broadcast (the op passes b_len 0)
    } else if (p.b_div == 1u) {
        // Elements 2i, 2i + 1 of the period b_len (even): pair (i mod b_len/2) of b.
        y = load2(p.addr_b, i % (p.b_len / 2u));
    } else {
        // b_div even: both elements share b[j]; read the pair that holds it.
        uint j = ((2u * i) / p.b_div) % p.b_len;
        vec2 t = load2(p.addr_b, j / 2u);
        y = vec2((j & 1u) != 0u ? t.y : t.x);
    }
    vec2 r = (OP == 0u) ? (p.alpha * x + p.beta * y) : (p.alpha * x * y);
    Pairs(p.addr_out).v[i] = packUint2x32(floatBitsToUint(r));
}
#else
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
#endif
