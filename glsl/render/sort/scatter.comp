#version 450
// Radix sort, pass part 2 (scatter): each block re-reads its keys in order and writes
// each one to offsets[d * blocks + b] + (rank among the block's earlier keys with the
// same digit). The rank is stable: per chunk of 256 keys, a one-hot of the digit packed
// as 16 counters of 16 bits (two uvec4) is prefix-summed over the subgroup, then over
// the subgroups; a running count per digit carries across chunks. Counters never carry
// into each other because a chunk holds at most 256 keys.
#extension GL_KHR_shader_subgroup_arithmetic : require
#include "common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const uint CHUNKS = 8;
layout(binding = 0) readonly buffer KeysLoIn { uint v[]; } keys_lo_in;
layout(binding = 1) readonly buffer KeysHiIn { uint v[]; } keys_hi_in;
layout(binding = 2) readonly buffer ValsIn { uint v[]; } vals_in;
layout(binding = 3) readonly buffer Count { uint v[]; } count;
layout(binding = 4) readonly buffer Offsets { uint v[]; } offsets;
layout(binding = 5) writeonly buffer KeysLoOut { uint v[]; } keys_lo_out;
layout(binding = 6) writeonly buffer KeysHiOut { uint v[]; } keys_hi_out;
layout(binding = 7) writeonly buffer ValsOut { uint v[]; } vals_out;
layout(push_constant) uniform Push { uint capacity; uint blocks; uint word; uint shift; } p;
shared uvec4 sa[256];
shared uvec4 sb[256];
shared uint run[16];
shared uvec4 tot[2];

uint field(uvec4 a, uvec4 b, uint d) {
    uint w = d < 8u ? a[(d >> 1u) & 3u] : b[(d >> 1u) & 3u];
    return (w >> ((d & 1u) * 16u)) & 0xffffu;
}

void main() {
    uint b = linear_group();
    if (b >= p.blocks) return;
    uint lid = gl_LocalInvocationID.x;
    uint n = min(count.v[0], p.capacity);
    uint base = b * 256u * CHUNKS;
    if (base >= n) return;  // a block past the count has no keys (uniform)
    if (lid < 16u) run[lid] = offsets.v[lid * p.blocks + b];
    barrier();
    for (uint c = 0u; c < CHUNKS; ++c) {
        uint i = base + c * 256u + lid;
        if (base + c * 256u >= n) break;  // uniform over the workgroup
        bool valid = i < n;
        uint klo = 0u, khi = 0u, val = 0u, d = 0u;
        uvec4 oa = uvec4(0u), ob = uvec4(0u);
        if (valid) {
            klo = keys_lo_in.v[i];
            khi = keys_hi_in.v[i];
            val = vals_in.v[i];
            d = ((p.word == 0u ? klo : khi) >> p.shift) & 15u;
            uint inc = 1u << ((d & 1u) * 16u);
            if (d < 8u) oa[(d >> 1u) & 3u] = inc; else ob[(d >> 1u) & 3u] = inc;
        }
        uvec4 ea = subgroupExclusiveAdd(oa);
        uvec4 eb = subgroupExclusiveAdd(ob);
        if (gl_SubgroupInvocationID == gl_SubgroupSize - 1u) {
            sa[gl_SubgroupID] = ea + oa;
            sb[gl_SubgroupID] = eb + ob;
        }
        barrier();
        if (lid == 0u) {
            uvec4 ra = uvec4(0u), rb = uvec4(0u);
            for (uint s = 0u; s < gl_NumSubgroups; ++s) {
                uvec4 ta = sa[s], tb = sb[s];
                sa[s] = ra;
                sb[s] = rb;
                ra += ta;
                rb += tb;
            }
            tot[0] = ra;
            tot[1] = rb;
        }
        barrier();
        if (valid) {
            uint rank = field(ea + sa[gl_SubgroupID], eb + sb[gl_SubgroupID], d);
            uint dst = run[d] + rank;
            keys_lo_out.v[dst] = klo;
            keys_hi_out.v[dst] = khi;
            vals_out.v[dst] = val;
        }
        barrier();
        if (lid < 16u) run[lid] += field(tot[0], tot[1], lid);
        barrier();
    }
}
