#version 450
// Precision boundary: out[i] = alpha * a[i] converted between f32 and f16 storage, the
// multiply done in f32 (it carries the f16 path's loss scale, docs/precision.md).
// Base variant: f32 in, f16 out (a value beyond ±65504 becomes ±inf, as IEEE rounding
// says; the callers keep such values in f32). Variant to_f32: f16 in, f32 out.
// @variant to_f32: CAST_TO_F32
#extension GL_EXT_shader_16bit_storage : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
#include "common.glsl"
#ifdef CAST_TO_F32
#define IN_T float16_t
#define OUT_T float
#else
#define IN_T float
#define OUT_T float16_t
#endif
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer A { IN_T v[]; } a;
layout(binding = 1) writeonly buffer Out { OUT_T v[]; } out_;
layout(push_constant) uniform Push { uint n; float alpha; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    out_.v[i] = OUT_T(p.alpha * float(a.v[i]));
}
