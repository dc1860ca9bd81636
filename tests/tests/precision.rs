//! f16 activations (issue 12, parts 3 and 5): the cast op at the precision boundaries
//! against a CPU reference (IEEE round-to-nearest-even from the `half` crate) with guard
//! regions, its rule (the gradient crosses multiplied by the loss scale), and the whole
//! pipeline — single-view probe (taps, latent, loss, image gradient) and the multi-view
//! probe of a stylisation (loss, dL/dSH) — in f16 against f32 on the same inputs, with
//! the portable kernels and with `--kernels tiled` and `coopmat` (emulated on lavapipe).
//! The measured differences are in docs/precision.md; the tolerances below leave a
//! margin of about 3-10× over them.
use dstyle_engine::{DType, Device, DeviceOptions, Graph, KernelTier, Tensor};
use dstyle_kernels::autodiff::{Grads, Net, Tape};
use dstyle_kernels::core;
use dstyle_tests::{assert_no_validation_errors, device, input, Guarded, Rng};
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};
use dstyle_vk::sd::probe::build_probe;
use dstyle_vk::sd::Sd15;
use dstyle_vk::stylize::demo::demo_style;
use dstyle_vk::stylize::{Precision, StyleConfig, StyleInputs, Stylizer};
use std::path::PathBuf;
use std::sync::OnceLock;

