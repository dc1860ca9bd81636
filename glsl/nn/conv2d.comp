#version 450
// 2-D convolution forward as an implicit GEMM (NCHW, no im2col buffer):
//   y[n, co, oy, ox] = bias[co] + (ACC ? y : 0)
//                    + sum_{ci, ky, kx} w[co, ci, ky, kx] * x[n, ci, oy*S - pad_top + ky, ox*S - pad_left + kx]
// (taps outside the image read 0, so padding may be asymmetric: the VAE's (0,1,0,1)).
// GEMM view per image: M = output channels, N = output pixels, K = Cin*KH*KW.
//
// Same register tiling as core/gemm: a subgroup owns SG output channels x SG*TN pixels;
// each lane loads one weight (its channel) and TN input taps (its pixels) per k, and
// the weights are shared through subgroupBroadcast (on llvmpipe a subgroup is one SIMD
// register, so this stays in registers; shared-memory tiles would be scalarised).
// The taps loop runs outermost so that bounds checks are hoisted out of the channel loop.
//
// Bindings cover one chunk (the op splits work over images and channels to respect
// maxStorageBufferRange): x holds `cin` channels starting at global channel ci_base,
// y holds `cout` channels starting at co_base; w and bias are whole.
//
// Tier variants (TILE_SIMT `tiled`, TILE_COOPMAT `coopmat`) run the same GEMM view through
// include/tile_mma.glsl: A = the weights (row co, k = ci*KH*KW + tap, contiguous), B = the
// implicit im2col of x (k, pixel), decoded per element; bias and accumulate in the epilogue.
// @variant f16: STORAGE_F16
// @variant tiled: TILE_SIMT
// @variant tiled_f16: TILE_SIMT STORAGE_F16
// @variant coopmat_emu: TILE_COOPMAT
// @variant coopmat_emu_f16: TILE_COOPMAT STORAGE_F16
// @variant coopmat: TILE_COOPMAT TILE_MMA_KHR
// @variant coopmat_f16: TILE_COOPMAT TILE_MMA_KHR STORAGE_F16
// @variant bda: CONV_BDA
// @variant bda_f16: CONV_BDA STORAGE_F16
// @variant bda_pair3: CONV_BDA CONV_PAIR3
//
// CONV_BDA (`bda`): the portable tiling, x and w read through buffer device addresses
// (Graph::dispatch_addressed; see core/gemm.comp): vector gathers on lavapipe. Taps
// outside the image load a valid element and are zeroed by a select, never a branch.
//
// CONV_PAIR3 (`bda_pair3`, f32): the 3x3, stride-1 convolutions with one column of padding
// on each side (every 3x3 convolution of the VAE and the UNet), on images whose width is a
// multiple of TN. Each lane owns TN horizontally adjacent output pixels of one row and reads
// the input row they need, x[ox0 - 1 .. ox0 + TN], as aligned 64-bit pairs: TN/2 + 2 loads
// per input channel and kernel row for TN pixels and three taps, against 3*TN in `bda`. On lavapipe every load whose address differs
// across lanes is a gather instruction, and on CPUs with the gather-data-sampling
// microcode fix one costs about as much as 30-40 cycles whatever its width: the
// portable convolution is bound by their count, not by its arithmetic. The forward also
// takes the stride-2 3x3 convolutions (the downsamplers; PAIR_S2, below).
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_KHR_shader_subgroup_shuffle_relative : require
#include "common.glsl"

#if !defined(TILE_SIMT) && !defined(TILE_COOPMAT)
layout(constant_id = 0) const uint SG = 8;
layout(constant_id = 1) const uint NSUB = 8;
layout(constant_id = 2) const uint TN = 4;
#endif
#if defined(TILE_SIMT) || defined(TILE_COOPMAT)
layout(constant_id = 3) const uint KH = 3;
layout(constant_id = 4) const uint KW = 3;
layout(constant_id = 5) const uint S = 1;
#else
// The portable variants take the kernel size and stride from the push constants: their
// tap loops stay loops either way (the unrolled channel block is the body), so one
// pipeline serves every convolution shape; on lavapipe each pipeline is about a second
// and a half of JIT at first use. The tile tiers decode k per element, where constant
// divisors are cheaper.
#define KH p.kh
#define KW p.kw
#define S p.s
#endif
layout(local_size_x_id = 6) in;                  // = SG * NSUB (spec name local_size_x)

