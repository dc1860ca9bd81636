#version 450
// Geometry-guided correspondences (docs/method.md §5) at one attention resolution r×r:
// for reference view b, source view j and token (x, y) of b,
//   p      = (x·(W−1)/(r−1), y·(H−1)/(r−1))          (align corners; centre when r = 1)
//   D      = depth_b at the nearest render pixel of p   (≤ 0: invalid)
//   X_w    = R_bᵀ (D·((p.x−cx)/fx, (p.y−cy)/fy, 1) − t_b),  cx = (W−1)/2, cy = (H−1)/2
//   X_j    = R_j X_w + t_j,  (u, v) = (fx_j X_j.x / z_j + cx_j, fy_j X_j.y / z_j + cy_j)
//   grid   = (2u/(W_j−1) − 1, 2v/(H_j−1) − 1)
//   vis    = D valid ∧ z_j > 1e-4 ∧ grid ∈ [−1, 1]²   [∧ |z_j − D_j(u, v)| ≤ 1% z_j]
// and for j = b the identity grid with vis = 1.
//
// Cameras come from the rasteriser's table (rows of kernels/src/render/splat/camera.rs CameraRow;
// the offsets CAM_* are declared once in splat_common.glsl) indexed by the per-view index
// tensor, so a replayed graph renders a new schedule every iteration.
// Invalid depth is encoded as a value ≤ 0 (the rasteriser's invalid marker), never NaN:
// llvmpipe may compile with fast-math, where NaN tests are not reliable.
#include "common.glsl"
#include "../../render/splat/splat_common.glsl"
layout(local_size_x = 64) in;

//
// GEO_BDA (`bda`, CPU devices): the cameras, the view indices and the depths read by device
// address. On lavapipe a storage-buffer load whose address differs across lanes (or whose
// index comes from a buffer, as the camera rows' does) is a checked scalar load per lane;
// a pointer load is one gather. The two camera rows were most of this kernel's code and of
// its JIT time at first use.
// @variant bda: GEO_BDA
#ifdef GEO_BDA
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 4) readonly buffer Floats { float v[]; };
layout(buffer_reference, std430, buffer_reference_align = 4) readonly buffer Uints { uint v[]; };
#define CAMS(i_) Floats(p.addr_cams).v[i_]
#define VIEWS(i_) Uints(p.addr_views).v[i_]
#define DEPTH(i_) Floats(p.addr_depth).v[i_]
#else
layout(binding = 0) readonly buffer Cameras { float v[]; } cams;
layout(binding = 1) readonly buffer Views { uint v[]; } views;
layout(binding = 2) readonly buffer Depth { float v[]; } depth;   // [N, H, W]
#define CAMS(i_) cams.v[i_]
#define VIEWS(i_) views.v[i_]
#define DEPTH(i_) depth.v[i_]
#endif
layout(binding = 3) writeonly buffer Grid { float v[]; } grid;    // [N, N, r, r, 2]
layout(binding = 4) writeonly buffer Visible { float v[]; } vis;  // [N, N, r, r]

layout(push_constant) uniform Push {
#ifdef GEO_BDA
    uint64_t addr_cams; uint64_t addr_views; uint64_t addr_depth;
#endif
    uint n_views;
    uint res;
    uint height;    // render (depth) size, shared by the views
    uint width;
    uint occlusion; // 1: also require the depth test against view j
#ifdef GEO_BDA
    uint pad_;
#endif
} p;

struct Cam { mat3 r; vec3 t; float fx, fy, cx, cy, w, h; };

Cam camera(uint view) {
    uint base = VIEWS(view) * CAM_STRIDE;
    uint bv = base + CAM_VIEW;
    Cam c;
    // GLSL matrices are column-major: column k holds R[·][k].
    c.r = mat3(CAMS(bv + 0u), CAMS(bv + 4u), CAMS(bv + 8u),
               CAMS(bv + 1u), CAMS(bv + 5u), CAMS(bv + 9u),
               CAMS(bv + 2u), CAMS(bv + 6u), CAMS(bv + 10u));
    c.t = vec3(CAMS(bv + 3u), CAMS(bv + 7u), CAMS(bv + 11u));
    c.fx = CAMS(base + CAM_FOCAL);
    c.fy = CAMS(base + CAM_FOCAL + 1u);
    c.w = CAMS(base + CAM_SIZE);
    c.h = CAMS(base + CAM_SIZE + 1u);
    c.cx = (c.w - 1.0) * 0.5;
    c.cy = (c.h - 1.0) * 0.5;
    return c;
}

float depth_at(uint view, vec2 px) {
    int x = clamp(int(floor(px.x + 0.5)), 0, int(p.width) - 1);
    int y = clamp(int(floor(px.y + 0.5)), 0, int(p.height) - 1);
    return DEPTH((view * p.height + uint(y)) * p.width + uint(x));
}

void main() {
    uint i = linear_group() * 64u + gl_LocalInvocationID.x;
    uint rr = p.res * p.res;
    uint total = p.n_views * p.n_views * rr;
    if (i >= total) return;
    uint tok = i % rr;
    uint j = (i / rr) % p.n_views;
    uint b = i / (rr * p.n_views);
    uint x = tok % p.res;
    uint y = tok / p.res;
    float W = float(p.width), H = float(p.height);
    vec2 pix = (p.res == 1u) ? vec2((W - 1.0) * 0.5, (H - 1.0) * 0.5)
                             : vec2(float(x) * (W - 1.0), float(y) * (H - 1.0)) / float(p.res - 1u);
    vec2 g;
    float visible;
    if (j == b) {
        g = 2.0 * pix / vec2(W - 1.0, H - 1.0) - 1.0;
        visible = 1.0;
    } else {
        Cam cb = camera(b);
        Cam cj = camera(j);
        float d = depth_at(b, pix);
        vec3 xc = d * vec3((pix.x - cb.cx) / cb.fx, (pix.y - cb.cy) / cb.fy, 1.0);
        vec3 xw = transpose(cb.r) * (xc - cb.t);
        vec3 xj = cj.r * xw + cj.t;
        float z = xj.z;
        bool ok = d > 0.0 && z > 1e-4;
        float zs = ok ? z : 1.0;
        vec2 uv = vec2(cj.fx * xj.x / zs + cj.cx, cj.fy * xj.y / zs + cj.cy);
        g = vec2(2.0 * uv.x / (cj.w - 1.0) - 1.0, 2.0 * uv.y / (cj.h - 1.0) - 1.0);
        ok = ok && all(greaterThanEqual(g, vec2(-1.0))) && all(lessThanEqual(g, vec2(1.0)));
        if (ok && p.occlusion != 0u) {
            float dj = depth_at(j, uv);
            ok = dj > 0.0 && abs(z - dj) <= 0.01 * z;
        }
        if (!ok) g = vec2(0.0);   // defined contents where not visible
        visible = ok ? 1.0 : 0.0;
    }
    grid.v[2u * i] = g.x;
    grid.v[2u * i + 1u] = g.y;
    vis.v[i] = visible;
}
