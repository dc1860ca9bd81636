//! SD1.5 model benchmark: UNet forward+backward (to the latent, through all 16 taps) and
//! VAE encoder forward+backward (to the image), for the small test architecture at a
//! 16×16 latent and the full-size SD1.5 architecture (random weights) at 32×32 latents,
//! next to PyTorch/diffusers on the CPU for the same configurations in the same run
//! (`bench/peers/sd.py`). `DSTYLE_BENCH_FULL64=1` adds full size at 64×64 latents.
//!
//! `DSTYLE_PYTHON=/path/to/python cargo bench -p dstyle-bench --bench sd`
use dstyle_bench::{device, peer, peer_value};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::core::fill;
use dstyle_kernels::tape::{Grads, Tape};
use dstyle_vk::sd::config::{UNetConfig, VaeConfig};
use dstyle_vk::sd::layers::Net;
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

/// (forward ms, backward ms) of the UNet on a `[1, 4, l, l]` latent.
fn unet_times(dev: &dstyle_engine::Device, cfg: UNetConfig, l: usize) -> (f64, f64) {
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
        grads.seed(&t.out, d);
    }
    tape.backward(&mut g, &mut grads).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap(); // JIT
    exec.run().unwrap();
    let p = exec.profile().unwrap();
    let bwd: f64 = p.nodes.iter().filter(|n| n.name.contains(".backward") || n.name.contains(".sum")).map(|n| n.ms).sum();
    (p.total_ms() - bwd, bwd)
}

fn vae_times(dev: &dstyle_engine::Device, cfg: VaeConfig, s: usize) -> (f64, f64) {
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
    grads.seed(&z, d);
    tape.backward(&mut g, &mut grads).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap();
    exec.run().unwrap();
    let p = exec.profile().unwrap();
    let bwd: f64 = p.nodes.iter().filter(|n| n.name.contains(".backward") || n.name.contains(".sum")).map(|n| n.ms).sum();
    (p.total_ms() - bwd, bwd)
}

fn main() {
    let dev = device();
    println!("device: {} ({})", dev.info().name, dev.info().driver);
    let mut cases: Vec<(&str, usize)> = vec![("small", 16), ("full", 32)];
    if std::env::var("DSTYLE_BENCH_FULL64").is_ok_and(|v| v == "1") {
        cases.push(("full", 64));
    }
    println!("{:<28} {:>10} {:>10} {:>12} {:>12} {:>8}", "model (latent)", "fwd ms", "bwd ms", "torch fwd", "torch bwd", "speedup");
    for (which, l) in cases {
        let (ucfg, vcfg) = if which == "small" { small_configs() } else { (UNetConfig::default(), VaeConfig::default()) };
        let p = peer("sd.py", &[which.to_string(), l.to_string()]);
        let (uf, ub) = unet_times(&dev, ucfg, l);
        let (vf, vb) = vae_times(&dev, vcfg, 8 * l);
        let f = |v: Option<f64>| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
        for (label, ours_f, ours_b, key) in [("UNet", uf, ub, "unet"), ("VAE encoder", vf, vb, "vae")] {
            let tf = peer_value(&p, &format!("{key}_fwd_ms"));
            let tb = peer_value(&p, &format!("{key}_bwd_ms"));
            let speedup = tf.zip(tb).map(|(a, b)| (a + b) / (ours_f + ours_b));
            println!(
                "{:<28} {:>10.1} {:>10.1} {:>12} {:>12} {:>7}",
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
