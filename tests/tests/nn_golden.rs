//! The nn kernels against golden values from PyTorch/diffusers, read from the committed
//! fixtures `tests/fixtures/nn/*.safetensors` (written by `tests/golden/gen_nn.py` with
//! the versions pinned in `tests/golden/requirements.txt`). Python is not needed here.
//! Hyper-parameters below repeat the script's; keep them in step.
mod nn_common;
use dstyle_engine::{DType, Tensor};
use dstyle_kernels::nn::act::{activation, activation_backward, geglu, geglu_backward, upsample2x, upsample2x_backward};
use dstyle_kernels::nn::sample::{grid_sample, grid_sample_backward, resize, resize_bilinear_backward};
use dstyle_kernels::nn::{Activation, Conv2d, GroupNorm, LayerNorm, Linear, Resize, TimestepEmbedding};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device};
use nn_common::{f64s, out, run};
use safetensors::SafeTensors;

struct Fixture {
    bytes: Vec<u8>,
    file: String,
}

impl Fixture {
    fn open(name: &str) -> Fixture {
        let file = format!("{}/fixtures/nn/{name}.safetensors", env!("CARGO_MANIFEST_DIR"));
        let bytes = std::fs::read(&file).unwrap_or_else(|e| panic!("{file}: {e} (run tests/golden/gen_nn.py)"));
        Fixture { bytes, file }
    }
    /// (shape, values) of an f32 tensor.
    fn get(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let st = SafeTensors::deserialize(&self.bytes).unwrap();
        let t = st.tensor(name).unwrap_or_else(|e| panic!("{}: {name}: {e}", self.file));
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "{name}");
        (t.shape().to_vec(), bytemuck::pod_collect_to_vec(t.data()))
    }
    fn tensor(&self, name: &str) -> Tensor {
        let (s, v) = self.get(name);
        let t = Tensor::new(device(), name, &s, DType::F32).unwrap();
        t.upload_f32(device(), &v).unwrap();
        t
    }
    fn want(&self, name: &str) -> Vec<f64> {
        f64s(&self.get(name).1)
    }
    fn shape(&self, name: &str) -> Vec<usize> {
        self.get(name).0
    }
}

// PyTorch's CPU kernels and ours both accumulate in f32 in different orders: ~1e-7
// relative error per value, NMSE ~1e-13; 1e-10 leaves room and still catches any
// semantic difference (a wrong padding, tanh-GELU, biased/unbiased variance, ...).
const TOL: f64 = 1e-10;

#[test]
fn conv2d_matches_pytorch() {
    let fx = Fixture::open("conv");
    let specs = [
        ("k3s1", Conv2d::k3(4, 6), true),
        ("k3s2", Conv2d::new(5, 3, 3, 2, 1), true),
        ("vae_down", Conv2d::vae_down(4), true),
        ("k1", Conv2d::k1(7, 5), false),
    ];
    for (name, cv, has_bias) in specs {
        let x = fx.tensor(&format!("{name}.x"));
        let w = fx.tensor(&format!("{name}.w"));
        let b = has_bias.then(|| fx.tensor(&format!("{name}.b")));
        let dy = fx.tensor(&format!("{name}.dy"));
        let y = out("y", &fx.shape(&format!("{name}.y")), DType::F32);
        let dx = out("dx", x.shape(), DType::F32);
        run("conv", |g| {
            cv.forward(g, name, &x, &w, b.as_ref(), &y.t, false).unwrap();
            cv.backward_input(g, name, &dy, &w, &dx.t, false).unwrap();
        });
        assert_nmse(&format!("{name} fwd vs torch"), &y.get(), &fx.want(&format!("{name}.y")), TOL);
        assert_nmse(&format!("{name} bwd vs torch"), &dx.get(), &fx.want(&format!("{name}.dx")), TOL);
    }
    assert_no_validation_errors();
}

