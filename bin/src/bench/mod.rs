//! `dstyle-vk bench`: kernel and whole-iteration timings on the device.
pub mod tiers;
