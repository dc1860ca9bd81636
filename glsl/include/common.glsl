// Shared helpers of every dstyle-vk kernel.
#ifndef DSTYLE_COMMON_GLSL
#define DSTYLE_COMMON_GLSL

// Linear workgroup index of a 1-D grid split over x and y (engine::groups_1d): grids
// of more than 65,535 workgroups along x are spread over y.
uint linear_group() { return gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x; }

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

#endif