#ifdef CONV_BDA
#define CONV_CB 4u
#extension GL_EXT_control_flow_attributes : require
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 2) readonly buffer Elems { STORE_T v[]; };
#else
layout(binding = 0) readonly buffer X { STORE_T v[]; } x;
#endif
#if defined(TILE_SIMT) || defined(TILE_COOPMAT)
// The tile tiers stage the weights (A, contiguous along k) with vec4 / f16vec4 loads where
// aligned (tile_mma.glsl's TILE_VEC4_A): element i is component i % 4 of vector i / 4.
#ifdef STORAGE_F16
layout(binding = 1) readonly buffer Wt { f16vec4 v[]; } w;
#else
layout(binding = 1) readonly buffer Wt { vec4 v[]; } w;
#endif
#elif !defined(CONV_BDA)
layout(binding = 1) readonly buffer Wt { STORE_T v[]; } w;
#endif
layout(binding = 2) readonly buffer Bias { STORE_T v[]; } bias;
layout(binding = 3) buffer Y { STORE_T v[]; } y;

layout(push_constant) uniform Push {
#ifdef CONV_BDA
    uint64_t addr_x; uint64_t addr_w;
#endif
    uint cin; uint h; uint w_; uint cout; uint ho; uint wo;
    int pad_top; int pad_left;
    uint cin_total; uint ci_base; uint co_base;
    uint x_img_stride; uint y_img_stride;
    uint has_bias; uint accumulate;
    uint kh; uint kw; uint s;   // kernel size and stride (the portable variants' only)
#ifdef CONV_BDA
    // accumulate bit 1 (CONV_PAIR3 only): + this tensor's element at y's index, after
    // y's own (bit 0): a resnet's shortcut, added in the epilogue instead of by a pass of
    // its own, in the last input-channel chunk.
    uint64_t addr_res;
#endif
} p;
#ifdef CONV_BDA
#define LOAD_X(i_) float(Elems(p.addr_x).v[i_])
#define LOAD_W(i_) float(Elems(p.addr_w).v[i_])
#ifdef CONV_PAIR3
layout(buffer_reference, std430, buffer_reference_align = 8) readonly buffer Pairs { uint64_t v[]; };
// Elements e and e + 1 of x (e even: the op checks that every pair is 8-byte aligned).
vec2 load_pair(uint e) { return uintBitsToFloat(unpackUint2x32(Pairs(p.addr_x).v[e >> 1u])); }
// Weights e, e + 1, e + 2 (one kernel row) from the two aligned pairs that hold them:
// two gathers on lavapipe where three element loads were three. The op checks that w is
// 8-byte aligned and has an even number of elements, so the second pair of a row that
// starts at an even e (never the tensor's last row: its e is odd) stays inside w.
void load_w3(uint e, out float w0, out float w1, out float w2) {
    vec2 p0 = uintBitsToFloat(unpackUint2x32(Pairs(p.addr_w).v[e >> 1u]));
    vec2 p1 = uintBitsToFloat(unpackUint2x32(Pairs(p.addr_w).v[(e >> 1u) + 1u]));
    bool odd = (e & 1u) != 0u;
    w0 = odd ? p0.y : p0.x;
    w1 = odd ? p1.x : p0.y;
    w2 = odd ? p1.y : p1.x;
}
#endif
#else
#define LOAD_X(i_) float(x.v[i_])
#define LOAD_W(i_) float(w.v[i_])
#endif

