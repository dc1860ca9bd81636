#version 450
// x[i] *= factor[index]: a scale decided on the device (the brightness guard's factor),
// usually 1, when nothing is written. A grid-stride loop over a capped grid (each
// invocation takes i, i + stride, ...): on lavapipe every workgroup costs about a
// microsecond even when it writes nothing, and a 4.8M-parameter SH tensor was 18,750 of
// them.
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) buffer X { float v[]; } x;
layout(binding = 1) readonly buffer Factor { float v[]; } factor;
layout(push_constant) uniform Push { uint n; uint index; uint stride; } p;
void main() {
    float f = factor.v[p.index];
    if (f == 1.0) return;
    for (uint i = gl_WorkGroupID.x * 256u + gl_LocalInvocationID.x; i < p.n; i += p.stride) x.v[i] *= f;
}
