#version 450
// 2-D convolution, gradient with respect to the input (weights are frozen: no weight
// gradient exists). The transposed convolution as an implicit GEMM per image:
//   dx[n, ci, iy, ix] = (ACC ? dx : 0) + sum_{co, ky, kx} w[co, ci, ky, kx] * dy[n, co, oy, ox]
//   where oy*S = iy + pad_top - ky and ox*S = ix + pad_left - kx (integral, in range).
// M = input channels, N = input pixels, K = Cout*KH*KW; register tiling as in conv2d.comp.
// For stride S > 1 the op dispatches once per pixel phase (iy mod S, ix mod S): within a
// phase only the taps with ky ≡ iy + pad_top (mod S) contribute, so the tap loops step
// by S and no lane multiplies zeros (a 4x saving for stride 2).
//
// Bindings cover one chunk: dy holds `cout` channels starting at co_base, dx holds `cin`
// channels starting at ci_base.
//
// Tier variants (TILE_SIMT `tiled`, TILE_COOPMAT `coopmat`) run the same per-phase GEMM
// through include/tile_mma.glsl: A = w (row ci, k = co * NT + phase tap), B = the gathered
// dy (k, phase pixel); only the NT = ceil((KH-ky0)/S) * ceil((KW-kx0)/S) taps of the phase
// enter K, so stride 2 multiplies no zeros here either.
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
// CONV_BDA (`bda`): the portable tiling, dy and w read through buffer device addresses
// in unrolled blocks of output channels (see conv2d.comp and core/gemm.comp).
//
// CONV_PAIR3 (`bda_pair3`, f32): 3x3, stride 1, one column of padding on each side, a
// width that TN divides: each lane owns TN adjacent input pixels of one row and reads the
// dy row they need as aligned 64-bit pairs, TN/2 + 2 loads per output channel and kernel
// row (see conv2d.comp). Also the stride-2 3x3 gradients per pixel phase (PAIR_S2, below).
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
// Kernel size and stride from the push constants in the portable variants (one pipeline
// for every shape; see conv2d.comp).
#define KH p.kh
#define KW p.kw
#define S p.s
#endif
layout(local_size_x_id = 6) in;

#ifdef CONV_BDA
#define CONV_CB 4u
#extension GL_EXT_control_flow_attributes : require
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 2) readonly buffer Elems { STORE_T v[]; };
#else
layout(binding = 0) readonly buffer DY { STORE_T v[]; } dy;
layout(binding = 1) readonly buffer Wt { STORE_T v[]; } w;
#endif
layout(binding = 2) buffer DX { STORE_T v[]; } dx;

layout(push_constant) uniform Push {
#ifdef CONV_BDA
    uint64_t addr_dy; uint64_t addr_w;
#endif
    uint cin; uint h; uint w_; uint cout; uint ho; uint wo;
    int pad_top; int pad_left;
    uint cin_total; uint ci_base; uint co_base;
    uint dy_img_stride; uint dx_img_stride;
    uint accumulate;
    uint py; uint px; uint hc; uint wc;   // this dispatch's phase and its pixel grid
    uint kh; uint kw; uint s;             // kernel size and stride (the portable variants' only)
#ifdef CONV_BDA
    uint pad_;
#endif
} p;
#ifdef CONV_BDA
#define LOAD_DY(i_) float(Elems(p.addr_dy).v[i_])
#define LOAD_W(i_) float(Elems(p.addr_w).v[i_])
#ifdef CONV_PAIR3
layout(buffer_reference, std430, buffer_reference_align = 8) readonly buffer Pairs { uint64_t v[]; };
// Elements e and e + 1 of dy (e even: the op checks that every pair is 8-byte aligned).
vec2 load_pair(uint e) { return uintBitsToFloat(unpackUint2x32(Pairs(p.addr_dy).v[e >> 1u])); }
// Weights e, e + 1, e + 2 (one kernel row) from the two aligned pairs that hold them (see
// nn/conv2d.comp: w 8-byte aligned with an even number of elements, the op checks).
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
#define LOAD_DY(i_) float(dy.v[i_])
#define LOAD_W(i_) float(w.v[i_])
#endif

