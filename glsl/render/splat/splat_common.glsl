// Shared definitions of the splatting kernels (docs/method.md §2, Inria-compatible).
#ifndef DSTYLE_SPLAT_COMMON
#define DSTYLE_SPLAT_COMMON

// Camera table row: 32 floats per camera, defined once in kernels/src/render/splat/camera.rs
// (CameraRow; its test checks these offsets against the Rust ones). Float offsets:
//   CAM_VIEW     0..11  world-to-view rows with the translation as 4th column [r0 t0 r1 t1 r2 t2]
//   CAM_CENTRE  12..14  camera centre in world coordinates
//   CAM_FOCAL   16, 17  fx, fy in pixels at the render size
//   CAM_TAN_FOV 18, 19  tan(fov/2) along x, y
//   CAM_SIZE    20, 21  render width, height in pixels
// The principal point is the image centre, ((W-1)/2, (H-1)/2), and is not stored.
const uint CAM_STRIDE = 32u;
const uint CAM_VIEW = 0u;
const uint CAM_CENTRE = 12u;
const uint CAM_FOCAL = 16u;
const uint CAM_TAN_FOV = 18u;
const uint CAM_SIZE = 20u;
const uint TILE = 16u;

// A Gaussian's exponent at offset d = mean - pixel, conic (a, b, c): -0.5 (a dx^2 + c dy^2)
// - b dx dy (the rasterisers' per-pixel power; Inria's renderCUDA).
float splat_power(vec3 conic, float dx, float dy) {
    return -0.5 * (conic.x * dx * dx + conic.z * dy * dy) - conic.y * dx * dy;
}
// The largest splat_power over the pixel centres of the box [pmin, pmax], as a bound: the
// concave quadratic's maximum over the continuous box (its centre if g lies inside;
// otherwise on one of the four edges, each the clamped 1-D maximum). Every pixel of the
// box has at most this power.
float splat_box_max_power(vec2 g, vec3 conic, vec2 pmin, vec2 pmax) {
    vec2 lo = g - pmax, hi = g - pmin;  // the range of d over the box
    if (lo.x <= 0.0 && hi.x >= 0.0 && lo.y <= 0.0 && hi.y >= 0.0) return 0.0;
    float a = max(conic.x, 1e-30), b = conic.y, c = max(conic.z, 1e-30);
    // Edges dy = lo.y and dy = hi.y (dx at its clamped optimum -b dy / a), then dx = lo.x
    // and dx = hi.x (dy at -b dx / c).
    float m = max(splat_power(conic, clamp(-b * lo.y / a, lo.x, hi.x), lo.y),
                  splat_power(conic, clamp(-b * hi.y / a, lo.x, hi.x), hi.y));
    m = max(m, splat_power(conic, lo.x, clamp(-b * lo.x / c, lo.y, hi.y)));
    return max(m, splat_power(conic, hi.x, clamp(-b * hi.x / c, lo.y, hi.y)));
}

// Whether Gaussian g (conic and opacity co) may pass the rasteriser's per-pixel test
// alpha = min(0.99, o e^power) >= 1/255 at some pixel of the box [pmin, pmax]. Conservative
// by a margin of 0.05 in power (the per-pixel powers round differently from the bound);
// a NaN anywhere counts as possible, so the per-pixel path sees it as before.
bool splat_may_contribute(vec2 g, vec4 co, vec2 pmin, vec2 pmax) {
    if (any(isnan(co)) || any(isnan(g))) return true;
    float maxp = splat_box_max_power(g, co.xyz, pmin, pmax);
    return !(maxp < log(1.0 / (255.0 * max(co.w, 1e-30))) - 0.05);
}

const float SH_C0 = 0.28209479177387814;
const float SH_C1 = 0.4886025119029199;
const float SH_C2[5] = float[5](1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
                                -1.0925484305920792, 0.5462742152960396);
const float SH_C3[7] = float[7](-0.5900435899266435, 2.890611442640554, -0.4570457994644658,
                                0.3731763325901154, -0.4570457994644658, 1.445305721320277,
                                -0.5900435899266435);

// Real SH basis of degree `deg` at unit direction d; entries past (deg+1)^2 are 0.
void sh_basis(uint deg, vec3 d, out float b[16]) {
    for (uint i = 0u; i < 16u; ++i) b[i] = 0.0;
    b[0] = SH_C0;
    if (deg < 1u) return;
    float x = d.x, y = d.y, z = d.z;
    b[1] = -SH_C1 * y;
    b[2] = SH_C1 * z;
    b[3] = -SH_C1 * x;
    if (deg < 2u) return;
    float xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
    b[4] = SH_C2[0] * xy;
    b[5] = SH_C2[1] * yz;
    b[6] = SH_C2[2] * (2.0 * zz - xx - yy);
    b[7] = SH_C2[3] * xz;
    b[8] = SH_C2[4] * (xx - yy);
    if (deg < 3u) return;
    b[9] = SH_C3[0] * y * (3.0 * xx - yy);
    b[10] = SH_C3[1] * xy * z;
    b[11] = SH_C3[2] * y * (4.0 * zz - xx - yy);
    b[12] = SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
    b[13] = SH_C3[4] * x * (4.0 * zz - xx - yy);
    b[14] = SH_C3[5] * z * (xx - yy);
    b[15] = SH_C3[6] * x * (xx - 3.0 * yy);
}

#endif
