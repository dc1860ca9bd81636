//! Kernel tiers: which family of kernels an op runs on a device.
//!
//! Every op that has faster kernels for real GPUs (today the GEMM and the convolution)
//! takes its variant from the device's [`KernelTier`]:
//!
//! - [`KernelTier::Portable`]: register tiles shared through subgroup broadcasts, no
//!   shared memory. Fastest on lavapipe (a subgroup is one SIMD register there, shared
//!   memory is scalarised) and the reference every other tier is tested against.
//! - [`KernelTier::Tiled`]: workgroup tiles staged through shared memory with vectorised
//!   global loads, the classic SIMT GEMM shape for GPUs with 32/64-wide subgroups.
//! - [`KernelTier::Coopmat`]: the same staging with the tile multiply done by
//!   `VK_KHR_cooperative_matrix` (f16 × f16 + f32, subgroup scope). On a device without
//!   cooperative matrices the same kernels run a portable emulation of the tile multiply,
//!   so their tiling logic is tested on lavapipe.
//!
//! The default ([`default_tier`]) is `portable` on CPU devices and `tiled` on GPUs.
//! `coopmat` is opt-in (`DSTYLE_KERNELS=coopmat` or [`crate::DeviceOptions::kernels`])
//! even where the device supports cooperative matrices, until a run on such hardware
//! has verified the hardware backend.
use crate::device::{DeviceInfo, Features};
use ash::vk;

/// The kernel family an op runs. Ordered slowest-first on GPUs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum KernelTier {
    /// Subgroup-broadcast register tiles, no shared memory (every device; the reference).
    Portable,
    /// Shared-memory staged tiles with plain FMAs (every device; meant for GPUs).
    Tiled,
    /// Shared-memory staged tiles multiplied with cooperative matrices (emulated where
    /// the device has none).
    Coopmat,
}

/// Environment variable that overrides the device's default tier.
pub const KERNELS_ENV: &str = "DSTYLE_KERNELS";

/// A string that names no tier.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown kernel tier '{0}': expected one of portable, tiled, coopmat")]
pub struct ParseTierError(pub String);

impl KernelTier {
    /// Every tier, slowest-first.
    pub const ALL: [KernelTier; 3] = [KernelTier::Portable, KernelTier::Tiled, KernelTier::Coopmat];

    /// The tier's name as `DSTYLE_KERNELS` / `--kernels` take it.
    pub fn name(self) -> &'static str {
        match self {
            KernelTier::Portable => "portable",
            KernelTier::Tiled => "tiled",
            KernelTier::Coopmat => "coopmat",
        }
    }
}

impl std::fmt::Display for KernelTier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for KernelTier {
    type Err = ParseTierError;
    fn from_str(s: &str) -> Result<KernelTier, ParseTierError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "portable" => Ok(KernelTier::Portable),
            "tiled" => Ok(KernelTier::Tiled),
            "coopmat" | "coop" | "cooperative-matrix" => Ok(KernelTier::Coopmat),
            _ => Err(ParseTierError(s.to_string())),
        }
    }
}

/// Element types of a cooperative-matrix shape (the subset of `VkComponentTypeKHR` the
/// engine names; anything else is `Other` with the raw value).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CoopType {
    /// 16-bit float.
    F16,
    /// 32-bit float.
    F32,
    /// Any other component type (integers, f64, bf16, ...), raw `VkComponentTypeKHR`.
    Other(i32),
}

impl CoopType {
    pub(crate) fn from_vk(t: vk::ComponentTypeKHR) -> CoopType {
        match t {
            vk::ComponentTypeKHR::FLOAT16 => CoopType::F16,
            vk::ComponentTypeKHR::FLOAT32 => CoopType::F32,
            other => CoopType::Other(other.as_raw()),
        }
    }
}

impl std::fmt::Display for CoopType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CoopType::F16 => f.write_str("f16"),
            CoopType::F32 => f.write_str("f32"),
            CoopType::Other(v) => write!(f, "type{v}"),
        }
    }
}

