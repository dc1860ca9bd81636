//! Splatting forward (render) and backward (dL/dcolour → dL/dSH) times on the current
//! device, versus Gaussian count (demo scene, SH degree 3, 512×512) and versus
//! resolution (fixed count), with the share of each stage. Ratios are to the smallest
//! configuration measured in the same run (how the cost scales).
//!
//! `cargo bench -p dstyle-bench --bench splat` (DSTYLE_BENCH_MAX=N caps the Gaussian
//! count; lavapipe on 2 cores manages 3·10^6 but takes minutes).
use dstyle_bench::{device, time_exec};
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::render::splat::{Splat, SplatConfig};
use dstyle_vk::render::{camera_table_row, upload_scene};
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};

struct Row {
    fwd_ms: f64,
    bwd_ms: f64,
    sort_pct: f64,
    raster_pct: f64,
    keys: u32,
}

fn run(dev: &dstyle_engine::Device, n: usize, w: u32, h: u32) -> Row {
    let scene = demo_scene(n);
    let cams = demo_cameras(8, w, h);
    let sc = upload_scene(dev, "scene", &scene).unwrap();
    let splat = Splat::new(dev, "splat", &sc, cams.len(), SplatConfig::new(w, h)).unwrap();
    let table: Vec<f32> = cams.iter().flat_map(|c| camera_table_row(c, w, h)).collect();
    splat.cameras.upload_f32(dev, &table).unwrap();
    splat.views.upload_u32(dev, &[1]).unwrap();
    let d_image = Tensor::new(dev, "d_image", splat.image.shape(), DType::F32).unwrap();
    d_image.upload_f32(dev, &vec![1e-3; d_image.len()]).unwrap();
    let d_sh = Tensor::new(dev, "d_sh", sc.sh.shape(), DType::F32).unwrap();
    let mut g = Graph::new(dev, "bench.splat");
    splat.record_forward(&mut g).unwrap();
    splat.record_backward(&mut g, &d_image, &d_sh).unwrap();
    let exec = g.build().unwrap();
    time_exec(&exec, 1, 3);
    splat.check_overflow(dev).unwrap();
    let p = exec.profile().unwrap();
    let bwd = p.nodes.iter().filter(|x| x.name.contains("backward")).map(|x| x.ms).sum::<f64>();
    let fwd = p.total_ms() - bwd;
    let sort = p.nodes.iter().filter(|x| x.name.contains(".sort.")).map(|x| x.ms).sum::<f64>();
    let raster = p.nodes.iter().filter(|x| x.name.ends_with(".raster")).map(|x| x.ms).sum::<f64>();
    Row {
        fwd_ms: fwd,
        bwd_ms: bwd,
        sort_pct: 100.0 * sort / fwd,
        raster_pct: 100.0 * raster / fwd,
        keys: splat.needed.download_u32(dev).unwrap()[0],
    }
}

fn main() {
    dstyle_bench::per_node_timestamps();
    let dev = device();
    println!("device: {} ({})", dev.info().name, dev.info().driver);
    let max: usize = std::env::var("DSTYLE_BENCH_MAX").ok().and_then(|v| v.parse().ok()).unwrap_or(3_000_000);
    println!(
        "{:<12} {:>10} {:>10} {:>10} {:>10} {:>7} {:>8} {:>9} {:>9}",
        "gaussians", "size", "keys", "fwd ms", "bwd ms", "sort%", "raster%", "fwd ×", "bwd ×"
    );
    let mut base: Option<(f64, f64)> = None;
    for &n in [10_000usize, 100_000, 1_000_000, 3_000_000].iter().filter(|&&n| n <= max) {
        let r = run(&dev, n, 512, 512);
        let (bf, bb) = *base.get_or_insert((r.fwd_ms, r.bwd_ms));
        println!(
            "{:<12} {:>10} {:>10} {:>10.2} {:>10.2} {:>6.0}% {:>7.0}% {:>8.2}x {:>8.2}x",
            n,
            "512×512",
            r.keys,
            r.fwd_ms,
            r.bwd_ms,
            r.sort_pct,
            r.raster_pct,
            r.fwd_ms / bf,
            r.bwd_ms / bb
        );
    }
    let n = 100_000.min(max);
    let mut base: Option<(f64, f64)> = None;
    for (w, h) in [(256u32, 256u32), (512, 512), (1280, 720), (1920, 1080)] {
        let r = run(&dev, n, w, h);
        let (bf, bb) = *base.get_or_insert((r.fwd_ms, r.bwd_ms));
        println!(
            "{:<12} {:>10} {:>10} {:>10.2} {:>10.2} {:>6.0}% {:>7.0}% {:>8.2}x {:>8.2}x",
            n,
            format!("{w}×{h}"),
            r.keys,
            r.fwd_ms,
            r.bwd_ms,
            r.sort_pct,
            r.raster_pct,
            r.fwd_ms / bf,
            r.bwd_ms / bb
        );
    }
}