#[test]
fn norms_match_pytorch() {
    let fx = Fixture::open("norm");
    for (name, silu, eps) in [("gn", false, 1e-5), ("gn_silu", true, 1e-6)] {
        let gn = GroupNorm { groups: 32, channels: 64, eps, silu };
        let x = fx.tensor(&format!("{name}.x"));
        let gamma = fx.tensor(&format!("{name}.gamma"));
        let beta = fx.tensor(&format!("{name}.beta"));
        let dy = fx.tensor(&format!("{name}.dy"));
        let y = out("y", x.shape(), DType::F32);
        let dx = out("dx", x.shape(), DType::F32);
        let st = gn.stats(device(), "stats", x.shape()[0]).unwrap();
        run("gn", |g| {
            gn.forward(g, name, &x, &gamma, &beta, &y.t, &st).unwrap();
            gn.backward_input(g, name, &x, &dy, &gamma, &beta, &st, &dx.t, false).unwrap();
        });
        assert_nmse(&format!("{name} fwd vs torch"), &y.get(), &fx.want(&format!("{name}.y")), TOL);
        assert_nmse(&format!("{name} bwd vs torch"), &dx.get(), &fx.want(&format!("{name}.dx")), TOL);
    }
    let ln = LayerNorm { channels: 48, eps: 1e-5 };
    let x = fx.tensor("ln.x");
    let gamma = fx.tensor("ln.gamma");
    let beta = fx.tensor("ln.beta");
    let dy = fx.tensor("ln.dy");
    let y = out("y", x.shape(), DType::F32);
    let dx = out("dx", x.shape(), DType::F32);
    let st = ln.stats(device(), "stats", 7).unwrap();
    run("ln", |g| {
        ln.forward(g, "ln", &x, &gamma, &beta, &y.t, &st).unwrap();
        ln.backward_input(g, "ln", &x, &dy, &gamma, &st, &dx.t, false).unwrap();
    });
    assert_nmse("layernorm fwd vs torch", &y.get(), &fx.want("ln.y"), TOL);
    assert_nmse("layernorm bwd vs torch", &dx.get(), &fx.want("ln.dx"), TOL);
    assert_no_validation_errors();
}

#[test]
fn elementwise_layers_match_pytorch() {
    let fx = Fixture::open("elementwise");
    for (name, a) in [("silu", Activation::Silu), ("gelu", Activation::Gelu), ("quick_gelu", Activation::QuickGelu)] {
        let x = fx.tensor(&format!("{name}.x"));
        let dy = fx.tensor(&format!("{name}.dy"));
        let y = out("y", x.shape(), DType::F32);
        let dx = out("dx", x.shape(), DType::F32);
        run(name, |g| {
            activation(g, name, a, &x, &y.t).unwrap();
            activation_backward(g, name, a, &x, &dy, &dx.t).unwrap();
        });
        assert_nmse(&format!("{name} fwd vs torch"), &y.get(), &fx.want(&format!("{name}.y")), TOL);
        assert_nmse(&format!("{name} bwd vs torch"), &dx.get(), &fx.want(&format!("{name}.dx")), TOL);
    }
    // diffusers' GEGLU module = Linear(16 → 48) then [a | gate] → a · gelu(gate).
    let x = fx.tensor("geglu.x");
    let w = fx.tensor("geglu.w");
    let b = fx.tensor("geglu.b");
    let dy = fx.tensor("geglu.dy");
    let lin = Linear::new(16, 48);
    let h = Tensor::new(device(), "h", &[6, 48], DType::F32).unwrap();
    let dh = Tensor::new(device(), "dh", &[6, 48], DType::F32).unwrap();
    let y = out("y", &[6, 24], DType::F32);
    let dx = out("dx", &[6, 16], DType::F32);
    run("geglu", |g| {
        lin.forward(g, "ff.net.0.proj", &x, &w, Some(&b), &h, false).unwrap();
        geglu(g, "ff.net.0", &h, &y.t).unwrap();
        geglu_backward(g, "ff.net.0.bwd", &h, &dy, &dh).unwrap();
        lin.backward_input(g, "ff.net.0.proj.bwd", &dh, &w, &dx.t, false).unwrap();
    });
    assert_nmse("GEGLU fwd vs diffusers", &y.get(), &fx.want("geglu.y"), TOL);
    assert_nmse("GEGLU bwd vs diffusers", &dx.get(), &fx.want("geglu.dx"), TOL);

    let lin = Linear::new(24, 40);
    let x = fx.tensor("linear.x");
    let w = fx.tensor("linear.w");
    let b = fx.tensor("linear.b");
    let dy = fx.tensor("linear.dy");
    let y = out("y", &[5, 40], DType::F32);
    let dx = out("dx", &[5, 24], DType::F32);
    run("linear", |g| {
        lin.forward(g, "lin", &x, &w, Some(&b), &y.t, false).unwrap();
        lin.backward_input(g, "lin.bwd", &dy, &w, &dx.t, false).unwrap();
    });
    assert_nmse("linear fwd vs torch", &y.get(), &fx.want("linear.y"), TOL);
    assert_nmse("linear bwd vs torch", &dx.get(), &fx.want("linear.dx"), TOL);

    let x = fx.tensor("up.x");
    let dy = fx.tensor("up.dy");
    let y = out("y", &fx.shape("up.y"), DType::F32);
    let dx = out("dx", x.shape(), DType::F32);
    run("up", |g| {
        upsample2x(g, "up", &x, &y.t).unwrap();
        upsample2x_backward(g, "up.bwd", &dy, &dx.t).unwrap();
    });
    assert_nmse("upsample fwd vs torch", &y.get(), &fx.want("up.y"), 0.0);
    assert_nmse("upsample bwd vs torch", &dx.get(), &fx.want("up.dx"), TOL);

    let t = fx.tensor("temb.t");
    let e = out("temb", &[3, 320], DType::F32);
    run("temb", |g| TimestepEmbedding::sd15(320).record(g, "time_proj", &t, &e.t).unwrap());
    // sin/cos of arguments up to 999 rad in f32 on both sides: ~1e-4 absolute at worst.
    assert_nmse("timestep embedding vs diffusers", &e.get(), &fx.want("temb.y"), 1e-7);
    assert_no_validation_errors();
}

