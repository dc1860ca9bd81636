//! The DiffStyle3D method's own ops (`glsl/method/`): the Attention-Aware Loss
//! ([`loss`], docs/method.md §4), the geometry-guided correspondences and mask ([`gga`],
//! §5), and the per-iteration ops of the optimisation loop ([`style`]: view schedule, loss
//! history rows, brightness guard, row gathers, latent noise; §5–§6).
pub mod gga;
pub mod loss;
pub mod style;
