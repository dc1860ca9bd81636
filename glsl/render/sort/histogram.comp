#version 450
// Radix sort, pass part 1 (reduce): per block of 256*CHUNKS keys, the histogram of one
// 4-bit digit, stored digit-major (hist[d * blocks + b]) so that one exclusive scan of
// the whole array gives every (digit, block) its output offset. Keys are 64-bit, split
// into lo/hi u32 arrays; `word` picks the half, `shift` the digit inside it. The key
// count is read from the device (count[0], clamped to the capacity), so a recorded
// graph sorts however many keys an earlier node produced.
#include "common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const uint CHUNKS = 8;
layout(binding = 0) readonly buffer KeysLo { uint v[]; } keys_lo;
layout(binding = 1) readonly buffer KeysHi { uint v[]; } keys_hi;
layout(binding = 2) readonly buffer Count { uint v[]; } count;
layout(binding = 3) writeonly buffer Hist { uint v[]; } hist;
layout(push_constant) uniform Push { uint capacity; uint blocks; uint word; uint shift; } p;
shared uint h[16];

void main() {
    uint b = linear_group();
    if (b >= p.blocks) return;
    uint lid = gl_LocalInvocationID.x;
    uint n = min(count.v[0], p.capacity);
    uint base = b * 256u * CHUNKS;
    // A block past the count (the capacity is sized for the worst case, the count is
    // usually far below it) only writes its zeros: no barrier, no loop.
    if (base >= n) {  // uniform over the workgroup
        if (lid < 16u) hist.v[lid * p.blocks + b] = 0u;
        return;
    }
    if (lid < 16u) h[lid] = 0u;
    barrier();
    // (Counting in a per-thread array first was slower on lavapipe: dynamically indexed
    // per-lane arrays go through memory.) Kept rolled: on lavapipe each trip's key load
    // and shared atomic are a scalar access per lane, and CHUNKS unrolled copies of them
    // were most of this kernel's JIT time at first use.
    [[dont_unroll]] for (uint c = 0u; c < CHUNKS; ++c) {
        uint i = base + c * 256u + lid;
        if (i < n) {
            uint k = p.word == 0u ? keys_lo.v[i] : keys_hi.v[i];
            atomicAdd(h[(k >> p.shift) & 15u], 1u);
        }
    }
    barrier();
    if (lid < 16u) hist.v[lid * p.blocks + b] = h[lid];
}
