#version 450
// Splatting, step 1, per Gaussian and view slot (docs/method.md §2): cull view z <= 0.2;
// Σ = R diag(exp(s))² Rᵀ from the normalised quaternion; EWA 2D covariance with the
// Jacobian at the mean clamped to ±1.3·tan(fov/2), +0.3 on the diagonal (optionally
// the Mip-Splatting opacity compensation); conic; radius ceil(3·sqrt(λmax)); the tile
// rectangle; colour = max(SH(dir) + 0.5, 0) with per-channel clamp flags (bits 0..2).
// Culled Gaussians get radius 0 and touch no tiles.
// Per-view state is bound per slot (index i); `sh` is bound for Gaussians
// [first, first + n) only, so that scenes whose SH exceed one binding run in chunks.
//
// PRE_BDA (`bda`, CPU devices; SplatConfig::cpu_forms): the Gaussians' parameters, their
// SH chunk and the camera table read by device address. On lavapipe a storage-buffer load
// whose address differs across lanes is a checked scalar load per lane, and the camera
// loads count as such too (their index comes from a buffer); a pointer load is one
// gather. The 30-odd loads were most of this kernel's code and of its JIT time at first
// use.
// @variant bda: PRE_BDA
#include "common.glsl"
#include "splat_common.glsl"
layout(local_size_x = 256) in;
#ifdef PRE_BDA
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 4) readonly buffer Floats { float v[]; };
#define MEANS(i_) Floats(p.addr_means).v[i_]
#define OPACITY(i_) Floats(p.addr_opacity).v[i_]
#define SCALES(i_) Floats(p.addr_scales).v[i_]
#define ROTS(i_) Floats(p.addr_rots).v[i_]
#define SH(i_) Floats(p.addr_sh).v[i_]
#define CAMS(i_) Floats(p.addr_cameras).v[i_]
#else
layout(binding = 0) readonly buffer Means { float v[]; } means;
layout(binding = 1) readonly buffer Opacity { float v[]; } opacity;
layout(binding = 2) readonly buffer Scales { float v[]; } scales;
layout(binding = 3) readonly buffer Rots { float v[]; } rots;
layout(binding = 4) readonly buffer Sh { float v[]; } sh;
layout(binding = 5) readonly buffer Cameras { float v[]; } cameras;
#define MEANS(i_) means.v[i_]
#define OPACITY(i_) opacity.v[i_]
#define SCALES(i_) scales.v[i_]
#define ROTS(i_) rots.v[i_]
#define SH(i_) sh.v[i_]
#define CAMS(i_) cameras.v[i_]
#endif
layout(binding = 6) readonly buffer Views { uint v[]; } views;
layout(binding = 7) writeonly buffer Xy { vec2 v[]; } xy;
layout(binding = 8) writeonly buffer ConicOpacity { vec4 v[]; } conic_opacity;
layout(binding = 9) writeonly buffer Rgb { float v[]; } rgb;
layout(binding = 10) writeonly buffer Depth { float v[]; } depth;
layout(binding = 11) writeonly buffer Radii { uint v[]; } radii;
layout(binding = 12) writeonly buffer Tiles { uint v[]; } tiles;
layout(binding = 13) writeonly buffer Clamped { uint v[]; } clamped;
layout(push_constant) uniform Push {
#ifdef PRE_BDA
    uint64_t addr_means; uint64_t addr_opacity; uint64_t addr_scales; uint64_t addr_rots;
    uint64_t addr_sh; uint64_t addr_cameras;
#endif
    uint n; uint first; uint coeffs; uint degree; uint width; uint height;
    uint tiles_x; uint tiles_y; uint slot; uint antialias; uint num_cameras;
#ifdef PRE_BDA
    uint pad_;
#endif
} p;

