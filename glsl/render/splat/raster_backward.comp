#version 450
// Backward of raster.comp with respect to the Gaussians' colours only (docs/method.md §2):
// per pixel, back to front from its last contributor, T recovered by division,
// dL/dc_i += α_i T_i dL/dC. Batches are loaded from the end of the tile's range, as in
// Inria's renderCUDA backward. Accumulation over pixels is, by default, a deterministic
// fixed-point sum (FIXED_ACCUM variant, fixed_accum.glsl: two u32 words per value,
// order-independent), or an atomic float add (ATOMIC_FLOAT), or a compare-and-swap loop
// on the float bits (no variant define).
//
// RASTER_BCAST (`fixed_bcast`, CPU devices; SplatConfig::cpu_forms): each subgroup walks
// a batch in chunks of its size, lane c reading Gaussian k0 + c from shared memory once and
// every lane taking it by subgroupBroadcast (raster.comp's RASTER_BCAST); the per-pixel
// fixed-point adds are those of `fixed`, so the sums are bit-equal to it. (Summing a
// Gaussian's terms over the subgroup with subgroupAdd before one lane's add was 2x slower
// than `fixed` on lavapipe: a reduction per Gaussian for every pixel, mostly of zeros.)
// As in raster.comp's bcast form, the range and the Gaussians are read by device address,
// each lane its chunk's Gaussian, without shared-memory staging or barriers.
// @variant atomic_float: ATOMIC_FLOAT
// @variant fixed: FIXED_ACCUM
// @variant fixed_bcast: FIXED_ACCUM RASTER_BCAST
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
#endif
#include "splat_common.glsl"
#ifdef ATOMIC_FLOAT
#extension GL_EXT_shader_atomic_float : require
#endif
#ifdef FIXED_ACCUM
#include "fixed_accum.glsl"
#endif
layout(local_size_x = 16, local_size_y = 16) in;
layout(binding = 0) readonly buffer Ranges { uvec2 v[]; } ranges;
layout(binding = 1) readonly buffer Vals { uint v[]; } vals;
layout(binding = 2) readonly buffer Xy { vec2 v[]; } xy;
layout(binding = 3) readonly buffer ConicOpacity { vec4 v[]; } conic_opacity;
layout(binding = 4) readonly buffer FinalT { float v[]; } final_t;
layout(binding = 5) readonly buffer NContrib { uint v[]; } n_contrib;
layout(binding = 6) readonly buffer DImage { float v[]; } d_image;
#ifdef ATOMIC_FLOAT
layout(binding = 7) buffer DRgb { float v[]; } d_rgb;
#else
layout(binding = 7) buffer DRgb { uint v[]; } d_rgb;
#endif
layout(push_constant) uniform Push {
#ifdef RASTER_BCAST
    uint64_t addr_ranges; uint64_t addr_vals; uint64_t addr_xy; uint64_t addr_co;  // as raster.comp
#endif
    uint n; uint width; uint height; uint tiles_x; uint slot;
#ifdef RASTER_BCAST
    uint pad_;
#endif
} p;

shared uint s_id[256];
shared vec2 s_xy[256];
shared vec4 s_co[256];

void add(uint idx, float x) {
    if (x == 0.0) return;
#if defined(FIXED_ACCUM)
    FIXED_ADD(d_rgb, 2u * idx, x);
#elif defined(ATOMIC_FLOAT)
    atomicAdd(d_rgb.v[idx], x);
#else
    uint old = d_rgb.v[idx];
    for (;;) {
        uint prev = atomicCompSwap(d_rgb.v[idx], old, floatBitsToUint(uintBitsToFloat(old) + x));
        if (prev == old) break;
        old = prev;
    }
#endif
}

// The three channels' adds through a rolled loop: on lavapipe every atomic is a scalar
// atomic per lane (the fixed-point add two of them), and three unrolled copies were most
// of this kernel's code and of its JIT time at first use.
void add_rgb(uint g, vec3 v) {
    [[dont_unroll]] for (uint c = 0u; c < 3u; ++c) add(g + c, v[c]);
}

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
    uint base = 0u;  // per-view state and d_rgb are bound per slot
    uint hw = p.width * p.height;
    uint pix = px.y * p.width + px.x;
    float T = 0.0;
    uint last = 0u;
    vec3 dpix = vec3(0.0);
    if (inside) {
        T = final_t.v[p.slot * hw + pix];
        last = n_contrib.v[p.slot * hw + pix];
        uint img = p.slot * 3u * hw + pix;
        dpix = vec3(d_image.v[img], d_image.v[img + hw], d_image.v[img + 2u * hw]);
    }
    bool done = !inside;
    uint todo = range.y - range.x;
    uint contributor = todo;
