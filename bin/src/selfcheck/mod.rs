//! `dstyle-vk selfcheck`, the hardware gate: every kernel family (GEMM, convolution
//! forward and input gradient, GroupNorm (+SiLU), plain and geometry-guided attention
//! forward and backward, radix sort, splatting forward and backward) runs on the device
//! at realistic SD1.5 shapes (or small ones with [`Options::quick`]) against CPU
//! references written from the math in f64 ([`cpu_ref`], [`splat_ref`]), one [`Check`]
//! per family, tier, dtype and shape. The thorough tests are in `tests/`.
//!
//! Error measure: NMSE `Σ(got − want)² / Σ want²` over the compared entries (the worst
//! of an op's outputs), or the count of mismatches for the sort; where a full CPU
//! reference would take minutes the outputs are subsampled (the shape column says so).
//!
//! ## Test hook
//! [`INJECT_ENV`] (`DSTYLE_SELFCHECK_INJECT`) deliberately breaks the gate so that tests
//! can prove it fails: `tolerance=F` multiplies every tolerance by `F` (e.g. `1e-30`),
//! `wrong-reference=FAMILY` perturbs that family's CPU reference (every output by 1 %
//! plus 0.01; for the sort one pair is swapped). It is for tests only; the CLI prints a
//! warning when it is set.
pub mod cpu_ref;
mod families;
pub mod splat_ref;

use dstyle_engine::{Device, EngineError, Exec};
use serde::Serialize;
use std::time::Instant;

/// The families, in the order they run ("validation" is the layer's error count, a row
/// only when the layer is on).
pub const FAMILIES: &[&str] = &["gemm", "conv", "group_norm", "attention", "attention_gga", "sort", "splat", "validation"];

/// The environment variable of the test hook (see the module docs).
pub const INJECT_ENV: &str = "DSTYLE_SELFCHECK_INJECT";

/// Errors of the self-check itself (a failing kernel is a failed [`Check`], not an error).
#[derive(Debug, thiserror::Error)]
pub enum SelfcheckError {
    /// Setting up a check failed (allocation, upload, download).
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// A family name that does not exist.
    #[error("unknown self-check family '{0}' (families: {families})", families = FAMILIES.join(", "))]
    UnknownFamily(String),
    /// A malformed [`INJECT_ENV`] value.
    #[error("{INJECT_ENV}='{0}': expected tolerance=FACTOR or wrong-reference=FAMILY")]
    BadInject(String),
}

/// A deliberate fault for tests (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub enum Inject {
    /// Multiply every tolerance by this factor.
    Tolerance(f64),
    /// Perturb this family's CPU reference.
    WrongReference(String),
}

impl Inject {
    /// Parses `tolerance=F` or `wrong-reference=FAMILY`.
    pub fn parse(s: &str) -> Result<Inject, SelfcheckError> {
        let bad = || SelfcheckError::BadInject(s.to_string());
        match s.trim().split_once('=') {
            Some(("tolerance", f)) => f.trim().parse().map(Inject::Tolerance).map_err(|_| bad()),
            Some(("wrong-reference", fam)) if FAMILIES.contains(&fam.trim()) => Ok(Inject::WrongReference(fam.trim().to_string())),
            Some(("wrong-reference", fam)) => Err(SelfcheckError::UnknownFamily(fam.trim().to_string())),
            _ => Err(bad()),
        }
    }
    /// The hook from [`INJECT_ENV`], if set and not empty.
    pub fn from_env() -> Result<Option<Inject>, SelfcheckError> {
        match std::env::var(INJECT_ENV) {
            Ok(v) if !v.trim().is_empty() => Inject::parse(&v).map(Some),
            _ => Ok(None),
        }
    }
}

/// What to check.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Small shapes (the test suite's lavapipe run) instead of SD1.5-sized ones.
    pub quick: bool,
    /// Families to run (empty: all of [`FAMILIES`]).
    pub families: Vec<String>,
    /// The test hook.
    pub inject: Option<Inject>,
    /// Only the families whose kernels depend on the tier (`bench::tiers::tiered`): for
    /// the second and later tiers, where the others would repeat the first tier's run.
    pub tiered_only: bool,
}

