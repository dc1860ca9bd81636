//! Tries portable GEMM register tilings (NSUB subgroups × TN columns per lane) on the
//! current device, with the cold cost (pipeline creation + first run, JIT included) of
//! each: `cargo run -p dstyle-bench --example gemm_tune --release`.
//! `DSTYLE_BENCH_GEMM=MxNxK` sets the shape (default 1024³), `DSTYLE_TUNE=8x4,4x4` the
//! tilings (NSUBxTN), `DSTYLE_TUNE_TRANS=tn` the transposes (A, B: t or n),
//! `DSTYLE_TUNE_LOADS=bound|addr|elems|rows` how A and B are read ([`GemmLoads`]; with
//! `rows` a tiling is ROWSxTN; `addr` takes the pairs where they apply, with 8 columns
//! per lane whatever TN says); `DSTYLE_TUNE_LDB` stores B with that leading dimension
//! (rows padded).
use dstyle_bench::{device, time_exec};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::core::fill;
use dstyle_kernels::core::gemm::{Gemm, GemmLoads, GemmPath};
use std::time::Instant;

fn dims(v: &str, sep: char) -> Vec<u32> {
    v.split(sep).map(|s| s.trim().parse().expect("a number")).collect()
}

/// User + system CPU seconds of this process (Linux; 0 elsewhere).
fn cpu_s() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let f: Vec<&str> = s.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let t = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (t(11) + t(12)) / 100.0
}

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    let shape = std::env::var("DSTYLE_BENCH_GEMM").map(|v| dims(&v, 'x')).unwrap_or_else(|_| vec![1024, 1024, 1024]);
    let (m, n, k) = (shape[0] as usize, shape[1] as usize, shape[2] as usize);
    let tiles: Vec<(u32, u32)> = match std::env::var("DSTYLE_TUNE") {
        Ok(v) => v.split(',').map(|t| dims(t, 'x')).map(|d| (d[0], d[1])).collect(),
        Err(_) => vec![(8, 4), (4, 4), (8, 2), (2, 4)],
    };
    let trans = std::env::var("DSTYLE_TUNE_TRANS").unwrap_or_else(|_| "nn".into());
    let (ta, tb) = (trans.starts_with('t'), trans.ends_with('t'));
    let dtype = if std::env::var("DSTYLE_TUNE_F16").is_ok() { DType::F16 } else { DType::F32 };
    // DSTYLE_TUNE_LDB: B's leading dimension as stored (rows padded past K or N).
    let ldb: Option<usize> = std::env::var("DSTYLE_TUNE_LDB").ok().map(|v| v.parse().expect("DSTYLE_TUNE_LDB=elements"));
    let a = Tensor::new(&dev, "a", &[m, k], dtype).unwrap();
    let b_rows = if tb { n } else { k };
    let b = Tensor::new(&dev, "b", &[b_rows, ldb.unwrap_or(if tb { k } else { n })], dtype).unwrap();
    let c = Tensor::new(&dev, "c", &[m, n], dtype).unwrap();
    println!("{m}×{n}×{k} {dtype:?} trans {trans}, subgroup {}", dev.info().subgroup_size);
    let mode = std::env::var("DSTYLE_TUNE_LOADS").unwrap_or_else(|_| "bound".into());
    for (tm, tn) in tiles {
        let loads = match mode.as_str() {
            "addr" => GemmLoads::Address,
            "elems" => GemmLoads::AddressElems,
            "rows" => GemmLoads::AddressRows(tm),
            _ => GemmLoads::Bound,
        };
        let mut g = Graph::new(&dev, "tune");
        fill(&mut g, "fa", &a, 0.5).unwrap();
        fill(&mut g, "fb", &b, 0.5).unwrap();
        let mut gemm = Gemm::new(m, n, k).transposed(ta, tb);
        if let Some(ld) = ldb {
            gemm.ldb = ld;
            gemm.stride_b = ld * b_rows;
        }
        let t0 = Instant::now();
        gemm.record_with(&mut g, "gemm", &a, &b, &c, GemmPath { sg: dev.info().subgroup_size, nsub: tm, tn, loads }).unwrap();
        let exec = g.build().unwrap();
        exec.run().unwrap();
        let cold = t0.elapsed().as_secs_f64();
        let c0 = cpu_s();
        let w0 = Instant::now();
        time_exec(&exec, 0, 3);
        let (cpu, wall) = (cpu_s() - c0, w0.elapsed().as_secs_f64());
        let ms = exec.profile().unwrap().sum_prefix("gemm");
        // CPU-time normalised: what the 3 runs would give with all cores to themselves.
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) as f64;
        let norm = 3.0 * gemm.flops() / (cpu / cores) / 1e9;
        println!(
            "{mode} {tm:2}x{tn}: {ms:8.1} ms, {:6.1} GFLOPS; {norm:6.1} GFLOPS per CPU time ({:.0}% of {cores} cores); cold build + first run {cold:.2} s",
            gemm.flops() / ms / 1e6,
            100.0 * cpu / wall / cores
        );
    }
}