fn fixture_model(dev: &Device, dtype: DType) -> Sd15 {
    Sd15::load_diffusers(dev, &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/sd"), dtype).unwrap()
}

fn f16_exact(v: f32) -> f32 {
    half::f16::from_f32(v).to_f32()
}

#[test]
fn cast_converts_with_round_to_nearest_and_scale() {
    let d = device();
    let mut rng = Rng::new(5);
    // 1000 elements (not a multiple of the 256-wide workgroup), values spread over
    // f16's normal and subnormal range and beyond its largest finite value.
    let n = 1000;
    let mut x: Vec<f32> = (0..n).map(|i| rng.normal() * 10f32.powi((i % 9) as i32 - 5)).collect();
    x[3] = 1.0e5; // 75000 after the scale: +inf
    x[4] = -87358.0; // -65518.5 after the scale: rounds to -65504 (below the halfway point 65520)
    x[5] = 3.0e-8; // below half the smallest subnormal: 0
    let alpha = 0.75f32;
    let a = input("cast.a", &[n], DType::F32, &x);
    let h = Guarded::new("cast.h", &[n], DType::F16);
    let back = Guarded::new("cast.back", &[n], DType::F32);
    let mut g = Graph::new(d, "cast");
    core::cast(&mut g, "cast.to_f16", &a, &h.t, alpha).unwrap();
    core::cast(&mut g, "cast.to_f32", &h.t, &back.t, 2.0).unwrap();
    g.build().unwrap().run().unwrap();
    let got16 = h.get();
    let got32 = back.get();
    for i in 0..n {
        // The product in f32, then one rounding to f16.
        let want = f16_exact(alpha * x[i]);
        assert!(got16[i] == want || (got16[i].is_nan() && want.is_nan()), "element {i}: {} -> {} want {want}", x[i], got16[i]);
        // f16 -> f32 is exact; the scale by 2 too.
        assert_eq!(got32[i], 2.0 * want, "element {i} back to f32");
    }
    assert_eq!(got16[3], f32::INFINITY);
    assert_eq!(got16[4], -65504.0);
    assert_eq!(got16[5], 0.0);
    // Bad dtype pairs are refused with the tensor named.
    let u = Tensor::new(d, "cast.u32", &[n], DType::U32).unwrap();
    let e = core::cast(&mut Graph::new(d, "bad"), "bad", &a, &u, 1.0).unwrap_err().to_string();
    assert!(e.contains("cast.u32"), "{e}");
    assert_no_validation_errors();
}

#[test]
fn cast_rule_scales_the_gradient_across_the_boundary() {
    let d = device();
    let mut rng = Rng::new(9);
    let n = 300;
    let x = rng.vec(n, -2.0, 2.0);
    let dy = rng.vec(n, -1.0, 1.0);
    let xt = input("rule.x", &[n], DType::F32, &x);
    let dyt = input("rule.dy", &[n], DType::F16, &dy);
    let dx = Tensor::new(d, "rule.dx_keep", &[n], DType::F32).unwrap();
    let mut g = Graph::new(d, "rule");
    let mut tape = Tape::new();
    let mut net = Net::new(&mut g, &mut tape, DType::F16, true);
    let y = net.cast("rule.cast", &xt, DType::F16, 0.25).unwrap();
    assert_eq!(y.dtype(), DType::F16);
    // The same dtype is the tensor itself (no node, no rule).
    let same = net.cast("rule.same", &y, DType::F16, 8.0).unwrap();
    assert_eq!(same.key(), y.key());
    let mut grads = Grads::new();
    grads.seed(&mut g, &y, dyt.clone()).unwrap();
    tape.backward(&mut g, &mut grads).unwrap();
    let got = grads.get(&xt).expect("x has a gradient");
    assert_eq!(got.dtype(), DType::F32);
    core::copy(&mut g, "rule.keep", &got, &dx).unwrap();
    g.build().unwrap().run().unwrap();
    let got = dx.download_f32(d).unwrap();
    for i in 0..n {
        // A cast is the identity on values: its derivative is 1, times the scale.
        assert_eq!(got[i], 0.25 * f16_exact(dy[i]), "element {i}");
    }
    assert_no_validation_errors();
}

/// What the single-view probe gives, downloaded.
struct ProbeRun {
    taps: Vec<Vec<f32>>,
    latent: Vec<f32>,
    loss: f64,
    grad_image: Vec<f32>,
    peak: u64,
}

/// The single-view probe on 64² random images, with the demo model (the SD1.5 block
/// layout at small widths, random weights scaled by fan-in; `stylize::demo`).
///
/// Not the diffusers fixture of the multi-view probes below: that one's weights come
/// from diffusers' own initialisation and its single-view probe is ill-conditioned —
/// rounding only its VAE and UNet weights to f16 (kept in f32 arithmetic) moved one tap
/// by 1.7e-2 and dL/dimage by 28%, and a change of f16 ulps in one convolution (another
/// summation order) moved the f16 probe's worst tap between 5e-4 and 1e-1 and its
/// gradient cosine between 0.99 and 0.68, so no threshold there bounds f16 error. On the
/// demo model the same two realisations (storage-buffer and by-address f16 convolutions,
/// `DSTYLE_GEMM_LOADS`) agree to within a few times.
fn single_view_probe(dev: &Device, dtype: DType) -> ProbeRun {
    let sd = dstyle_vk::stylize::demo::demo_model_as(dev, 5, dtype).unwrap();
    let s = 64;
    let mut rng = Rng::new(21);
    let img = |name: &str, rng: &mut Rng| {
        let t = Tensor::new(dev, name, &[3, s, s], DType::F32).unwrap();
        t.upload_f32(dev, &rng.vec(3 * s * s, 0.0, 1.0)).unwrap();
        t
    };
    let (render, content, style) = (img("image.render", &mut rng), img("image.content", &mut rng), img("image.style", &mut rng));
    let layers: Vec<usize> = (0..sd.unet.tap_count()).collect();
    let mut g = Graph::new(dev, "probe");
    let out = build_probe(&mut g, &sd, &render, &content, &style, &layers, 0.1).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap();
    ProbeRun {
        taps: out.taps.iter().map(|(_, t)| t.download_f32(dev).unwrap()).collect(),
        latent: out.latent.download_f32(dev).unwrap(),
        loss: out.loss.total.download_f32(dev).unwrap()[0] as f64,
        grad_image: out.grad_image.download_f32(dev).unwrap(),
        peak: exec.memory().peak_bytes(),
    }
}

/// ‖a − b‖ / ‖b‖ (NaN and inf in `a` fail).
fn rel(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    assert!(a.iter().all(|v| v.is_finite()), "non-finite values");
    let num: f64 = a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum();
    let den: f64 = b.iter().map(|&y| (y as f64).powi(2)).sum();
    (num / den.max(1e-300)).sqrt()
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum();
    let na: f64 = a.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
    dot / (na * nb).max(1e-300)
}

#[test]
fn single_view_probe_f16_agrees_with_f32() {
    let d = device();
    let a = single_view_probe(d, DType::F32);
    let h = single_view_probe(d, DType::F16);
    let per_tap: Vec<f64> = h.taps.iter().zip(&a.taps).map(|(x, y)| rel(x, y)).collect();
    eprintln!("per-tap relative error f16 vs f32: {:?}", per_tap.iter().map(|e| format!("{e:.1e}")).collect::<Vec<_>>());
    let gmax = a.grad_image.iter().fold(0f32, |m, v| m.max(v.abs()));
    let grms = (a.grad_image.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / a.grad_image.len() as f64).sqrt();
    eprintln!("f32 dL/dimage: max |g| {gmax:.3e}, rms {grms:.3e}");
    let worst_tap = per_tap.iter().copied().fold(0.0, f64::max);
    let latent = rel(&h.latent, &a.latent);
    let loss = (h.loss - a.loss).abs() / a.loss;
    let gcos = cosine(&h.grad_image, &a.grad_image);
    let grel = rel(&h.grad_image, &a.grad_image);
    eprintln!(
        "single-view probe f16 vs f32: worst tap rel {worst_tap:.2e}, latent rel {latent:.2e}, loss rel {loss:.2e}, dL/dimage cos {gcos:.6} rel {grel:.2e}; peak memory f32 {} B, f16 {} B",
        a.peak, h.peak
    );
    // Measured on lavapipe (docs/precision.md), f16 convolutions with storage-buffer
    // loads / by address: worst tap 6.7e-3 / 1.0e-2, latent 2.2e-3 / 2.0e-3, loss 2.4e-5 /
    // 4.0e-4, dL/dimage cosine 0.99995 / 0.99873 (relative 9.7e-3 / 5.1e-2).
    assert!(worst_tap < 3e-2, "tap relative error {worst_tap:e}");
    assert!(latent < 1e-2, "latent relative error {latent:e}");
    assert!(loss < 5e-3, "loss relative error {loss:e}");
    assert!(gcos > 0.995, "dL/dimage cosine {gcos}");
    assert!(grel < 0.2, "dL/dimage relative error {grel:e}");
    assert!(h.peak < a.peak, "f16 peak {} not below f32 {}", h.peak, a.peak);
    assert_no_validation_errors();
}

/// One multi-view iteration's loss terms and dL/dSH.
struct MultiView {
    loss: f64,
    layers: Vec<f32>,
    d_sh: Vec<f32>,
    peak: u64,
}

fn multi_view(dev: &Device, precision: Precision) -> MultiView {
    let sd = fixture_model(dev, precision.dtype());
    let scene = demo_scene(400);
    let cams = demo_cameras(6, 64, 64);
    let style = demo_style();
    let mut cfg = StyleConfig::defaults(64, 2, (0..sd.unet.tap_count()).collect());
    cfg.grey_init = false;
    cfg.iters = 1;
    // The t = 1 noise (the same ε for both precisions: seeded per iteration), so the f16
    // path's noise cast is exercised too.
    cfg.add_noise = true;
    cfg.precision = precision;
    let views = [0usize, 1];
    let inp = StyleInputs {
        sd: &sd,
        scene: &scene,
        cameras: &cams,
        style: &style,
        content_photos: None,
        probe_views: Some(&views),
        keep_geometry: true,
    };
    let st = Stylizer::new(dev, &inp, &cfg, |_, _, _| {}).unwrap();
    st.wait(st.submit().unwrap()).unwrap();
    let mut layers = st.loss.loss_style.download_f32(dev).unwrap();
    layers.extend(st.loss.loss_content.download_f32(dev).unwrap());
    MultiView {
        loss: st.loss.total.download_f32(dev).unwrap()[0] as f64,
        layers,
        d_sh: st.d_sh.download_f32(dev).unwrap(),
        peak: st.exec().memory().peak_bytes(),
    }
}

fn compare_multi_view(label: &str, h: &MultiView, a: &MultiView) {
    let loss = (h.loss - a.loss).abs() / a.loss;
    let terms = rel(&h.layers, &a.layers);
    let cos = cosine(&h.d_sh, &a.d_sh);
    let grel = rel(&h.d_sh, &a.d_sh);
    eprintln!(
        "multi-view probe {label} vs portable f32: loss rel {loss:.2e}, per-layer terms rel {terms:.2e}, dL/dSH cos {cos:.6} rel {grel:.2e}; peak memory {} B vs {} B",
        h.peak, a.peak
    );
    // Measured on lavapipe (docs/precision.md), portable / tiled / coopmat f16: loss
    // 2.1e-4 / 2.1e-4 / 8.2e-5, terms 2.6e-3 / 1.7e-3 / 1.8e-3, dL/dSH cosine 0.99931 /
    // 0.99932 / 0.99937 (relative 3.6e-2 … 3.8e-2).
    assert!(loss < 1e-2, "{label}: loss relative error {loss:e}");
    assert!(terms < 2e-2, "{label}: per-layer loss terms relative error {terms:e}");
    assert!(cos > 0.995, "{label}: dL/dSH cosine {cos}");
    assert!(grel < 0.15, "{label}: dL/dSH relative error {grel:e}");
}

/// The portable f32 multi-view reference, computed once per binary.
fn reference() -> &'static MultiView {
    static R: OnceLock<MultiView> = OnceLock::new();
    R.get_or_init(|| multi_view(device(), Precision::F32))
}