impl Options {
    /// Fails on a family name that does not exist.
    pub fn validate(&self) -> Result<(), SelfcheckError> {
        match self.families.iter().find(|f| !FAMILIES.contains(&f.as_str())) {
            Some(f) => Err(SelfcheckError::UnknownFamily(f.clone())),
            None => Ok(()),
        }
    }
    fn wants(&self, family: &str) -> bool {
        (self.families.is_empty() || self.families.iter().any(|f| f == family))
            && (!self.tiered_only || family == "validation" || crate::bench::tiers::tiered(family))
    }
}

/// One check's outcome (one line of the report, one object of `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    /// Kernel family and direction, e.g. `conv3x3s2.bwd`.
    pub family: String,
    /// Kernel tier the device ran.
    pub tier: String,
    /// Storage dtype.
    pub dtype: String,
    /// Shape, and how the outputs were sampled.
    pub shape: String,
    /// Error measure: `nmse` or `mismatches`.
    pub metric: String,
    /// The error (the worst output's).
    pub error: f64,
    /// Largest absolute difference over the compared entries.
    pub max_abs: f64,
    /// The tolerance the error is held to.
    pub tol: f64,
    /// Device milliseconds of the checked graph (wall-clock where the device has no
    /// timestamps).
    pub ms: f64,
    /// Whether the error is within the tolerance.
    pub pass: bool,
    /// What failed or was skipped, or empty.
    pub note: String,
}

/// The state the family checks share.
pub(crate) struct Ctx<'a> {
    pub dev: &'a Device,
    pub tier: &'a str,
    pub quick: bool,
    pub inject: Option<&'a Inject>,
    pub out: Vec<Check>,
    /// Called with each row as it is decided (progress on slow devices).
    pub on_row: &'a mut dyn FnMut(&Check),
}

/// One compared output of an op: its name, the device values and the reference.
pub(crate) type Part<'a> = (&'a str, Vec<f32>, Vec<f64>);

impl Ctx<'_> {
    fn tol(&self, tol: f64) -> f64 {
        match self.inject {
            Some(Inject::Tolerance(f)) => tol * f,
            _ => tol,
        }
    }
    fn wrong(&self, family: &str) -> bool {
        matches!(self.inject, Some(Inject::WrongReference(f)) if family.starts_with(f.as_str()))
    }

    /// Records an NMSE check over several outputs (the worst one counts).
    pub fn nmse(&mut self, family: &str, dtype: &str, shape: String, parts: Vec<Part<'_>>, tol: f64, ms: f64) {
        let wrong = self.wrong(family.split('.').next().unwrap_or(family));
        let (mut worst, mut worst_name, mut max_abs) = (0f64, String::new(), 0f64);
        for (name, got, mut want) in parts {
            if wrong {
                want.iter_mut().for_each(|w| *w = *w * 1.01 + 0.01);
            }
            let (mut num, mut den) = (0f64, 0f64);
            for (&g, &w) in got.iter().zip(&want) {
                let d = if g.is_finite() { (g as f64 - w).abs() } else { f64::INFINITY };
                num += d * d;
                den += w * w;
                max_abs = max_abs.max(d);
            }
            let e = if got.len() != want.len() { f64::INFINITY } else { num / den.max(1e-30) };
            let e = if e.is_nan() { f64::INFINITY } else { e };
            // NaN counts as the worst error.
            if e.is_nan() || e > worst {
                worst = e;
                worst_name = name.to_string();
            }
        }
        let tol = self.tol(tol);
        let pass = worst <= tol;
        let note = if pass { String::new() } else { format!("worst output: {worst_name}") };
        self.push(Check {
            family: family.into(),
            tier: self.tier.into(),
            dtype: dtype.into(),
            shape,
            metric: "nmse".into(),
            error: worst,
            max_abs,
            tol,
            ms,
            pass,
            note,
        });
    }

    /// Records an exact comparison (the number of differing entries must be 0, or at
    /// most the tolerance).
    pub fn exact(&mut self, family: &str, shape: String, got: &[u64], want: &mut [u64], ms: f64) {
        if self.wrong(family) && want.len() > 1 {
            want.swap(0, want.len() - 1);
        }
        let mism = got.iter().zip(want.iter()).filter(|(a, b)| a != b).count() + got.len().abs_diff(want.len());
        let tol = self.tol(0.0);
        let pass = mism as f64 <= tol;
        self.push(Check {
            family: family.into(),
            tier: self.tier.into(),
            dtype: "u32".into(),
            shape,
            metric: "mismatches".into(),
            error: mism as f64,
            max_abs: mism as f64,
            tol,
            ms,
            pass,
            note: String::new(),
        });
    }

    /// Records a check that could not run (an engine error from the op): a failure.
    pub fn failed(&mut self, family: &str, dtype: &str, shape: String, e: &EngineError) {
        self.push(Check {
            family: family.into(),
            tier: self.tier.into(),
            dtype: dtype.into(),
            shape,
            metric: "nmse".into(),
            error: f64::INFINITY,
            max_abs: f64::INFINITY,
            tol: 0.0,
            ms: 0.0,
            pass: false,
            note: format!("{e}"),
        });
    }

    fn push(&mut self, c: Check) {
        (self.on_row)(&c);
        self.out.push(c);
    }
}