#if defined(TILE_SIMT) || defined(TILE_COOPMAT)
const uint KTAPS = KH * KW;
// A's m (ci) has stride KTAPS, its k strides over co: m is the nearer-contiguous index.
const bool TILE_A_K_FAST = false;
const bool TILE_B_N_FAST = true;
uint g_yb, g_xb, g_ky0, g_kx0, g_nkx, g_nt;
// Phase tap t of the K index: (co, ky, kx).
void phase_tap(uint k, out uint co, out uint ky, out uint kx) {
    co = k / g_nt;
    uint t = k % g_nt;
    ky = g_ky0 + (t / g_nkx) * S;
    kx = g_kx0 + (t % g_nkx) * S;
}
float tile_load_a(uint m, uint k) {
    uint co, ky, kx;
    phase_tap(k, co, ky, kx);
    return float(w.v[((p.co_base + co) * p.cin_total + p.ci_base + m) * KTAPS + ky * KW + kx]);
}
float tile_load_b(uint k, uint n) {
    uint co, ky, kx;
    phase_tap(k, co, ky, kx);
    // ny = iy + pad_top - ky is a multiple of S by the choice of ky0 (the phase).
    int ny = int((n / p.wc) * S + p.py) + p.pad_top - int(ky);
    int nx = int((n % p.wc) * S + p.px) + p.pad_left - int(kx);
    if (ny < 0 || nx < 0) return 0.0;
    uint oy = uint(ny) / S, ox = uint(nx) / S;
    if (oy >= p.ho || ox >= p.wo) return 0.0;
    return float(dy.v[g_yb + co * (p.ho * p.wo) + oy * p.wo + ox]);
}
void tile_store_c(uint m, uint n, float acc) {
    uint iy = (n / p.wc) * S + p.py, ix = (n % p.wc) * S + p.px;
    uint xi = g_xb + m * (p.h * p.w_) + iy * p.w_ + ix;
    float v = acc;
    if (p.accumulate != 0u) v += float(dx.v[xi]);
    dx.v[xi] = TO_STORE(v);
}
#include "tile_mma.glsl"

