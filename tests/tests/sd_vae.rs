//! The VAE encoder on the engine against diffusers golden values (tests/golden/gen_sd.py:
//! a small random-weight AutoencoderKL of the SD1.5 layout): the latent mean and the
//! input gradient of a weighted sum of it, through the tape.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::autodiff::{Grads, Net, Tape};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device};
use dstyle_vk::sd::config::VaeConfig;
use dstyle_vk::sd::vae::VaeEncoder;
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

#[test]
fn latent_and_input_gradient_match_diffusers() {
    let d = device();
    let dir = fixtures().join("vae");
    let config = VaeConfig::from_file(&dir.join("config.json")).unwrap();
    assert_eq!(config.downscale(), 8);
    let files = WeightFiles::open_dir(&dir).unwrap();
    let vae = VaeEncoder::load(&VarBuilder::new(&files, d, DType::F32), config).unwrap();
    let l = S / 8;
    let image = Tensor::new(d, "vae.image", &[1, 3, S, S], DType::F32).unwrap();
    image.upload_f32(d, &golden("image.render", &[3, S, S])).unwrap();
    let latent_out = Tensor::new(d, "vae.latent.out", &[1, 4, l, l], DType::F32).unwrap();
    let grad_out = Tensor::new(d, "vae.grad.out", &[1, 3, S, S], DType::F32).unwrap();
    let weight = Tensor::new(d, "vae.weight", &[1, 4, l, l], DType::F32).unwrap();
    weight.upload_f32(d, &golden("vae.weight", &[4, l, l])).unwrap();

    let mut g = Graph::new(d, "vae");
    let mut tape = Tape::new();
    let latent = {
        let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: true };
        vae.forward(&mut net, "vae", &image).unwrap()
    };
    dstyle_kernels::core::copy(&mut g, "vae.latent.copy", &latent, &latent_out).unwrap();
    // d(Σ w·latent)/d latent = w
    let mut grads = Grads::new();
    grads.seed(&mut g, &latent, weight.clone()).unwrap();
    tape.backward(&mut g, &mut grads).unwrap();
    let dimage = grads.get(&image).expect("the gradient reaches the image");
    dstyle_kernels::core::copy(&mut g, "vae.grad.copy", &dimage, &grad_out).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap();
    let m = exec.memory();
    assert!(m.arena_bytes < m.transient_bytes, "activations share memory: {m}");

    let want: Vec<f64> = golden("vae.latent", &[4, l, l]).iter().map(|&v| v as f64).collect();
    // f32 on both sides, ~30 layers deep: summation order only; NMSE well under 1e-8.
    assert_nmse("VAE latent mean × 0.18215", &latent_out.download_f32(d).unwrap(), &want, 1e-8);
    let want: Vec<f64> = golden("vae.grad_image", &[3, S, S]).iter().map(|&v| v as f64).collect();
    assert_nmse("VAE input gradient", &grad_out.download_f32(d).unwrap(), &want, 1e-7);
    assert_no_validation_errors();
}

#[test]
fn vae_config_errors_name_the_file() {
    let tmp = std::env::temp_dir().join(format!("dstyle-vae-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let cfg = tmp.join("config.json");
    std::fs::write(&cfg, r#"{"block_out_channels": [30, 64], "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D"]}"#).unwrap();
    let e = VaeConfig::from_file(&cfg).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("multiples of norm_num_groups"), "{e}");
    let _ = std::fs::remove_dir_all(&tmp);
}
