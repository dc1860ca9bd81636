#version 450
// The device's attainable multiply-add rate (`cargo bench --bench gemm` reports kernels
// against it beside the estimate from the clock): every invocation runs CHAINS
// independent a = a * x + y chains, `iters` times 8 steps each, from registers only.
// On lavapipe fma() is a multiply and an add (its NIR lowers ffma), and each loop-carried
// value is blended with the loop's execution mask once per 8 steps.
#extension GL_EXT_control_flow_attributes : require
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const uint CHAINS = 12;
layout(binding = 0) buffer Out { float v[]; } o;
layout(push_constant) uniform Push { float x; float y; uint iters; } p;

void main() {
    float a[CHAINS];
    [[unroll]] for (uint i = 0u; i < CHAINS; ++i) a[i] = float(gl_LocalInvocationIndex + i) * 1e-3;
    for (uint it = 0u; it < p.iters; ++it) {
        [[unroll]] for (uint u = 0u; u < 8u; ++u)
            [[unroll]] for (uint i = 0u; i < CHAINS; ++i) a[i] = fma(a[i], p.x, p.y);
    }
    float s = 0.0;
    [[unroll]] for (uint i = 0u; i < CHAINS; ++i) s += a[i];
    o.v[gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationIndex] = s;
}
