// One workgroup-tile matrix multiply, C[m0.., n0..] = sum_k A[m, k] B[k, n], shared by the
// `tiled` and `coopmat` kernel tiers (core/gemm, nn/conv2d, nn/conv2d_bwd).
//
// The kernel defines, before including this file:
//   float tile_load_a(uint m, uint k);           // op(A)[m, k]; called only for m < M, k < K
//   float tile_load_b(uint k, uint n);           // op(B)[k, n]; called only for k < K, n < N
//   void  tile_store_c(uint m, uint n, float v); // epilogue; called only for m < M, n < N
//   const bool TILE_A_K_FAST, TILE_B_N_FAST;     // which index is contiguous in memory, so
//                                                // that neighbouring lanes load neighbours
// and calls tile_mma(m0, n0, M, N, K) from every invocation of the workgroup.
// Optionally (vectorised staging), a kernel that defines TILE_VEC4_A and/or TILE_VEC4_B
// also gives
//   vec4 tile_load_a4(uint m, uint k);  // 4 neighbours along A's contiguous index (k when
//   bool tile_a4_ok(uint m, uint k);    // TILE_A_K_FAST, else m), and whether that vec4
//   vec4 tile_load_b4(uint k, uint n);  // load is aligned; likewise for B. The stager
//   bool tile_b4_ok(uint k, uint n);    // uses one vec4 load where all four lie inside
//                                       // M/N/K and it is aligned, else scalar loads.
//
// Staging (global -> shared memory), edge handling (zeros outside M/N/K, stores masked)
// and the epilogue are written once here; the multiply of the staged tiles has backends:
//
//   TILE_SIMT (tier `tiled`): every invocation owns a TM x TN register micro-tile of the
//     BM x BN tile (rows ty*TM.., columns tx + j*BN/TN so that neighbouring lanes read
//     neighbouring shared words), f32 operands in shared memory.
//   TILE_COOPMAT (tier `coopmat`): every subgroup owns a 32 x 32 fragment (2 x 2 blocks of
//     16 x 16) of a 64 x 64 tile, BK = 16, operands rounded to f16 in shared memory, f32
//     accumulation; the fragment is written to a shared f32 C tile and the epilogue reads
//     it back (coalesced along n). Two implementations of that fragment multiply:
//       TILE_MMA_KHR: GL_KHR_cooperative_matrix (coopMatLoad / coopMatMulAdd / coopMatStore);
//       otherwise:    the portable emulation — each lane accumulates its share of the
//                     fragment in the shared C tile with plain FMAs over the same f16-rounded
//                     operands, so the tiling, staging and epilogue of the coopmat kernels run
//                     (and are tested) on devices without cooperative matrices.
#ifndef DSTYLE_TILE_MMA_GLSL
#define DSTYLE_TILE_MMA_GLSL

#if defined(TILE_SIMT)
// Tile shape of the SIMT backend, chosen by the op from the device (specialisation).
layout(constant_id = 20) const uint BM = 64;
layout(constant_id = 21) const uint BN = 64;
layout(constant_id = 22) const uint BK = 16;
layout(constant_id = 23) const uint TM = 4;
layout(constant_id = 24) const uint TN = 4;
// +1 column: the A tile is read down a column (fixed k, TM rows), so an odd row stride
// spreads those reads over banks.
const uint LDA_S = BK + 1u;
// +4: a distinct specialisation constant (a plain `= BN` would alias BN and take its
// name in the SPIR-V, hiding BN from specialisation by name); keeps rows 16-byte aligned.
const uint LDB_S = BN + 4u;
shared float sh_a[BM * LDA_S];
shared float sh_b[BK * LDB_S];
const uint TILE_THREADS = (BM / TM) * (BN / TN);
#define MMA_T float
#define MMA_ROUND(val_) (val_)
#elif defined(TILE_COOPMAT)
// Fixed shape: 64 x 64 tiles, four subgroups of 32 x 32 (2 x 2 blocks of 16 x 16), BK 16
// (subgroups = BM/32 * BN/32).
// Fixed rather than specialised so that the coopmat arrays have compile-time sizes.
// A kernel may shrink the tile by defining TILE_COOP_BM / TILE_COOP_BN (multiples of 32)
// before including this file: the flash-attention kernels use 32 x 32 (one subgroup) so
// that their score and accumulator tiles fit beside it in 32 KiB of shared memory.
#ifndef TILE_COOP_BM
#define TILE_COOP_BM 64u
#endif
#ifndef TILE_COOP_BN
#define TILE_COOP_BN 64u
#endif
const uint BM = TILE_COOP_BM;
const uint BN = TILE_COOP_BN;
const uint BK = 16u;
const uint FRAG = 16u;
const uint WSUB = 32u;                 // rows/columns of a subgroup's fragment
const uint NSUB_N = BN / WSUB;         // subgroups across n
// Row strides padded by 8 elements (16 bytes of f16) to spread banks; coopMatLoad needs
// strides that are multiples of 16 bytes, which these are for f16 and f32.
const uint LDA_S = BK + 8u;
const uint LDB_S = BN + 8u;
const uint LDC_S = BN + 4u;
#ifdef TILE_MMA_KHR
#extension GL_KHR_cooperative_matrix : require
#extension GL_KHR_memory_scope_semantics : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
#define MMA_T float16_t
#define MMA_ROUND(val_) float16_t(val_)
#else
// Emulation: f32 words holding the value rounded to f16's 11-bit significand, round to
// nearest even, done on the bits because packHalf2x16's rounding is implementation-defined
// (lavapipe does not round to nearest). Equals float16_t(x) — what the hardware path
// multiplies — over f16's normal range; unlike f16 it neither overflows above 65504 nor
// flushes below 2^-14 (those differ from the hardware path, by design of the emulation
// being a test of the tiling rather than of f16 range).
#define MMA_T float
float mma_round_f16(float x) {
    uint u = floatBitsToUint(x);
    u = (u + 0x0FFFu + ((u >> 13) & 1u)) & 0xFFFFE000u;
    return uintBitsToFloat(u);
}
#define MMA_ROUND(val_) mma_round_f16(val_)
#endif
shared MMA_T sh_a[BM * LDA_S];
shared MMA_T sh_b[BK * LDB_S];
shared float sh_c[BM * LDC_S];
#else
#error "tile_mma.glsl: define TILE_SIMT or TILE_COOPMAT"
#endif

