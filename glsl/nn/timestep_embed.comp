#version 450
// Sinusoidal timestep embedding (diffusers `get_timestep_embedding`):
//   half = dim / 2, f_j = exp(-ln(max_period) * j / (half - freq_shift)),
//   e = [sin(t f) | cos(t f)] (or [cos | sin] with flip_sin_to_cos), zero-padded when dim is odd.
// Timesteps come from a buffer so that a replayed graph can change them.
#include "common.glsl"
layout(local_size_x = 64) in;
layout(binding = 0) readonly buffer T { float v[]; } t;
layout(binding = 1) writeonly buffer E { float v[]; } e;
layout(push_constant) uniform Push { uint n; uint dim; uint flip; float freq_shift; float max_period; float scale; } p;
void main() {
    uint i = linear_group() * 64u + gl_LocalInvocationID.x;
    if (i >= p.n * p.dim) return;
    uint b = i / p.dim, k = i % p.dim;
    uint half_ = p.dim / 2u;
    if (k >= 2u * half_) { e.v[i] = 0.0; return; }
    bool first = k < half_;
    uint j = first ? k : k - half_;
    float f = exp(-log(p.max_period) * float(j) / (float(half_) - p.freq_shift));
    float a = p.scale * t.v[b] * f;
    bool use_sin = (first != (p.flip != 0u));
    e.v[i] = use_sin ? sin(a) : cos(a);
}
