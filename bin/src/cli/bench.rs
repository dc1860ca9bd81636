//! `dstyle-vk bench`: kernel timings per tier at SD1.5 shapes and one whole iteration,
//! as a table or `--json` (see `dstyle_vk::bench`).
use super::Global;
use anyhow::Context;
use dstyle_vk::bench::iteration::{self, Model, Spec, SCENE_ITERATIONS};
use dstyle_vk::bench::{kernels, pct, peaks, tiers};
use dstyle_vk::engine::vk;
use std::path::PathBuf;

/// What `bench` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum What {
    /// GEMM, convolution and attention kernels.
    Kernels,
    /// One whole iteration, split by stage.
    Iteration,
    /// Both.
    All,
}

/// Options of `bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// What to run.
    #[arg(long, value_enum, default_value = "all")]
    pub what: What,
    /// Tiny kernel shapes and a tiny iteration (64², N = 2, 2000 Gaussians, demo model)
    /// unless given explicitly: for CPU devices and tests.
    #[arg(long)]
    pub quick: bool,
    /// Kernel tier (repeatable; `all`, the default, is every tier the device supports).
    #[arg(long = "tier", value_name = "TIER")]
    pub tiers: Vec<String>,
    /// Timed replays per kernel (median reported).
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Iteration working size, a multiple of 64 (default 512).
    #[arg(long)]
    pub size: Option<usize>,
    /// Iteration views N (default 4).
    #[arg(long)]
    pub views: Option<usize>,
    /// Gaussians of the demo scene (default 100000).
    #[arg(long)]
    pub gaussians: Option<usize>,
    /// Model: `demo` (small, random weights), `sd15-random` (full-size SD1.5 layout,
    /// random weights) or a path to SD1.5 weights. Default: `sd15-random` on GPUs,
    /// `demo` on CPU devices.
    #[arg(long)]
    pub model: Option<String>,
    /// Keep the model in f32 even where the device has 16-bit storage (default: f16
    /// where supported).
    #[arg(long)]
    pub f32: bool,
    /// Storage type of the model and the kernel benchmarks, f32 or f16 (the iteration's
    /// `--precision`; default: f16 where the device has 16-bit storage, as `--f32` says).
    #[arg(long, value_name = "f32|f16", conflicts_with = "f32")]
    pub precision: Option<dstyle_vk::stylize::Precision>,
    /// Untimed iterations first.
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Timed iterations.
    #[arg(long, default_value_t = 3)]
    pub iters: usize,
    /// Write the inputs of the PyTorch peer of the iteration (`bench/peers/iteration.py`)
    /// into this folder.
    #[arg(long, value_name = "DIR")]
    pub peer_dir: Option<PathBuf>,
    /// Print the report as JSON on stdout instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// Also write the JSON report to this file.
    #[arg(long, value_name = "FILE")]
    pub report: Option<PathBuf>,
}

fn gib(b: u64) -> f64 {
    b as f64 / (1u64 << 30) as f64
}