// Global -> shared staging of one BK slice. Invocation i of `nthreads` loads elements
// i, i + nthreads, ...; the linear index runs along the contiguous dimension of the
// source so that neighbouring lanes read neighbouring addresses.
void tile_stage(uint tid, uint nthreads, uint m0, uint n0, uint k0, uint M, uint N, uint K) {
#ifdef TILE_VEC4_A
    // Groups of 4 along the contiguous index (BK, BM are multiples of 4).
    const uint GA = TILE_A_K_FAST ? BK / 4u : BM / 4u;
    for (uint i = tid; i < BM * BK / 4u; i += nthreads) {
        uint mm = TILE_A_K_FAST ? i / GA : (i % GA) * 4u;
        uint kk = TILE_A_K_FAST ? (i % GA) * 4u : i / GA;
        uint m = m0 + mm, k = k0 + kk;
        bool whole = TILE_A_K_FAST ? (m < M && k + 3u < K) : (k < K && m + 3u < M);
        vec4 v = vec4(0.0);
        if (whole && tile_a4_ok(m, k)) {
            v = tile_load_a4(m, k);
        } else {
            for (uint e = 0u; e < 4u; ++e) {
                uint me = TILE_A_K_FAST ? m : m + e, ke = TILE_A_K_FAST ? k + e : k;
                v[e] = (me < M && ke < K) ? tile_load_a(me, ke) : 0.0;
            }
        }
        for (uint e = 0u; e < 4u; ++e)
            sh_a[(TILE_A_K_FAST ? mm : mm + e) * LDA_S + (TILE_A_K_FAST ? kk + e : kk)] = MMA_ROUND(v[e]);
    }
#else
    for (uint i = tid; i < BM * BK; i += nthreads) {
        uint mm = TILE_A_K_FAST ? i / BK : i % BM;
        uint kk = TILE_A_K_FAST ? i % BK : i / BM;
        uint m = m0 + mm, k = k0 + kk;
        float v = (m < M && k < K) ? tile_load_a(m, k) : 0.0;
        sh_a[mm * LDA_S + kk] = MMA_ROUND(v);
    }
#endif
#ifdef TILE_VEC4_B
    const uint GB = TILE_B_N_FAST ? BN / 4u : BK / 4u;
    for (uint i = tid; i < BK * BN / 4u; i += nthreads) {
        uint kk = TILE_B_N_FAST ? i / GB : (i % GB) * 4u;
        uint nn = TILE_B_N_FAST ? (i % GB) * 4u : i / GB;
        uint k = k0 + kk, n = n0 + nn;
        bool whole = TILE_B_N_FAST ? (k < K && n + 3u < N) : (n < N && k + 3u < K);
        vec4 v = vec4(0.0);
        if (whole && tile_b4_ok(k, n)) {
            v = tile_load_b4(k, n);
        } else {
            for (uint e = 0u; e < 4u; ++e) {
                uint ke = TILE_B_N_FAST ? k : k + e, ne = TILE_B_N_FAST ? n + e : n;
                v[e] = (ke < K && ne < N) ? tile_load_b(ke, ne) : 0.0;
            }
        }
        for (uint e = 0u; e < 4u; ++e)
            sh_b[(TILE_B_N_FAST ? kk : kk + e) * LDB_S + (TILE_B_N_FAST ? nn + e : nn)] = MMA_ROUND(v[e]);
    }
#else
    for (uint i = tid; i < BK * BN; i += nthreads) {
        uint kk = TILE_B_N_FAST ? i / BN : i % BK;
        uint nn = TILE_B_N_FAST ? i % BN : i / BK;
        uint k = k0 + kk, n = n0 + nn;
        float v = (k < K && n < N) ? tile_load_b(k, n) : 0.0;
        sh_b[kk * LDB_S + nn] = MMA_ROUND(v);
    }
#endif
}

