//! SD1.5 model benchmark: UNet forward+backward (to the latent, through all 16 taps) and
//! VAE encoder forward+backward (to the image), for the small test architecture at a
//! 16×16 latent and the full-size SD1.5 architecture (random weights) at 32×32 latents,
//! next to PyTorch/diffusers on the CPU for the same configurations in the same run
//! (`bench/peers/sd.py`, input gradients only on both sides). `DSTYLE_BENCH_FULL64=1`
//! adds full size at 64×64 latents; `DSTYLE_BENCH_SD=small:16,full:32` picks the cases.
//!
//! Our times are the device timestamps of the graph's nodes (pipeline creation, where
//! lavapipe JITs, happens before): the median of 3 replays after a warm-up for the small
//! model, one replay for full size (minutes each on lavapipe). Backward = the nodes of the
//! tape's backward (`*.backward`, gradient sums); forward = the rest.
//!
//! `DSTYLE_BENCH_TOP=N` prints each graph's N slowest nodes; `DSTYLE_BENCH_SD_ONLY=unet|vae`
//! runs one model of each case.
//!
//! `DSTYLE_PYTHON=/path/to/python cargo bench -p dstyle-bench --bench sd`
use dstyle_bench::{device, median, peer, peer_value};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::autodiff::{Grads, Net, Tape};
use dstyle_kernels::core::fill;
use dstyle_vk::sd::config::{UNetConfig, VaeConfig};
use dstyle_vk::sd::unet::UNet;
use dstyle_vk::sd::vae::VaeEncoder;
use dstyle_vk::weights::VarBuilder;
use std::path::PathBuf;

fn small_configs() -> (UNetConfig, VaeConfig) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join("tests").join("fixtures").join("sd");
    (
        UNetConfig::from_file(&dir.join("unet").join("config.json")).unwrap(),
        VaeConfig::from_file(&dir.join("vae").join("config.json")).unwrap(),
    )
}

/// (forward ms, backward ms) from the node profile: the median over `reps` replays
/// (after one warm-up replay when `reps > 1`).
fn split_times(exec: &dstyle_engine::Exec, reps: usize) -> (f64, f64) {
    // Full size takes many minutes per replay on a loaded lavapipe: wait far longer than
    // the default host-wait timeout.
    let run = || {
        let v = exec.submit().unwrap();
        exec.wait(v, std::time::Duration::from_secs(4 * 3600)).unwrap();
    };
    if reps > 1 {
        run();
    }
    let (mut f, mut b) = (vec![], vec![]);
    for _ in 0..reps.max(1) {
        run();
        let p = exec.profile().unwrap();
        if let Some(top) = std::env::var("DSTYLE_BENCH_TOP").ok().and_then(|v| v.parse::<usize>().ok()) {
            let mut nodes = p.nodes.clone();
            nodes.sort_by(|a, b| b.ms.partial_cmp(&a.ms).unwrap_or(std::cmp::Ordering::Equal));
            for n in nodes.iter().take(top) {
                println!("    {:>10.1} ms  {}", n.ms, n.name);
            }
        }
        let bwd: f64 = p.nodes.iter().filter(|n| n.name.contains(".backward") || n.name.contains(".sum")).map(|n| n.ms).sum();
        f.push(p.total_ms() - bwd);
        b.push(bwd);
    }
    (median(&mut f), median(&mut b))
}

/// (forward ms, backward ms) of the UNet on a `[1, 4, l, l]` latent.
fn unet_times(dev: &dstyle_engine::Device, cfg: UNetConfig, l: usize, reps: usize) -> (f64, f64) {
    let cross = cfg.cross_attention_dim;
    let unet = UNet::load(&VarBuilder::random(dev, DType::F32, 1), cfg).unwrap();
    let latent = Tensor::new(dev, "bench.latent", &[1, 4, l, l], DType::F32).unwrap();
    let text = Tensor::new(dev, "bench.text", &[77, cross], DType::F32).unwrap();
    let ts = Tensor::new(dev, "bench.t", &[1], DType::F32).unwrap();
    ts.upload_f32(dev, &[1.0]).unwrap();
    let mut g = Graph::new(dev, "bench.unet");
    fill(&mut g, "init.latent", &latent, 0.3).unwrap();
    fill(&mut g, "init.text", &text, 0.1).unwrap();
    let mut tape = Tape::new();
    let taps = {
        let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: true };
        unet.forward(&mut net, "unet", &latent, &ts, &text).unwrap()
    };
    let mut grads = Grads::new();
    for (i, t) in taps.iter().enumerate() {
        let d = Tensor::transient(dev, &format!("seed.{i}"), t.out.shape(), DType::F32);
        fill(&mut g, &format!("seed.{i}"), &d, 1e-3).unwrap();
        grads.seed(&mut g, &t.out, d).unwrap();
    }
    tape.backward(&mut g, &mut grads).unwrap();
    let exec = g.build().unwrap();
    split_times(&exec, reps)
}

