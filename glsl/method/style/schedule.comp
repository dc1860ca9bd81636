#version 450
// The view schedule of a run (docs/method.md §5): views[s] = schedule[t·slots + s] with t the
// iteration index read from the device (the Adam step count), clamped to the last row.
// The host writes the whole schedule once; a replayed graph picks its own row.
#include "common.glsl"
layout(local_size_x = 64) in;
layout(binding = 0) readonly buffer Schedule { uint v[]; } schedule; // [rows, slots]
layout(binding = 1) readonly buffer Step { uint v[]; } step_;         // [1]
layout(binding = 2) writeonly buffer Views { uint v[]; } views;      // [slots]
layout(push_constant) uniform Push { uint slots; uint rows; } p;
void main() {
    uint s = gl_GlobalInvocationID.x;
    if (s >= p.slots) return;
    uint t = min(step_.v[0], p.rows - 1u);
    views.v[s] = schedule.v[t * p.slots + s];
}
