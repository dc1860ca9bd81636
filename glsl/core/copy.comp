#version 450
// Strided 4-D copy: out[i0,i1,i2,i3] = in[i0,i1,i2,i3] with separate element strides,
// for explicit layout conversions (NCHW <-> tokens-major) and slicing.
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer In { STORE_T v[]; } in_;
layout(binding = 1) writeonly buffer Out { STORE_T v[]; } out_;
layout(push_constant) uniform Push {
    uvec4 shape;
    uvec4 src_stride;
    uvec4 dst_stride;
    uint src_offset;
    uint dst_offset;
    uint n;
    uint pad_;
    // Division by shape.w, .z, .y (components x, y, z) as a multiply and shifts
    // (div_magic in common.glsl): three per element here.
    uvec4 magic;
    uvec4 shifts;  // per divisor: first shift | second shift << 8
} p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    uint r = i;
    uint q = div_magic(r, p.magic.x, p.shifts.x);
    uint i3 = r - q * p.shape.w; r = q;
    q = div_magic(r, p.magic.y, p.shifts.y);
    uint i2 = r - q * p.shape.z; r = q;
    q = div_magic(r, p.magic.z, p.shifts.z);
    uint i1 = r - q * p.shape.y;
    uint i0 = q;
    uvec4 idx = uvec4(i0, i1, i2, i3);
    uint s = p.src_offset + idx.x * p.src_stride.x + idx.y * p.src_stride.y + idx.z * p.src_stride.z + idx.w * p.src_stride.w;
    uint d = p.dst_offset + idx.x * p.dst_stride.x + idx.y * p.dst_stride.y + idx.z * p.dst_stride.z + idx.w * p.dst_stride.w;
    out_.v[d] = in_.v[s];
}
