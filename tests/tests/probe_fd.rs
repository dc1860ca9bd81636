//! Finite differences on the whole multi-view probe (issue 6): for a tiny demo scene,
//! two views and the small random-weight SD1.5-layout fixture model, dL/dSH of a few
//! coefficients from the GPU backward (render → resize → VAE → UNet with geometry-guided
//! attention → loss with M_G → back through everything to the SH) against central
//! differences of the loss computed by replaying the same recorded graph (content term
//! only: see below).
use dstyle_tests::{assert_no_validation_errors, device};
use dstyle_vk::engine::DType;
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};
use dstyle_vk::sd::Sd15;
use dstyle_vk::stylize::demo::demo_style;
use dstyle_vk::stylize::{StyleConfig, StyleInputs, Stylizer};
use std::path::PathBuf;

#[test]
fn whole_probe_gradient_matches_finite_differences() {
    let dev = device();
    let sd = Sd15::load_diffusers(dev, &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/sd"), DType::F32).unwrap();
    let scene = demo_scene(400);
    let cams = demo_cameras(6, 64, 64);
    let style = demo_style();
    let mut cfg = StyleConfig::defaults(64, 2, (0..sd.unet.tap_count()).collect());
    cfg.grey_init = false;
    cfg.iters = 1;
    // The style target softmax(Q_N K_sᵀ)V_s depends on the rendered queries but is
    // detached (docs/method.md §4), so the method's gradient is not the derivative of its loss;
    // the content term's targets are constants: L = λ Σ L_c is a function of the SH and
    // its gradient runs through the whole chain (render, resize, VAE, UNet with
    // geometry-guided attention, masked loss).
    cfg.style_weight = 0.0;
    cfg.content_weight = 1.0;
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
    let loss_at = |sh: &[f32]| -> f64 {
        st.scene.sh.upload_f32(dev, sh).unwrap();
        st.wait(st.submit().unwrap()).unwrap();
        st.loss.total.download_f32(dev).unwrap()[0] as f64
    };
    let sh0 = scene.sh.clone();
    let l0 = loss_at(&sh0);
    assert!(l0.is_finite() && l0 > 0.0, "loss {l0}");
    // The views overlap: geometry guidance is really exercised.
    let vis = st.probe.as_ref().unwrap().corr.iter().find(|c| c.res == 8).unwrap().visible.download_f32(dev).unwrap();
    let cross: f32 = vis[64..128].iter().sum();
    assert!(cross > 0.0, "view 0 sees nothing of view 1: the test would not exercise GGA");
    let grad = st.d_sh.download_f32(dev).unwrap();
    // The coefficients with the largest gradients: two DC terms, two higher-order terms.
    let k3 = 3 * scene.sh_coeffs();
    let mut by_mag: Vec<usize> = (0..grad.len()).collect();
    by_mag.sort_by(|&a, &b| grad[b].abs().total_cmp(&grad[a].abs()));
    let dc: Vec<usize> = by_mag.iter().copied().filter(|&i| i % k3 < 3).take(2).collect();
    let rest: Vec<usize> = by_mag.iter().copied().filter(|&i| i % k3 >= 3).take(2).collect();
    let eps = 1e-2f32;
    for &i in dc.iter().chain(&rest) {
        let mut sp = sh0.clone();
        sp[i] += eps;
        let lp = loss_at(&sp);
        let mut sm = sh0.clone();
        sm[i] -= eps;
        let lm = loss_at(&sm);
        let fd = (lp - lm) / (2.0 * eps as f64);
        let g = grad[i] as f64;
        // f32 loss (≈1e-7 relative) over 2ε: ≈1e-5 absolute noise in the difference
        // quotient; the chain's piecewise-linear clamps are far from these coefficients.
        let floor = 2e-4;
        let tol = 0.05 * g.abs().max(fd.abs()) + floor;
        eprintln!("coefficient {i} (gaussian {}, element {}): GPU {g:.6e}, FD {fd:.6e}", i / k3, i % k3);
        // The comparison is relative only if both sides are well above the absolute
        // floor: at ≥ 50× the floor it adds at most 2% of the value to the 5% relative
        // tolerance, so a gradient that is off by a factor cannot pass on tiny values.
        // Seen on lavapipe: |GPU|, |FD| from 3.7e-2 to 1.1e-1 (185× to 550× the floor),
        // so 50× leaves a margin of ≈4 for other drivers and summation orders.
        assert!(
            g.abs().min(fd.abs()) >= 50.0 * floor,
            "coefficient {i}: GPU gradient {g:e} / finite difference {fd:e} too close to the tolerance floor {floor:e}"
        );
        assert!((g - fd).abs() <= tol, "coefficient {i}: GPU gradient {g:e} vs finite difference {fd:e}");
    }
    assert_no_validation_errors();
}
