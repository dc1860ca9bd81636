// Deterministic accumulation with 32-bit atomics: a value is rounded to a signed 64-bit
// fixed-point number with FIXED_FRAC_BITS fraction bits and added to two u32 words
// (lo, hi) with an explicit carry. Integer addition is associative, so the final sum is
// exact and independent of the order in which threads add (float atomics are not), which
// makes replays, resumed runs and farm jobs reproducible bit for bit. Range ±2^19,
// resolution 2^-44 ≈ 5.7e-14 per added term.
#ifndef DSTYLE_FIXED_ACCUM_GLSL
#define DSTYLE_FIXED_ACCUM_GLSL
#extension GL_ARB_gpu_shader_int64 : require

const float FIXED_SCALE = 17592186044416.0;      // 2^44
const float FIXED_MAX = 524287.0;                 // 2^19 − 1: |value| clamped here

// Adds x to the fixed-point number in words (base, base + 1) of `buf` (a `uint v[]`).
#define FIXED_ADD(BUF_, BASE_, VAL_)                                                       \
    {                                                                                 \
        float fx_ = clamp((VAL_), -FIXED_MAX, FIXED_MAX);                                \
        uvec2 w_ = unpackUint2x32(uint64_t(int64_t(round(fx_ * FIXED_SCALE))));       \
        uint old_ = atomicAdd(BUF_.v[(BASE_)], w_.x);                                    \
        uint carry_ = (old_ + w_.x < old_) ? 1u : 0u;                                 \
        if (w_.y + carry_ != 0u) atomicAdd(BUF_.v[(BASE_) + 1u], w_.y + carry_);         \
    }

// The value of the fixed-point number (lo, hi).
float fixed_value(uint lo, uint hi) {
    return float(int64_t(packUint2x32(uvec2(lo, hi)))) / FIXED_SCALE;
}
#endif
