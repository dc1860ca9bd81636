#version 450
// Brightness guard, pass 1 (docs/method.md §6): per view, a histogram of the brightness
// (mean of R, G, B of the clamped working-size image) of its non-black pixels
// (brightness > 0). BINS bins over [0, 1]; the histogram is zeroed by an earlier node.
#include "common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const uint BINS = 4096;
layout(binding = 0) readonly buffer Image { float v[]; } img; // [N, 3, H, W]
layout(binding = 1) buffer Hist { uint v[]; } hist;           // [N, BINS]
layout(push_constant) uniform Push { uint pixels; } p;       // H·W
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    uint view = gl_WorkGroupID.z;
    if (i >= p.pixels) return;
    uint base = view * 3u * p.pixels + i;
    float b = (clamp(img.v[base], 0.0, 1.0) + clamp(img.v[base + p.pixels], 0.0, 1.0) + clamp(img.v[base + 2u * p.pixels], 0.0, 1.0)) / 3.0;
    if (!(b > 0.0)) return;
    uint bin = min(uint(b * float(BINS)), BINS - 1u);
    atomicAdd(hist.v[view * BINS + bin], 1u);
}