#if defined(TILE_SIMT) || defined(TILE_COOPMAT)
const uint KTAPS = KH * KW;
const bool TILE_A_K_FAST = true;
const bool TILE_B_N_FAST = true;
uint g_xb, g_yb;
uint tile_a_index(uint m, uint k) { return ((p.co_base + m) * p.cin_total + p.ci_base) * KTAPS + k; }
float tile_load_a(uint m, uint k) { uint i = tile_a_index(m, k); return float(w.v[i >> 2u][i & 3u]); }
#define TILE_VEC4_A
bool tile_a4_ok(uint m, uint k) { return (tile_a_index(m, k) & 3u) == 0u; }
vec4 tile_load_a4(uint m, uint k) { return vec4(w.v[tile_a_index(m, k) >> 2u]); }
float tile_load_b(uint k, uint n) {
    uint ci = k / KTAPS, tap = k % KTAPS;
    int iy = int((n / p.wo) * S) - p.pad_top + int(tap / KW);
    int ix = int((n % p.wo) * S) - p.pad_left + int(tap % KW);
    if (iy < 0 || ix < 0 || iy >= int(p.h) || ix >= int(p.w_)) return 0.0;
    return float(x.v[g_xb + ci * (p.h * p.w_) + uint(iy) * p.w_ + uint(ix)]);
}
void tile_store_c(uint m, uint n, float acc) {
    uint yi = g_yb + m * (p.ho * p.wo) + n;
    float v = acc;
    if (p.has_bias != 0u) v += float(bias.v[p.co_base + m]);
    if (p.accumulate != 0u) v += float(y.v[yi]);
    y.v[yi] = TO_STORE(v);
}
#include "tile_mma.glsl"

