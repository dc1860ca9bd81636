//! The cost of a dispatch that does almost nothing, as the iteration's many small nodes
//! pay it: graphs of `DSTYLE_BENCH_FLOOR_N` (default 500) tiny fills, independent (no
//! barrier between them) and chained (each writes what the previous wrote: a barrier before
//! every one), each without per-node timestamps and with them, and the same with
//! `DSTYLE_BENCH_FLOOR_WG` workgroups per fill (default 1 and 64).
//! `cargo run --release -p dstyle-bench --example dispatch_floor`
use dstyle_bench::{device, time_exec};
use dstyle_engine::{DType, Graph, Tensor, Timestamps};
use dstyle_kernels::core::fill;

fn main() {
    let dev = device();
    let n: usize = std::env::var("DSTYLE_BENCH_FLOOR_N").ok().and_then(|v| v.parse().ok()).unwrap_or(500);
    let wgs: Vec<usize> = std::env::var("DSTYLE_BENCH_FLOOR_WG")
        .map(|v| v.split(',').map(|s| s.trim().parse().expect("DSTYLE_BENCH_FLOOR_WG=a,b")).collect())
        .unwrap_or_else(|_| vec![1, 64]);
    println!("{n} tiny fills per graph; µs per dispatch (wall of the replay, median of 7)");
    println!("{:<12} {:<12} {:>12} {:>12}", "elements", "dependence", "stage ts", "node ts");
    for wg in wgs {
        // fill runs 256 elements per workgroup.
        let len = 256 * wg;
        let t = Tensor::new(&dev, "floor", &[len * n], DType::F32).unwrap();
        for chained in [false, true] {
            let mut row = vec![];
            for ts in [Timestamps::Stages, Timestamps::Nodes] {
                let mut g = Graph::new(&dev, "bench.floor");
                g.set_timestamps(ts);
                for i in 0..n {
                    let off = if chained { 0 } else { i * len };
                    fill(&mut g, &format!("fill.{i}"), &t.view("v", off, &[len]).unwrap(), i as f32).unwrap();
                }
                let exec = g.build().unwrap();
                let tm = time_exec(&exec, 2, 7);
                row.push(tm.wall_ms * 1e3 / n as f64);
            }
            println!("{:<12} {:<12} {:>12.1} {:>12.1}", len, if chained { "chained" } else { "independent" }, row[0], row[1]);
        }
    }
}
