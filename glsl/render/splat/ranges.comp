#version 450
// Splatting, step 5: per tile, the [start, end) of its keys in the sorted list (tiles
// without keys keep the zero range the graph filled in before).
//
// A grid-stride loop over the keys the view has (`count`, on the device): the grid is
// sized for the device (`Splat`'s ranges_groups), not for the key capacity (2^20 at the
// least), whose workgroups past the count each still cost a dispatch of their subgroups
// on lavapipe (4096 of them were 1.4 ms a view for a few ten thousand keys).
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer KeysHi { uint v[]; } keys_hi;
layout(binding = 1) readonly buffer Count { uint v[]; } count;
layout(binding = 2) buffer Ranges { uvec2 v[]; } ranges;
layout(push_constant) uniform Push { uint capacity; uint tiles; uint slot; uint stride; } p;

void main() {
    uint n = min(count.v[0], p.capacity);
    uint base = p.slot * p.tiles;
    for (uint i = linear_group() * 256u + gl_LocalInvocationID.x; i < n; i += p.stride) {
        uint tile = keys_hi.v[i];
        if (i == 0u) ranges.v[base + tile].x = 0u;
        else {
            uint prev = keys_hi.v[i - 1u];
            if (prev != tile) {
                ranges.v[base + prev].y = i;
                ranges.v[base + tile].x = i;
            }
        }
        if (i == n - 1u) ranges.v[base + tile].y = n;
    }
}
