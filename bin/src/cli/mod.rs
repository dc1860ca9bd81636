//! Subcommands. Each lives in its own file; this file dispatches and holds what they
//! share (option parsing, the validation check, how library errors name options).
use clap::{Parser, Subcommand};
use std::process::ExitCode;

mod batch;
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
    /// Kernel tier for GEMM, convolution and attention: portable, tiled or coopmat (default:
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
    /// Run many stylisation jobs from a manifest on one device, the model loaded once; each job resumable.
    Batch(batch::BatchArgs),
}

/// Ends the command with this exit code, without an error message (a run stopped by a
/// signal after its checkpoint: 128 + the signal number).
#[derive(Debug)]
pub struct Exit(pub u8);

impl std::fmt::Display for Exit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "exit {}", self.0)
    }
}

impl std::error::Error for Exit {}

/// The engine error anywhere in an error chain (directly or inside a library error).
fn engine_error(e: &anyhow::Error) -> Option<&dstyle_vk::engine::EngineError> {
    e.chain().find_map(|c| {
        c.downcast_ref::<dstyle_vk::engine::EngineError>().or_else(|| match c.downcast_ref::<dstyle_vk::sd::SdError>() {
            Some(dstyle_vk::sd::SdError::Engine(e)) => Some(e),
            _ => None,
        })
    })
}

/// The exit code of a failed command. The table (farm schedulers retry on 4):
///
/// | code | meaning |
/// |---|---|
/// | 0 | success (also: `--resume auto` on a finished run) |
/// | 1 | internal or runtime error (e.g. a non-finite loss) |
/// | 2 | bad usage or input (clap's usage errors too) |
/// | 3 | no usable Vulkan device |
/// | 4 | device fault: device lost, GPU hang / timeout — retryable, perhaps on another node |
/// | 5 | an output or checkpoint could not be written (disk full, I/O error) |
/// | 129 / 130 / 143 | SIGHUP / SIGINT / SIGTERM, after a checkpoint |
pub fn exit_code(e: &anyhow::Error) -> u8 {
    use dstyle_vk::engine::{vk, EngineError};
    use dstyle_vk::sd::SdError;
    if let Some(Exit(c)) = e.downcast_ref::<Exit>() {
        return *c;
    }
    let write_failed = |c: &(dyn std::error::Error + 'static)| {
        c.downcast_ref::<dstyle_vk::io::WriteError>().is_some()
            || matches!(c.downcast_ref::<SdError>(), Some(SdError::Output(_) | SdError::Write(_)))
            || matches!(c.downcast_ref::<dstyle_vk::scene::SceneError>(), Some(dstyle_vk::scene::SceneError::Write(_)))
    };
    if e.chain().any(write_failed) {
        return 5;
    }
    if let Some(ee) = engine_error(e) {
        return match ee {
            EngineError::NoLoader(_) | EngineError::NoDevice(_) | EngineError::DeviceNotFound { .. } => 3,
            EngineError::DeviceLost { .. } | EngineError::Timeout { .. } => 4,
            EngineError::Vk { result: vk::Result::ERROR_DEVICE_LOST, .. } => 4,
            _ => 1,
        };
    }
    let bad_input =
        e.downcast_ref::<SdError>().is_some_and(|e| !matches!(e, SdError::Engine(_) | SdError::NonFinite(_) | SdError::Cancelled))
            || e.downcast_ref::<dstyle_vk::scene::SceneError>().is_some_and(|e| matches!(e, dstyle_vk::scene::SceneError::Bad { .. }));
    if bad_input {
        2
    } else {
        1
    }
}

/// The one-line error message of a failed command (library settings named as options).
pub fn error_line(e: &anyhow::Error) -> String {
    describe(e)
}

/// Runs the command; the exit codes are [`exit_code`]'s table. Under `--json-progress`
/// (`--progress json`) an error is also a JSON event on stdout:
/// `{"event": "error", "message": …, "exit_code": …, "retryable": …}`.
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
        Cmd::Batch(a) => batch::batch(&cli.global, a),
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let code = exit_code(&e);
            if e.downcast_ref::<Exit>().is_none() {
                let msg = describe(&e);
                eprintln!("error: {msg}");
                let mode = match &cli.cmd {
                    Cmd::Run(a) => Some(a.mode()),
                    Cmd::Batch(a) => Some(a.mode()),
                    _ => None,
                };
                match mode {
                    Some(run::ProgressMode::Json) => {
                        println!("{}", serde_json::json!({"event": "error", "message": msg, "exit_code": code, "retryable": code == 4}))
                    }
                    Some(run::ProgressMode::Openjd) => println!("openjd_fail: {msg}"),
                    _ => {}
                }
            }
            ExitCode::from(code)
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

#[cfg(test)]
mod tests {
    use super::{exit_code, Exit};
    use dstyle_vk::engine::EngineError;
    use dstyle_vk::sd::SdError;

    #[test]
    fn exit_code_table() {
        let lost = || EngineError::DeviceLost { graph: "iteration".into(), last_node: "unet.up.0".into() };
        let timeout = || EngineError::Timeout { what: "iteration".into(), waited_ms: 600_000 };
        assert_eq!(exit_code(&lost().into()), 4);
        assert_eq!(exit_code(&SdError::Engine(timeout()).into()), 4);
        assert_eq!(exit_code(&anyhow::Error::from(SdError::Engine(lost())).context("running the job")), 4);
        assert_eq!(exit_code(&EngineError::NoDevice(String::new()).into()), 3);
        let out = dstyle_vk::io::IoError::new(std::path::Path::new("/out/point_cloud.ply"), "No space left on device");
        assert_eq!(exit_code(&SdError::Output(out).into()), 5);
        assert_eq!(exit_code(&SdError::Setting { field: "size", reason: "odd".into() }.into()), 2);
        assert_eq!(exit_code(&SdError::NonFinite("nan".into()).into()), 1);
        assert_eq!(exit_code(&EngineError::Graph { graph: "g".into(), reason: "r".into() }.into()), 1);
        assert_eq!(exit_code(&Exit(143).into()), 143);
    }
}
