#version 450
// Batched strided GEMM, portable path:
//   C[b] = alpha * op(A[b]) op(B[b]) + beta * C[b]
// op(A) is M x K (A stored M x K with leading dimension lda, or K x M when TRANS_A),
// op(B) is K x N (B stored K x N, or N x K when TRANS_B); all row-major.
//
// Register tiling without shared memory: a subgroup owns an SG x (SG*TN) tile of C. At
// every k each lane loads one element of A (its row) and TN elements of B (its
// columns), and the A values are shared through subgroupBroadcast. On llvmpipe a
// subgroup is one SIMD register, so broadcasts are register shuffles and loads stay
// vector loads; shared-memory tiles would be scalarised there. Real GPUs get faster
// variants of this op (shared-memory tiles, cooperative matrices) selected by the
// device's kernel tier; this one stays the reference every variant is tested against.
//
// Tier variants (TILE_SIMT: `tiled`, TILE_COOPMAT: `coopmat`, emulated without
// TILE_MMA_KHR) run the workgroup tile multiply of include/tile_mma.glsl; this file gives
// them only the element loads (transposes, batch offsets) and the alpha/beta epilogue.
// @variant f16: STORAGE_F16
// @variant tiled: TILE_SIMT
// @variant tiled_f16: TILE_SIMT STORAGE_F16
// @variant coopmat_emu: TILE_COOPMAT
// @variant coopmat_emu_f16: TILE_COOPMAT STORAGE_F16
// @variant coopmat: TILE_COOPMAT TILE_MMA_KHR
// @variant coopmat_f16: TILE_COOPMAT TILE_MMA_KHR STORAGE_F16
// @variant bda: GEMM_BDA
// @variant bda_f16: GEMM_BDA STORAGE_F16
// @variant bda_rows: GEMM_BDA GEMM_ROWS
// @variant bda_rows_f16: GEMM_BDA GEMM_ROWS STORAGE_F16
// @variant bda_pairs: GEMM_BDA GEMM_PAIRS
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#include "common.glsl"

#if !defined(TILE_SIMT) && !defined(TILE_COOPMAT)
layout(constant_id = 0) const uint SG = 8;        // subgroup size: rows per broadcast step
layout(constant_id = 1) const uint NSUB = 8;      // subgroups per workgroup, stacked along M
layout(constant_id = 2) const uint TN = 4;        // columns per lane
#endif
#ifdef GEMM_BDA
// A and B read through buffer device addresses (Graph::dispatch_addressed). lavapipe
// turns a pointer load whose address differs across the lanes into one vector gather,
// where a storage-buffer load is a branchy scalar load per lane (the bound check and
// the execution mask tested lane by lane). Loads use clamped indices, never a branch:
// a pointer load has no bound check, and clamped rows/columns feed only accumulators
// that are never stored.
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_control_flow_attributes : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
layout(buffer_reference, std430, buffer_reference_align = 2) readonly buffer Elems { STORE_T v[]; };
#ifdef GEMM_PAIRS
// GEMM_PAIRS (`bda_pairs`, f32; ldb and the batch stride even, B 8-byte aligned, N even
// where B is stored K x N: the op checks): each lane owns TN adjacent columns and reads B
// as aligned 64-bit pairs (one gather each on lavapipe, whatever it carries): per two k's,
// TN/2 pairs of each of the two rows (B stored K x N) or one pair (k, k + 1) of each of its
// TN columns (B stored N x K, a linear layer's weight), where the base tiling gathers each
// element. A as in the base tiling: one element per lane and k, shared by
// subgroupBroadcast.
layout(buffer_reference, std430, buffer_reference_align = 8) readonly buffer Pairs { uint64_t v[]; };
// Rows per lane: each lane reads RPL elements of A per k (rows lane, SG + lane, ...), so a
// subgroup owns SG * RPL rows and every B pair feeds RPL times as many multiply-adds.
layout(constant_id = 7) const uint RPL = 1;
// PAIR_A: A stored M x K (not transposed), lda and the batch stride even, A 8-byte aligned
// (the op checks): each lane reads its row's elements k and k + 1 as one pair, half the
// gathers of A. PAIR_TB: B is stored N x K (the op's trans_b, specialised so that the
// loop holds only the loads of B's layout).
layout(constant_id = 8) const bool PAIR_A = false;
layout(constant_id = 9) const bool PAIR_TB = false;
#endif
#ifdef GEMM_ROWS
// Each workgroup is one subgroup owning ROWS rows, and all lanes read the same A element
// (one load broadcast to the lanes); without GEMM_ROWS, the subgroupBroadcast tiling of
// the base variant.
layout(constant_id = 6) const uint ROWS = 8;
#endif
#endif
#ifndef GEMM_BDA
layout(constant_id = 3) const bool TRANS_A = false;
layout(constant_id = 4) const bool TRANS_B = false;
#endif
layout(local_size_x_id = 5) in;                  // = SG * NSUB, or the tile's threads

