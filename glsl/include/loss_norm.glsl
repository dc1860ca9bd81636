// Centre-and-normalise of the Attention-Aware Loss (docs/method.md §4), shared by the loss's
// forward and backward: n(x) = (x − mean x) / max(‖x − mean x‖, 1e-6) over head_dim.
#ifndef DSTYLE_LOSS_NORM_GLSL
#define DSTYLE_LOSS_NORM_GLSL
const float LOSS_NORM_EPS = 1e-6;
#endif
