#version 450
// First pass of a reduce-then-scan prefix sum over u32: partial[b] = sum of block b
// (256 elements per workgroup). The partials are scanned next (recursively), then
// scan_block.comp scans each block again starting from its partial offset. No
// workgroup ever waits on another (lavapipe has no forward-progress guarantee).
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer X { uint v[]; } x;
layout(binding = 1) writeonly buffer Partial { uint v[]; } partial;
layout(push_constant) uniform Push { uint n; } p;
shared uint sg[256];

void main() {
    uint b = linear_group();
    if (b * 256u >= p.n) return;  // the whole workgroup leaves together
    uint i = b * 256u + gl_LocalInvocationID.x;
    uint s = subgroupAdd(i < p.n ? x.v[i] : 0u);
    if (subgroupElect()) sg[gl_SubgroupID] = s;
    barrier();
    if (gl_LocalInvocationID.x == 0u) {
        uint t = 0u;
        for (uint k = 0u; k < gl_NumSubgroups; ++k) t += sg[k];
        partial.v[b] = t;
    }
}