#if defined(TILE_SIMT) || defined(TILE_COOPMAT)
// The tile tiers stage A and B with vec4 / f16vec4 loads where aligned (tile_mma.glsl's
// TILE_VEC4_A/B), scalar loads at the edges: A and B are arrays of 4-vectors, element i
// being component i % 4 of vector i / 4.
#ifdef STORAGE_F16
#define STORE4_T f16vec4
#else
#define STORE4_T vec4
#endif
layout(binding = 0) readonly buffer A { STORE4_T v[]; } a;
layout(binding = 1) readonly buffer B { STORE4_T v[]; } b;
#define LOAD_A(i_) float(a.v[(i_) >> 2u][(i_) & 3u])
#define LOAD_B(i_) float(b.v[(i_) >> 2u][(i_) & 3u])
#elif !defined(GEMM_BDA)
layout(binding = 0) readonly buffer A { STORE_T v[]; } a;
layout(binding = 1) readonly buffer B { STORE_T v[]; } b;
#endif
layout(binding = 2) buffer C { STORE_T v[]; } c;

layout(push_constant) uniform Push {
#ifdef GEMM_BDA
    uint64_t addr_a; uint64_t addr_b;
#endif
    uint M; uint N; uint K;
    uint lda; uint ldb; uint ldc;
    uint stride_a; uint stride_b; uint stride_c;
    float alpha; float beta;
#ifdef GEMM_BDA
    // The by-address variants read the transposes here instead of specialising on them
    // (one pipeline for every layout; on lavapipe each is over a second of JIT at first
    // use): their loads go through element strides, whose choice is uniform.
    uint trans_a; uint trans_b;
    // A bias per column of C added after the product (a linear layer's; has_bias != 0),
    // by address: one pass over C fewer than a separate add.
    uint has_bias; uint64_t addr_bias;
    // An addend laid out as C (has_res != 0), by address, added last: a residual
    // connection in the epilogue instead of an add node (the same f32 adds, in order).
    uint has_res; uint pad_res_; uint64_t addr_res;
#endif
} p;

// The alpha/beta epilogue of every variant: C[base_c + m * ldc + n] from an accumulator.
// The by-address variants add `bias_v` (column n's bias, 0 without one) last.
void store_c(uint base_c, uint m, uint n, float acc, float bias_v) {
    uint ci = base_c + m * p.ldc + n;
    float v = p.alpha * acc;
    if (p.beta != 0.0) v += p.beta * float(c.v[ci]);
#ifdef GEMM_BDA
    v += bias_v;
    if (p.has_res != 0u) v += float(Elems(p.addr_res).v[ci]);
#endif
    c.v[ci] = TO_STORE(v);
}

