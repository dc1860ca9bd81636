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

layout(binding = 0) readonly buffer Cameras { float v[]; } cams;
layout(binding = 1) readonly buffer Views { uint v[]; } views;
layout(binding = 2) readonly buffer Depth { float v[]; } depth;   // [N, H, W]
layout(binding = 3) writeonly buffer Grid { float v[]; } grid;    // [N, N, r, r, 2]
layout(binding = 4) writeonly buffer Visible { float v[]; } vis;  // [N, N, r, r]

layout(push_constant) uniform Push {
    uint n_views;
    uint res;
    uint height;    // render (depth) size, shared by the views
    uint width;
    uint occlusion; // 1: also require the depth test against view j
} p;

struct Cam { mat3 r; vec3 t; float fx, fy, cx, cy, w, h; };

Cam camera(uint view) {
    uint base = views.v[view] * CAM_STRIDE;
    uint bv = base + CAM_VIEW;
    Cam c;
    // GLSL matrices are column-major: column k holds R[·][k].
    c.r = mat3(cams.v[bv + 0u], cams.v[bv + 4u], cams.v[bv + 8u],
               cams.v[bv + 1u], cams.v[bv + 5u], cams.v[bv + 9u],
               cams.v[bv + 2u], cams.v[bv + 6u], cams.v[bv + 10u]);
    c.t = vec3(cams.v[bv + 3u], cams.v[bv + 7u], cams.v[bv + 11u]);
    c.fx = cams.v[base + CAM_FOCAL];
    c.fy = cams.v[base + CAM_FOCAL + 1u];
    c.w = cams.v[base + CAM_SIZE];
    c.h = cams.v[base + CAM_SIZE + 1u];
    c.cx = (c.w - 1.0) * 0.5;
    c.cy = (c.h - 1.0) * 0.5;
    return c;
}

float depth_at(uint view, vec2 px) {
    int x = clamp(int(floor(px.x + 0.5)), 0, int(p.width) - 1);
    int y = clamp(int(floor(px.y + 0.5)), 0, int(p.height) - 1);
    return depth.v[(view * p.height + uint(y)) * p.width + uint(x)];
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
