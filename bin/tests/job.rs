//! The library job (`dstyle_vk::stylize::job::stylize`) as a render-farm host drives it,
//! on lavapipe with the validation layer on: one device and one model shared by several
//! jobs, in-memory inputs and results, progress through the observer, cancellation
//! during the setup (returns before any iteration) and between iterations (checkpoints
//! on disk and in memory), and a resumed job ending bit-identical to an uninterrupted one.
use dstyle_vk::engine::{Device, DeviceOptions};
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};
use dstyle_vk::stylize::job::{self, CancelToken, Event, JobConfig, JobInputs, Outcome};
use dstyle_vk::stylize::{checkpoint, StyleConfig};
use std::path::PathBuf;

const ITERS: usize = 3;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dstyle-job-test-{}", std::process::id())).join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// What an observer saw, in order.
#[derive(Debug, Default)]
struct Seen {
    setup: Vec<String>,
    started: usize,
    iterations: Vec<usize>,
    checkpoints: Vec<usize>,
}

impl Seen {
    fn record(&mut self, e: &Event<'_>) {
        match e {
            Event::Setup { phase, .. } => self.setup.push(phase.to_string()),
            Event::Started(_) => self.started += 1,
            Event::Iteration(i) => {
                assert_eq!(i.total, ITERS);
                assert!(i.row.loss.is_finite());
                self.iterations.push(i.iteration);
            }
            Event::Checkpoint { iteration, .. } => self.checkpoints.push(*iteration),
            Event::Outputs { .. } => {}
        }
    }
}