#[test]
fn multi_view_probe_f16_agrees_with_f32() {
    let d = device();
    let h = multi_view(d, Precision::F16);
    compare_multi_view("portable f16", &h, reference());
    assert!(h.peak < reference().peak, "f16 peak {} not below f32 {}", h.peak, reference().peak);
    assert_no_validation_errors();
}

#[test]
fn multi_view_probe_f16_on_tiled_and_coopmat_kernels_agrees_with_f32() {
    let want = reference();
    for tier in [KernelTier::Tiled, KernelTier::Coopmat] {
        let dev = Device::new(&DeviceOptions { validation: Some(true), kernels: Some(tier), ..Default::default() }).unwrap();
        assert_eq!(dev.kernel_tier(), tier);
        let h = multi_view(&dev, Precision::F16);
        compare_multi_view(&format!("{tier} f16"), &h, want);
        let n = dev.validation().error_count();
        assert_eq!(n, 0, "{tier}: validation errors: {:#?}", dev.validation().messages());
    }
    assert_no_validation_errors();
}

#[test]
fn precision_setting_is_checked_against_the_model() {
    let d = device();
    // f16 config, f32 weights: a setting error naming the field.
    let sd = fixture_model(d, DType::F32);
    let scene = demo_scene(50);
    let cams = demo_cameras(2, 64, 64);
    let style = demo_style();
    let mut cfg = StyleConfig::defaults(64, 1, vec![0]);
    cfg.precision = Precision::F16;
    let inp = StyleInputs {
        sd: &sd,
        scene: &scene,
        cameras: &cams,
        style: &style,
        content_photos: None,
        probe_views: None,
        keep_geometry: false,
    };
    let e = Stylizer::new(d, &inp, &cfg, |_, _, _| {}).err().expect("mismatch refused").to_string();
    assert!(e.starts_with("precision:") && e.contains("F32"), "{e}");
    assert_eq!("f16".parse::<Precision>().unwrap(), Precision::F16);
    assert_eq!(" FP32 ".parse::<Precision>().unwrap(), Precision::F32);
    assert!("f8".parse::<Precision>().unwrap_err().to_string().contains("f32 or f16"));
    // lavapipe is a CPU device: f32 stays its default.
    if d.info().device_type == dstyle_engine::vk::PhysicalDeviceType::CPU {
        assert_eq!(Precision::default_for(d), Precision::F32);
    }
    // Old run.json / checkpoints without the field were f32.
    let mut v = serde_json::to_value(&cfg).unwrap();
    v.as_object_mut().unwrap().remove("precision");
    let back: StyleConfig = serde_json::from_value(v).unwrap();
    assert_eq!(back.precision, Precision::F32);
}

