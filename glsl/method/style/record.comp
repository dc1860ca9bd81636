#version 450
// Per-iteration history: hist[t·stride + col + i] = src[i] for i < k, t the iteration
// index on the device (the Adam step count before this iteration's step). The host
// reads finished rows while later iterations run: nothing is re-recorded.
#include "common.glsl"
layout(local_size_x = 64) in;
layout(binding = 0) readonly buffer Src { float v[]; } src;
layout(binding = 1) readonly buffer Step { uint v[]; } step_;
layout(binding = 2) buffer Hist { float v[]; } hist;
layout(push_constant) uniform Push { uint k; uint col; uint stride; uint rows; uint step_offset; } p;
void main() {
    uint i = gl_GlobalInvocationID.x;
    // step_offset: 1 when this node runs after the step count was incremented.
    uint t = step_.v[0] - p.step_offset;
    if (i >= p.k || t >= p.rows) return;
    hist.v[t * p.stride + p.col + i] = src.v[i];
}
