#version 450
// Token + position embedding: out[t, c] = table[ids[t], c] + pos[t, c] (CLIP's input).
// The table is bound as two row ranges (rows < split, rows ≥ split): SD1.5's f32 table
// (49408 × 768) is larger than one storage-buffer range on some devices, and which rows
// are read is only known on the device.
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 64) in;
layout(binding = 0) readonly buffer Ids { uint v[]; } ids;
layout(binding = 1) readonly buffer TableLo { STORE_T v[]; } table_lo;
layout(binding = 4) readonly buffer TableHi { STORE_T v[]; } table_hi;
layout(binding = 2) readonly buffer Pos { STORE_T v[]; } pos;
layout(binding = 3) writeonly buffer Out { STORE_T v[]; } out_;
layout(push_constant) uniform Push { uint tokens; uint channels; uint vocab; uint split; } p;
void main() {
    uint i = linear_group() * 64u + gl_LocalInvocationID.x;
    if (i >= p.tokens * p.channels) return;
    uint t = i / p.channels;
    uint c = i % p.channels;
    uint id = min(ids.v[t], p.vocab - 1u);  // ids are checked on the host; never read out of range
    float e = (id < p.split) ? float(table_lo.v[id * p.channels + c]) : float(table_hi.v[(id - p.split) * p.channels + c]);
    out_.v[i] = TO_STORE(e + float(pos.v[i]));
}
