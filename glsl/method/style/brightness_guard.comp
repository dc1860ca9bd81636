#version 450
// Brightness guard, pass 2 (docs/method.md §6): q_v = the 85th percentile of view v's
// non-black brightness (from the histogram: the bin holding rank 0.85·(n−1), linearly
// placed inside it, so within 1/BINS of torch.quantile), then Q = the 85th percentile
// of the q_v over the views (linear interpolation, torch.quantile's default). When the
// iteration (1-based, read from the step count after this iteration's Adam step) is in
// first..=last and Q > threshold, factor = scale, else 1. out = (Q, factor).
// A view without non-black pixels has q_v = 0.
#include "common.glsl"
layout(local_size_x = 1) in;
layout(constant_id = 0) const uint BINS = 4096;
layout(binding = 0) readonly buffer Hist { uint v[]; } hist;  // [N, BINS]
layout(binding = 1) readonly buffer Step { uint v[]; } step_;
layout(binding = 2) writeonly buffer Out { float v[]; } out_; // [2]
layout(push_constant) uniform Push {
    uint views; uint first; uint last; float threshold; float scale; float q; uint enabled;
} p;
const uint MAXV = 64u;
void main() {
    float qv[MAXV];
    uint nv = min(p.views, MAXV);
    for (uint v = 0u; v < nv; ++v) {
        uint n = 0u;
        for (uint b = 0u; b < BINS; ++b) n += hist.v[v * BINS + b];
        float val = 0.0;
        if (n > 0u) {
            float rank = p.q * float(n - 1u);
            uint seen = 0u;
            for (uint b = 0u; b < BINS; ++b) {
                uint c = hist.v[v * BINS + b];
                if (c > 0u && float(seen + c) > rank) {
                    // Spread the c samples of bin b evenly over it.
                    float f = (rank - float(seen) + 0.5) / float(c);
                    val = (float(b) + clamp(f, 0.0, 1.0)) / float(BINS);
                    break;
                }
                seen += c;
            }
        }
        qv[v] = val;
    }
    // Insertion sort of the (few) view values.
    for (uint i = 1u; i < nv; ++i) {
        float x = qv[i];
        int j = int(i) - 1;
        while (j >= 0 && qv[j] > x) { qv[j + 1] = qv[j]; --j; }
        qv[j + 1] = x;
    }
    float pos = p.q * float(nv - 1u);
    uint lo = uint(floor(pos));
    uint hi = min(lo + 1u, nv - 1u);
    float Q = mix(qv[lo], qv[hi], pos - float(lo));
    uint it = step_.v[0];
    bool fire = p.enabled != 0u && it >= p.first && it <= p.last && Q > p.threshold;
    out_.v[0] = Q;
    out_.v[1] = fire ? p.scale : 1.0;
}
