// Helpers shared by the nn/ kernels (not attention).
#ifndef DSTYLE_NN_COMMON_GLSL
#define DSTYLE_NN_COMMON_GLSL
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_arithmetic : require

// Workgroup-wide sum: subgroup sums, then one partial per subgroup in shared memory.
// Every invocation of the workgroup must call it (it contains barriers). A kernel whose
// workgroup can be a single subgroup defines WG_ONE_SG to a boolean specialisation
// constant before including this file: where it is true, the subgroup's sum is the
// workgroup's and the barriers are compiled out.
shared float nn_red_partial[128];
float wg_sum(float v) {
    float s = subgroupAdd(v);
#ifdef WG_ONE_SG
    if (WG_ONE_SG) return s;
#endif
    if (subgroupElect()) nn_red_partial[gl_SubgroupID] = s;
    barrier();
    float t = 0.0;
    for (uint i = 0u; i < gl_NumSubgroups; ++i) t += nn_red_partial[i];
    barrier();
    return t;
}

float sigmoid(float x) { return 1.0 / (1.0 + exp(-x)); }

// erfc with fractional error below 1.2e-7 everywhere (Numerical Recipes' Chebyshev fit
// `erfcc`). GLSL has no erf; the tanh approximation of GELU is NOT what SD1.5 uses.
float erfc_approx(float x) {
    float z = abs(x);
    float t = 1.0 / (1.0 + 0.5 * z);
    float r = t * exp(-z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 +
              t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 +
              t * (-0.82215223 + t * 0.17087277)))))))));
    return x >= 0.0 ? r : 2.0 - r;
}

// Exact (erf) GELU: x * Phi(x), and its derivative Phi(x) + x * phi(x).
float gelu_erf(float x) { return x * 0.5 * erfc_approx(-x * 0.70710678118654752); }
float gelu_erf_grad(float x) {
    float cdf = 0.5 * erfc_approx(-x * 0.70710678118654752);
    return cdf + x * 0.39894228040143268 * exp(-0.5 * x * x);
}

// Activation selected by a specialization constant: 0 SiLU, 1 exact GELU, 2 quick GELU
// (CLIP: x * sigmoid(1.702 x)), 3 identity.
float act_f(uint op, float x) {
    if (op == 0u) return x * sigmoid(x);
    if (op == 1u) return gelu_erf(x);
    if (op == 2u) return x * sigmoid(1.702 * x);
    return x;
}
float act_grad(uint op, float x) {
    if (op == 0u) { float s = sigmoid(x); return s * (1.0 + x * (1.0 - s)); }
    if (op == 1u) return gelu_erf_grad(x);
    if (op == 2u) { float s = sigmoid(1.702 * x); return s * (1.0 + 1.702 * x * (1.0 - s)); }
    return 1.0;
}
#endif