fn vae_times(dev: &dstyle_engine::Device, cfg: VaeConfig, s: usize, reps: usize) -> (f64, f64) {
    let vae = VaeEncoder::load(&VarBuilder::random(dev, DType::F32, 2), cfg).unwrap();
    let image = Tensor::new(dev, "bench.image", &[1, 3, s, s], DType::F32).unwrap();
    let mut g = Graph::new(dev, "bench.vae");
    fill(&mut g, "init.image", &image, 0.5).unwrap();
    let mut tape = Tape::new();
    let z = {
        let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: true };
        vae.forward(&mut net, "vae", &image).unwrap()
    };
    let d = Tensor::transient(dev, "seed", z.shape(), DType::F32);
    fill(&mut g, "seed", &d, 1e-3).unwrap();
    let mut grads = Grads::new();
    grads.seed(&mut g, &z, d).unwrap();
    tape.backward(&mut g, &mut grads).unwrap();
    let exec = g.build().unwrap();
    split_times(&exec, reps)
}

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    println!("device: {} ({})", dev.info().name, dev.info().driver);
    let mut cases: Vec<(String, usize)> = match std::env::var("DSTYLE_BENCH_SD") {
        Ok(v) if !v.trim().is_empty() => v
            .split(',')
            .map(|c| {
                let (w, l) = c.trim().split_once(':').expect("DSTYLE_BENCH_SD: cases like small:16,full:32");
                assert!(w == "small" || w == "full", "DSTYLE_BENCH_SD: model 'small' or 'full', not '{w}'");
                (w.to_string(), l.parse().expect("DSTYLE_BENCH_SD: latent size"))
            })
            .collect(),
        _ => vec![("small".into(), 16), ("full".into(), 32)],
    };
    if std::env::var("DSTYLE_BENCH_FULL64").is_ok_and(|v| v == "1") {
        cases.push(("full".into(), 64));
    }
    println!("{:<28} {:>10} {:>10} {:>12} {:>12} {:>8}", "model (latent)", "fwd ms", "bwd ms", "torch fwd", "torch bwd", "torch/ours");
    for (which, l) in cases {
        let small = which == "small";
        let (ucfg, vcfg) = if small { small_configs() } else { (UNetConfig::default(), VaeConfig::default()) };
        let t0 = std::time::Instant::now();
        let p = peer("sd.py", &[which.to_string(), l.to_string()]);
        let t_peer = t0.elapsed().as_secs_f64();
        let reps = if small { 3 } else { 1 };
        let f = |v: Option<f64>| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
        let models: [(&str, &str, Box<dyn Fn() -> (f64, f64)>); 2] = [
            ("UNet", "unet", Box::new(|| unet_times(&dev, ucfg.clone(), l, reps))),
            ("VAE encoder", "vae", Box::new(|| vae_times(&dev, vcfg.clone(), 8 * l, reps))),
        ];
        let only = std::env::var("DSTYLE_BENCH_SD_ONLY").unwrap_or_default();
        for (label, key, run) in models {
            if !only.is_empty() && only != key {
                continue;
            }
            let t0 = std::time::Instant::now();
            let (ours_f, ours_b) = run();
            let wall = t0.elapsed().as_secs_f64();
            let tf = peer_value(&p, &format!("{key}_fwd_ms"));
            let tb = peer_value(&p, &format!("{key}_bwd_ms"));
            let speedup = tf.zip(tb).map(|(a, b)| (a + b) / (ours_f + ours_b));
            println!(
                "{:<28} {:>10.1} {:>10.1} {:>12} {:>12} {:>7}   ({wall:.0} s wall with weights and JIT; peer run {t_peer:.0} s)",
                format!("{label} {which} ({l}x{l})"),
                ours_f,
                ours_b,
                f(tf),
                f(tb),
                speedup.map(|s| format!("{s:.2}x")).unwrap_or_else(|| "-".into())
            );
        }
    }
}
