//! The autodiff layer: input gradients of frozen-weight models, built into the same
//! static graph as the forward.
//!
//! - [`Tape`] and [`Grads`] ([`tape`]): backward builders run in reverse, gradients by tensor.
//! - [`Net`] ([`net`]): what models build with; each differentiable op is a `Net` method
//!   that records the forward and pushes its input-gradient rule. Most rules have one
//!   input and are written with [`Net::unary`]; sums with [`Net::pass_through`].
//!
//! Every rule lives beside its op:
//!
//! | `Net` method | op module |
//! |---|---|
//! | `conv` ([`ConvW`]) | [`crate::nn::conv`] |
//! | `group_norm` ([`GroupNormW`]), `layer_norm` ([`LayerNormW`]) | [`crate::nn::norm`] |
//! | `linear` ([`LinearW`]) | [`crate::nn::linear`] |
//! | `act`, `geglu`, `upsample2x` | [`crate::nn::act`] |
//! | `resize_bilinear` | [`crate::nn::sample`] |
//! | `concat_channels` | [`crate::nn::concat`] |
//! | `clamp` | [`crate::core::clamp`] |
//! | `add`, `add_channel_bias`, `affine`, `permute`, `to_tokens`, `to_nchw`, `split_heads`, `merge_heads` | [`core_ops`] (rules of [`crate::core`]) |
//! | `attention`, `attention_materialised`, `gga_attention` | [`crate::nn::attention`] |
//!
//! The weight-holding structs ([`ConvW`], [`GroupNormW`], [`LinearW`], [`LayerNormW`]) are
//! plain data: a layer's shape plus its frozen weight tensors. Loading them from a weight
//! file is the application's business (its weight format and naming), not this crate's.
pub mod core_ops;
pub mod net;
pub mod tape;

pub use crate::nn::conv::ConvW;
pub use crate::nn::linear::LinearW;
pub use crate::nn::norm::{GroupNormW, LayerNormW};
pub use net::Net;
pub use tape::{Grads, Tape};
