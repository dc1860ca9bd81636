//! The 3D Gaussian Splatting renderer: preprocess, tile keys, radix sort, tile ranges,
//! rasteriser and its colour backward (`glsl/render/`). See docs/method.md §2.
pub mod sort;
pub mod splat;
