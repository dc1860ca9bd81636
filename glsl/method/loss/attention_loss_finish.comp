#version 450
// Attention-Aware Loss of one layer from the row sums:
//   den = heads·d·Σ mask + 1e-6,  loss_s[l] = Σ part_s / den,  loss_c[l] = Σ part_c / den
// and the layer's term is added to the total, total += w_s·loss_s + λ·loss_c (w_s = 1 in
// the method; 0 isolates the content term, e.g. for finite differences) (the caller
// zeroes the total first; layers are recorded in order, so this is race-free).
layout(local_size_x = 1) in;
layout(binding = 0) readonly buffer Sums { float v[]; } sums;     // [2]
layout(binding = 1) readonly buffer MaskSum { float v[]; } msum;  // [1]
layout(binding = 2) buffer LossStyle { float v[]; } loss_s;       // [L]
layout(binding = 3) buffer LossContent { float v[]; } loss_c;     // [L]
layout(binding = 4) buffer Total { float v[]; } total;            // [1]
layout(binding = 5) writeonly buffer Den { float v[]; } den_out;  // [1], for the backward
layout(push_constant) uniform Push { uint layer; uint heads; uint d; float content_weight; float style_weight; } p;
void main() {
    float den = float(p.heads * p.d) * msum.v[0] + 1e-6;
    float ls = sums.v[0] / den;
    float lc = sums.v[1] / den;
    loss_s.v[p.layer] = ls;
    loss_c.v[p.layer] = lc;
    total.v[0] += p.style_weight * ls + p.content_weight * lc;
    den_out.v[0] = den;
}
