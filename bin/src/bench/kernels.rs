//! Kernel benchmarks at SD1.5 shapes (512² renders, N = 4 views): GEMM, convolution
//! forward and input gradient, plain and geometry-guided attention forward and
//! backward, each per dtype on the device's current tier.
use super::peaks::{percent, Peaks};
use super::{median_ms, KernelRow};
use crate::selfcheck::cpu_ref::Lcg;
use dstyle_engine::{DType, Device, Graph, Result, Tensor};
use dstyle_kernels::core::gemm::Gemm;
use dstyle_kernels::nn::attention::{Attention, AttentionGrads, AttentionIo, Keys};
use dstyle_kernels::nn::Conv2d;

/// A tensor of small pseudo-random values (the timings do not depend on them, but
/// softmax rows of zeros would be unrealistically flat).
fn filled(dev: &Device, name: &str, shape: &[usize], dt: DType, rng: &mut Lcg) -> Result<Tensor> {
    let t = Tensor::new(dev, name, shape, dt)?;
    let n: usize = shape.iter().product();
    // A short random pattern repeated keeps host time small for 40M-element tensors.
    let pat = rng.vec(4099);
    let data: Vec<f32> = (0..n).map(|i| pat[i % pat.len()]).collect();
    t.upload_f32(dev, &data)?;
    Ok(t)
}

struct Ctx<'a> {
    tier: &'a str,
    peaks: Peaks,
    reps: usize,
    rows: Vec<KernelRow>,
}

impl Ctx<'_> {
    fn time(&mut self, op: &str, dt: DType, shape: String, flops: f64, g: Graph) -> Result<()> {
        let exec = g.build()?;
        let ms = median_ms(&exec, 1, self.reps)?;
        let f16 = dt == DType::F16;
        self.rows.push(KernelRow {
            op: op.into(),
            tier: self.tier.into(),
            dtype: if f16 { "f16" } else { "f32" }.into(),
            shape,
            gflop: flops * 1e-9,
            ms,
            tflops: flops / (ms * 1e-3) * 1e-12,
            pct_f32_peak: self.peaks.table.map(|p| percent(flops, ms, p.f32_tflops)),
            pct_f16_matrix_peak: self.peaks.table.filter(|_| f16).map(|p| percent(flops, ms, p.f16_matrix_tflops)),
            pct_f32_attained: self.peaks.attained_f32_tflops.map(|t| percent(flops, ms, t)),
        });
        Ok(())
    }
}

