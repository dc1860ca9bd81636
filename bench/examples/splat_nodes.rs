//! Per-node times of one splat forward + backward (demo scene, SH degree 3): which
//! kernels the render's time goes to on the current device.
//! `cargo run -p dstyle-bench --example splat_nodes` (`DSTYLE_BENCH_SPLAT=N,W,H,VIEWS`,
//! default 100000,64,64,4: the demo iteration bench's render).
//!
//! On lavapipe (2 cores) the tile rasteriser and its backward take about 60% of it. A
//! rasteriser variant without shared-memory staging that read the Gaussians by device
//! address, as the portable GEMM does, was 1.75× slower in the same run (708 against
//! 404 ms) and was not kept: there every lane of the tile reads the same Gaussian,
//! which lavapipe gathers anyway, where the staged loop reads shared memory.
use dstyle_bench::{device, time_exec};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::render::splat::{Splat, SplatConfig};
use dstyle_vk::render::{camera_table_row, upload_scene};
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    let arg = std::env::var("DSTYLE_BENCH_SPLAT").unwrap_or_else(|_| "100000,64,64,4".into());
    let v: Vec<usize> = arg.split(',').map(|s| s.trim().parse().expect("a number")).collect();
    let (n, w, h, views) = (v[0], v[1] as u32, v[2] as u32, v[3]);
    let scene = demo_scene(n);
    let cams = demo_cameras(views, w, h);
    let sc = upload_scene(&dev, "scene", &scene).unwrap();
    let splat = Splat::new(&dev, "splat", &sc, cams.len(), SplatConfig::new(w, h)).unwrap();
    let table: Vec<f32> = cams.iter().flat_map(|c| camera_table_row(c, w, h)).collect();
    splat.cameras.upload_f32(&dev, &table).unwrap();
    splat.views.upload_u32(&dev, &[views as u32]).unwrap();
    let d_image = Tensor::new(&dev, "d_image", splat.image.shape(), DType::F32).unwrap();
    d_image.upload_f32(&dev, &vec![1e-3; d_image.len()]).unwrap();
    let d_sh = Tensor::new(&dev, "d_sh", sc.sh.shape(), DType::F32).unwrap();
    let mut g = Graph::new(&dev, "bench.splat");
    splat.record_forward(&mut g).unwrap();
    splat.record_backward(&mut g, &d_image, &d_sh).unwrap();
    let exec = g.build().unwrap();
    time_exec(&exec, 1, 3);
    let p = exec.profile().unwrap();
    let total = p.total_ms();
    println!("{n} Gaussians, {views} views of {w}×{h}: {total:.1} ms");
    let mut nodes: Vec<_> = p.nodes.iter().collect();
    nodes.sort_by(|a, b| b.ms.total_cmp(&a.ms));
    for x in nodes.iter().take(20) {
        println!("{:>9.2} ms {:>5.1}%  {}", x.ms, 100.0 * x.ms / total, x.name);
    }
}