/// One entry of `vkGetPhysicalDeviceCooperativeMatrixPropertiesKHR`: `C(M×N) += A(M×K) B(K×N)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CoopMatShape {
    /// Rows of A and C.
    pub m: u32,
    /// Columns of B and C.
    pub n: u32,
    /// Columns of A, rows of B.
    pub k: u32,
    /// Element type of A.
    pub a: CoopType,
    /// Element type of B.
    pub b: CoopType,
    /// Element type of C.
    pub c: CoopType,
    /// Element type of the result.
    pub result: CoopType,
    /// Whether the accumulation saturates (integers only).
    pub saturating: bool,
    /// Whether the scope is a subgroup (`VK_SCOPE_SUBGROUP_KHR`), the only scope the
    /// kernels use.
    pub subgroup_scope: bool,
}

impl std::fmt::Display for CoopMatShape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}x{}x{} {}*{}+{}->{}{}",
            self.m,
            self.n,
            self.k,
            self.a,
            self.b,
            self.c,
            self.result,
            if self.subgroup_scope { "" } else { " (non-subgroup scope)" }
        )
    }
}

/// The shape the coopmat kernels use: f16 × f16 + f32 → f32 at subgroup scope. The
/// kernels are written for 16×16×16 (what NVIDIA, AMD and Intel all list); other shapes
/// are not used, so a device listing only those has no hardware coopmat backend.
pub fn pick_coopmat_shape(shapes: &[CoopMatShape]) -> Option<CoopMatShape> {
    shapes
        .iter()
        .copied()
        .filter(|s| {
            s.subgroup_scope
                && s.a == CoopType::F16
                && s.b == CoopType::F16
                && s.c == CoopType::F32
                && s.result == CoopType::F32
                && !s.saturating
        })
        .find(|s| (s.m, s.n, s.k) == (16, 16, 16))
}

/// Whether the device can run the hardware cooperative-matrix backend (the extension is
/// enabled, f16 storage is on, and it lists the f16 16×16×16 subgroup shape).
pub fn coopmat_native(info: &DeviceInfo, features: &Features) -> bool {
    features.cooperative_matrix && features.storage_f16 && info.coopmat_shape.is_some()
}

/// The tiers that run on a device: `portable` and `tiled` everywhere (they need only
/// core Vulkan 1.3), `coopmat` everywhere too — natively with cooperative matrices,
/// else through the emulated tile multiply (slow; for tests).
pub fn supported_tiers(_info: &DeviceInfo, _features: &Features) -> Vec<KernelTier> {
    KernelTier::ALL.to_vec()
}

/// The tier a device uses unless overridden: `portable` on CPU devices (lavapipe),
/// `tiled` on GPUs. `coopmat` is never the default yet: it is opt-in until a run on
/// hardware with `VK_KHR_cooperative_matrix` verifies the hardware backend.
pub fn default_tier(info: &DeviceInfo, _features: &Features) -> KernelTier {
    match info.device_type {
        vk::PhysicalDeviceType::CPU => KernelTier::Portable,
        _ => KernelTier::Tiled,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_round_trips_and_rejects() {
        for t in KernelTier::ALL {
            assert_eq!(t.name().parse::<KernelTier>(), Ok(t));
            assert_eq!(t.name().to_uppercase().parse::<KernelTier>(), Ok(t));
        }
        assert_eq!("fast".parse::<KernelTier>(), Err(ParseTierError("fast".into())));
        assert!("".parse::<KernelTier>().is_err());
    }

    #[test]
    fn coopmat_shape_pick() {
        let s = |m, n, k, a, c| CoopMatShape { m, n, k, a, b: a, c, result: c, saturating: false, subgroup_scope: true };
        let list = [
            s(16, 8, 16, CoopType::F16, CoopType::F32),
            s(16, 16, 16, CoopType::F16, CoopType::F16),
            s(16, 16, 16, CoopType::F16, CoopType::F32),
        ];
        assert_eq!(pick_coopmat_shape(&list), Some(list[2]));
        assert_eq!(pick_coopmat_shape(&list[..2]), None);
        let mut wg = list[2];
        wg.subgroup_scope = false;
        assert_eq!(pick_coopmat_shape(&[wg]), None);
    }
}