#[test]
fn jobs_share_a_model_cancel_and_resume_exactly() {
    let dev = Device::new(&DeviceOptions { validation: Some(true), ..Default::default() }).expect("a Vulkan device");
    // Loaded once, shared by every job below.
    let sd = dstyle_vk::stylize::demo::demo_model(&dev, 7).unwrap();
    let scene = demo_scene(3000);
    let cameras = demo_cameras(8, 96, 96);
    let style = dstyle_vk::stylize::demo::demo_style();
    let inputs = JobInputs { sd: &sd, scene: &scene, cameras: &cameras, style: &style, content_photos: None };
    let mut style_cfg = StyleConfig::defaults(64, 4, (0..16).collect());
    style_cfg.iters = ITERS;
    style_cfg.seed = 7;
    let base = JobConfig { renders: false, ..JobConfig::new(style_cfg) };

    // 1. Uninterrupted, in memory: nothing written, every event in order.
    let mut seen = Seen::default();
    let full = match job::stylize(&dev, &inputs, &base, &mut |e: &Event<'_>| seen.record(e)).unwrap() {
        Outcome::Finished(f) => f,
        o => panic!("expected a finished job, got {o:?}"),
    };
    for phase in ["style", "content", "record"] {
        assert!(seen.setup.iter().any(|p| p == phase), "no '{phase}' setup phase in {:?}", seen.setup);
    }
    assert_eq!(seen.started, 1);
    assert_eq!(seen.iterations, (1..=ITERS).collect::<Vec<_>>());
    assert!(seen.checkpoints.is_empty(), "no output folder: no checkpoint files");
    assert_eq!(full.history.len(), ITERS);
    assert_eq!(full.record["iterations"], ITERS);
    assert!(full.before.is_empty() && full.after.is_empty());
    assert_eq!(full.scene.len(), scene.len());
    assert!(full.scene.sh != scene.sh, "colours unchanged");
    assert!(full.scene.positions == scene.positions, "geometry changed");

    // 2. Cancelled during the setup: returns before any iteration, nothing to resume.
    let cfg = JobConfig { cancel: CancelToken::new(), ..base.clone() };
    let token = cfg.cancel.clone();
    let mut seen = Seen::default();
    let o = job::stylize(&dev, &inputs, &cfg, &mut |e: &Event<'_>| {
        seen.record(e);
        if matches!(e, Event::Setup { phase: "style", done: 1, .. }) {
            token.cancel();
        }
    })
    .unwrap();
    match o {
        Outcome::Cancelled(s) => {
            assert_eq!(s.iteration, 0);
            assert!(s.state.is_none() && s.checkpoint.is_none());
            assert_eq!(s.reason, 1);
        }
        o => panic!("expected a cancelled job, got {o:?}"),
    }
    assert_eq!(seen.started, 0, "a job cancelled in its setup must not start iterating");
    assert!(!seen.setup.iter().any(|p| p == "content"), "the setup went on after the cancel: {:?}", seen.setup);

    // 2b. Cancelled when the loop starts (from the Started event, before any iteration
    // was submitted): a cancelled job at iteration 0 with a state to resume from.
    let cfg = JobConfig { cancel: CancelToken::new(), ..base.clone() };
    let token = cfg.cancel.clone();
    let mut seen = Seen::default();
    let o = job::stylize(&dev, &inputs, &cfg, &mut |e: &Event<'_>| {
        seen.record(e);
        if matches!(e, Event::Started(_)) {
            token.cancel();
        }
    })
    .unwrap();
    match o {
        Outcome::Cancelled(s) => {
            assert_eq!(s.iteration, 0);
            assert!(s.state.is_some(), "a job cancelled at its start keeps a state to resume from");
            assert_eq!(s.reason, 1);
        }
        o => panic!("expected a cancelled job, got {o:?}"),
    }
    assert!(seen.iterations.is_empty(), "iterations after a cancel at the start: {:?}", seen.iterations);

    // 3. Cancelled after its first iteration, with an output folder: the iteration in
    // flight finishes, a checkpoint is written there and kept in memory, no result.
    let out = tmp("cancelled");
    let cfg = JobConfig { out: Some(out.clone()), checkpoint_every: 0, cancel: CancelToken::new(), ..base.clone() };
    let token = cfg.cancel.clone();
    let mut seen = Seen::default();
    let o = job::stylize(&dev, &inputs, &cfg, &mut |e: &Event<'_>| {
        seen.record(e);
        if matches!(e, Event::Iteration(i) if i.iteration == 1) {
            token.cancel_with(15);
        }
    })
    .unwrap();
    let stopped = match o {
        Outcome::Cancelled(s) => s,
        o => panic!("expected a cancelled job, got {o:?}"),
    };
    assert_eq!(stopped.reason, 15);
    assert!((1..ITERS).contains(&stopped.iteration), "stopped at {}", stopped.iteration);
    assert_eq!(seen.checkpoints, vec![stopped.iteration]);
    assert_eq!(stopped.checkpoint.as_deref(), Some(checkpoint::folder(&out).as_path()));
    assert!(!out.join("point_cloud.ply").exists() && !job::finished(&out));
    let on_disk: checkpoint::Checkpoint<serde_json::Value> = checkpoint::load(&out).unwrap();
    // The checkpoint on disk is the one in memory (bit for bit: unfinished history rows are NaN).
    let in_memory = stopped.state.as_ref().expect("a state to resume from");
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(on_disk.state.iteration, in_memory.iteration);
    for (name, a, b) in [
        ("sh", &on_disk.state.sh, &in_memory.sh),
        ("adam.m", &on_disk.state.adam_m, &in_memory.adam_m),
        ("adam.v", &on_disk.state.adam_v, &in_memory.adam_v),
        ("history", &on_disk.state.history, &in_memory.history),
    ] {
        assert!(bits(a) == bits(b), "checkpoint '{name}' on disk differs from the one in memory");
    }

    // 4. Resumed from the disk checkpoint into the same folder: the same colours, bit for
    // bit, as the uninterrupted job; outputs written, run.json last, checkpoint gone.
    let cfg = JobConfig { out: Some(out.clone()), resume: Some(on_disk.state), ..base.clone() };
    let mut seen = Seen::default();
    let resumed = match job::stylize(&dev, &inputs, &cfg, &mut |e: &Event<'_>| seen.record(e)).unwrap() {
        Outcome::Finished(f) => f,
        o => panic!("expected a finished job, got {o:?}"),
    };
    assert_eq!(seen.iterations, (stopped.iteration + 1..=ITERS).collect::<Vec<_>>());
    assert!(bits(&resumed.scene.sh) == bits(&full.scene.sh), "resumed colours differ from the uninterrupted job");
    let losses = |h: &[dstyle_vk::report::LossRow]| h.iter().map(|r| r.loss.to_bits()).collect::<Vec<_>>();
    assert_eq!(losses(&resumed.history), losses(&full.history));
    assert_eq!(resumed.record["resumed_from"], stopped.iteration);
    assert!(job::finished(&out), "a finished job's folder is recognised as finished");
    assert!(!checkpoint::folder(&out).exists());
    let ply = dstyle_vk::scene::read_ply(&out.join("point_cloud.ply")).unwrap();
    assert!(bits(&ply.sh) == bits(&full.scene.sh), "the written PLY is not the returned scene");
    assert!(!out.join("renders").exists() && !out.join("contact_sheet.png").exists(), "renders were off");

    assert_eq!(dev.validation().error_count(), 0, "validation errors: {:#?}", dev.validation().messages());
}
