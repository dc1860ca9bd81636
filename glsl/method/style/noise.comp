#version 450
// out[i] = sigma · ε_i, ε ~ N(0, 1) from a counter-based hash of (seed, iteration, i)
// (Box–Muller on two PCG-hashed uniforms): every iteration draws fresh noise on the
// device, and a resumed run draws the same noise as an uninterrupted one.
#include "common.glsl"
layout(local_size_x = 256) in;
layout(binding = 0) readonly buffer Step { uint v[]; } step_;
layout(binding = 1) writeonly buffer Out { float v[]; } out_;
layout(push_constant) uniform Push { uint n; uint seed; float sigma; } p;
uint pcg(uint v) {
    uint state = v * 747796405u + 2891336453u;
    uint word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}
void main() {
    uint i = linear_group() * 256u + gl_LocalInvocationID.x;
    if (i >= p.n) return;
    uint h = pcg(p.seed ^ pcg(step_.v[0] + 0x9e3779b9u) ^ pcg(i * 2u + 1u));
    uint h2 = pcg(h ^ 0x85ebca6bu);
    float u1 = (float(h >> 8u) + 1.0) / 16777217.0;   // (0, 1]
    float u2 = float(h2 >> 8u) / 16777216.0;
    out_.v[i] = p.sigma * sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
}
