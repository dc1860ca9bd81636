#version 450
// Splatting, step 6: one 16×16 workgroup per tile, front to back over the tile's sorted
// Gaussians, loaded 256 at a time into shared memory (docs/method.md §2, Inria's renderCUDA):
// power = −½(a dx² + c dy²) − b dx dy (skip > 0), α = min(0.99, o·e^power), skip
// α < 1/255, stop before T(1−α) < 1e-4, C += c α T. Outputs per pixel: colour +
// background·T (planar [views, 3, H, W]), final T, last contributor, and expected
// z-depth Σ zαT / (1−T), 0 where 1−T < 0.5 (invalid: valid depths exceed the 0.2 near
// plane; not NaN, which fast-math compilers may fold away in the consumers' tests).
//
// RASTER_BCAST (`bcast`, CPU devices; SplatConfig::cpu_forms): each subgroup walks the
// tile's range in chunks of its size: lane c reads Gaussian k0 + c once, and every lane
// takes it by subgroupBroadcast. On lavapipe every shared or storage load inside the loop
// is a gather or worse (its index is a loop counter), so the per-Gaussian loads of the
// portable loop (position, conic, and colour and depth of each contributor) cost far more
// than its arithmetic; per pixel the same Gaussians, in the same order, with the same
// arithmetic. The bcast form reads the range and the Gaussians by device address (a
// pointer load is one gather there, a storage-buffer or shared load a checked scalar load
// per lane): no shared-memory staging, no barrier, and each subgroup stops on its own
// once its pixels are saturated.
// @variant bcast: RASTER_BCAST
#include "common.glsl"
#ifdef RASTER_BCAST
#extension GL_KHR_shader_subgroup_arithmetic : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_KHR_shader_subgroup_vote : require
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 8) readonly buffer U64s { uint64_t v[]; };
layout(buffer_reference, std430, buffer_reference_align = 4) readonly buffer U32s { uint v[]; };
layout(buffer_reference, std430, buffer_reference_align = 4) readonly buffer F32s { float v[]; };
#endif
#include "splat_common.glsl"
layout(local_size_x = 16, local_size_y = 16) in;
layout(binding = 0) readonly buffer Ranges { uvec2 v[]; } ranges;
layout(binding = 1) readonly buffer Vals { uint v[]; } vals;
layout(binding = 2) readonly buffer Xy { vec2 v[]; } xy;
layout(binding = 3) readonly buffer ConicOpacity { vec4 v[]; } conic_opacity;
layout(binding = 4) readonly buffer Rgb { float v[]; } rgb;
layout(binding = 5) readonly buffer Depth { float v[]; } depth;
layout(binding = 6) writeonly buffer Image { float v[]; } image;
layout(binding = 7) writeonly buffer FinalT { float v[]; } final_t;
layout(binding = 8) writeonly buffer NContrib { uint v[]; } n_contrib;
layout(binding = 9) writeonly buffer DepthOut { float v[]; } depth_out;
layout(push_constant) uniform Push {
#ifdef RASTER_BCAST
    // ranges (all slots), and this slot's vals, xy, conic_opacity, rgb and depth
    uint64_t addr_ranges; uint64_t addr_vals; uint64_t addr_xy; uint64_t addr_co; uint64_t addr_rgb; uint64_t addr_depth;
#endif
    uint n; uint width; uint height; uint tiles_x; uint slot; float bg_r; float bg_g; float bg_b;
} p;

shared uint s_id[256];
shared vec2 s_xy[256];
shared vec4 s_co[256];
shared uint s_done;

