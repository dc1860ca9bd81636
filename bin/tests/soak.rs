//! Soak (heavy, `#[ignore]`: `DSTYLE_HEAVY=1 scripts/test.sh` or `cargo test -p dstyle-vk
//! --test soak -- --ignored --nocapture`): the demo model for the method's full 600
//! iterations (`DSTYLE_SOAK_ITERS` to change) at size 64 on the demo scene, the loop of
//! `dstyle-vk run` (two replays in flight, a history row read per iteration). Checks that
//! host RSS, the engine's device memory and its Vulkan object counts stay flat after
//! warm-up, that the loss history is complete, and that the command buffer was recorded
//! once; prints the memory curve.
use dstyle_vk::engine::{Device, DeviceOptions, LiveObjects};
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};
use dstyle_vk::stylize::demo::{demo_model, demo_style};
use dstyle_vk::stylize::{history_columns, uniform_render_size, StyleConfig, StyleInputs, Stylizer};
use std::time::Instant;

/// Resident set size of this process in bytes (`VmRSS`).
fn rss_bytes() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

#[test]
#[ignore = "heavy: 600 iterations on lavapipe"]
fn six_hundred_iterations_do_not_leak() {
    let iters: usize = std::env::var("DSTYLE_SOAK_ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(600);
    let t0 = Instant::now();
    let dev = Device::new(&DeviceOptions { validation: Some(true), ..Default::default() }).expect("a Vulkan device");
    let scene = demo_scene(3000);
    let cameras = uniform_render_size(&demo_cameras(8, 96, 96), 1.0).unwrap();
    let style = demo_style();
    let sd = demo_model(&dev, 7).unwrap();
    let mut cfg = StyleConfig::defaults(64, 4, (0..16).collect());
    cfg.iters = iters;
    cfg.seed = 7;
    let inputs = StyleInputs {
        sd: &sd,
        scene: &scene,
        cameras: &cameras,
        style: &style,
        content_photos: None,
        probe_views: None,
        keep_geometry: false,
    };
    let st = Stylizer::new(&dev, &inputs, &cfg, |_, _, _| {}).unwrap();
    let recorded = dev.command_buffers_recorded();
    let setup_s = t0.elapsed().as_secs_f64();
    // (iteration, seconds, RSS, live objects)
    let mut curve: Vec<(usize, f64, u64, LiveObjects)> = vec![(0, setup_s, rss_bytes(), dev.live_objects())];
    let every = (iters / 30).max(1);
    let mut inflight = std::collections::VecDeque::new();
    let (mut next, mut done) = (0usize, 0usize);
    let t_loop = Instant::now();
    while done < iters {
        while next < iters && inflight.len() < 2 {
            inflight.push_back((next, st.submit().unwrap()));
            next += 1;
        }
        let (it, v) = inflight.pop_front().unwrap();
        st.wait(v).unwrap();
        done = it + 1;
        let row = st.history_row(it).unwrap();
        assert!(row.loss.is_finite(), "iteration {it}: loss {}", row.loss);
        if done % every == 0 || done == iters {
            curve.push((done, t0.elapsed().as_secs_f64(), rss_bytes(), dev.live_objects()));
        }
    }
    let loop_s = t_loop.elapsed().as_secs_f64();
    println!(
        "soak: {iters} iterations, setup {setup_s:.1} s, loop {loop_s:.1} s ({:.2} s/iteration), total {:.1} s",
        loop_s / iters as f64,
        t0.elapsed().as_secs_f64()
    );
    println!(
        "{:>9} {:>9} {:>10} {:>8} {:>12} {:>6} {:>6} {:>6} {:>9}",
        "iteration", "s", "RSS MiB", "buffers", "buffer MiB", "cmdpl", "descpl", "query", "pipelines"
    );
    for (i, s, rss, l) in &curve {
        println!(
            "{i:>9} {s:>9.1} {:>10.1} {:>8} {:>12.2} {:>6} {:>6} {:>6} {:>9}",
            *rss as f64 / 1048576.0,
            l.buffers,
            l.buffer_bytes as f64 / 1048576.0,
            l.command_pools,
            l.descriptor_pools,
            l.query_pools,
            l.pipelines
        );
    }
    // The loss history is complete: every row written, finite.
    let cols = history_columns(cfg.layers.len());
    let hist = st.history_raw().unwrap();
    assert_eq!(hist.len(), iters * cols);
    for i in 0..iters {
        assert!(
            hist[i * cols..(i + 1) * cols].iter().all(|v| v.is_finite()),
            "history row {i} incomplete: {:?}",
            &hist[i * cols..(i + 1) * cols]
        );
    }
    // Recorded once, replayed `iters` times; nothing re-recorded since the build.
    assert_eq!(st.exec().recordings(), 1);
    assert_eq!(dev.command_buffers_recorded(), recorded);
    // Flat after warm-up (the first tenth): the same Vulkan objects and device bytes,
    // host RSS within 16 MiB (allocator noise), not growing with the iterations.
    let warm = curve.iter().find(|c| c.0 >= iters / 10).expect("a sample after warm-up").clone();
    for c in curve.iter().filter(|c| c.0 >= warm.0) {
        assert_eq!(c.3, warm.3, "Vulkan objects changed between iteration {} and {}", warm.0, c.0);
        assert!(c.2 <= warm.2 + (16 << 20), "host RSS grew from {} to {} bytes between iteration {} and {}", warm.2, c.2, warm.0, c.0);
    }
    drop(st);
    assert_eq!(dev.validation().error_count(), 0, "{:#?}", dev.validation().messages());
}