/// Replays `exec` once; device milliseconds from its timestamps, else wall-clock.
pub(crate) fn timed(exec: &Exec) -> dstyle_engine::Result<f64> {
    let t = Instant::now();
    exec.run()?;
    let wall = t.elapsed().as_secs_f64() * 1e3;
    let dev_ms = exec.profile().map(|p| p.total_ms()).unwrap_or(f64::NAN);
    Ok(if dev_ms.is_finite() && dev_ms > 0.0 { dev_ms } else { wall })
}

/// Runs the selected families on `dev`, which runs kernel tier `tier` (the name goes
/// into every row; the caller opens one device per tier).
pub fn run(dev: &Device, tier: &str, opts: &Options) -> Result<Vec<Check>, SelfcheckError> {
    run_with(dev, tier, opts, &mut |_| {})
}

/// [`run`], handing each row to `on_row` as soon as it is decided.
pub fn run_with(dev: &Device, tier: &str, opts: &Options, on_row: &mut dyn FnMut(&Check)) -> Result<Vec<Check>, SelfcheckError> {
    opts.validate()?;
    let mut c = Ctx { dev, tier, quick: opts.quick, inject: opts.inject.as_ref(), out: vec![], on_row };
    type Family = fn(&mut Ctx) -> dstyle_engine::Result<()>;
    let fams: [(&str, Family); 7] = [
        ("gemm", families::gemm),
        ("conv", families::conv),
        ("group_norm", families::group_norm),
        ("attention", families::attention),
        ("attention_gga", families::attention_gga),
        ("sort", families::sort),
        ("splat", families::splat),
    ];
    for (name, f) in fams {
        if opts.wants(name) {
            f(&mut c)?;
        }
    }
    if opts.wants("validation") && dev.validation_enabled() {
        let errors = dev.validation().error_count();
        let mut want = vec![0u64];
        if errors > 0 {
            // The first message says what the driver or we did wrong.
            let first: String = dev.validation().messages().into_iter().next().unwrap_or_default().chars().take(300).collect();
            let tol = c.tol(0.0);
            c.push(Check {
                family: "validation".into(),
                tier: tier.into(),
                dtype: "u32".into(),
                shape: "layer messages at error severity".into(),
                metric: "mismatches".into(),
                error: errors as f64,
                max_abs: errors as f64,
                tol,
                ms: 0.0,
                pass: false,
                note: first,
            });
        } else {
            c.exact("validation", "layer messages at error severity".into(), &[0], &mut want, 0.0);
        }
    }
    Ok(c.out)
}