#ifdef RASTER_BCAST
    uint sg = gl_SubgroupSize, lane = gl_SubgroupInvocationID;
    // As raster.comp's bcast form: a chunk's Gaussians that cannot reach alpha >= 1/255 at
    // any pixel of the subgroup's box are skipped (their per-pixel test fails anyway, so
    // the sums are bit for bit the same), the others visited through the ballot's bits.
    vec2 pmin = vec2(subgroupMin(pixf.x), subgroupMin(pixf.y));
    vec2 pmax = vec2(subgroupMax(pixf.x), subgroupMax(pixf.y));
    for (uint k0 = 0u; k0 < todo && subgroupAny(!done); k0 += sg) {
        // Lane c reads the (k0 + c)-th Gaussian from the back (the first one past the end).
        uint mid = U32s(p.addr_vals).v[range.y - min(k0 + lane, todo - 1u) - 1u];
        vec2 mxy = uintBitsToFloat(unpackUint2x32(U64s(p.addr_xy).v[base + mid]));
        vec4 mco = vec4(uintBitsToFloat(unpackUint2x32(U64s(p.addr_co).v[2u * (base + mid)])),
                        uintBitsToFloat(unpackUint2x32(U64s(p.addr_co).v[2u * (base + mid) + 1u])));
        uvec4 may = subgroupBallot(k0 + lane < todo && splat_may_contribute(mxy, mco, pmin, pmax));
        for (uint wd = 0u; wd < 2u; ++wd) {
            uint bits = wd == 0u ? may.x : may.y;
            while (bits != 0u) {
                uint c = 32u * wd + uint(findLSB(bits));
                bits &= bits - 1u;
                // Uniform control flow to the subgroup operations: the skips of the
                // portable loop are flags here.
                vec2 gxy = subgroupBroadcast(mxy, c);
                vec4 co = subgroupBroadcast(mco, c);
                uint id = subgroupBroadcast(mid, c);
                // The portable loop's count after its decrement for this Gaussian (every
                // lane not done has decremented it once per Gaussian before).
                uint contributor_c = todo - (k0 + c) - 1u;
                bool act = !done && contributor_c < last;
                vec2 d = gxy - pixf;
                float power = splat_power(co.xyz, d.x, d.y);
                act = act && power <= 0.0;
                float alpha = min(0.99, co.w * exp(power));
                act = act && alpha >= 1.0 / 255.0;
                if (act) {
                    T = T / (1.0 - alpha);
                    float w = alpha * T;
                    uint g = (base + id) * 3u;
                    add_rgb(g, w * dpix);
                    if (contributor_c == 0u) done = true;
                }
            }
        }
    }
#else
    for (uint done_n = 0u; done_n < todo; done_n += 256u) {
        barrier();
        uint j = done_n + rank;
        if (j < todo) {
            uint id = vals.v[range.y - j - 1u];
            s_id[rank] = id;
            s_xy[rank] = xy.v[base + id];
            s_co[rank] = conic_opacity.v[base + id];
        }
        barrier();
        uint cnt = min(256u, todo - done_n);
        for (uint k = 0u; !done && k < cnt; ++k) {
            contributor--;
            if (contributor >= last) continue;
            vec2 d = s_xy[k] - pixf;
            vec4 co = s_co[k];
            float power = splat_power(co.xyz, d.x, d.y);
            if (power > 0.0) continue;
            float alpha = min(0.99, co.w * exp(power));
            if (alpha < 1.0 / 255.0) continue;
            T = T / (1.0 - alpha);
            float w = alpha * T;
            uint g = (base + s_id[k]) * 3u;
            add_rgb(g, w * dpix);
            if (contributor == 0u) done = true;
        }
    }
#endif
}
