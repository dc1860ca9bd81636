//! Radix sort throughput (keys/s) of 64-bit keys with u32 values on the current device,
//! next to Rust's `sort_unstable` of the same (key, value) pairs on one CPU core, in the
//! same run. Two key widths: all 64 bits (16 passes) and splatting keys (tile << 32 |
//! depth, 45 bits → 12 passes).
//!
//! `cargo bench -p dstyle-bench --bench sort` (DSTYLE_BENCH_MAX=N caps the size).
use dstyle_bench::{device, time_exec};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::render::sort::RadixSort;
use std::time::Instant;

fn keys(n: usize, bits: u32, seed: u64) -> Vec<u64> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            let z = z ^ (z >> 31);
            if bits == 64 {
                z
            } else {
                z & ((1u64 << bits) - 1)
            }
        })
        .collect()
}

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    println!("device: {} ({})", dev.info().name, dev.info().driver);
    let max: usize = std::env::var("DSTYLE_BENCH_MAX").ok().and_then(|v| v.parse().ok()).unwrap_or(10_000_000);
    println!("{:<10} {:>5} {:>10} {:>12} {:>10} {:>12} {:>9}", "keys", "bits", "gpu ms", "gpu Mkeys/s", "cpu ms", "cpu Mkeys/s", "gpu/cpu");
    for &n in [100_000usize, 1_000_000, 3_000_000, 10_000_000].iter().filter(|&&n| n <= max) {
        for bits in [64u32, 45] {
            let k = keys(n, bits, n as u64 + bits as u64);
            let lo = Tensor::new(&dev, "lo", &[n], DType::U32).unwrap();
            let hi = Tensor::new(&dev, "hi", &[n], DType::U32).unwrap();
            let vals = Tensor::new(&dev, "vals", &[n], DType::U32).unwrap();
            let count = Tensor::new(&dev, "count", &[1], DType::U32).unwrap();
            count.upload_u32(&dev, &[n as u32]).unwrap();
            let lo_src = Tensor::new(&dev, "lo_src", &[n], DType::U32).unwrap();
            let hi_src = Tensor::new(&dev, "hi_src", &[n], DType::U32).unwrap();
            lo_src.upload_u32(&dev, &k.iter().map(|&x| x as u32).collect::<Vec<_>>()).unwrap();
            hi_src.upload_u32(&dev, &k.iter().map(|&x| (x >> 32) as u32).collect::<Vec<_>>()).unwrap();
            let sort = RadixSort::new(&dev, "sort", n).unwrap();
            let mut g = Graph::new(&dev, "bench.sort");
            // Every replay sorts the same unsorted keys: copy them in first (not timed).
            g.copy("load.lo", lo_src.range(), lo.range()).unwrap();
            g.copy("load.hi", hi_src.range(), hi.range()).unwrap();
            sort.record(&mut g, "sort", &lo, &hi, &vals, &count, bits).unwrap();
            let exec = g.build().unwrap();
            time_exec(&exec, 1, 3);
            let prof = exec.profile().unwrap();
            let ms = prof.sum_prefix("sort");
            if std::env::var("DSTYLE_BENCH_PROFILE").is_ok() {
                println!("{prof}");
            }
            let mut pairs: Vec<(u64, u32)> = k.iter().copied().zip(0u32..).collect();
            let t = Instant::now();
            pairs.sort_unstable();
            let cpu = t.elapsed().as_secs_f64() * 1e3;
            std::hint::black_box(&pairs);
            let mk = |ms: f64| n as f64 / (ms * 1e-3) / 1e6;
            println!("{:<10} {:>5} {:>10.2} {:>12.1} {:>10.2} {:>12.1} {:>8.2}x", n, bits, ms, mk(ms), cpu, mk(cpu), cpu / ms);
        }
    }
}
