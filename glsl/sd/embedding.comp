#version 450
// Token + position embedding: out[t, c] = table[ids[t], c] + pos[t, c] (CLIP's input).
// @variant f16: STORAGE_F16
#include "common.glsl"
layout(local_size_x = 64) in;
layout(binding = 0) readonly buffer Ids { uint v[]; } ids;
layout(binding = 1) readonly buffer Table { STORE_T v[]; } table;
layout(binding = 2) readonly buffer Pos { STORE_T v[]; } pos;
layout(binding = 3) writeonly buffer Out { STORE_T v[]; } out_;
layout(push_constant) uniform Push { uint tokens; uint channels; uint vocab; } p;
void main() {
    uint i = linear_group() * 64u + gl_LocalInvocationID.x;
    if (i >= p.tokens * p.channels) return;
    uint t = i / p.channels;
    uint c = i % p.channels;
    uint id = min(ids.v[t], p.vocab - 1u);  // ids are checked on the host; never read out of range
    out_.v[i] = TO_STORE(float(table.v[id * p.channels + c]) + float(pos.v[i]));
}