#[test]
fn sampling_matches_pytorch() {
    let fx = Fixture::open("sample");
    let x = fx.tensor("grid.x");
    let grid = fx.tensor("grid.grid");
    let dy = fx.tensor("grid.dy");
    let y = out("y", &fx.shape("grid.y"), DType::F32);
    let dx = out("dx", x.shape(), DType::F32);
    run("grid", |g| {
        grid_sample(g, "grid", &x, &grid, &y.t).unwrap();
        grid_sample_backward(g, "grid.bwd", &dy, &grid, &dx.t, false).unwrap();
    });
    assert_nmse("grid_sample fwd vs torch", &y.get(), &fx.want("grid.y"), TOL);
    assert_nmse("grid_sample bwd vs torch", &dx.get(), &fx.want("grid.dx"), TOL);
    for name in ["bilinear_up", "bilinear_down"] {
        let x = fx.tensor(&format!("{name}.x"));
        let dy = fx.tensor(&format!("{name}.dy"));
        let y = out("y", &fx.shape(&format!("{name}.y")), DType::F32);
        let dx = out("dx", x.shape(), DType::F32);
        run(name, |g| {
            resize(g, name, Resize::Bilinear, &x, &y.t).unwrap();
            resize_bilinear_backward(g, name, &dy, &dx.t).unwrap();
        });
        assert_nmse(&format!("{name} fwd vs torch"), &y.get(), &fx.want(&format!("{name}.y")), TOL);
        assert_nmse(&format!("{name} bwd vs torch"), &dx.get(), &fx.want(&format!("{name}.dx")), TOL);
    }
    let x = fx.tensor("bicubic.x");
    let y = out("y", &fx.shape("bicubic.y"), DType::F32);
    run("bicubic", |g| resize(g, "bicubic", Resize::Bicubic, &x, &y.t).unwrap());
    assert_nmse("bicubic fwd vs torch", &y.get(), &fx.want("bicubic.y"), TOL);
    assert_no_validation_errors();
}
