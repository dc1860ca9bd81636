#version 450
// Radix sort scatter, serial-segment variant (chosen on CPU Vulkan devices such as
// lavapipe, where barriers and subgroup scans are expensive and sequential loops are
// cheap). Same contract as scatter.comp: a block is 256·CHUNKS keys; here each of 64
// threads owns a contiguous segment of 4·CHUNKS keys, counts its digits, the per-digit
// counts are scanned across the threads (stable: thread order is key order), and each
// thread writes its keys with running per-digit cursors. Two barriers per block.
#include "common.glsl"
layout(local_size_x = 64) in;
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
shared uint cnt[16 * 64];

uint digit(uint i) {
    return ((p.word == 0u ? keys_lo_in.v[i] : keys_hi_in.v[i]) >> p.shift) & 15u;
}

void main() {
    uint b = linear_group();
    if (b >= p.blocks) return;
    uint lid = gl_LocalInvocationID.x;
    uint n = min(count.v[0], p.capacity);
    if (b * 256u * CHUNKS >= n) return;  // a block past the count has no keys (uniform)
    uint per = 4u * CHUNKS;
    uint seg = b * 256u * CHUNKS + lid * per;
    uint end = min(seg + per, n);
    // c[] is indexed by digit, so it lives in memory anyway: the loops over the 16 digits
    // stay rolled (unrolled, their shared-memory accesses were 16 scalar accesses per lane
    // each on lavapipe, most of the kernel's JIT time at first use).
    uint c[16];
    [[dont_unroll]] for (uint d = 0u; d < 16u; ++d) c[d] = 0u;
    for (uint i = seg; i < end; ++i) c[digit(i)]++;
    [[dont_unroll]] for (uint d = 0u; d < 16u; ++d) cnt[d * 64u + lid] = c[d];
    barrier();
    if (lid < 16u) {
        uint run = offsets.v[lid * p.blocks + b];
        for (uint t = 0u; t < 64u; ++t) {
            uint x = cnt[lid * 64u + t];
            cnt[lid * 64u + t] = run;
            run += x;
        }
    }
    barrier();
    [[dont_unroll]] for (uint d = 0u; d < 16u; ++d) c[d] = cnt[d * 64u + lid];
    for (uint i = seg; i < end; ++i) {
        uint klo = keys_lo_in.v[i], khi = keys_hi_in.v[i];
        uint d = ((p.word == 0u ? klo : khi) >> p.shift) & 15u;
        uint dst = c[d]++;
        keys_lo_out.v[dst] = klo;
        keys_hi_out.v[dst] = khi;
        vals_out.v[dst] = vals_in.v[i];
    }
}
