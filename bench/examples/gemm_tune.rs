//! Tries GEMM paths (TN, NSUB) on the current device: `cargo run -p dstyle-bench --example gemm_tune --release`.
use dstyle_bench::{device, time_exec};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::core::fill;
use dstyle_kernels::core::gemm::{Gemm, GemmPath};

fn main() {
    let dev = device();
    let (m, n, k) = (1024, 1024, 1024);
    let a = Tensor::new(&dev, "a", &[m, k], DType::F32).unwrap();
    let b = Tensor::new(&dev, "b", &[k, n], DType::F32).unwrap();
    let c = Tensor::new(&dev, "c", &[m, n], DType::F32).unwrap();
    for (tn, nsub) in [(1, 8), (2, 8), (4, 8), (1, 4), (2, 4), (1, 16), (2, 2)] {
        let mut g = Graph::new(&dev, "tune");
        fill(&mut g, "fa", &a, 0.5).unwrap();
        fill(&mut g, "fb", &b, 0.5).unwrap();
        let gemm = Gemm::new(m, n, k);
        gemm.record_with(&mut g, "gemm", &a, &b, &c, GemmPath { sg: dev.info().subgroup_size, nsub, tn }).unwrap();
        let exec = g.build().unwrap();
        time_exec(&exec, 1, 2);
        let ms = exec.profile().unwrap().sum_prefix("gemm");
        println!("tn {tn} nsub {nsub}: {ms:.1} ms, {:.1} GFLOPS", gemm.flops() / ms / 1e6);
    }
}
