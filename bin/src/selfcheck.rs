//! A quick on-device check of every kernel family against CPU references, for
//! `dstyle-vk selfcheck` (a user's first look at whether their driver computes right).
//! The thorough tests are in `tests/`.
use dstyle_engine::{DType, Device, Graph, Result, Tensor};
use dstyle_kernels::{core, gemm::Gemm, reduce};
use std::time::Instant;

/// One check's outcome.
#[derive(Debug, Clone)]
pub struct Check {
    /// What was checked.
    pub name: String,
    /// Whether it passed.
    pub ok: bool,
    /// Error measure and time.
    pub detail: String,
}

fn lcg(seed: &mut u64) -> f32 {
    *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
}

fn nmse(got: &[f32], want: &[f64]) -> f64 {
    let num: f64 = got.iter().zip(want).map(|(&g, &w)| if g.is_nan() { f64::INFINITY } else { (g as f64 - w).powi(2) }).sum();
    let den: f64 = want.iter().map(|w| w * w).sum();
    num / den.max(1e-30)
}

/// Runs the checks.
pub fn run(dev: &Device) -> Result<Vec<Check>> {
    let mut out = vec![];
    let mut seed = 7u64;
    for dtype in [DType::F32, DType::F16] {
        if dtype == DType::F16 && !dev.features().storage_f16 {
            continue;
        }
        let (m, n, k) = (129, 97, 67);
        let a: Vec<f32> = (0..m * k).map(|_| lcg(&mut seed)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| lcg(&mut seed)).collect();
        let round = |v: &[f32]| -> Vec<f32> {
            if dtype == DType::F16 {
                v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
            } else {
                v.to_vec()
            }
        };
        let (ar, br) = (round(&a), round(&b));
        let mut want = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                want[i * n + j] = (0..k).map(|p| ar[i * k + p] as f64 * br[p * n + j] as f64).sum();
            }
        }
        let ta = Tensor::new(dev, "selfcheck.a", &[m, k], dtype)?;
        let tb = Tensor::new(dev, "selfcheck.b", &[k, n], dtype)?;
        let tc = Tensor::new(dev, "selfcheck.c", &[m, n], dtype)?;
        ta.upload_f32(dev, &a)?;
        tb.upload_f32(dev, &b)?;
        let mut g = Graph::new(dev, "selfcheck.gemm");
        Gemm::new(m, n, k).record(&mut g, "selfcheck.gemm", &ta, &tb, &tc)?;
        let t0 = Instant::now();
        g.build()?.run()?;
        let e = nmse(&tc.download_f32(dev)?, &want);
        // f32: accumulation-order rounding only; f16: output rounding (2^-11 relative).
        let tol = if dtype == DType::F32 { 1e-10 } else { 1e-6 };
        out.push(Check {
            name: format!("gemm {m}x{n}x{k} {dtype:?}"),
            ok: e <= tol,
            detail: format!("nmse {e:.2e} (tol {tol:.0e}), {:.1} ms", t0.elapsed().as_secs_f64() * 1e3),
        });
    }
    // Elementwise + reduction.
    let len = 100_003;
    let x: Vec<f32> = (0..len).map(|_| lcg(&mut seed)).collect();
    let tx = Tensor::new(dev, "selfcheck.x", &[len], DType::F32)?;
    let ty = Tensor::new(dev, "selfcheck.y", &[len], DType::F32)?;
    let ts = Tensor::new(dev, "selfcheck.sum", &[1], DType::F32)?;
    let tm = Tensor::new(dev, "selfcheck.max", &[1], DType::F32)?;
    tx.upload_f32(dev, &x)?;
    let mut g = Graph::new(dev, "selfcheck.reduce");
    core::fill(&mut g, "selfcheck.fill", &ty, 1.0)?;
    core::axpy(&mut g, "selfcheck.axpy", 2.0, &tx, &ty)?;
    reduce::reduce_all(&mut g, "selfcheck.sum", reduce::ReduceOp::Sum, &ty, &ts)?;
    reduce::reduce_all(&mut g, "selfcheck.max", reduce::ReduceOp::Max, &ty, &tm)?;
    g.build()?.run()?;
    let want_sum: f64 = x.iter().map(|&v| 2.0 * v as f64 + 1.0).sum();
    let want_max = x.iter().map(|&v| 2.0 * v + 1.0).fold(f32::MIN, f32::max);
    let got_sum = ts.download_f32(dev)?[0] as f64;
    let got_max = tm.download_f32(dev)?[0];
    let rel = (got_sum - want_sum).abs() / x.iter().map(|&v| (2.0 * v as f64 + 1.0).abs()).sum::<f64>();
    out.push(Check { name: format!("axpy + sum over {len}"), ok: rel < 1e-6, detail: format!("relative error {rel:.2e}") });
    out.push(Check { name: format!("max over {len}"), ok: got_max == want_max, detail: format!("{got_max} vs {want_max}") });
    Ok(out)
}
