//! Test harness shared by every test binary: one device per binary (validation on), a
//! deterministic RNG, normalised MSE, poisoned and guarded tensors.
//!
//! No Vulkan device is a failure, not a skip: the message says what to install.
use dstyle_engine::{DType, Device, DeviceOptions, Tensor};
use std::sync::OnceLock;

static DEVICE: OnceLock<Device> = OnceLock::new();

/// The binary's shared device, with the Khronos validation layer on.
pub fn device() -> &'static Device {
    DEVICE.get_or_init(|| {
        let opts = DeviceOptions { validation: Some(true), ..Default::default() };
        match Device::new(&opts) {
            Ok(d) => d,
            Err(e) => panic!(
                "no Vulkan device for the tests: {e}\n(install with scripts/setup.sh: mesa-vulkan-drivers from bookworm-backports, vulkan-validationlayers)"
            ),
        }
    })
}

/// Fails the test if the validation layer reported any error so far in this binary.
pub fn assert_no_validation_errors() {
    let d = device();
    assert!(d.validation_enabled(), "the validation layer must be on in tests");
    let n = d.validation().error_count();
    assert_eq!(n, 0, "validation errors: {:#?}", d.validation().messages());
}

/// A small deterministic RNG (SplitMix64), so tests need no extra crates.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// Seeded generator.
    pub fn new(seed: u64) -> Rng {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1))
    }
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform(1e-7, 1.0);
        let u2 = self.uniform(0.0, 1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }
    /// `n` uniform values in [lo, hi).
    pub fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }
}

/// Normalised mean squared error `Σ(got-want)² / Σ want²`; any NaN in `got` fails.
pub fn nmse(got: &[f32], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "length mismatch");
    if let Some(i) = got.iter().position(|v| v.is_nan()) {
        panic!("NaN at element {i} of {}", got.len());
    }
    let num: f64 = got.iter().zip(want).map(|(&g, &w)| (g as f64 - w).powi(2)).sum();
    let den: f64 = want.iter().map(|w| w * w).sum();
    num / den.max(1e-30)
}

/// Asserts `nmse(got, want) <= tol`, printing the case.
pub fn assert_nmse(case: &str, got: &[f32], want: &[f64], tol: f64) {
    let e = nmse(got, want);
    assert!(e <= tol, "{case}: NMSE {e:.3e} > {tol:.1e}");
}

/// Rounds to f16 and back (what an f16 tensor stores).
pub fn round_f16(x: &[f32]) -> Vec<f32> {
    x.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect()
}

/// Elements of guard on each side of a guarded tensor (256 bytes of f32: a multiple of
/// every device's storage-offset alignment).
pub const GUARD: usize = 64;

/// A tensor with poisoned guard regions around it, to catch out-of-bounds writes, and
/// poisoned contents, to catch elements a kernel forgot to write.
#[derive(Debug)]
pub struct Guarded {
    /// Guard + tensor + guard.
    pub whole: Tensor,
    /// The tensor under test.
    pub t: Tensor,
    poison: Vec<u8>,
}

impl Guarded {
    /// Allocates and poisons (a NaN bit pattern, so an unwritten element fails NMSE).
    pub fn new(name: &str, shape: &[usize], dtype: DType) -> Guarded {
        let d = device();
        let n: usize = shape.iter().product();
        let guard = GUARD * 4 / dtype.size() as usize;
        let whole = Tensor::new(d, &format!("{name}.guarded"), &[guard + n + guard], dtype).unwrap();
        let t = whole.view(name, guard, shape).unwrap();
        let poison: Vec<u8> = match dtype {
            DType::F16 => std::iter::repeat([0x5Au8, 0x7E]).take(whole.len()).flatten().collect(),
            _ => std::iter::repeat([0xA5u8, 0xA5, 0xA5, 0x7F]).take(whole.len()).flatten().collect(),
        };
        whole.upload_bytes(d, &poison).unwrap();
        Guarded { whole, t, poison }
    }

    /// Asserts both guard regions are untouched.
    pub fn check_guards(&self) {
        let b = self.whole.download_bytes(device()).unwrap();
        let es = self.whole.dtype().size() as usize;
        let g = (self.whole.len() - self.t.len()) / 2 * es;
        let end = b.len() - g;
        assert_eq!(&b[..g], &self.poison[..g], "'{}': guard before the tensor was overwritten", self.t.name());
        assert_eq!(&b[end..], &self.poison[end..], "'{}': guard after the tensor was overwritten", self.t.name());
    }

    /// Downloads the tensor as f32.
    pub fn get(&self) -> Vec<f32> {
        self.check_guards();
        self.t.download_f32(device()).unwrap()
    }
}

/// An input tensor with the given values.
pub fn input(name: &str, shape: &[usize], dtype: DType, data: &[f32]) -> Tensor {
    let t = Tensor::new(device(), name, shape, dtype).unwrap();
    t.upload_f32(device(), data).unwrap();
    t
}
