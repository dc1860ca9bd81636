//! `dstyle-vk selfcheck`: the hardware gate (see `dstyle_vk::selfcheck`). Exits non-zero
//! when any check fails.
use super::Global;
use anyhow::Context;
use dstyle_vk::bench::tiers;
use dstyle_vk::selfcheck::{self, Check, Inject, Options, INJECT_ENV};
use std::path::PathBuf;

/// Options of `selfcheck`.
#[derive(Debug, clap::Args)]
pub struct SelfcheckArgs {
    /// Small shapes (seconds on a CPU device) instead of SD1.5-sized ones.
    #[arg(long)]
    pub quick: bool,
    /// Print the report as JSON on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Also write the JSON report to this file.
    #[arg(long, value_name = "FILE")]
    pub report: Option<PathBuf>,
    /// Only this family (repeatable): gemm, conv, group_norm, attention, attention_gga,
    /// sort, splat, validation.
    #[arg(long = "family", value_name = "FAMILY")]
    pub families: Vec<String>,
    /// Kernel tier to check (repeatable; `all`, the default, is every tier the device
    /// supports).
    #[arg(long = "tier", value_name = "TIER")]
    pub tiers: Vec<String>,
}

fn line(c: &Check) -> String {
    format!(
        "  {:<20} {:<8} {:<4} {:<48} {:<10} {:>9.2e} / {:<7.0e} max|d| {:>8.2e} {:>10.2} ms  {}{}",
        c.family,
        c.tier,
        c.dtype,
        c.shape,
        c.metric,
        c.error,
        c.tol,
        c.max_abs,
        c.ms,
        if c.pass { "PASS" } else { "FAIL" },
        if c.note.is_empty() { String::new() } else { format!("  ({})", c.note) }
    )
}

pub fn selfcheck(g: &Global, a: &SelfcheckArgs) -> anyhow::Result<()> {
    let inject = Inject::from_env()?;
    if let Some(i) = &inject {
        eprintln!("warning: {INJECT_ENV} is set ({i:?}): the self-check is deliberately broken (a test hook)");
    }
    let opts = Options { quick: a.quick, families: a.families.clone(), inject, tiered_only: false };
    opts.validate()?;
    let base = g.device_options();
    let probe = dstyle_vk::engine::Device::new(&base)?;
    let (run, skipped) = tiers::resolve(&probe, &a.tiers).map_err(anyhow::Error::msg)?;
    let (name, driver, validation) = (probe.info().name.clone(), probe.info().driver.clone(), probe.validation_enabled());
    drop(probe);
    if !a.json {
        println!(
            "self-check on {name} ({driver}), {} shapes, validation {}, tiers {}{}",
            if a.quick { "quick" } else { "SD1.5-sized" },
            if validation { "on" } else { "off" },
            run.join(", "),
            if skipped.is_empty() { String::new() } else { format!(" (not supported here: {})", skipped.join(", ")) }
        );
    }
    let mut checks = vec![];
    for (i, tier) in run.iter().enumerate() {
        let dev = tiers::open(&base, tier)?;
        // Families whose kernels do not depend on the tier run on the first one only.
        let o = Options { tiered_only: i > 0, ..opts.clone() };
        let mut show = |r: &Check| {
            if !a.json {
                println!("{}", line(r));
            }
        };
        let rows = selfcheck::run_with(&dev, &tiers::current(&dev), &o, &mut show).with_context(|| format!("self-check on tier {tier}"))?;
        checks.extend(rows);
    }
    let failed: Vec<&Check> = checks.iter().filter(|c| !c.pass).collect();
    let report = serde_json::json!({
        "device": name,
        "driver": driver,
        "quick": a.quick,
        "validation": validation,
        "tiers": run,
        "tiers_skipped": skipped,
        "passed": checks.len() - failed.len(),
        "failed": failed.len(),
        "checks": checks,
    });
    let text = serde_json::to_string_pretty(&report)?;
    if let Some(p) = &a.report {
        dstyle_vk::io::write_atomic(p, text.as_bytes())?;
    }
    if a.json {
        println!("{text}");
    }
    if checks.is_empty() {
        anyhow::bail!("no checks ran");
    }
    if !failed.is_empty() {
        let names: Vec<String> = failed.iter().map(|c| format!("{} {} {}", c.family, c.tier, c.dtype)).collect();
        anyhow::bail!("{} of {} checks failed: {}", failed.len(), checks.len(), names.join(", "));
    }
    if !a.json {
        println!("all {} checks passed", checks.len());
    }
    Ok(())
}