/// The full-size SD1.5 layout (random weights, generated) in f16 and f32 on the same
/// 64² images: peak device memory, loss and image-gradient agreement. Heavy on lavapipe
/// (`cargo test -p dstyle-tests --test precision -- --ignored`, or DSTYLE_HEAVY=1
/// scripts/test.sh); the measured numbers are in docs/precision.md.
#[test]
#[ignore]
fn full_size_sd15_probe_f16_against_f32() {
    use dstyle_vk::sd::config::{ClipConfig, UNetConfig, VaeConfig};
    let d = device();
    let s = 64;
    let mut rng = Rng::new(3);
    let images: Vec<Vec<f32>> = (0..3).map(|_| rng.vec(3 * s * s, 0.0, 1.0)).collect();
    let run = |dtype: DType| {
        let t0 = std::time::Instant::now();
        let sd = Sd15::random(d, dtype, 7, ClipConfig::default(), VaeConfig::default(), UNetConfig::default()).unwrap();
        let img = |name: &str, v: &[f32]| input(name, &[3, s, s], DType::F32, v);
        let (r, c, st) = (img("full.render", &images[0]), img("full.content", &images[1]), img("full.style", &images[2]));
        let mut g = Graph::new(d, "probe.full");
        let out = build_probe(&mut g, &sd, &r, &c, &st, &(0..16).collect::<Vec<_>>(), 0.1).unwrap();
        let exec = g.build().unwrap();
        let v = exec.submit().unwrap();
        exec.wait(v, std::time::Duration::from_secs(3 * 3600)).unwrap();
        let loss = out.loss.total.download_f32(d).unwrap()[0] as f64;
        let grad = out.grad_image.download_f32(d).unwrap();
        eprintln!("full-size SD1.5 probe {dtype:?} at {s}²: loss {loss}, {}, {:.1} s", exec.memory(), t0.elapsed().as_secs_f64());
        (loss, grad, exec.memory().peak_bytes())
    };
    let (l32, g32, m32) = run(DType::F32);
    let (l16, g16, m16) = run(DType::F16);
    let loss = (l16 - l32).abs() / l32;
    let cos = cosine(&g16, &g32);
    eprintln!("full-size f16 vs f32: loss rel {loss:.2e}, dL/dimage cos {cos:.6} rel {:.2e}; peak {m16} B vs {m32} B", rel(&g16, &g32));
    assert!(loss < 1e-2, "loss relative error {loss:e}");
    assert!(cos > 0.98, "dL/dimage cosine {cos}");
    assert!(m16 < m32);
    assert_no_validation_errors();
}

