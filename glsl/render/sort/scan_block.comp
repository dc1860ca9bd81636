#version 450
// Prefix sum of u32 within blocks of 256, plus an optional per-block offset (the scanned
// partials of scan_reduce.comp): out[i] = offsets[b] + sum of x[b*256 .. i] (inclusive)
// or of x[b*256 .. i-1] (exclusive). Wrapping u32 arithmetic, like the CPU reference.
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer X { uint v[]; } x;
layout(binding = 1) readonly buffer Offsets { uint v[]; } offsets;
layout(binding = 2) writeonly buffer Out { uint v[]; } out_;
layout(push_constant) uniform Push { uint n; uint inclusive; uint has_offsets; } p;
shared uint sg[256];

void main() {
    uint b = linear_group();
    if (b * 256u >= p.n) return;
    uint i = b * 256u + gl_LocalInvocationID.x;
    uint val = i < p.n ? x.v[i] : 0u;
    uint incl = subgroupInclusiveAdd(val);
    if (gl_SubgroupInvocationID == gl_SubgroupSize - 1u) sg[gl_SubgroupID] = incl;
    barrier();
    if (gl_LocalInvocationID.x == 0u) {
        uint run = p.has_offsets != 0u ? offsets.v[b] : 0u;
        for (uint k = 0u; k < gl_NumSubgroups; ++k) {
            uint t = sg[k];
            sg[k] = run;
            run += t;
        }
    }
    barrier();
    incl += sg[gl_SubgroupID];
    if (i < p.n) out_.v[i] = p.inclusive != 0u ? incl : incl - val;
}
