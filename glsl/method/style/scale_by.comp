#version 450
// x[i] *= factor[0]: a scale decided on the device (the brightness guard's factor).
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) buffer X { float v[]; } x;
layout(binding = 1) readonly buffer Factor { float v[]; } factor;
layout(push_constant) uniform Push { uint n; uint index; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    float f = factor.v[p.index];
    if (f != 1.0) x.v[i] *= f;
}