/// Runs the kernel benchmarks (`quick`: tiny shapes for CPU devices and tests;
/// `tiered_only`: only the ops whose kernels depend on the tier; today every one here:
/// GEMM, convolution and attention).
pub fn run(dev: &Device, tier: &str, quick: bool, reps: usize, peaks: Peaks, _tiered_only: bool) -> Result<Vec<KernelRow>> {
    let mut c = Ctx { tier, peaks, reps: reps.max(1), rows: vec![] };
    let mut rng = Lcg(11);
    let dtypes: Vec<DType> = if dev.features().storage_f16 { vec![DType::F32, DType::F16] } else { vec![DType::F32] };
    let n = if quick { 1 } else { 4 };
    // GEMM: the transformer projections of the first level (N·4096 tokens × 320), the
    // GEGLU up projection and the feed-forward down projection.
    let gemms: &[(usize, usize, usize)] =
        if quick { &[(256, 64, 64), (256, 128, 64)] } else { &[(16384, 320, 320), (16384, 2560, 320), (16384, 320, 1280)] };
    for &dt in &dtypes {
        for &(m, nn, k) in gemms {
            let a = filled(dev, "bench.gemm.a", &[m, k], dt, &mut rng)?;
            let b = filled(dev, "bench.gemm.b", &[k, nn], dt, &mut rng)?;
            let o = Tensor::new(dev, "bench.gemm.c", &[m, nn], dt)?;
            let gm = Gemm::new(m, nn, k);
            let mut g = Graph::new(dev, "bench.gemm");
            gm.record(&mut g, "bench.gemm", &a, &b, &o)?;
            c.time("gemm", dt, format!("{m}x{nn}x{k}"), gm.flops(), g)?;
        }
    }
    // Convolutions: the UNet's 3×3 at each level's width and resolution.
    let convs: &[(usize, usize)] = if quick { &[(8, 16)] } else { &[(320, 64), (640, 32), (1280, 16)] };
    for &dt in &dtypes {
        for &(ch, hw) in convs {
            let cv = Conv2d::k3(ch, ch);
            let x = filled(dev, "bench.conv.x", &[n, ch, hw, hw], dt, &mut rng)?;
            let w = filled(dev, "bench.conv.w", &[ch, ch, 3, 3], dt, &mut rng)?;
            let y = Tensor::new(dev, "bench.conv.y", &[n, ch, hw, hw], dt)?;
            let dx = Tensor::new(dev, "bench.conv.dx", &[n, ch, hw, hw], dt)?;
            let shape = format!("{n}x{ch}x{hw}x{hw} 3x3");
            let mut g = Graph::new(dev, "bench.conv.fwd");
            cv.forward(&mut g, "bench.conv.fwd", &x, &w, None, &y, false)?;
            c.time("conv.fwd", dt, shape.clone(), cv.flops(n, hw, hw), g)?;
            let mut g = Graph::new(dev, "bench.conv.bwd");
            cv.backward_input(&mut g, "bench.conv.bwd", &y, &w, &dx, false)?;
            c.time("conv.bwd", dt, shape, cv.flops(n, hw, hw), g)?;
        }
    }
    // Attention (tiered too: portable, tiled and coopmat kernels): SD1.5's 8 heads at each level (head dim 40/80/160, 4096/1024/256 tokens).
    let attns: &[(usize, usize)] = if quick { &[(8, 64)] } else { &[(40, 4096), (80, 1024), (160, 256)] };
    let heads = if quick { 1 } else { 8 };
    for &dt in &dtypes {
        for &(d, t) in attns {
            let att = Attention::new(n, heads, t, t, d);
            let sh = [n, heads, t, d];
            let q = filled(dev, "bench.attn.q", &sh, dt, &mut rng)?;
            let k = filled(dev, "bench.attn.k", &sh, dt, &mut rng)?;
            let v = filled(dev, "bench.attn.v", &sh, dt, &mut rng)?;
            let dout = filled(dev, "bench.attn.dout", &sh, dt, &mut rng)?;
            let mk = |name: &str, s: &[usize], dt: DType| Tensor::new(dev, name, s, dt);
            let (o, dq, dk, dv) =
                (mk("bench.attn.o", &sh, dt)?, mk("bench.attn.dq", &sh, dt)?, mk("bench.attn.dk", &sh, dt)?, mk("bench.attn.dv", &sh, dt)?);
            let (lse, delta) = (mk("bench.attn.lse", &att.row_shape(), DType::F32)?, mk("bench.attn.delta", &att.row_shape(), DType::F32)?);
            let shape = format!("{n}x{heads}x{t}x{d}");
            let mut g = Graph::new(dev, "bench.attn.fwd");
            att.forward(
                &mut g,
                "bench.attn.fwd",
                &AttentionIo { q: &q, k: &k, v: &v, keys: Keys::Plain { bias: None }, o: &o, lse: &lse },
            )?;
            c.time("attention.fwd", dt, shape.clone(), att.flops_forward(), g)?;
            let mut g = Graph::new(dev, "bench.attn.bwd");
            let grads = AttentionGrads { dout: &dout, delta: &delta, dq: &dq, dk: &dk, dv: &dv };
            att.backward(
                &mut g,
                "bench.attn.bwd",
                &AttentionIo { q: &q, k: &k, v: &v, keys: Keys::Plain { bias: None }, o: &o, lse: &lse },
                grads,
            )?;
            c.time("attention.bwd", dt, shape, att.flops_backward(), g)?;
        }
    }
    // Geometry-guided attention at the first level: N views × 64² tokens, N·4096 keys.
    let (views, res, d) = if quick { (2, 6, 8) } else { (4, 64, 40) };
    let att = Attention::guided(views, heads, res, d);
    let sh = att.qshape();
    let q = filled(dev, "bench.gga.q", &sh, DType::F32, &mut rng)?;
    let k = filled(dev, "bench.gga.k", &sh, DType::F32, &mut rng)?;
    let v = filled(dev, "bench.gga.v", &sh, DType::F32, &mut rng)?;
    let dout = filled(dev, "bench.gga.dout", &sh, DType::F32, &mut rng)?;
    let grid = filled(dev, "bench.gga.grid", &[views, views, res, res, 2], DType::F32, &mut rng)?;
    let vis = Tensor::new(dev, "bench.gga.visible", &[views, views, res, res], DType::F32)?;
    vis.upload_f32(dev, &vec![1.0; vis.len()])?;
    let mk = |name: &str, s: &[usize]| Tensor::new(dev, name, s, DType::F32);
    let (o, dq, dk, dv) = (mk("bench.gga.o", &sh)?, mk("bench.gga.dq", &sh)?, mk("bench.gga.dk", &sh)?, mk("bench.gga.dv", &sh)?);
    let (lse, delta) = (mk("bench.gga.lse", &att.row_shape())?, mk("bench.gga.delta", &att.row_shape())?);
    let shape = format!("{views} views x{heads}x{res}²x{d}");
    let mut g = Graph::new(dev, "bench.gga.fwd");
    att.forward(
        &mut g,
        "bench.gga.fwd",
        &AttentionIo { q: &q, k: &k, v: &v, keys: Keys::Guided { grid: &grid, visible: &vis }, o: &o, lse: &lse },
    )?;
    c.time("attention_gga.fwd", DType::F32, shape.clone(), att.flops_forward(), g)?;
    let mut g = Graph::new(dev, "bench.gga.bwd");
    let grads = AttentionGrads { dout: &dout, delta: &delta, dq: &dq, dk: &dk, dv: &dv };
    att.backward(
        &mut g,
        "bench.gga.bwd",
        &AttentionIo { q: &q, k: &k, v: &v, keys: Keys::Guided { grid: &grid, visible: &vis }, o: &o, lse: &lse },
        grads,
    )?;
    c.time("attention_gga.bwd", DType::F32, shape, att.flops_backward(), g)?;
    Ok(c.rows)
}
