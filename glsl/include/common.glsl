// Shared helpers of every dstyle-vk kernel.
#ifndef DSTYLE_COMMON_GLSL
#define DSTYLE_COMMON_GLSL

// Linear workgroup index of a 1-D grid split over x and y (engine::groups_1d): grids
// of more than 65,535 workgroups along x are spread over y.
uint linear_group() { return gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x; }

// n / d for an invariant divisor d as a multiply-high and two shifts (kernels/src/core's
// DivMagic makes `m` and `sh` = first shift | second shift << 8; exact for every u32 n):
// a 32-bit division is a scalar instruction per lane on CPU devices (emulated on GPUs).
uint div_magic(uint n, uint m, uint sh) {
    uint hi, lo;
    umulExtended(n, m, hi, lo);
    return (hi + ((n - hi) >> (sh & 255u))) >> (sh >> 8u);
}

// Storage element type: f32, or f16 storage with f32 arithmetic (variant STORAGE_F16).
#ifdef STORAGE_F16
#extension GL_EXT_shader_16bit_storage : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
#define STORE_T float16_t
#define TO_STORE(x) float16_t(x)
#else
#define STORE_T float
#define TO_STORE(x) (x)
#endif

// Rolled epilogues of register-tiled kernels. lavapipe turns every storage-buffer load or
// store whose address differs across the lanes into a bounds-checked scalar access per
// lane (about five basic blocks each), so an unrolled SG x TN epilogue of loads and stores
// was most of such a kernel's code and of its JIT time at first use (core/gemm@bda_pairs:
// 57,645 lines of LLVM IR and 3.1 s of JIT unrolled, 7,015 lines and 0.3 s rolled). The
// epilogue's loops stay loops ([[dont_unroll]]), each trip reads the tile at index 0, and
// the tile's values then move down one place: register moves, never an indexed array.
#extension GL_EXT_control_flow_attributes : require
// a_[r] = a_[r + 1] for r < R_ - 1 (rows of C_ values).
#define TILE_SHIFT_ROWS(a_, R_, C_) \
    [[unroll]] for (uint sr_ = 0u; sr_ + 1u < (R_); ++sr_) \
        [[unroll]] for (uint sc_ = 0u; sc_ < (C_); ++sc_) a_[sr_][sc_] = a_[sr_ + 1u][sc_]
// a_[i] = a_[i + K_] for i < C_ - K_; TILE_SHIFT: by one.
#define TILE_SHIFT_BY(a_, C_, K_) [[unroll]] for (uint si_ = 0u; si_ + (K_) < (C_); ++si_) a_[si_] = a_[si_ + (K_)]
#define TILE_SHIFT(a_, C_) TILE_SHIFT_BY(a_, C_, 1u)

#endif