void main() {
    g_yb = gl_WorkGroupID.z * p.dy_img_stride;
    g_xb = gl_WorkGroupID.z * p.dx_img_stride;
    g_ky0 = (p.py + uint(p.pad_top)) % S;
    g_kx0 = (p.px + uint(p.pad_left)) % S;
    uint nky = g_ky0 < KH ? (KH - g_ky0 + S - 1u) / S : 0u;
    g_nkx = g_kx0 < KW ? (KW - g_kx0 + S - 1u) / S : 0u;
    g_nt = nky * g_nkx;
    tile_mma(gl_WorkGroupID.y * BM, gl_WorkGroupID.x * BN, p.cin, p.hc * p.wc, p.cout * g_nt);
}
#elif defined(CONV_PAIR3)
// Input channels per lane: each lane reads the weights of RPL channels (lane, SG + lane,
// ...), so a subgroup owns SG * RPL channels and every dy pair feeds RPL times the
// multiply-adds (see nn/conv2d.comp's RPL).
layout(constant_id = 7) const uint RPL = 1;
// PAIR_S2: the stride-2 3x3 input gradient (the downsamplers'), one dispatch per pixel
// phase (py, px) as in `bda`, with a left padding of 0 or 1 and a phase width wc that TN
// divides (the op checks). Phase pixel (qy, qx) is dx pixel (2 qy + py, 2 qx + px); its
// taps are ky = ky0 + 2 jy and kx = kx0 + 2 jx, with ky0 = (py + pad_top) % 2 and
// cy = (py + pad_top) / 2 (likewise x), and read dy[qy + cy - jy][qx + cx - jx]. A lane's
// TN phase pixels read the TN + 1 dy columns they need as TP + 1 aligned pairs. S2_X =
// px + pad_left fixes kx0, cx and the number of x taps at compile time (one pipeline per
// value, at most 3), so no lane multiplies a tap the phase does not have.
layout(constant_id = 8) const bool PAIR_S2 = false;
layout(constant_id = 9) const uint S2_X = 0;
void main() {
    uint lane = gl_SubgroupInvocationID;
    const uint ROWS_SG = SG * RPL;
    uint m0 = (gl_WorkGroupID.y * NSUB + gl_SubgroupID) * ROWS_SG;
    uint n0 = gl_WorkGroupID.x * (SG * TN);
    if (m0 >= p.cin) return;  // uniform over the subgroup, no barrier
    uint onpix = p.ho * p.wo;
    uint yb = gl_WorkGroupID.z * p.dy_img_stride;
    const uint TP = TN / 2u;  // pixel pairs per lane

    float acc[ROWS_SG][TN];
    [[unroll]] for (uint r = 0u; r < ROWS_SG; ++r)
        [[unroll]] for (uint t = 0u; t < TN; ++t) acc[r][t] = 0.0;
    // Rows past cin read the last row's weights and are never stored.
    uint co_step = p.cin_total * 9u;
    uint w_row[RPL];
    [[unroll]] for (uint q = 0u; q < RPL; ++q)
        w_row[q] = (p.co_base * p.cin_total + p.ci_base + min(m0 + q * SG + lane, p.cin - 1u)) * 9u;

    if (PAIR_S2) {
        const uint KX0 = S2_X & 1u, CX = S2_X >> 1u;
        const uint NKX = KX0 == 0u ? 2u : 1u;
        uint q0 = n0 + TN * lane;
        bool pix_ok = q0 < p.hc * p.wc;
        int qy = pix_ok ? int(q0 / p.wc) : 0;
        int qx0 = pix_ok ? int(q0 % p.wc) : 0;
        uint ky0 = (p.py + uint(p.pad_top)) & 1u;
        int cy = int((p.py + uint(p.pad_top)) >> 1u);
        uint nky = ky0 == 0u ? 2u : 1u;
        // b[m] = dy[col0 + m] (col0 even, wo even: each pair lies in the row or wholly
        // outside it, where it reads zeros); phase pixel qx0 + i takes b[i + 2 - CX - jx]
        // through tap jx.
        int col0 = qx0 - 2 + 2 * int(CX);
        uint pcol[TP + 1u];
        bool pok[TP + 1u];
        [[unroll]] for (uint j = 0u; j <= TP; ++j) {
            int col = col0 + 2 * int(j);
            pok[j] = col >= 0 && col + 1 < int(p.wo);
            pcol[j] = uint(clamp(col, 0, int(p.wo) - 2));
        }
        for (uint jy = 0u; jy < nky; ++jy) {
            int oy = qy + cy - int(jy);
            bool ok = pix_ok && oy >= 0 && oy < int(p.ho);
            uint row = yb + uint(clamp(oy, 0, int(p.ho) - 1)) * p.wo;
            uint wi[RPL];
            [[unroll]] for (uint q = 0u; q < RPL; ++q) wi[q] = w_row[q] + (ky0 + 2u * jy) * 3u + KX0;
            for (uint co = 0u; co < p.cout; ++co) {
                float a0[RPL], a1[RPL];
                [[unroll]] for (uint q = 0u; q < RPL; ++q) {
                    a0[q] = LOAD_W(wi[q]);
                    a1[q] = NKX > 1u ? LOAD_W(wi[q] + 2u) : 0.0;
                    wi[q] += co_step;
                }
                float b[2u * TP + 2u];
                [[unroll]] for (uint j = 0u; j <= TP; ++j) {
                    vec2 v = load_pair(row + pcol[j]);
                    b[2u * j] = ok && pok[j] ? v.x : 0.0;
                    b[2u * j + 1u] = ok && pok[j] ? v.y : 0.0;
                }
                row += onpix;
                [[unroll]] for (uint q = 0u; q < RPL; ++q)
                    [[unroll]] for (uint r = 0u; r < SG; ++r) {
                        float w0 = subgroupBroadcast(a0[q], r);
                        if (NKX > 1u) {
                            float w1 = subgroupBroadcast(a1[q], r);
                            [[unroll]] for (uint i = 0u; i < TN; ++i)
                                acc[q * SG + r][i] = fma(w1, b[i + 1u - CX], fma(w0, b[i + 2u - CX], acc[q * SG + r][i]));
                        } else {
                            [[unroll]] for (uint i = 0u; i < TN; ++i) acc[q * SG + r][i] = fma(w0, b[i + 2u - CX], acc[q * SG + r][i]);
                        }
                    }
            }
        }
        uint xb = gl_WorkGroupID.z * p.dx_img_stride;
        if (!pix_ok) return;  // after the last subgroup operation
        uint npix = p.h * p.w_;
        uint rows = min(ROWS_SG, p.cin - m0);
        [[dont_unroll]] for (uint r = 0u; r < rows; ++r) {
            float v[TN];
            [[unroll]] for (uint i = 0u; i < TN; ++i) v[i] = acc[0][i];
            uint xi = xb + (m0 + r) * npix + (2u * uint(qy) + p.py) * p.w_ + 2u * uint(qx0) + p.px;
            [[dont_unroll]] for (uint i = 0u; i < TN; ++i) {
                float o = v[0];
                if (p.accumulate != 0u) o += float(dx.v[xi + 2u * i]);
                dx.v[xi + 2u * i] = TO_STORE(o);
                TILE_SHIFT(v, TN);
            }
            TILE_SHIFT_ROWS(acc, ROWS_SG, TN);
        }
        return;
    }

    uint npix = p.h * p.w_;   // one phase (stride 1); wo == w, a multiple of TN (the op checks)

    // The lane's TN input pixels q0 .. q0 + TN - 1 lie in one row.
    uint q0 = n0 + TN * lane;
    bool pix_ok = q0 < npix;
    int iy = pix_ok ? int(q0 / p.w_) : 0;
    uint ix0 = pix_ok ? q0 % p.w_ : 0u;
    bool l_ok = ix0 > 0u;            // dy[ix0 - 1] exists
    bool r_ok = ix0 + TN < p.wo;     // dy[ix0 + TN] exists
    bool first = lane == 0u, last = lane == SG - 1u;
    for (uint ky = 0u; ky < 3u; ++ky) {
        int oy = iy + p.pad_top - int(ky);
        bool ok = pix_ok && oy >= 0 && oy < int(p.ho);
        uint c_off = yb + uint(clamp(oy, 0, int(p.ho) - 1)) * p.wo + ix0;
        uint e_off = first ? (l_ok ? c_off - 2u : c_off) : (last && r_ok ? c_off + TN : c_off);
        uint wi[RPL];
        [[unroll]] for (uint q = 0u; q < RPL; ++q) wi[q] = w_row[q] + ky * 3u;
        for (uint co = 0u; co < p.cout; ++co) {
            float a0[RPL], a1[RPL], a2[RPL];
            [[unroll]] for (uint q = 0u; q < RPL; ++q) {
                load_w3(wi[q], a0[q], a1[q], a2[q]);
                wi[q] += co_step;
            }
            // b[j] = dy[ix0 + j - 1], zero outside the image; input pixel ix0 + i takes
            // dy[ix0 + i + 1 - kx] = b[i + 2 - kx] through tap kx. The ends come from the
            // neighbouring lanes by shuffles, the subgroup's first and last lanes' from one
            // pair load (see nn/conv2d.comp).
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
            c_off += onpix; e_off += onpix;
            [[unroll]] for (uint q = 0u; q < RPL; ++q)
                [[unroll]] for (uint r = 0u; r < SG; ++r) {
                    float w0 = subgroupBroadcast(a0[q], r), w1 = subgroupBroadcast(a1[q], r), w2 = subgroupBroadcast(a2[q], r);
                    [[unroll]] for (uint i = 0u; i < TN; ++i)
                        acc[q * SG + r][i] = fma(w0, b[i + 2u], fma(w1, b[i + 1u], fma(w2, b[i], acc[q * SG + r][i])));
                }
        }
    }

    uint xb = gl_WorkGroupID.z * p.dx_img_stride;
    if (!pix_ok) return;  // after the last subgroup operation
    // Rolled (see TILE_SHIFT_ROWS in common.glsl): row r's values are at acc[0].
    uint rows = min(ROWS_SG, p.cin - m0);
    [[dont_unroll]] for (uint r = 0u; r < rows; ++r) {
        float v[TN];
        [[unroll]] for (uint i = 0u; i < TN; ++i) v[i] = acc[0][i];
        uint xi = xb + (m0 + r) * npix + q0;
        [[dont_unroll]] for (uint i = 0u; i < TN; ++i) {
            float o = v[0];
            if (p.accumulate != 0u) o += float(dx.v[xi + i]);
            dx.v[xi + i] = TO_STORE(o);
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
    if (m0 >= p.cin) return;
    uint npix = p.h * p.w_;
    uint cpix = p.hc * p.wc;
    uint onpix = p.ho * p.wo;
    uint yb = img * p.dy_img_stride;

    float acc[SG][TN];
    for (uint r = 0u; r < SG; ++r)
        for (uint t = 0u; t < TN; ++t) acc[r][t] = 0.0;

    // Pixel (qy, qx) of the phase grid is input pixel (qy*S + py, qx*S + px). The phase's
    // taps are ky = ky0 + jy*S with ky0 = (py + pad_top) mod S, so iy + pad_top - ky =
    // S * (qy + cy - jy) with cy = (py + pad_top) / S: the output row is qy + cy - jy,
    // no division per tap.
    int qy[TN]; int qx[TN]; bool pix_ok[TN];
    for (uint t = 0u; t < TN; ++t) {
        uint q = n0 + lane + SG * t;
        pix_ok[t] = q < cpix;
        qy[t] = pix_ok[t] ? int(q / p.wc) : 0;
        qx[t] = pix_ok[t] ? int(q % p.wc) : 0;
    }

    uint ci = m0 + lane;
    bool row_ok = ci < p.cin;
    uint ktaps = KH * KW;
    uint co_step = p.cin_total * ktaps;

    uint ky0 = (p.py + uint(p.pad_top)) % S;
    uint kx0 = (p.px + uint(p.pad_left)) % S;
    int cy = int((p.py + uint(p.pad_top)) / S);
    int cx = int((p.px + uint(p.pad_left)) / S);
    int jy = 0;
    for (uint ky = ky0; ky < KH; ky += S, ++jy) {
        int jx = 0;
        for (uint kx = kx0; kx < KW; kx += S, ++jx) {
            bool ok[TN]; uint off[TN];
            for (uint t = 0u; t < TN; ++t) {
                int oy = qy[t] + cy - jy;
                int ox = qx[t] + cx - jx;
                ok[t] = pix_ok[t] && oy >= 0 && ox >= 0 && oy < int(p.ho) && ox < int(p.wo);
                off[t] = ok[t] ? yb + uint(oy) * p.wo + uint(ox) : 0u;
            }
            uint wi = (p.co_base * p.cin_total + p.ci_base + (row_ok ? ci : 0u)) * ktaps + ky * KW + kx;
#ifdef CONV_BDA
            // Rows past cin read row 0's weights (valid memory) and are never stored;
            // output channels past cout get a zero weight.
            for (uint co0 = 0u; co0 < p.cout; co0 += CONV_CB) {
                float part[SG][TN];
                [[unroll]] for (uint j = 0u; j < CONV_CB; ++j) {
                    uint co = min(co0 + j, p.cout - 1u);
                    float wv = LOAD_W(wi + co * co_step);
                    float av = co0 + j < p.cout ? wv : 0.0;
                    float bv[TN];
                    [[unroll]] for (uint t = 0u; t < TN; ++t) {
                        float gv = LOAD_DY(off[t] + co * onpix);
                        bv[t] = ok[t] ? gv : 0.0;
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
            for (uint co = 0u; co < p.cout; ++co) {
                float av = row_ok ? LOAD_W(wi) : 0.0;
                wi += co_step;
                float bv[TN];
                for (uint t = 0u; t < TN; ++t) bv[t] = ok[t] ? LOAD_DY(off[t]) : 0.0;
                for (uint t = 0u; t < TN; ++t) off[t] += onpix;
                for (uint r = 0u; r < SG; ++r) {
                    float ar = subgroupBroadcast(av, r);
                    for (uint t = 0u; t < TN; ++t) acc[r][t] = fma(ar, bv[t], acc[r][t]);
                }
            }
#endif
        }
    }

    uint xb = img * p.dx_img_stride;
    uint rows = min(SG, p.cin - m0);
    [[dont_unroll]] for (uint r = 0u; r < rows; ++r) {
        uint m = m0 + r;
        float v[TN];
        int vy[TN], vx[TN];
        [[unroll]] for (uint t = 0u; t < TN; ++t) { v[t] = acc[0][t]; vy[t] = qy[t]; vx[t] = qx[t]; }
        [[dont_unroll]] for (uint t = 0u; t < TN; ++t) {
            uint q = n0 + lane + SG * t;
            if (q < cpix) {
                uint xi = xb + m * npix + (uint(vy[0]) * S + p.py) * p.w_ + uint(vx[0]) * S + p.px;
                float o = v[0];
                if (p.accumulate != 0u) o += float(dx.v[xi]);
                dx.v[xi] = TO_STORE(o);
            }
            TILE_SHIFT(v, TN);
            TILE_SHIFT(vy, TN);
            TILE_SHIFT(vx, TN);
        }
        TILE_SHIFT_ROWS(acc, SG, TN);
    }
}
#endif