/// A VAE whose mid-block head is wider than the flash kernels take (264 > 256, like
/// SD's 512): an f16 net runs that attention's materialised path in f32 between casts.
/// Latent and input gradient in f16 against f32 (random weights, 16² image).
#[test]
fn vae_wide_head_runs_in_f16() {
    use dstyle_vk::sd::config::VaeConfig;
    use dstyle_vk::sd::vae::VaeEncoder;
    use dstyle_vk::weights::VarBuilder;
    let d = device();
    let cfg = VaeConfig {
        block_out_channels: vec![264],
        layers_per_block: 1,
        norm_num_groups: 8,
        down_block_types: vec!["DownEncoderBlock2D".into()],
        ..VaeConfig::default()
    };
    let s = 16;
    let mut rng = Rng::new(31);
    let image = rng.vec(3 * s * s, 0.0, 1.0);
    let run = |dtype: DType| -> (Vec<f32>, Vec<f32>) {
        let vae = VaeEncoder::load(&VarBuilder::random(d, dtype, 11), cfg.clone()).unwrap();
        let x = input("wide.image", &[1, 3, s, s], DType::F32, &image);
        let mut g = Graph::new(d, "wide");
        let mut tape = Tape::new();
        let mut net = Net::new(&mut g, &mut tape, dtype, true);
        let z = vae.forward(&mut net, "vae", &x).unwrap();
        let ones = Tensor::new(d, "wide.dz", z.shape(), dtype).unwrap();
        ones.upload_f32(d, &vec![1.0; z.len()]).unwrap();
        let z32 = Tensor::new(d, "wide.z", z.shape(), DType::F32).unwrap();
        core::cast(&mut g, "wide.z.keep", &z, &z32, 1.0).unwrap();
        let mut grads = Grads::new();
        grads.seed(&mut g, &z, ones).unwrap();
        tape.backward(&mut g, &mut grads).unwrap();
        let dx = grads.get(&x).expect("the image has a gradient");
        let dx_keep = Tensor::new(d, "wide.dx", x.shape(), DType::F32).unwrap();
        core::copy(&mut g, "wide.dx.keep", &dx, &dx_keep).unwrap();
        g.build().unwrap().run().unwrap();
        (z32.download_f32(d).unwrap(), dx_keep.download_f32(d).unwrap())
    };
    let (z32, g32) = run(DType::F32);
    let (z16, g16) = run(DType::F16);
    let (zr, gc) = (rel(&z16, &z32), cosine(&g16, &g32));
    eprintln!("wide-head VAE f16 vs f32: latent rel {zr:.2e}, dL/dimage cos {gc:.6} rel {:.2e}", rel(&g16, &g32));
    assert!(zr < 1e-2, "latent relative error {zr:e}");
    assert!(gc > 0.99, "input gradient cosine {gc}");
    assert_no_validation_errors();
}
