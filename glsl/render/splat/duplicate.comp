#version 450
// Splatting, step 3: one key per (Gaussian, touched tile), written at the Gaussian's
// exclusive prefix offset: key = tile id << 32 | depth bits (positive floats order like
// their bits), value = Gaussian index. Thread i emits the keys of Gaussian order[i], the
// view's depth order (depth_order.comp; `offsets` is the scan in that order), so the keys
// come out depth-sorted and need sorting by tile only. Keys past the fixed capacity are not written;
// the last thread records the count to sort (clamped) and, in `needed`, the full count,
// which the host compares with the capacity to report an overflow.
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer Xy { vec2 v[]; } xy;
layout(binding = 1) readonly buffer Radii { uint v[]; } radii;
layout(binding = 2) readonly buffer Depth { float v[]; } depth;
layout(binding = 3) readonly buffer Offsets { uint v[]; } offsets;  // inclusive scan
layout(binding = 4) writeonly buffer KeysLo { uint v[]; } keys_lo;
layout(binding = 5) writeonly buffer KeysHi { uint v[]; } keys_hi;
layout(binding = 6) writeonly buffer Vals { uint v[]; } vals;
layout(binding = 7) writeonly buffer Count { uint v[]; } count;
layout(binding = 8) writeonly buffer Needed { uint v[]; } needed;
layout(binding = 9) readonly buffer Order { uint v[]; } order;
layout(push_constant) uniform Push { uint n; uint capacity; uint tiles_x; uint tiles_y; uint slot; } p;
const float TILEF = 16.0;

void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    uint total = offsets.v[p.n - 1u];
    if (i == p.n - 1u) {
        count.v[0] = min(total, p.capacity);
        needed.v[p.slot] = total;
    }
    uint o = order.v[i];  // per-view state is bound per slot
    uint rad = radii.v[o];
    if (rad == 0u) return;
    float radius = float(rad);
    vec2 pix = xy.v[o];
    int x0 = min(int(p.tiles_x), max(0, int((pix.x - radius) / TILEF)));
    int y0 = min(int(p.tiles_y), max(0, int((pix.y - radius) / TILEF)));
    int x1 = min(int(p.tiles_x), max(0, int((pix.x + radius + TILEF - 1.0) / TILEF)));
    int y1 = min(int(p.tiles_y), max(0, int((pix.y + radius + TILEF - 1.0) / TILEF)));
    uint dst = i == 0u ? 0u : offsets.v[i - 1u];
    uint dbits = floatBitsToUint(depth.v[o]);
    for (int ty = y0; ty < y1; ++ty) {
        for (int tx = x0; tx < x1; ++tx) {
            if (dst < p.capacity) {
                keys_lo.v[dst] = dbits;
                keys_hi.v[dst] = uint(ty) * p.tiles_x + uint(tx);
                vals.v[dst] = o;
            }
            dst++;
        }
    }
}