pub fn bench(g: &Global, a: &BenchArgs) -> anyhow::Result<()> {
    if a.size.is_some_and(|s| s == 0 || s % 64 != 0) || a.views == Some(0) || a.gaussians == Some(0) || a.iters == 0 {
        anyhow::bail!("bench: --size must be a positive multiple of 64; --views, --gaussians and --iters must be positive");
    }
    let base = g.device_options();
    let probe = dstyle_vk::engine::Device::new(&base)?;
    let (run, skipped) = tiers::resolve(&probe, &a.tiers).map_err(anyhow::Error::msg)?;
    let info = probe.info().clone();
    let cpu = info.device_type == vk::PhysicalDeviceType::CPU;
    let f16 = match a.precision {
        Some(p) if p == dstyle_vk::stylize::Precision::F16 && !dstyle_vk::stylize::Precision::f16_supported(&probe) => {
            anyhow::bail!("bench: --precision f16 needs 16-bit storage and f16 arithmetic, which '{}' lacks", probe.info().name)
        }
        Some(p) => p == dstyle_vk::stylize::Precision::F16,
        None => !a.f32 && probe.features().storage_f16,
    };
    let peak = peaks::lookup(&info.name);
    // The attained f32 rate, measured on this device (a fraction of a second; the
    // kernels' "%att" column). A failure is reported, not fatal: it only loses a column.
    let attained = match peaks::measure_f32_tflops(&probe, 12) {
        Ok(t) => Some(t),
        Err(e) => {
            eprintln!("bench: the attained f32 rate was not measured: {e}");
            None
        }
    };
    drop(probe);
    let peaks = peaks::Peaks { table: peak, attained_f32_tflops: attained };
    let model = match a.model.as_deref() {
        Some("demo") => Model::Demo,
        Some("sd15-random") => Model::Sd15Random,
        Some(p) => Model::Weights(PathBuf::from(p)),
        None if cpu || a.quick => Model::Demo,
        None => Model::Sd15Random,
    };
    let q = a.quick;
    let spec = Spec {
        size: a.size.unwrap_or(if q { 64 } else { 512 }),
        views: a.views.unwrap_or(if q { 2 } else { 4 }),
        gaussians: a.gaussians.unwrap_or(if q { 2000 } else { 100_000 }),
        model,
        f16,
        warmup: a.warmup,
        iters: a.iters,
        peer_dir: a.peer_dir.clone(),
    };
    let say = |s: String| {
        if !a.json {
            println!("{s}");
        }
    };
    say(format!(
        "bench on {} ({}), tiers {}{}; peak: {}; attained: {}",
        info.name,
        info.driver,
        run.join(", "),
        if skipped.is_empty() { String::new() } else { format!(" (not supported here: {})", skipped.join(", ")) },
        peak.map_or("unknown peak (not in the table of known devices)".to_string(), |p| format!(
            "{} ({} TFLOPS f32 SIMT, {} TFLOPS f16 matrix, vendor datasheet)",
            p.name, p.f32_tflops, p.f16_matrix_tflops
        )),
        attained.map_or("not measured".to_string(), |t| format!("{:.3} TFLOPS f32 multiply-add, measured here (%att)", t))
    ));
    let (mut krows, mut iters) = (vec![], vec![]);
    for (i, tier) in run.iter().enumerate() {
        let dev = tiers::open(&base, tier)?;
        let tier = &tiers::current(&dev);
        if a.what != What::Iteration {
            // Attention kernels do not depend on the tier: timed on the first one only.
            let rows =
                kernels::run(&dev, tier, a.quick, a.reps, peaks, i > 0).with_context(|| format!("kernel benchmarks on tier {tier}"))?;
            say(format!(
                "\n{:<18} {:<8} {:<4} {:<26} {:>9} {:>10} {:>8} {:>7} {:>8} {:>6}",
                "kernel", "tier", "type", "shape", "GFLOP", "ms", "TFLOPS", "%f32pk", "%f16mx", "%att"
            ));
            for r in &rows {
                say(format!(
                    "{:<18} {:<8} {:<4} {:<26} {:>9.2} {:>10.3} {:>8.2} {:>7} {:>8} {:>6}",
                    r.op,
                    r.tier,
                    r.dtype,
                    r.shape,
                    r.gflop,
                    r.ms,
                    r.tflops,
                    pct(r.pct_f32_peak),
                    pct(r.pct_f16_matrix_peak),
                    pct(r.pct_f32_attained)
                ));
            }
            krows.extend(rows);
        }
        if a.what != What::Kernels {
            let rep = iteration::run(&dev, &spec, peaks).with_context(|| format!("the iteration benchmark on tier {tier}"))?;
            say(format!(
                "\niteration, tier {tier}: {} ({}), {}², N = {}, {} Gaussians; setup {:.1} s",
                rep.model, rep.dtype, rep.size, rep.views, rep.gaussians, rep.setup_s
            ));
            say(format!("  {:<30} {:>10} {:>9} {:>8} {:>7} {:>8} {:>6}", "stage", "ms", "GFLOP", "TFLOPS", "%f32pk", "%f16mx", "%att"));
            for s in rep.stages.iter().filter(|s| s.ms > 0.0 || s.gflop.is_some()) {
                say(format!(
                    "  {:<30} {:>10.2} {:>9} {:>8} {:>7} {:>8} {:>6}",
                    s.stage,
                    s.ms,
                    s.gflop.map_or("—".into(), |v| format!("{v:.1}")),
                    s.tflops.map_or("—".into(), |v| format!("{v:.2}")),
                    pct(s.pct_f32_peak),
                    pct(s.pct_f16_matrix_peak),
                    pct(s.pct_f32_attained)
                ));
            }
            say(format!(
                "  {:.3} s/iteration (device {:.3} s), projected {:.0} s per scene ({SCENE_ITERATIONS} iterations), peak device memory {:.2} GiB",
                rep.s_per_iteration,
                rep.device_s_per_iteration,
                rep.projected_s_per_scene,
                gib(rep.peak_device_bytes)
            ));
            iters.push(serde_json::json!({ "tier": tier, "report": rep }));
        }
    }
    let report = serde_json::json!({
        "device": info.name,
        "driver": info.driver,
        "peak": peak,
        "peak_note": if peak.is_some() { "vendor datasheet, dense" } else { "unknown peak" },
        "attained_f32_tflops": attained,
        "attained_note": "f32 multiply-add chains from registers (glsl/bench/peak.comp), measured on this device",
        "tiers": run,
        "tiers_skipped": skipped,
        "kernels": krows,
        "iterations": iters,
    });
    let text = serde_json::to_string_pretty(&report)?;
    if let Some(p) = &a.report {
        dstyle_vk::io::write_atomic(p, text.as_bytes())?;
    }
    if a.json {
        println!("{text}");
    }
    Ok(())
}