void main() {
    uint il = linear_group() * 256u + gl_LocalInvocationID.x;
    if (il >= p.n) return;
    uint i = p.first + il;
    uint o = i;  // per-view state (bound per slot)
    radii.v[o] = 0u;
    tiles.v[i] = 0u;  // only the current slot's scan reads it: not per view
    clamped.v[o] = 0u;
    xy.v[o] = vec2(0.0);
    conic_opacity.v[o] = vec4(0.0);
    depth.v[o] = 0.0;
    for (uint c = 0u; c < 3u; ++c) rgb.v[o * 3u + c] = 0.0;
    uint cam = min(views.v[p.slot], p.num_cameras - 1u) * CAM_STRIDE;
    uint cv = cam + CAM_VIEW, cc = cam + CAM_CENTRE;
    mat3 W = mat3(CAMS(cv + 0u), CAMS(cv + 4u), CAMS(cv + 8u),
                  CAMS(cv + 1u), CAMS(cv + 5u), CAMS(cv + 9u),
                  CAMS(cv + 2u), CAMS(cv + 6u), CAMS(cv + 10u));  // columns
    vec3 tw = vec3(CAMS(cv + 3u), CAMS(cv + 7u), CAMS(cv + 11u));
    vec3 campos = vec3(CAMS(cc), CAMS(cc + 1u), CAMS(cc + 2u));
    float fx = CAMS(cam + CAM_FOCAL), fy = CAMS(cam + CAM_FOCAL + 1u);
    float tanx = CAMS(cam + CAM_TAN_FOV), tany = CAMS(cam + CAM_TAN_FOV + 1u);

    vec3 m = vec3(MEANS(3u * i), MEANS(3u * i + 1u), MEANS(3u * i + 2u));
    vec3 t = W * m + tw;
    if (t.z <= 0.2) return;

    vec4 q = vec4(ROTS(4u * i), ROTS(4u * i + 1u), ROTS(4u * i + 2u), ROTS(4u * i + 3u));
    q /= length(q);
    float r = q.x, x = q.y, y = q.z, z = q.w;
    // Standard rotation matrix of the quaternion (w, x, y, z), given by columns.
    mat3 R = mat3(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + r * z), 2.0 * (x * z - r * y),
                  2.0 * (x * y - r * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + r * x),
                  2.0 * (x * z + r * y), 2.0 * (y * z - r * x), 1.0 - 2.0 * (x * x + y * y));
    vec3 s = exp(vec3(SCALES(3u * i), SCALES(3u * i + 1u), SCALES(3u * i + 2u)));
    mat3 M = R * mat3(s.x, 0.0, 0.0, 0.0, s.y, 0.0, 0.0, 0.0, s.z);
    mat3 Sigma = M * transpose(M);

    float limx = 1.3 * tanx, limy = 1.3 * tany;
    float tx = clamp(t.x / t.z, -limx, limx) * t.z;
    float ty = clamp(t.y / t.z, -limy, limy) * t.z;
    // J (rows): [fx/z, 0, -fx tx/z²], [0, fy/z, -fy ty/z²]; as a 3x3 with a zero row.
    mat3 J = mat3(fx / t.z, 0.0, 0.0,
                  0.0, fy / t.z, 0.0,
                  -fx * tx / (t.z * t.z), -fy * ty / (t.z * t.z), 0.0);
    mat3 T = J * W;
    mat3 cov = T * Sigma * transpose(T);
    float a = cov[0][0], b = cov[0][1], c = cov[1][1];
    float det0 = a * c - b * b;
    a += 0.3;
    c += 0.3;
    float det = a * c - b * b;
    if (det == 0.0) return;
    float h_scale = p.antialias != 0u ? sqrt(max(0.000025, det0 / det)) : 1.0;
    float det_inv = 1.0 / det;
    vec3 conic = vec3(c * det_inv, -b * det_inv, a * det_inv);
    float mid = 0.5 * (a + c);
    float l1 = mid + sqrt(max(0.1, mid * mid - det));
    float l2 = mid - sqrt(max(0.1, mid * mid - det));
    float radius = ceil(3.0 * sqrt(max(l1, l2)));
    vec2 pix = vec2(fx * t.x / t.z + 0.5 * (float(p.width) - 1.0),
                    fy * t.y / t.z + 0.5 * (float(p.height) - 1.0));
    int x0 = min(int(p.tiles_x), max(0, int((pix.x - radius) / float(TILE))));
    int y0 = min(int(p.tiles_y), max(0, int((pix.y - radius) / float(TILE))));
    int x1 = min(int(p.tiles_x), max(0, int((pix.x + radius + float(TILE) - 1.0) / float(TILE))));
    int y1 = min(int(p.tiles_y), max(0, int((pix.y + radius + float(TILE) - 1.0) / float(TILE))));
    uint touched = uint((x1 - x0) * (y1 - y0));
    if (touched == 0u) return;

    vec3 dir = normalize(m - campos);
    float basis[16];
    sh_basis(p.degree, dir, basis);
    uint flags = 0u;
    for (uint ch = 0u; ch < 3u; ++ch) {
        float col = 0.0;
        for (uint k = 0u; k < p.coeffs; ++k) col += basis[k] * SH((il * p.coeffs + k) * 3u + ch);
        col += 0.5;
        if (col < 0.0) flags |= 1u << ch;
        rgb.v[o * 3u + ch] = max(col, 0.0);
    }
    float op = 1.0 / (1.0 + exp(-OPACITY(i)));
    clamped.v[o] = flags;
    depth.v[o] = t.z;
    radii.v[o] = uint(radius);
    xy.v[o] = pix;
    conic_opacity.v[o] = vec4(conic, op * h_scale);
    tiles.v[i] = touched;
}