void main() {
    uint tile = gl_WorkGroupID.y * p.tiles_x + gl_WorkGroupID.x;
    uint tiles = p.tiles_x * gl_NumWorkGroups.y;
    uvec2 px = gl_WorkGroupID.xy * 16u + gl_LocalInvocationID.xy;
    bool inside = px.x < p.width && px.y < p.height;
    vec2 pixf = vec2(px);
#ifdef RASTER_BCAST
    uvec2 range = unpackUint2x32(U64s(p.addr_ranges).v[p.slot * tiles + tile]);
#else
    uvec2 range = ranges.v[p.slot * tiles + tile];
#endif
    uint rank = gl_LocalInvocationIndex;
    uint base = 0u;  // per-view state is bound per slot
    bool done = !inside;
    float T = 1.0;
    vec3 C = vec3(0.0);
    float D = 0.0;
    uint contributor = 0u, last = 0u;
#ifdef RASTER_BCAST
    uint sg = gl_SubgroupSize, lane = gl_SubgroupInvocationID;
    // The subgroup's pixel box: a chunk's Gaussians that cannot reach alpha >= 1/255 at any
    // of its pixels (splat_may_contribute, a bound) are skipped as a whole, the loop running
    // over the others only (a ballot's bits: a uniform loop, so lavapipe does not execute
    // the skipped bodies with every lane masked off). Per pixel the skipped ones failed
    // the alpha test anyway, so every output is bit for bit the same; n_contrib counts
    // every Gaussian of the range up to the pixel's last contributor (its index + 1).
    vec2 pmin = vec2(subgroupMin(pixf.x), subgroupMin(pixf.y));
    vec2 pmax = vec2(subgroupMax(pixf.x), subgroupMax(pixf.y));
    for (uint k0 = range.x; k0 < range.y && subgroupAny(!done); k0 += sg) {
        // Lane c reads Gaussian k0 + c (the last one past the range's end).
        uint id = U32s(p.addr_vals).v[min(k0 + lane, range.y - 1u)];
        uint g = base + id;
        vec2 mxy = uintBitsToFloat(unpackUint2x32(U64s(p.addr_xy).v[g]));
        vec4 mco = vec4(uintBitsToFloat(unpackUint2x32(U64s(p.addr_co).v[2u * g])),
                        uintBitsToFloat(unpackUint2x32(U64s(p.addr_co).v[2u * g + 1u])));
        vec4 mcd = vec4(F32s(p.addr_rgb).v[3u * g], F32s(p.addr_rgb).v[3u * g + 1u], F32s(p.addr_rgb).v[3u * g + 2u],
                        F32s(p.addr_depth).v[g]);
        uvec4 may = subgroupBallot(k0 + lane < range.y && splat_may_contribute(mxy, mco, pmin, pmax));
        // Every lane runs the same trips (the bits are subgroup-uniform), reaching the
        // broadcasts together.
        for (uint w = 0u; w < 2u; ++w) {
            uint bits = w == 0u ? may.x : may.y;
            while (bits != 0u) {
                uint c = 32u * w + uint(findLSB(bits));
                bits &= bits - 1u;
                vec2 gxy = subgroupBroadcast(mxy, c);
                vec4 co = subgroupBroadcast(mco, c);
                vec4 cd = subgroupBroadcast(mcd, c);
                if (done) continue;
                vec2 d = gxy - pixf;
                float power = splat_power(co.xyz, d.x, d.y);
                if (power > 0.0) continue;
                float alpha = min(0.99, co.w * exp(power));
                if (alpha < 1.0 / 255.0) continue;
                float test_t = T * (1.0 - alpha);
                if (test_t < 0.0001) {
                    done = true;
                    continue;
                }
                float wt = alpha * T;
                C += wt * cd.rgb;
                D += wt * cd.w;
                T = test_t;
                last = k0 + c - range.x + 1u;
            }
        }
    }
#else
    for (uint start = range.x; start < range.y; start += 256u) {
        if (rank == 0u) s_done = 0u;
        barrier();
        if (done) atomicAdd(s_done, 1u);
        uint j = start + rank;
        if (j < range.y) {
            uint id = vals.v[j];
            s_id[rank] = id;
            s_xy[rank] = xy.v[base + id];
            s_co[rank] = conic_opacity.v[base + id];
        }
        barrier();
        if (s_done == 256u) break;  // every pixel of the tile is saturated
        uint cnt = min(256u, range.y - start);
        for (uint k = 0u; !done && k < cnt; ++k) {
            contributor++;
            vec2 d = s_xy[k] - pixf;
            vec4 co = s_co[k];
            float power = splat_power(co.xyz, d.x, d.y);
            if (power > 0.0) continue;
            float alpha = min(0.99, co.w * exp(power));
            if (alpha < 1.0 / 255.0) continue;
            float test_t = T * (1.0 - alpha);
            if (test_t < 0.0001) {
                done = true;
                continue;
            }
            uint g = base + s_id[k];
            float w = alpha * T;
            C += w * vec3(rgb.v[3u * g], rgb.v[3u * g + 1u], rgb.v[3u * g + 2u]);
            D += w * depth.v[g];
            T = test_t;
            last = contributor;
        }
        barrier();
    }
#endif
    if (!inside) return;
    uint hw = p.width * p.height;
    uint pix = px.y * p.width + px.x;
    uint img = p.slot * 3u * hw + pix;
    image.v[img] = C.r + T * p.bg_r;
    image.v[img + hw] = C.g + T * p.bg_g;
    image.v[img + 2u * hw] = C.b + T * p.bg_b;
    uint o = p.slot * hw + pix;
    final_t.v[o] = T;
    n_contrib.v[o] = last;
    depth_out.v[o] = (1.0 - T) >= 0.5 ? D / (1.0 - T) : 0.0;
}
