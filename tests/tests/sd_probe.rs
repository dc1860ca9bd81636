//! The single-view probe (text encoder, VAE, UNet with taps, targets, loss, backward to
//! the image) against diffusers golden values from tests/golden/gen_sd.py.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device};
use dstyle_vk::sd::probe::build_probe;
use dstyle_vk::sd::Sd15;
use dstyle_vk::weights::{VarBuilder, WeightFiles};
use std::path::PathBuf;

const S: usize = 128;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures").join("sd")
}

fn golden(name: &str, shape: &[usize]) -> Vec<f32> {
    let files = WeightFiles::open(&[fixtures().join("golden.safetensors")]).unwrap();
    VarBuilder::new(&files, device(), DType::F32).get_host(name, shape).unwrap()
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

#[test]
fn probe_matches_diffusers_taps_loss_and_image_gradient() {
    let d = device();
    let sd = Sd15::load_diffusers(d, &fixtures(), DType::F32).unwrap();
    assert_eq!(sd.unet.tap_count(), 16);
    let img = |name: &str| {
        let t = Tensor::new(d, name, &[3, S, S], DType::F32).unwrap();
        t.upload_f32(d, &golden(name, &[3, S, S])).unwrap();
        t
    };
    let (render, content, style) = (img("image.render"), img("image.content"), img("image.style"));
    let layers: Vec<usize> = (0..16).collect();
    let mut g = Graph::new(d, "probe");
    let out = build_probe(&mut g, &sd, &render, &content, &style, &layers, 0.1).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap();
    assert_eq!(exec.recordings(), 1);

    let l = S / 8;
    // f32 everywhere, bf16/fp16-exact weights: differences are summation order through
    // ~100 layers. Taps and the latent agree to NMSE ≲ 1e-9; the loss to 1e-5 relative;
    // the image gradient, through the whole backward, to NMSE 1e-6.
    assert_nmse("latent", &out.latent.download_f32(d).unwrap(), &f64s(&golden("latent", &[4, l, l])), 1e-8);
    for (i, t) in &out.taps {
        let want = golden(&format!("tap.{i}"), t.shape());
        assert_nmse(&format!("tap.{i}"), &t.download_f32(d).unwrap(), &f64s(&want), 1e-7);
    }
    let loss = out.loss.total.download_f32(d).unwrap()[0] as f64;
    let want = golden("loss", &[1])[0] as f64;
    assert!((loss - want).abs() <= 1e-4 * want, "loss {loss} vs {want}");
    assert_nmse("loss_style", &out.loss.loss_style.download_f32(d).unwrap(), &f64s(&golden("loss_style", &[16])), 1e-8);
    assert_nmse("loss_content", &out.loss.loss_content.download_f32(d).unwrap(), &f64s(&golden("loss_content", &[16])), 1e-8);
    assert_nmse("grad_image", &out.grad_image.download_f32(d).unwrap(), &f64s(&golden("grad_image", &[3, S, S])), 1e-6);
    println!("probe memory: {}", exec.memory());
    assert_no_validation_errors();
}

/// The full-size SD1.5 architecture (random weights, generated, never downloaded) builds
/// and runs the probe forward and backward on a 64×64 image. Heavy on lavapipe: run with
/// `cargo test -p dstyle-tests --test sd_probe -- --ignored` (or DSTYLE_HEAVY=1 scripts/test.sh).
///
/// Measured on the 2-core lavapipe (Mesa 25.0.7), lightly loaded: 117 s in all, peak
/// 3.9 GiB (3.88 GiB of f32 weights, 4,084 transients of 421 MiB planned into 39 MiB).
/// The slowest node, 36 s, is the text encoder's first attention: the first dispatch of
/// the head_dim-64 causal attention pipeline (a one-time llvmpipe cost; the other 11
/// layers' identical attentions are not among the slow nodes). Next come the UNet's
/// conv input gradients at 1×1 and 2×2 pixels (≈0.5 s each: the implicit-GEMM pixel
/// tiles are mostly empty at such sizes) and the GEGLU projections' backward.
#[test]
#[ignore]
fn full_size_sd15_runs_forward_and_backward_at_64() {
    use dstyle_vk::sd::config::{ClipConfig, UNetConfig, VaeConfig};
    let d = device();
    let t0 = std::time::Instant::now();
    let sd = Sd15::random(d, DType::F32, 7, ClipConfig::default(), VaeConfig::default(), UNetConfig::default()).unwrap();
    assert_eq!(sd.unet.tap_count(), 16);
    let s = 64;
    let mut rng = dstyle_tests::Rng::new(3);
    let img = |name: &str, rng: &mut dstyle_tests::Rng| dstyle_tests::input(name, &[3, s, s], DType::F32, &rng.vec(3 * s * s, 0.0, 1.0));
    let (r, c, st) = (img("full.render", &mut rng), img("full.content", &mut rng), img("full.style", &mut rng));
    let mut g = Graph::new(d, "probe.full");
    // Its slowest nodes are printed: a timestamp after every node.
    g.set_timestamps(dstyle_engine::Timestamps::Nodes);
    let out = build_probe(&mut g, &sd, &r, &c, &st, &(0..16).collect::<Vec<_>>(), 0.1).unwrap();
    let exec = g.build().unwrap();
    // Far longer than the default host-wait timeout on a CPU device.
    let v = exec.submit().unwrap();
    exec.wait(v, std::time::Duration::from_secs(3 * 3600)).unwrap();
    let mut prof = exec.profile().unwrap().nodes;
    prof.sort_by(|a, b| b.ms.partial_cmp(&a.ms).unwrap());
    for n in prof.iter().take(8) {
        println!("  {:>10.1} ms  {}", n.ms, n.name);
    }
    let loss = out.loss.total.download_f32(d).unwrap()[0];
    let grad = out.grad_image.download_f32(d).unwrap();
    assert!(loss.is_finite() && loss > 0.0, "loss {loss}");
    assert!(grad.iter().all(|v| v.is_finite()) && grad.iter().any(|&v| v != 0.0));
    println!("full-size SD1.5 probe at {s}x{s}: loss {loss}, {}, {:.1} s total", exec.memory(), t0.elapsed().as_secs_f64());
    assert_no_validation_errors();
}
