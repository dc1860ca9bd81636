#version 450
// Splatting, the depth order (before step 2): the renderer sorts the Gaussians of a view
// by depth once and emits their tile keys in that order, so that the keys need sorting
// by tile only (2 radix passes of 4 bits for up to 256 tiles, against 10 for tile and
// depth bits together; the sort being stable, each tile's keys stay in depth order, ties
// by Gaussian index, as in a sort by (tile, depth)).
//   default: sort keys of the n Gaussians: lo = depth bits (positive floats order like
//            their bits; Gaussians that touch no tile last), hi = 0, vals = index;
//   gather:  tiles touched in the sorted order, sorted[i] = tiles[order[i]], for the scan
//            that gives each Gaussian its first key slot.
// @variant gather: DO_GATHER
#include "common.glsl"
layout(local_size_x = 256) in;
#ifdef DO_GATHER
layout(binding = 0) readonly buffer Order { uint v[]; } order;
layout(binding = 1) readonly buffer Tiles { uint v[]; } tiles;
layout(binding = 2) writeonly buffer Sorted { uint v[]; } sorted;
#else
layout(binding = 0) readonly buffer Depth { float v[]; } depth;
layout(binding = 1) readonly buffer Radii { uint v[]; } radii;
layout(binding = 2) writeonly buffer KeysLo { uint v[]; } keys_lo;
layout(binding = 3) writeonly buffer KeysHi { uint v[]; } keys_hi;
layout(binding = 4) writeonly buffer Vals { uint v[]; } vals;
#endif
layout(push_constant) uniform Push { uint n; } p;
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
#ifdef DO_GATHER
    sorted.v[i] = tiles.v[order.v[i]];
#else
    keys_lo.v[i] = radii.v[i] == 0u ? 0xFFFFFFFFu : floatBitsToUint(depth.v[i]);
    keys_hi.v[i] = 0u;
    vals.v[i] = i;
#endif
}
