#version 450
// out[s, :] = table[views[s] − first, :] for the slots whose camera lies in this table
// chunk (first ≤ views[s] < first + rows); other slots are left alone (another chunk's
// dispatch writes them). Row length `len` floats. x: row elements, z: slot.
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer Table { float v[]; } table;
layout(binding = 1) readonly buffer Views { uint v[]; } views;
layout(binding = 2) buffer Out { float v[]; } out_;
layout(push_constant) uniform Push { uint len; uint first; uint rows; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    uint s = gl_WorkGroupID.z;
    uint cam = views.v[s];
    if (i >= p.len || cam < p.first || cam >= p.first + p.rows) return;
    out_.v[s * p.len + i] = table.v[(cam - p.first) * p.len + i];
}