#if defined(TILE_SIMT) || defined(TILE_COOPMAT)
uint g_base_a, g_base_b, g_base_c;
// A stored M x K is contiguous along k, stored K x M along m; likewise B.
const bool TILE_A_K_FAST = !TRANS_A;
const bool TILE_B_N_FAST = !TRANS_B;
uint tile_a_index(uint m, uint k) { return g_base_a + (TRANS_A ? k * p.lda + m : m * p.lda + k); }
uint tile_b_index(uint k, uint n) { return g_base_b + (TRANS_B ? n * p.ldb + k : k * p.ldb + n); }
float tile_load_a(uint m, uint k) { return LOAD_A(tile_a_index(m, k)); }
float tile_load_b(uint k, uint n) { return LOAD_B(tile_b_index(k, n)); }
#define TILE_VEC4_A
#define TILE_VEC4_B
bool tile_a4_ok(uint m, uint k) { return (tile_a_index(m, k) & 3u) == 0u; }
bool tile_b4_ok(uint k, uint n) { return (tile_b_index(k, n) & 3u) == 0u; }
vec4 tile_load_a4(uint m, uint k) { return vec4(a.v[tile_a_index(m, k) >> 2u]); }
vec4 tile_load_b4(uint k, uint n) { return vec4(b.v[tile_b_index(k, n) >> 2u]); }
void tile_store_c(uint m, uint n, float acc) { store_c(g_base_c, m, n, acc, 0.0); }
#include "tile_mma.glsl"

void main() {
    uint batch = gl_WorkGroupID.z;
    g_base_a = batch * p.stride_a;
    g_base_b = batch * p.stride_b;
    g_base_c = batch * p.stride_c;
    tile_mma(gl_WorkGroupID.y * BM, gl_WorkGroupID.x * BN, p.M, p.N, p.K);
}
#elif defined(GEMM_BDA)
float ld_a(uint i) { return float(Elems(p.addr_a).v[i]); }
float ld_b(uint i) { return float(Elems(p.addr_b).v[i]); }
// The biases of the lane's TN columns n0 + step * t (clamped to the last; 0 without a
// bias), loaded once before the stores rather than per stored element.
// A branch, not a select: without a bias the address is 0 and must not be read.
void col_bias(out float bb[TN], uint n0, uint step) {
    [[unroll]] for (uint t = 0u; t < TN; ++t) bb[t] = 0.0;
    if (p.has_bias != 0u) {
        [[unroll]] for (uint t = 0u; t < TN; ++t) bb[t] = float(Elems(p.addr_bias).v[min(n0 + step * t, p.N - 1u)]);
    }
}