#if defined(TILE_SIMT)
void tile_mma(uint m0, uint n0, uint M, uint N, uint K) {
    uint tid = gl_LocalInvocationIndex;
    uint tx = tid % (BN / TN);
    uint ty = tid / (BN / TN);
    float acc[TM][TN];
    for (uint i = 0u; i < TM; ++i)
        for (uint j = 0u; j < TN; ++j) acc[i][j] = 0.0;
    for (uint k0 = 0u; k0 < K; k0 += BK) {
        tile_stage(tid, TILE_THREADS, m0, n0, k0, M, N, K);
        barrier();
        for (uint kk = 0u; kk < BK; ++kk) {
            float av[TM];
            float bv[TN];
            for (uint i = 0u; i < TM; ++i) av[i] = sh_a[(ty * TM + i) * LDA_S + kk];
            for (uint j = 0u; j < TN; ++j) bv[j] = sh_b[kk * LDB_S + tx + j * (BN / TN)];
            for (uint i = 0u; i < TM; ++i)
                for (uint j = 0u; j < TN; ++j) acc[i][j] = fma(av[i], bv[j], acc[i][j]);
        }
        barrier();
    }
    for (uint i = 0u; i < TM; ++i) {
        uint m = m0 + ty * TM + i;
        if (m >= M) break;
        for (uint j = 0u; j < TN; ++j) {
            uint n = n0 + tx + j * (BN / TN);
            if (n < N) tile_store_c(m, n, acc[i][j]);
        }
    }
}
#else
void tile_mma(uint m0, uint n0, uint M, uint N, uint K) {
    uint tid = gl_LocalInvocationIndex;
    uint nthreads = gl_WorkGroupSize.x;
    uint sub = gl_SubgroupID;
    uint wm = (sub / NSUB_N) * WSUB;   // this subgroup's fragment origin in the tile
    uint wn = (sub % NSUB_N) * WSUB;
#ifdef TILE_MMA_KHR
    coopmat<float, gl_ScopeSubgroup, 16, 16, gl_MatrixUseAccumulator> acc[2][2];
    for (uint i = 0u; i < 2u; ++i)
        for (uint j = 0u; j < 2u; ++j) acc[i][j] = coopmat<float, gl_ScopeSubgroup, 16, 16, gl_MatrixUseAccumulator>(0.0);
#else
    uint lane = gl_SubgroupInvocationID;
    uint sg = gl_SubgroupSize;
    for (uint e = lane; e < WSUB * WSUB; e += sg) sh_c[(wm + e / WSUB) * LDC_S + wn + e % WSUB] = 0.0;
#endif
    for (uint k0 = 0u; k0 < K; k0 += BK) {
        tile_stage(tid, nthreads, m0, n0, k0, M, N, K);
        barrier();
#ifdef TILE_MMA_KHR
        coopmat<float16_t, gl_ScopeSubgroup, 16, 16, gl_MatrixUseA> fa[2];
        coopmat<float16_t, gl_ScopeSubgroup, 16, 16, gl_MatrixUseB> fb[2];
        for (uint i = 0u; i < 2u; ++i)
            coopMatLoad(fa[i], sh_a, (wm + i * FRAG) * LDA_S, LDA_S, gl_CooperativeMatrixLayoutRowMajor);
        for (uint j = 0u; j < 2u; ++j)
            coopMatLoad(fb[j], sh_b, wn + j * FRAG, LDB_S, gl_CooperativeMatrixLayoutRowMajor);
        for (uint i = 0u; i < 2u; ++i)
            for (uint j = 0u; j < 2u; ++j) acc[i][j] = coopMatMulAdd(fa[i], fb[j], acc[i][j]);
#else
        // Each lane owns elements lane, lane + sg, ... of the fragment (row-major): only
        // it touches them, so no synchronisation is needed inside the subgroup.
        for (uint e = lane; e < WSUB * WSUB; e += sg) {
            uint r = wm + e / WSUB, c = wn + e % WSUB;
            float s = sh_c[r * LDC_S + c];
            for (uint kk = 0u; kk < BK; ++kk) s = fma(sh_a[r * LDA_S + kk], sh_b[kk * LDB_S + c], s);
            sh_c[r * LDC_S + c] = s;
        }
#endif
        barrier();
    }
#ifdef TILE_MMA_KHR
    for (uint i = 0u; i < 2u; ++i)
        for (uint j = 0u; j < 2u; ++j)
            coopMatStore(acc[i][j], sh_c, (wm + i * FRAG) * LDC_S + wn + j * FRAG, LDC_S, gl_CooperativeMatrixLayoutRowMajor);
#endif
    barrier();
    // Epilogue from the shared C tile: neighbouring lanes store neighbouring n.
    for (uint i = tid; i < BM * BN; i += nthreads) {
        uint m = m0 + i / BN, n = n0 + i % BN;
        if (m < M && n < N) tile_store_c(m, n, sh_c[(i / BN) * LDC_S + i % BN]);
    }
}
#endif

#endif
