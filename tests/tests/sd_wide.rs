//! The SD models where the width changes between levels, as in SD1.5 (UNet 320/640/1280,
//! VAE 128/256/512), against diffusers golden values from tests/golden/gen_sd.py's
//! `sd_wide/` fixture: UNet (8, 16, 24, 24) with 2 heads and VAE (8, 16, 24, 24), so
//! down-block resnets have `conv_shortcut`s where the width grows, down samplers and
//! the mid block run at the new width, and up blocks concatenate skips of three widths
//! (the `sd/` fixture is 32 wide everywhere); 64×64 images. The fixture shares `sd/`'s
//! text encoder (whose embedding tests/tests/sd_clip.rs checks).
//! Checked: the VAE latent and input gradient on their own, then the whole single-view
//! probe (latent, the 16 taps, the loss and its per-layer terms, dL/d image).
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::autodiff::{Grads, Net, Tape};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device};
use dstyle_vk::sd::clip::ClipTextEncoder;
use dstyle_vk::sd::config::{ClipConfig, UNetConfig, VaeConfig};
use dstyle_vk::sd::probe::build_probe;
use dstyle_vk::sd::unet::UNet;
use dstyle_vk::sd::vae::VaeEncoder;
use dstyle_vk::sd::Sd15;
use dstyle_vk::weights::{VarBuilder, WeightFiles};
use std::path::PathBuf;

const S: usize = 64;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

fn golden(name: &str, shape: &[usize]) -> Vec<f32> {
    let files = WeightFiles::open(&[fixtures().join("sd_wide").join("golden.safetensors")]).unwrap();
    VarBuilder::new(&files, device(), DType::F32).get_host(name, shape).unwrap()
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

fn wide_vae() -> VaeEncoder {
    let dir = fixtures().join("sd_wide").join("vae");
    let config = VaeConfig::from_file(&dir.join("config.json")).unwrap();
    assert_eq!(config.block_out_channels, [8, 16, 24, 24], "the fixture's widths change between levels");
    let files = WeightFiles::open_dir(&dir).unwrap();
    VaeEncoder::load(&VarBuilder::new(&files, device(), DType::F32), config).unwrap()
}

#[test]
fn wide_vae_latent_and_input_gradient_match_diffusers() {
    let d = device();
    let vae = wide_vae();
    let l = S / 8;
    let image = Tensor::new(d, "wide.vae.image", &[1, 3, S, S], DType::F32).unwrap();
    image.upload_f32(d, &golden("image.render", &[3, S, S])).unwrap();
    let latent_out = Tensor::new(d, "wide.vae.latent.out", &[1, 4, l, l], DType::F32).unwrap();
    let grad_out = Tensor::new(d, "wide.vae.grad.out", &[1, 3, S, S], DType::F32).unwrap();
    let weight = Tensor::new(d, "wide.vae.weight", &[1, 4, l, l], DType::F32).unwrap();
    weight.upload_f32(d, &golden("vae.weight", &[4, l, l])).unwrap();
    let mut g = Graph::new(d, "wide.vae");
    let mut tape = Tape::new();
    let latent = {
        let mut net = Net { g: &mut g, tape: &mut tape, dtype: DType::F32, differentiate: true };
        vae.forward(&mut net, "vae", &image).unwrap()
    };
    dstyle_kernels::core::copy(&mut g, "wide.vae.latent.copy", &latent, &latent_out).unwrap();
    // d(Σ w·latent)/d latent = w
    let mut grads = Grads::new();
    grads.seed(&mut g, &latent, weight.clone()).unwrap();
    tape.backward(&mut g, &mut grads).unwrap();
    let dimage = grads.get(&image).expect("the gradient reaches the image");
    dstyle_kernels::core::copy(&mut g, "wide.vae.grad.copy", &dimage, &grad_out).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap();
    // As for the 32-wide VAE (tests/tests/sd_vae.rs): f32 on both sides with fp16-exact
    // weights, ~30 layers deep, so summation order only.
    assert_nmse("wide VAE latent mean × 0.18215", &latent_out.download_f32(d).unwrap(), &f64s(&golden("vae.latent", &[4, l, l])), 1e-8);
    assert_nmse("wide VAE input gradient", &grad_out.download_f32(d).unwrap(), &f64s(&golden("vae.grad_image", &[3, S, S])), 1e-7);
    assert_no_validation_errors();
}

#[test]
fn wide_probe_matches_diffusers_taps_loss_and_image_gradient() {
    let d = device();
    let te = fixtures().join("sd").join("text_encoder");
    let te_files = WeightFiles::open_dir(&te).unwrap();
    let clip =
        ClipTextEncoder::load(&VarBuilder::new(&te_files, d, DType::F32), ClipConfig::from_file(&te.join("config.json")).unwrap()).unwrap();
    let ud = fixtures().join("sd_wide").join("unet");
    let unet_config = UNetConfig::from_file(&ud.join("config.json")).unwrap();
    assert_eq!(unet_config.block_out_channels, [8, 16, 24, 24], "the fixture's widths change between levels");
    let u_files = WeightFiles::open_dir(&ud).unwrap();
    let unet = UNet::load(&VarBuilder::new(&u_files, d, DType::F32), unet_config).unwrap();
    let sd = Sd15 { clip, vae: wide_vae(), unet };
    assert_eq!(sd.unet.tap_count(), 16);
    let img = |name: &str| {
        let t = Tensor::new(d, &format!("wide.{name}"), &[3, S, S], DType::F32).unwrap();
        t.upload_f32(d, &golden(name, &[3, S, S])).unwrap();
        t
    };
    let (render, content, style) = (img("image.render"), img("image.content"), img("image.style"));
    let layers: Vec<usize> = (0..16).collect();
    let mut g = Graph::new(d, "wide.probe");
    let out = build_probe(&mut g, &sd, &render, &content, &style, &layers, 0.1).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap();

    let l = S / 8;
    // The same bounds as the 32-wide fixture (tests/tests/sd_probe.rs): f32 everywhere with
    // bf16/fp16-exact weights, differences from summation order only.
    assert_nmse("latent", &out.latent.download_f32(d).unwrap(), &f64s(&golden("latent", &[4, l, l])), 1e-8);
    // Taps at all three widths: 2 heads of 4, 8 and 12 channels.
    let mut head_dims = vec![];
    for (i, t) in &out.taps {
        let want = golden(&format!("tap.{i}"), t.shape());
        assert_nmse(&format!("tap.{i}"), &t.download_f32(d).unwrap(), &f64s(&want), 1e-7);
        head_dims.push(t.shape()[3]);
    }
    assert!([4, 8, 12].iter().all(|hd| head_dims.contains(hd)), "tap head dims {head_dims:?}");
    let loss = out.loss.total.download_f32(d).unwrap()[0] as f64;
    let want = golden("loss", &[1])[0] as f64;
    assert!((loss - want).abs() <= 1e-4 * want, "loss {loss} vs {want}");
    assert_nmse("loss_style", &out.loss.loss_style.download_f32(d).unwrap(), &f64s(&golden("loss_style", &[16])), 1e-8);
    assert_nmse("loss_content", &out.loss.loss_content.download_f32(d).unwrap(), &f64s(&golden("loss_content", &[16])), 1e-8);
    assert_nmse("grad_image", &out.grad_image.download_f32(d).unwrap(), &f64s(&golden("grad_image", &[3, S, S])), 1e-6);
    assert_no_validation_errors();
}