void main() {
    uint lane = gl_SubgroupInvocationID;
    uint batch = gl_WorkGroupID.z;
    uint base_a = batch * p.stride_a;
    uint base_b = batch * p.stride_b;
    uint base_c = batch * p.stride_c;
    // Element strides: op(A)[m, k] at m * sam + k * sak, op(B)[k, n] at k * sbk + n * sbn.
    uint sam = p.trans_a != 0u ? 1u : p.lda;
    uint sak = p.trans_a != 0u ? p.lda : 1u;
    uint sbk = p.trans_b != 0u ? 1u : p.ldb;
    uint sbn = p.trans_b != 0u ? p.ldb : 1u;
    uint n0 = gl_WorkGroupID.x * (SG * TN);
#ifndef GEMM_PAIRS
    uint bcol[TN];   // B's offset of this lane's column t (clamped to the last)
    for (uint t = 0u; t < TN; ++t) bcol[t] = base_b + min(n0 + lane + SG * t, p.N - 1u) * sbn;
#endif

#if defined(GEMM_PAIRS)
    {
        const uint ROWS_SG = SG * RPL;
        uint m0 = (gl_WorkGroupID.y * NSUB + gl_SubgroupID) * ROWS_SG;
        if (m0 >= p.M) return;  // uniform over the subgroup; no barrier here
        const uint TP = TN / 2u;
        uint q0 = n0 + TN * lane;  // the lane's first column
        // B stored K x N (N even): the lane's columns of row k are pairs bq[j] of the row
        // (clamped to the row's last pair). B stored N x K: column q0 + t's elements k and
        // k + 1 are pair bc[t] + k / 2 (columns clamped to the last). Clamped columns feed
        // only accumulators that are never stored.
        uint bq[TP];
        [[unroll]] for (uint j = 0u; j < TP; ++j) bq[j] = base_b / 2u + min(q0 / 2u + j, p.N / 2u - 1u);
        uint bc[TN];
        [[unroll]] for (uint t = 0u; t < TN; ++t) bc[t] = (base_b + min(q0 + t, p.N - 1u) * p.ldb) / 2u;
        bool tb = PAIR_TB;
        uint ldp = p.ldb / 2u;
        float acc[ROWS_SG][TN];
        [[unroll]] for (uint r = 0u; r < ROWS_SG; ++r)
            [[unroll]] for (uint t = 0u; t < TN; ++t) acc[r][t] = 0.0;
        // Rows past M read the last row and are never stored.
        uint ai[RPL];
        [[unroll]] for (uint q = 0u; q < RPL; ++q) ai[q] = base_a + min(m0 + q * SG + lane, p.M - 1u) * sam;
        uint rowp = 0u;  // pair offset of row k of B (stored K x N)
        // Two k's per step: TN pairs of B either way.
        for (uint kp = 0u; kp < p.K / 2u; ++kp) {
            float a0[RPL], a1[RPL];
            [[unroll]] for (uint q = 0u; q < RPL; ++q) {
                if (PAIR_A) {
                    vec2 v = uintBitsToFloat(unpackUint2x32(Pairs(p.addr_a).v[ai[q] / 2u]));
                    a0[q] = v.x;
                    a1[q] = v.y;
                } else {
                    a0[q] = ld_a(ai[q]);
                    a1[q] = ld_a(ai[q] + sak);
                }
                ai[q] += 2u * sak;
            }
            float b0[TN], b1[TN];
            if (tb) {
                [[unroll]] for (uint t = 0u; t < TN; ++t) {
                    vec2 v = uintBitsToFloat(unpackUint2x32(Pairs(p.addr_b).v[bc[t] + kp]));
                    b0[t] = v.x;
                    b1[t] = v.y;
                }
            } else {
                [[unroll]] for (uint j = 0u; j < TP; ++j) {
                    vec2 v = uintBitsToFloat(unpackUint2x32(Pairs(p.addr_b).v[rowp + bq[j]]));
                    vec2 w = uintBitsToFloat(unpackUint2x32(Pairs(p.addr_b).v[rowp + ldp + bq[j]]));
                    b0[2u * j] = v.x;
                    b0[2u * j + 1u] = v.y;
                    b1[2u * j] = w.x;
                    b1[2u * j + 1u] = w.y;
                }
                rowp += 2u * ldp;
            }
            [[unroll]] for (uint q = 0u; q < RPL; ++q)
                [[unroll]] for (uint r = 0u; r < SG; ++r) {
                    float ar0 = subgroupBroadcast(a0[q], r), ar1 = subgroupBroadcast(a1[q], r);
                    [[unroll]] for (uint t = 0u; t < TN; ++t)
                        acc[q * SG + r][t] = fma(ar1, b1[t], fma(ar0, b0[t], acc[q * SG + r][t]));
                }
        }
        if ((p.K & 1u) != 0u) {  // the last k of an odd K, by elements
            uint k = p.K - 1u;
            float a0[RPL];
            [[unroll]] for (uint q = 0u; q < RPL; ++q) a0[q] = ld_a(ai[q]);
            float b0[TN];
            [[unroll]] for (uint t = 0u; t < TN; ++t)
                b0[t] = tb ? ld_b(2u * bc[t] + k) : ld_b(2u * (rowp + bq[t / 2u]) + (t & 1u));
            [[unroll]] for (uint q = 0u; q < RPL; ++q)
                [[unroll]] for (uint r = 0u; r < SG; ++r) {
                    float ar0 = subgroupBroadcast(a0[q], r);
                    [[unroll]] for (uint t = 0u; t < TN; ++t) acc[q * SG + r][t] = fma(ar0, b0[t], acc[q * SG + r][t]);
                }
        }
        float bb[TN];
        col_bias(bb, q0, 1u);
        // Rolled (see TILE_SHIFT_ROWS in common.glsl): row r's values are at acc[0].
        uint rows = min(ROWS_SG, p.M - m0);
        [[dont_unroll]] for (uint r = 0u; r < rows; ++r) {
            float v[TN], vb[TN];
            [[unroll]] for (uint t = 0u; t < TN; ++t) { v[t] = acc[0][t]; vb[t] = bb[t]; }
            [[dont_unroll]] for (uint t = 0u; t < TN; ++t) {
                if (q0 + t < p.N) store_c(base_c, m0 + r, q0 + t, v[0], vb[0]);
                TILE_SHIFT(v, TN);
                TILE_SHIFT(vb, TN);
            }
            TILE_SHIFT_ROWS(acc, ROWS_SG, TN);
        }
    }
#elif defined(GEMM_ROWS)
    {
        uint m0 = gl_WorkGroupID.y * ROWS;
        uint arow0[ROWS];
        for (uint r = 0u; r < ROWS; ++r) arow0[r] = base_a + min(m0 + r, p.M - 1u) * sam;
        float acc[ROWS][TN];
        for (uint r = 0u; r < ROWS; ++r)
            for (uint t = 0u; t < TN; ++t) acc[r][t] = 0.0;
        for (uint k = 0u; k < p.K; ++k) {
            float bv[TN];
            for (uint t = 0u; t < TN; ++t) bv[t] = ld_b(bcol[t] + k * sbk);
            for (uint r = 0u; r < ROWS; ++r) {
                float ar = ld_a(arow0[r] + k * sak);
                for (uint t = 0u; t < TN; ++t) acc[r][t] = fma(ar, bv[t], acc[r][t]);
            }
        }
        float bb[TN];
        col_bias(bb, n0 + lane, SG);
        uint rows = min(ROWS, p.M - m0);
        [[dont_unroll]] for (uint r = 0u; r < rows; ++r) {
            float v[TN], vb[TN];
            [[unroll]] for (uint t = 0u; t < TN; ++t) { v[t] = acc[0][t]; vb[t] = bb[t]; }
            [[dont_unroll]] for (uint t = 0u; t < TN; ++t) {
                uint n = n0 + lane + SG * t;
                if (n < p.N) store_c(base_c, m0 + r, n, v[0], vb[0]);
                TILE_SHIFT(v, TN);
                TILE_SHIFT(vb, TN);
            }
            TILE_SHIFT_ROWS(acc, ROWS, TN);
        }
    }
#else

    // Per block of SG k's, lane i holds op(A)[m0 + i, k0 + j] in arow[j] (its row
    // clamped to the last, zero past K), and row r's value at k0 + kk is lane r's
    // arow[kk]. The unrolled block sums into block-local values and adds them to the
    // accumulators once: on llvmpipe every update of a loop-carried value is blended
    // with the loop's execution mask, once per block instead of once per k.
    uint m0 = (gl_WorkGroupID.y * NSUB + gl_SubgroupID) * SG;
    if (m0 >= p.M) return;  // rows all past M (uniform over the subgroup; no barrier here)
    float acc[SG][TN];
    [[unroll]] for (uint r = 0u; r < SG; ++r)
        [[unroll]] for (uint t = 0u; t < TN; ++t) acc[r][t] = 0.0;
    uint my_row = base_a + min(m0 + lane, p.M - 1u) * sam;
    for (uint k0 = 0u; k0 < p.K; k0 += SG) {
        float arow[SG];
        [[unroll]] for (uint j = 0u; j < SG; ++j) {
            float v = ld_a(my_row + min(k0 + j, p.K - 1u) * sak);
            arow[j] = k0 + j < p.K ? v : 0.0;
        }
        float part[SG][TN];
        [[unroll]] for (uint kk = 0u; kk < SG; ++kk) {
            uint k = min(k0 + kk, p.K - 1u);
            float bv[TN];
            [[unroll]] for (uint t = 0u; t < TN; ++t) bv[t] = ld_b(bcol[t] + k * sbk);
            [[unroll]] for (uint r = 0u; r < SG; ++r) {
                float ar = subgroupBroadcast(arow[kk], r);
                [[unroll]] for (uint t = 0u; t < TN; ++t) part[r][t] = kk == 0u ? ar * bv[t] : fma(ar, bv[t], part[r][t]);
            }
        }
        [[unroll]] for (uint r = 0u; r < SG; ++r)
            [[unroll]] for (uint t = 0u; t < TN; ++t) acc[r][t] += part[r][t];
    }
    float bb[TN];
    col_bias(bb, n0 + lane, SG);
    uint rows = min(SG, p.M - m0);
    [[dont_unroll]] for (uint r = 0u; r < rows; ++r) {
        float v[TN], vb[TN];
        [[unroll]] for (uint t = 0u; t < TN; ++t) { v[t] = acc[0][t]; vb[t] = bb[t]; }
        [[dont_unroll]] for (uint t = 0u; t < TN; ++t) {
            uint n = n0 + lane + SG * t;
            if (n < p.N) store_c(base_c, m0 + r, n, v[0], vb[0]);
            TILE_SHIFT(v, TN);
            TILE_SHIFT(vb, TN);
        }
        TILE_SHIFT_ROWS(acc, SG, TN);
    }
#endif
}
#else
void main() {
    uint lane = gl_SubgroupInvocationID;
    uint sub = gl_SubgroupID;
    uint batch = gl_WorkGroupID.z;
    uint m0 = (gl_WorkGroupID.y * NSUB + sub) * SG;
    if (m0 >= p.M) return;  // rows all past M (uniform over the subgroup; no barrier here)
    uint n0 = gl_WorkGroupID.x * (SG * TN);
    uint base_a = batch * p.stride_a;
    uint base_b = batch * p.stride_b;
    uint base_c = batch * p.stride_c;

    float acc[SG][TN];
    for (uint r = 0u; r < SG; ++r)
        for (uint t = 0u; t < TN; ++t) acc[r][t] = 0.0;

    if (TRANS_A) {
        // A stored K x M: lane i reads A[k, m0 + i], contiguous across the subgroup.
        uint my_row = m0 + lane;
        bool row_ok = my_row < p.M;
        uint a_idx = base_a + my_row;
        for (uint k = 0u; k < p.K; ++k) {
            float av = row_ok ? float(a.v[a_idx]) : 0.0;
            a_idx += p.lda;
            float bv[TN];
            for (uint t = 0u; t < TN; ++t) {
                uint n = n0 + lane + SG * t;
                bv[t] = (n < p.N) ? float(b.v[base_b + (TRANS_B ? n * p.ldb + k : k * p.ldb + n)]) : 0.0;
            }
            for (uint r = 0u; r < SG; ++r) {
                float ar = subgroupBroadcast(av, r);
                for (uint t = 0u; t < TN; ++t) acc[r][t] = fma(ar, bv[t], acc[r][t]);
            }
        }
    } else {
        // A stored M x K: per block of SG k's, lane i reads A[m0 + r, k0 + i] for every
        // row r (contiguous loads, not a gather); A[m0 + r, k0 + kk] is then broadcast
        // from lane kk of row r's register.
        for (uint k0 = 0u; k0 < p.K; k0 += SG) {
            float arow[SG];
            uint kl = k0 + lane;
            for (uint r = 0u; r < SG; ++r) {
                uint m = m0 + r;
                arow[r] = (m < p.M && kl < p.K) ? float(a.v[base_a + m * p.lda + kl]) : 0.0;
            }
            uint kend = min(SG, p.K - k0);
            for (uint kk = 0u; kk < kend; ++kk) {
                uint k = k0 + kk;
                float bv[TN];
                for (uint t = 0u; t < TN; ++t) {
                    uint n = n0 + lane + SG * t;
                    bv[t] = (n < p.N) ? float(b.v[base_b + (TRANS_B ? n * p.ldb + k : k * p.ldb + n)]) : 0.0;
                }
                for (uint r = 0u; r < SG; ++r) {
                    float ar = subgroupBroadcast(arow[r], kk);
                    for (uint t = 0u; t < TN; ++t) acc[r][t] = fma(ar, bv[t], acc[r][t]);
                }
            }
        }
    }

    uint rows = min(SG, p.M - m0);
    [[dont_unroll]] for (uint r = 0u; r < rows; ++r) {
        float v[TN];
        [[unroll]] for (uint t = 0u; t < TN; ++t) v[t] = acc[0][t];
        [[dont_unroll]] for (uint t = 0u; t < TN; ++t) {
            uint n = n0 + lane + SG * t;
            if (n < p.N) store_c(base_c, m0 + r, n, v[0], 0.0);
            TILE_SHIFT(v, TN);
        }
        TILE_SHIFT_ROWS(acc, SG, TN);
    }
}
#endif
