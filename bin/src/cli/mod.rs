//! Subcommands. Each lives in its own file; this file dispatches and holds what they
//! share (option parsing, the validation check, how library errors name options).
use clap::{Parser, Subcommand};
use std::process::ExitCode;

mod bench;
mod demo_scene;
mod eval;
mod info;
mod probe;
mod probe_mv;
mod render;
mod run;
mod selfcheck;

/// Global options shared by every subcommand.
#[derive(Debug, clap::Args, Clone)]
pub struct Global {
    /// Vulkan device: index or name substring (default: DSTYLE_DEVICE, then the best GPU).
    #[arg(long, global = true)]
    pub device: Option<String>,
    /// Turn on the Khronos validation layer.
    #[arg(long, global = true)]
    pub validate: bool,
    /// Kernel tier for GEMM and convolution: portable, tiled or coopmat (default:
    /// DSTYLE_KERNELS, else the fastest the device supports; coopmat is opt-in).
    #[arg(long, global = true, value_name = "TIER")]
    pub kernels: Option<dstyle_vk::engine::KernelTier>,
}

impl Global {
    /// The device options these flags select.
    pub fn device_options(&self) -> dstyle_vk::engine::DeviceOptions {
        dstyle_vk::engine::DeviceOptions {
            selector: self.device.clone(),
            validation: self.validate.then_some(true),
            kernels: self.kernels,
            ..Default::default()
        }
    }
    /// Opens the device these options select.
    pub fn open_device(&self) -> anyhow::Result<dstyle_vk::engine::Device> {
        Ok(dstyle_vk::engine::Device::new(&self.device_options())?)
    }
}

#[derive(Debug, Parser)]
#[command(
    name = "dstyle-vk",
    version,
    about = "DiffStyle3D stylisation of 3D Gaussian Splatting scenes on a headless Vulkan compute engine"
)]
struct Cli {
    #[command(flatten)]
    global: Global,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// List Vulkan devices, drivers, and the features and limits that matter here.
    Info(info::InfoArgs),
    /// Time GEMM, convolution and attention per kernel tier and one whole iteration, with % of peak.
    Bench(Box<bench::BenchArgs>),
    /// Run every kernel family on the device against CPU references and report.
    Selfcheck(selfcheck::SelfcheckArgs),
    /// Render a scene's cameras: colour PNGs, depth EXRs, a contact sheet.
    Render(render::RenderArgs),
    /// Write the procedural demo scene (PLY + cameras.json).
    DemoScene(demo_scene::DemoSceneArgs),
    /// Single-view Attention-Aware Loss of an image and its gradient (no geometry guidance).
    Probe(probe::ProbeArgs),
    /// Geometric short- and long-range consistency RMSE of a scene's renders (docs/method.md §8), as a table and JSON.
    Eval(eval::EvalArgs),
    /// Stylise a 3DGS scene after a style image (DiffStyle3D): the whole optimisation on the device.
    Run(Box<run::RunArgs>),
}

/// Exit codes: 0 success, 1 runtime failure, 2 bad usage or input (clap uses 2 too),
/// 3 no usable Vulkan device.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let res = match &cli.cmd {
        Cmd::Info(a) => info::info(&cli.global, a),
        Cmd::Bench(a) => bench::bench(&cli.global, a),
        Cmd::Selfcheck(a) => selfcheck::selfcheck(&cli.global, a),
        Cmd::Render(a) => render::render(&cli.global, a),
        Cmd::DemoScene(a) => demo_scene::demo_scene_cmd(&cli.global, a),
        Cmd::Probe(a) => probe::probe(&cli.global, a),
        Cmd::Eval(a) => eval::eval(&cli.global, a),
        Cmd::Run(a) => run::run(&cli.global, a),
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", describe(&e));
            let no_device = e.downcast_ref::<dstyle_vk::engine::EngineError>().is_some_and(|e| {
                matches!(
                    e,
                    dstyle_vk::engine::EngineError::NoLoader(_)
                        | dstyle_vk::engine::EngineError::NoDevice(_)
                        | dstyle_vk::engine::EngineError::DeviceNotFound { .. }
                )
            });
            let bad_input = e.downcast_ref::<dstyle_vk::sd::SdError>().is_some_and(|e| !matches!(e, dstyle_vk::sd::SdError::Engine(_)))
                || e.downcast_ref::<dstyle_vk::scene::SceneError>().is_some_and(|e| matches!(e, dstyle_vk::scene::SceneError::Bad { .. }));
            ExitCode::from(if no_device {
                3
            } else if bad_input {
                2
            } else {
                1
            })
        }
    }
}

/// The command-line option of a library setting ([`dstyle_vk::sd::SdError::Setting`]).
fn flag(field: &str) -> String {
    match field {
        "content_photos" => "--content-images".into(),
        "probe_views" => "--views".into(),
        f => format!("--{}", f.replace('_', "-")),
    }
}

/// An error chain as `{:#}` prints it, with library settings named as options.
fn describe(e: &anyhow::Error) -> String {
    use dstyle_vk::sd::SdError;
    let parts: Vec<String> = e
        .chain()
        .map(|c| match c.downcast_ref::<SdError>() {
            Some(SdError::Setting { field, reason }) => format!("{}: {reason}", flag(field)),
            Some(SdError::Memory { reason, try_instead }) => {
                let items: Vec<String> =
                    try_instead.iter().map(|(f, v)| if v == "true" { flag(f) } else { format!("{} {v}", flag(f)) }).collect();
                let list = match items.split_last() {
                    Some((last, rest)) if !rest.is_empty() => format!("{} or {last}", rest.join(", ")),
                    Some((last, _)) => last.clone(),
                    None => "other settings".into(),
                };
                format!("{reason}; try {list}")
            }
            _ => c.to_string(),
        })
        .collect();
    // What anyhow's `{:#}` prints: the chain joined with ": ".
    parts.join(": ")
}

/// Parses `a..b` or `i,j,k` (`--layers`).
pub fn parse_layers(s: &str) -> anyhow::Result<Vec<usize>> {
    use anyhow::{bail, Context};
    let s = s.trim();
    if let Some((a, b)) = s.split_once("..") {
        let (a, b): (usize, usize) = (a.trim().parse().context("--layers start")?, b.trim().parse().context("--layers end")?);
        if a >= b {
            bail!("--layers {s}: empty range");
        }
        return Ok((a..b).collect());
    }
    let v = s
        .split(',')
        .map(|x| x.trim().parse::<usize>().with_context(|| format!("--layers: '{x}' is not a layer index")))
        .collect::<anyhow::Result<Vec<_>>>()?;
    if v.is_empty() {
        bail!("--layers is empty");
    }
    Ok(v)
}

/// With `--validate`: a validation error anywhere in the command fails it.
pub fn check_validation(dev: &dstyle_vk::engine::Device) -> anyhow::Result<()> {
    if dev.validation_enabled() && dev.validation().error_count() > 0 {
        anyhow::bail!(
            "the Vulkan validation layer reported {} error(s): {:#?}",
            dev.validation().error_count(),
            dev.validation().messages()
        );
    }
    Ok(())
}
