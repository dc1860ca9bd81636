//! Helpers shared by the nn_* test binaries: finite differences of an f64 reference,
//! running a one-op graph, and guarded outputs.
#![allow(dead_code)]
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_tests::{device, input, Guarded};

/// `d/dx Σ r·f(x)` by central differences in f64. For the ops tested this way (linear
/// in x, or smooth) with h = 1e-3 the truncation error is ~h²·f''' ≈ 1e-6 relative.
pub fn fd_grad(f: &dyn Fn(&[f64]) -> Vec<f64>, x: &[f64], r: &[f64], h: f64) -> Vec<f64> {
    let mut xp = x.to_vec();
    (0..x.len())
        .map(|i| {
            let x0 = xp[i];
            xp[i] = x0 + h;
            let lp: f64 = f(&xp).iter().zip(r).map(|(a, b)| a * b).sum();
            xp[i] = x0 - h;
            let lm: f64 = f(&xp).iter().zip(r).map(|(a, b)| a * b).sum();
            xp[i] = x0;
            (lp - lm) / (2.0 * h)
        })
        .collect()
}

/// f32 → f64.
pub fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// Builds a graph with `record`, runs it once.
pub fn run(name: &str, record: impl FnOnce(&mut Graph)) {
    let mut g = Graph::new(device(), name);
    record(&mut g);
    g.build().unwrap().run().unwrap();
}

/// An input tensor holding `data` (rounded to f16 when `dtype` is f16).
pub fn inp(name: &str, shape: &[usize], dtype: DType, data: &[f32]) -> Tensor {
    input(name, shape, dtype, data)
}

/// A poisoned, guarded output.
pub fn out(name: &str, shape: &[usize], dtype: DType) -> Guarded {
    Guarded::new(name, shape, dtype)
}

/// [`fd_grad`] at the coordinates `idx` only (for ops whose full finite-difference
/// gradient would be too slow); returns (got[idx], fd[idx]) ready for NMSE.
pub fn fd_grad_at(f: &dyn Fn(&[f64]) -> Vec<f64>, x: &[f64], r: &[f64], h: f64, idx: &[usize], got: &[f32]) -> (Vec<f32>, Vec<f64>) {
    let mut xp = x.to_vec();
    let mut want = vec![];
    for &i in idx {
        let x0 = xp[i];
        xp[i] = x0 + h;
        let lp: f64 = f(&xp).iter().zip(r).map(|(a, b)| a * b).sum();
        xp[i] = x0 - h;
        let lm: f64 = f(&xp).iter().zip(r).map(|(a, b)| a * b).sum();
        xp[i] = x0;
        want.push((lp - lm) / (2.0 * h));
    }
    (idx.iter().map(|&i| got[i]).collect(), want)
}

/// About `k` coordinates spread over `0..n` (always including the first and the last).
pub fn spread(n: usize, k: usize) -> Vec<usize> {
    let step = (n / k.max(1)).max(1);
    let mut v: Vec<usize> = (0..n).step_by(step).collect();
    if v.last() != Some(&(n - 1)) {
        v.push(n - 1);
    }
    v
}