void main() {
    g_xb = gl_WorkGroupID.z * p.x_img_stride;
    g_yb = gl_WorkGroupID.z * p.y_img_stride;
    tile_mma(gl_WorkGroupID.y * BM, gl_WorkGroupID.x * BN, p.cout, p.ho * p.wo, p.cin * KTAPS);
}
#elif defined(CONV_PAIR3)
// Output channels per lane: each lane reads the weights of RPL channels (lane, SG + lane,
// ...), so a subgroup owns SG * RPL channels and every input pair feeds RPL times the
// multiply-adds (see core/gemm.comp's RPL).
layout(constant_id = 7) const uint RPL = 1;
// PAIR_S2: the stride-2 3x3 convolutions (the downsamplers) with a left padding of 0 or 1
// on an even width, wo a multiple of TN (the op checks): a lane's TN outputs read the
// input row's 2 TN + 1 columns from 2 ox0 - pad_left as TN + 1 aligned pairs from
// 2 ox0 - 2 pad_left, against 3 TN element loads in `bda`.
layout(constant_id = 8) const bool PAIR_S2 = false;
void main() {
    uint lane = gl_SubgroupInvocationID;
    const uint ROWS_SG = SG * RPL;
    uint m0 = (gl_WorkGroupID.y * NSUB + gl_SubgroupID) * ROWS_SG;
    uint n0 = gl_WorkGroupID.x * (SG * TN);
    if (m0 >= p.cout) return;  // uniform over the subgroup, no barrier (see below)
    uint npix = p.ho * p.wo;   // wo a multiple of TN (== w at stride 1; the op checks)
    uint hw = p.h * p.w_;
    uint xb = gl_WorkGroupID.z * p.x_img_stride;
    const uint TP = TN / 2u;   // pixel pairs per lane

    float acc[ROWS_SG][TN];
    [[unroll]] for (uint r = 0u; r < ROWS_SG; ++r)
        [[unroll]] for (uint t = 0u; t < TN; ++t) acc[r][t] = 0.0;

    // The lane's TN pixels q0 .. q0 + TN - 1 lie in one row (TN divides the width).
    uint q0 = n0 + TN * lane;
    bool pix_ok = q0 < npix;
    int oy = pix_ok ? int(q0 / p.wo) : 0;
    uint ox0 = pix_ok ? q0 % p.wo : 0u;
    bool l_ok = ox0 > 0u;              // x[ox0 - 1] exists (else it is the left padding)
    bool r_ok = ox0 + TN < p.w_;       // x[ox0 + TN] exists
    bool first = lane == 0u, last = lane == SG - 1u;
    // Rows past cout read the last row: they feed only accumulators never stored.
    uint w_row[RPL];
    [[unroll]] for (uint q = 0u; q < RPL; ++q)
        w_row[q] = ((p.co_base + min(m0 + q * SG + lane, p.cout - 1u)) * p.cin_total + p.ci_base) * 9u;

    if (PAIR_S2) {
        for (uint ky = 0u; ky < 3u; ++ky) {
            int iy = 2 * oy - p.pad_top + int(ky);
            bool ok = pix_ok && iy >= 0 && iy < int(p.h);
            uint row = xb + uint(clamp(iy, 0, int(p.h) - 1)) * p.w_;
            int a = 2 * int(ox0) - 2 * p.pad_left;  // the first pair's column (even)
            // Pair t (columns a + 2t, a + 2t + 1) lies in the row or wholly in the padding.
            uint poff[TN + 1u];
            bool pok[TN + 1u];
            [[unroll]] for (uint t = 0u; t <= TN; ++t) {
                int col = a + 2 * int(t);
                pok[t] = ok && col >= 0 && col + 1 < int(p.w_);
                poff[t] = row + uint(clamp(col, 0, int(p.w_) - 2));
            }
            bool sh = p.pad_left != 0;
            uint wi[RPL];
            [[unroll]] for (uint q = 0u; q < RPL; ++q) wi[q] = w_row[q] + ky * 3u;
            for (uint ci = 0u; ci < p.cin; ++ci) {
                float a0[RPL], a1[RPL], a2[RPL];
                [[unroll]] for (uint q = 0u; q < RPL; ++q) {
                    load_w3(wi[q], a0[q], a1[q], a2[q]);
                    wi[q] += 9u;
                }
                float wb[2u * TN + 2u];
                [[unroll]] for (uint t = 0u; t <= TN; ++t) {
                    vec2 v = load_pair(poff[t]);
                    wb[2u * t] = pok[t] ? v.x : 0.0;
                    wb[2u * t + 1u] = pok[t] ? v.y : 0.0;
                    poff[t] += hw;
                }
                // b[j] = x[2 ox0 - pad_left + j]: output i takes b[2i + kx] through tap kx.
                float b[2u * TN + 1u];
                [[unroll]] for (uint j = 0u; j <= 2u * TN; ++j) b[j] = sh ? wb[j + 1u] : wb[j];
                [[unroll]] for (uint q = 0u; q < RPL; ++q)
                    [[unroll]] for (uint r = 0u; r < SG; ++r) {
                        float w0 = subgroupBroadcast(a0[q], r), w1 = subgroupBroadcast(a1[q], r), w2 = subgroupBroadcast(a2[q], r);
                        [[unroll]] for (uint i = 0u; i < TN; ++i)
                            acc[q * SG + r][i] = fma(w0, b[2u * i], fma(w1, b[2u * i + 1u], fma(w2, b[2u * i + 2u], acc[q * SG + r][i])));
                    }
            }
        }
    } else
    for (uint ky = 0u; ky < 3u; ++ky) {
        int iy = oy - p.pad_top + int(ky);
        bool ok = pix_ok && iy >= 0 && iy < int(p.h);
        uint c_off = xb + uint(clamp(iy, 0, int(p.h) - 1)) * p.w_ + ox0;
        // The first lane's left pair, the last lane's right pair (a valid pair where the
        // image ends there).
        uint e_off = first ? (l_ok ? c_off - 2u : c_off) : (last && r_ok ? c_off + TN : c_off);
        uint wi[RPL];
        [[unroll]] for (uint q = 0u; q < RPL; ++q) wi[q] = w_row[q] + ky * 3u;
        for (uint ci = 0u; ci < p.cin; ++ci) {
            float a0[RPL], a1[RPL], a2[RPL];
            [[unroll]] for (uint q = 0u; q < RPL; ++q) {
                load_w3(wi[q], a0[q], a1[q], a2[q]);
                wi[q] += 9u;
            }
            // b[j] = x[ox0 + j - 1] for j in 0..TN+1, zero outside the image: TP pair loads
            // for the lane's TN pixels and one for the ends. A lane's neighbours in its row
            // are the lanes beside it (their pixels adjoin), so x[ox0 - 1] and x[ox0 + TN]
            // come from them by shuffles; only the subgroup's first and last lanes load
            // theirs, from one pair load (the left one's pair, or the right one's).
            float b[TN + 2u];
            [[unroll]] for (uint t = 0u; t < TP; ++t) {
                vec2 c = load_pair(c_off + 2u * t);
                b[1u + 2u * t] = ok ? c.x : 0.0;
                b[2u + 2u * t] = ok ? c.y : 0.0;
            }
            vec2 e = load_pair(e_off);
            float left = subgroupShuffleUp(b[TN], 1u), right = subgroupShuffleDown(b[1], 1u);
            b[0] = l_ok ? (first ? (ok ? e.y : 0.0) : left) : 0.0;
            b[TN + 1u] = r_ok ? (last ? (ok ? e.x : 0.0) : right) : 0.0;
            c_off += hw; e_off += hw;
            [[unroll]] for (uint q = 0u; q < RPL; ++q)
                [[unroll]] for (uint r = 0u; r < SG; ++r) {
                    float w0 = subgroupBroadcast(a0[q], r), w1 = subgroupBroadcast(a1[q], r), w2 = subgroupBroadcast(a2[q], r);
                    [[unroll]] for (uint i = 0u; i < TN; ++i)
                        acc[q * SG + r][i] = fma(w0, b[i], fma(w1, b[i + 1u], fma(w2, b[i + 2u], acc[q * SG + r][i])));
                }
        }
    }

    uint yb = gl_WorkGroupID.z * p.y_img_stride;
    if (!pix_ok) return;  // after the last subgroup operation
    // Rolled (see TILE_SHIFT_ROWS in common.glsl): row r's values are at acc[0].
    uint rows = min(ROWS_SG, p.cout - m0);
    [[dont_unroll]] for (uint r = 0u; r < rows; ++r) {
        uint m = m0 + r;
        float bsv = p.has_bias != 0u ? float(bias.v[p.co_base + m]) : 0.0;
        float v[TN];
        [[unroll]] for (uint i = 0u; i < TN; ++i) v[i] = acc[0][i];
        uint yi = yb + m * npix + q0;
        [[dont_unroll]] for (uint i = 0u; i < TN; ++i) {
            float o = v[0] + bsv;
            if ((p.accumulate & 1u) != 0u) o += float(y.v[yi + i]);
            if ((p.accumulate & 2u) != 0u) o += float(Elems(p.addr_res).v[yi + i]);
            y.v[yi + i] = TO_STORE(o);
            TILE_SHIFT(v, TN);
        }
        TILE_SHIFT_ROWS(acc, ROWS_SG, TN);
    }
}
#else
void main() {
    uint lane = gl_SubgroupInvocationID;
    uint sub = gl_SubgroupID;
    uint img = gl_WorkGroupID.z;
    uint m0 = (gl_WorkGroupID.y * NSUB + sub) * SG;
    uint n0 = gl_WorkGroupID.x * (SG * TN);
    // A subgroup whose channel rows all lie past the last one has nothing to do (no
    // barrier follows; the return is uniform over the subgroup): the workgroup's
    // NSUB * SG channels outnumber small layers' (32 in the demo VAE, 3 in a
    // conv_in's input gradient), and lavapipe runs every subgroup it is given.
    if (m0 >= p.cout) return;
    uint npix = p.ho * p.wo;
    uint hw = p.h * p.w_;
    uint xb = img * p.x_img_stride;

    float acc[SG][TN];
    for (uint r = 0u; r < SG; ++r)
        for (uint t = 0u; t < TN; ++t) acc[r][t] = 0.0;

    int iy0[TN]; int ix0[TN]; bool pix_ok[TN];
    for (uint t = 0u; t < TN; ++t) {
        uint q = n0 + lane + SG * t;
        pix_ok[t] = q < npix;
        uint oy = pix_ok[t] ? q / p.wo : 0u;
        uint ox = pix_ok[t] ? q % p.wo : 0u;
        iy0[t] = int(oy * S) - p.pad_top;
        ix0[t] = int(ox * S) - p.pad_left;
    }

    uint co = m0 + lane;
    bool row_ok = co < p.cout;
    uint ktaps = KH * KW;
    // weight index of (co_base + co, ci_base + ci, tap)
#ifdef CONV_BDA
    // Rows past cout read the last row: they feed only accumulators never stored.
    uint w_row = ((p.co_base + min(co, p.cout - 1u)) * p.cin_total + p.ci_base) * ktaps;
#else
    uint w_row = row_ok ? ((p.co_base + co) * p.cin_total + p.ci_base) * ktaps : 0u;
#endif

    for (uint ky = 0u; ky < KH; ++ky) {
        for (uint kx = 0u; kx < KW; ++kx) {
            bool ok[TN]; uint off[TN];
            for (uint t = 0u; t < TN; ++t) {
                int iy = iy0[t] + int(ky);
                int ix = ix0[t] + int(kx);
                ok[t] = pix_ok[t] && iy >= 0 && iy < int(p.h) && ix >= 0 && ix < int(p.w_);
                off[t] = ok[t] ? xb + uint(iy) * p.w_ + uint(ix) : 0u;
            }
            uint wi = w_row + ky * KW + kx;
#ifdef CONV_BDA
            // Blocks of CONV_CB input channels, unrolled, summed into block-local values
            // that reach the accumulators once per block (see core/gemm.comp: on
            // llvmpipe each update of a loop-carried value is blended with the loop
            // mask). Channels past cin get a zero weight.
            for (uint ci0 = 0u; ci0 < p.cin; ci0 += CONV_CB) {
                float part[SG][TN];
                [[unroll]] for (uint j = 0u; j < CONV_CB; ++j) {
                    uint ci = min(ci0 + j, p.cin - 1u);
                    float wv = LOAD_W(wi + ci * ktaps);
                    float av = ci0 + j < p.cin ? wv : 0.0;
                    float bv[TN];
                    [[unroll]] for (uint t = 0u; t < TN; ++t) {
                        float xv = LOAD_X(off[t] + ci * hw);
                        bv[t] = ok[t] ? xv : 0.0;
                    }
                    [[unroll]] for (uint r = 0u; r < SG; ++r) {
                        float ar = subgroupBroadcast(av, r);
                        [[unroll]] for (uint t = 0u; t < TN; ++t) part[r][t] = j == 0u ? ar * bv[t] : fma(ar, bv[t], part[r][t]);
                    }
                }
                [[unroll]] for (uint r = 0u; r < SG; ++r)
                    [[unroll]] for (uint t = 0u; t < TN; ++t) acc[r][t] += part[r][t];
            }
#else
            for (uint ci = 0u; ci < p.cin; ++ci) {
                float av = row_ok ? LOAD_W(wi) : 0.0;
                wi += ktaps;
                float bv[TN];
                for (uint t = 0u; t < TN; ++t) bv[t] = ok[t] ? LOAD_X(off[t]) : 0.0;
                for (uint t = 0u; t < TN; ++t) off[t] += hw;
                for (uint r = 0u; r < SG; ++r) {
                    float ar = subgroupBroadcast(av, r);
                    for (uint t = 0u; t < TN; ++t) acc[r][t] = fma(ar, bv[t], acc[r][t]);
                }
            }
#endif
        }
    }

    uint yb = img * p.y_img_stride;
    uint rows = min(SG, p.cout - m0);
    [[dont_unroll]] for (uint r = 0u; r < rows; ++r) {
        uint m = m0 + r;
        float bsv = p.has_bias != 0u ? float(bias.v[p.co_base + m]) : 0.0;
        float v[TN];
        [[unroll]] for (uint t = 0u; t < TN; ++t) v[t] = acc[0][t];
        [[dont_unroll]] for (uint t = 0u; t < TN; ++t) {
            uint q = n0 + lane + SG * t;
            if (q < npix) {
                uint yi = yb + m * npix + q;
                float o = v[0] + bsv;
                if (p.accumulate != 0u) o += float(y.v[yi]);
                y.v[yi] = TO_STORE(o);
            }
            TILE_SHIFT(v, TN);
        }
        TILE_SHIFT_ROWS(acc, SG, TN);
    }
}
#endif
