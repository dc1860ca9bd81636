//! One whole DiffStyle3D iteration (docs/method.md §3–§6), split by stage, next to the same
//! iteration in PyTorch/diffusers on the CPU, measured in the same run (issue 7).
//!
//! Ours: the [`Stylizer`]'s recorded iteration graph on the demo scene (6000 Gaussians,
//! 8 cameras at 192²) with the demo model (`demo_configs()`, random weights), all 16
//! taps, content targets cached. After warm-up replays (lavapipe JIT-compiles on the
//! first ones) K iterations are replayed; the wall time is submit → timeline wait per
//! iteration, the stage split comes from the per-node timestamps of each replay (mean
//! over the K replays), grouped by the stage tags the stage functions give their nodes.
//!
//! The peer (`bench/peers/iteration.py`) gets, through files this bench writes, the
//! inputs of the last timed iteration (the N renders, the correspondences `grid`,
//! `visible`, `mask_g` at every attention resolution) and diffusers `config.json` files
//! for `UNet2DConditionModel`, `AutoencoderKL` and `CLIPTextModel` built from the same
//! `demo_configs()`; it times clamp/resize, VAE encode, the UNet with geometry-guided
//! attn1 (grid_sample + SDPA with a −∞ mask), the loss, and the backward in steps.
//! Weights are random on both sides: only time is compared.
//!
//! `DSTYLE_PYTHON=/root/golden-venv/bin/python cargo bench -p dstyle-bench --bench iteration`
//!
//! Environment: `DSTYLE_BENCH_ITER=128:4,64:4` (working size:views cases, default
//! `128:4`), `DSTYLE_BENCH_ITER_K` (timed iterations, default 5),
//! `DSTYLE_BENCH_ITER_WARMUP` (default 1), `DSTYLE_BENCH_GAUSSIANS` (default 6000),
//! `DSTYLE_BENCH_ITER_NODES=1` prints the slowest nodes of the last replay,
//! `DSTYLE_BENCH_ITER_MATCH=text` every node whose name contains `text`, in recorded order.
use dstyle_bench::{device, peer, peer_value};
use dstyle_engine::{Device, Profile};
use dstyle_vk::io::write_safetensors;
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};
use dstyle_vk::sd::config::{ClipConfig, UNetConfig, VaeConfig};
use dstyle_vk::stylize::demo::{demo_configs, demo_model, demo_style};
use dstyle_vk::stylize::stages;
use dstyle_vk::stylize::{StyleConfig, StyleInputs, Stylizer};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The stages of the table, in order: (label, peer key or None where PyTorch has no peer).
const STAGES: &[(&str, Option<&str>)] = &[
    (stages::RENDER, None),
    (stages::CORRESPONDENCES, None),
    (stages::CLAMP_RESIZE, Some("resize_fwd")),
    (stages::VAE, Some("vae_fwd")),
    (stages::UNET, Some("unet_fwd")),
    (stages::LOSS, Some("loss_fwd")),
    (stages::LOSS_BACKWARD, Some("loss_bwd")),
    (stages::UNET_BACKWARD, Some("unet_bwd")),
    (stages::VAE_BACKWARD, Some("vae_bwd")),
    (stages::RESIZE_BACKWARD, Some("resize_bwd")),
    (stages::SPLAT_BACKWARD, None),
    (stages::CONTENT, None),
    (stages::ADAM, Some("adam")),
    (stages::BOOKKEEPING, None),
    (stages::OTHER, None),
];

fn split(p: &Profile) -> Vec<f64> {
    let ours = stages::split(p);
    STAGES.iter().map(|(k, _)| ours.iter().find(|e| e.0 == *k).map_or(0.0, |e| e.1)).collect()
}

/// CPU seconds of this process, all threads (user + system, `/proc/self/stat`, USER_HZ
/// = 100): lavapipe's worker threads run in-process, so this is our compute's CPU time,
/// less sensitive than wall time to other work on a shared machine.
fn cpu_seconds() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let rest = s.rsplit_once(')').map(|r| r.1).unwrap_or("");
    let f: Vec<f64> = rest.split_whitespace().map(|x| x.parse().unwrap_or(0.0)).collect();
    // Fields after the command: state is index 0, utime 11, stime 12.
    if f.len() > 12 {
        (f[11] + f[12]) / 100.0
    } else {
        f64::NAN
    }
}

/// The 1-minute load average.
fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg").ok().and_then(|s| s.split_whitespace().next().map(String::from)).unwrap_or_else(|| "?".into())
}

fn env_usize(key: &str, default: usize) -> usize {
    std::env::var(key).ok().and_then(|v| v.trim().parse().ok()).unwrap_or(default)
}

/// A JSON value for the hand-written configs (the bench crate has no serde_json).
fn js<T: std::fmt::Debug>(v: T) -> String {
    format!("{v:?}")
}

/// JSON object text from (key, value text) pairs.
fn obj(fields: &[(&str, String)]) -> String {
    let body: Vec<String> = fields.iter().map(|(k, v)| format!("  \"{k}\": {v}")).collect();
    format!("{{\n{}\n}}\n", body.join(",\n"))
}

/// diffusers / transformers `config.json` texts for the demo model's configurations.
fn diffusers_configs(clip: &ClipConfig, vae: &VaeConfig, unet: &UNetConfig) -> [(&'static str, String); 3] {
    let heads: Vec<usize> = unet.block_out_channels.iter().enumerate().map(|(i, &c)| unet.heads(i, c)).collect();
    let unet_j = obj(&[
        ("_class_name", js("UNet2DConditionModel")),
        ("in_channels", js(unet.in_channels)),
        ("out_channels", js(unet.in_channels)),
        ("block_out_channels", js(&unet.block_out_channels)),
        ("layers_per_block", js(unet.layers_per_block)),
        ("cross_attention_dim", js(unet.cross_attention_dim)),
        // SD1.x naming: attention_head_dim is the number of heads.
        ("attention_head_dim", js(&heads)),
        ("down_block_types", js(&unet.down_block_types)),
        ("up_block_types", js(&unet.up_block_types)),
        ("mid_block_type", js(&unet.mid_block_type)),
        ("norm_num_groups", js(unet.norm_num_groups)),
        ("norm_eps", format!("{:e}", unet.norm_eps)),
        ("flip_sin_to_cos", js(unet.flip_sin_to_cos)),
        ("freq_shift", format!("{:.1}", unet.freq_shift)),
        ("use_linear_projection", js(unet.use_linear_projection)),
        ("transformer_layers_per_block", js(unet.transformer_layers_per_block)),
    ]);
    let vae_j = obj(&[
        ("_class_name", js("AutoencoderKL")),
        ("in_channels", js(vae.in_channels)),
        ("out_channels", js(vae.in_channels)),
        ("latent_channels", js(vae.latent_channels)),
        ("block_out_channels", js(&vae.block_out_channels)),
        ("layers_per_block", js(vae.layers_per_block)),
        ("norm_num_groups", js(vae.norm_num_groups)),
        ("scaling_factor", format!("{}", vae.scaling_factor)),
        ("mid_block_add_attention", js(vae.mid_block_add_attention)),
        ("use_quant_conv", js(vae.use_quant_conv)),
        ("down_block_types", js(&vae.down_block_types)),
        ("up_block_types", js(vec!["UpDecoderBlock2D"; vae.down_block_types.len()])),
    ]);
    let clip_j = obj(&[
        ("architectures", js(["CLIPTextModel"])),
        ("model_type", js("clip_text_model")),
        ("vocab_size", js(clip.vocab_size)),
        ("hidden_size", js(clip.hidden_size)),
        ("intermediate_size", js(clip.intermediate_size)),
        ("num_attention_heads", js(clip.num_attention_heads)),
        ("num_hidden_layers", js(clip.num_hidden_layers)),
        ("max_position_embeddings", js(clip.max_position_embeddings)),
        ("layer_norm_eps", format!("{:e}", clip.layer_norm_eps)),
        ("hidden_act", js(&clip.hidden_act)),
        ("bos_token_id", js(49406)),
        ("eos_token_id", js(49407)),
    ]);
    [("unet", unet_j), ("vae", vae_j), ("text_encoder", clip_j)]
}

struct Ours {
    wall_ms: f64,
    cpu_ms: f64,
    device_ms: f64,
    stages: Vec<f64>,
    setup_s: f64,
    nodes: usize,
    recordings: u64,
    loss_first: f32,
    loss_last: f32,
}

/// Builds the Stylizer, replays, and writes the peer's inputs into `dir`.
fn ours(dev: &Device, size: usize, views: usize, gaussians: usize, warmup: usize, k: usize, dir: &Path) -> Ours {
    let scene = demo_scene(gaussians);
    let cams = demo_cameras(8, 192, 192);
    let sd = demo_model(dev, 0).unwrap();
    let style = demo_style();
    let mut cfg = StyleConfig::defaults(size, views, (0..sd.unet.tap_count()).collect());
    cfg.iters = warmup + k;
    let t0 = Instant::now();
    let st = Stylizer::new(
        dev,
        &StyleInputs {
            sd: &sd,
            scene: &scene,
            cameras: &cams,
            style: &style,
            content_photos: None,
            probe_views: None,
            keep_geometry: true,
        },
        &cfg,
        |_, _, _| {},
    )
    .unwrap();
    let setup_s = t0.elapsed().as_secs_f64();
    for _ in 0..warmup {
        st.wait(st.submit().unwrap()).unwrap();
    }
    let (mut wall, mut total, mut stages) = (0.0, 0.0, vec![0.0; STAGES.len()]);
    let mut last = Profile::default();
    let cpu0 = cpu_seconds();
    for _ in 0..k {
        let t = Instant::now();
        st.wait(st.submit().unwrap()).unwrap();
        wall += t.elapsed().as_secs_f64() * 1e3;
        last = st.exec().profile().unwrap();
        total += last.total_ms();
        for (a, b) in stages.iter_mut().zip(split(&last)) {
            *a += b;
        }
    }
    let cpu_ms = (cpu_seconds() - cpu0) * 1e3 / k as f64;
    st.splat.check_overflow(dev).unwrap();
    let kf = k as f64;
    if std::env::var("DSTYLE_BENCH_ITER_NODES").is_ok_and(|v| v == "1") {
        let mut n = last.nodes.clone();
        n.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        for x in n.iter().take(30) {
            println!("    {:<72} {:>9.2} ms", x.name, x.ms);
        }
    }
    // DSTYLE_BENCH_ITER_MATCH=text: every node whose name contains text, in recorded order.
    if let Ok(m) = std::env::var("DSTYLE_BENCH_ITER_MATCH") {
        for x in last.nodes.iter().filter(|x| x.name.contains(m.as_str())) {
            println!("    {:<72} {:>9.3} ms", x.name, x.ms);
        }
    }
    let others: Vec<&str> = last.nodes.iter().filter(|n| stages::stage_of(n) == stages::OTHER).map(|n| n.name.as_str()).collect();
    if !others.is_empty() {
        println!("  nodes outside the named stages: {:?}{}", &others[..others.len().min(8)], if others.len() > 8 { " …" } else { "" });
    }

    // The peer's inputs: this iteration's renders and correspondences, and the configs.
    let (clip, vae, unet) = demo_configs();
    for (sub, text) in diffusers_configs(&clip, &vae, &unet) {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
        std::fs::write(dir.join(sub).join("config.json"), text).unwrap();
    }
    let mut t: Vec<(String, Vec<usize>, Vec<f32>)> = vec![
        ("render".into(), st.splat.image.shape().to_vec(), st.splat.image.download_f32(dev).unwrap()),
        ("sh".into(), st.scene.sh.shape().to_vec(), st.scene.sh.download_f32(dev).unwrap()),
    ];
    for c in &st.probe.as_ref().expect("keep_geometry").corr {
        t.push((format!("grid.{}", c.res), c.grid.shape().to_vec(), c.grid.download_f32(dev).unwrap()));
        t.push((format!("visible.{}", c.res), c.visible.shape().to_vec(), c.visible.download_f32(dev).unwrap()));
        t.push((format!("mask_g.{}", c.res), c.mask.shape().to_vec(), c.mask.download_f32(dev).unwrap()));
    }
    write_safetensors(&dir.join("inputs.safetensors"), &t).unwrap();
    let meta = obj(&[
        ("size", js(size)),
        ("views", js(views)),
        ("layers", js(&cfg.layers)),
        ("content_weight", format!("{}", cfg.content_weight)),
        ("lr_dc", format!("{:e}", cfg.lr_dc)),
        ("lr_rest", format!("{:e}", cfg.lr_rest)),
        ("sh_coeffs", js(scene.sh_coeffs())),
    ]);
    std::fs::write(dir.join("meta.json"), meta).unwrap();

    let first = st.history_row(0).unwrap().loss;
    let lastl = st.history_row(warmup + k - 1).unwrap().loss;
    Ours {
        wall_ms: wall / kf,
        cpu_ms,
        device_ms: total / kf,
        stages: stages.iter().map(|v| v / kf).collect(),
        setup_s,
        nodes: st.exec().node_names().len(),
        recordings: st.exec().recordings(),
        loss_first: first,
        loss_last: lastl,
    }
}

fn main() {
    let dev = device();
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    println!(
        "ours: {} ({}); peer: PyTorch on the CPU of the same machine ({cpu}, {cores} cores available)",
        dev.info().name,
        dev.info().driver
    );
    let cases: Vec<(usize, usize)> = match std::env::var("DSTYLE_BENCH_ITER") {
        Ok(v) if !v.trim().is_empty() => v
            .split(',')
            .map(|c| {
                let (s, n) = c.trim().split_once(':').expect("DSTYLE_BENCH_ITER: cases like 128:4,64:4");
                (s.parse().expect("working size"), n.parse().expect("views"))
            })
            .collect(),
        _ => vec![(128, 4)],
    };
    let k = env_usize("DSTYLE_BENCH_ITER_K", 5).max(1);
    let warmup = env_usize("DSTYLE_BENCH_ITER_WARMUP", 1);
    let gaussians = env_usize("DSTYLE_BENCH_GAUSSIANS", 6000);
    let root = PathBuf::from(std::env::var("CARGO_TARGET_DIR").unwrap_or_else(|_| "target".into())).join("bench-iteration");
    for (size, views) in cases {
        let dir = root.join(format!("s{size}_n{views}"));
        std::fs::create_dir_all(&dir).unwrap();
        println!();
        println!(
            "== demo model (SD1.5 layout, UNet 32/64/64/64, VAE 32, random weights), working size {size}², N = {views}, \
             {gaussians} Gaussians SH3, 8 cameras rendered at 192², 16 taps, content targets cached =="
        );
        let t0 = Instant::now();
        let load0 = loadavg();
        let o = ours(&dev, size, views, gaussians, warmup, k, &dir);
        println!(
            "  ours: setup {:.1} s, {warmup} warm-up + {k} timed iterations in {:.1} s; graph of {} nodes recorded {} time(s); loss {:.4} → {:.4}",
            o.setup_s,
            t0.elapsed().as_secs_f64(),
            o.nodes,
            o.recordings,
            o.loss_first,
            o.loss_last
        );
        let load1 = loadavg();
        let t1 = Instant::now();
        let p = peer("iteration.py", &[dir.display().to_string(), k.to_string()]);
        println!(
            "  peer: {:.1} s (model build, untimed setup, 1 warm-up + {k} timed iterations); 1-min load average: {load0} before ours, \
             {load1} before the peer, {} after",
            t1.elapsed().as_secs_f64(),
            loadavg()
        );
        if let Some(th) = peer_value(&p, "torch_threads") {
            println!("  torch threads: {th}");
        }
        println!("  {:<30} {:>11} {:>13} {:>11}", "stage (mean per iteration)", "ours ms", "PyTorch ms", "torch/ours");
        let mut peer_sum = 0.0;
        for (i, (label, key)) in STAGES.iter().enumerate() {
            let ours_ms = o.stages[i];
            if *label == stages::OTHER && ours_ms == 0.0 {
                continue;
            }
            let theirs = key.and_then(|k| peer_value(&p, &format!("{k}_ms")));
            if let Some(v) = theirs {
                peer_sum += v;
            }
            let (ts, ratio) = match (key, theirs) {
                (Some(_), Some(v)) => (format!("{v:.2}"), if ours_ms > 0.0 { format!("{:.2}", v / ours_ms) } else { "-".into() }),
                (Some(_), None) => ("(peer failed)".into(), "-".into()),
                (None, _) => ("no peer".into(), "-".into()),
            };
            println!("  {label:<30} {ours_ms:>11.2} {ts:>13} {ratio:>11}");
        }
        let shared: f64 = STAGES.iter().enumerate().filter(|(_, s)| s.1.is_some()).map(|(i, _)| o.stages[i]).sum();
        println!("  {:<30} {:>11.2} {:>13.2} {:>11.2}", "sum of stages with a peer", shared, peer_sum, peer_sum / shared);
        println!("  {:<30} {:>11.2} {:>13}", "device total (timestamps)", o.device_ms, "");
        let pw = peer_value(&p, "iteration_wall_ms");
        println!(
            "  {:<30} {:>11.2} {:>13} {:>11}",
            "wall per iteration",
            o.wall_ms,
            pw.map(|v| format!("{v:.2}")).unwrap_or_else(|| "-".into()),
            pw.map(|v| format!("{:.2}", v / o.wall_ms)).unwrap_or_else(|| "-".into())
        );
        let pc = peer_value(&p, "iteration_cpu_ms");
        println!(
            "  {:<30} {:>11.2} {:>13} {:>11}",
            "CPU time per iteration",
            o.cpu_ms,
            pc.map(|v| format!("{v:.2}")).unwrap_or_else(|| "-".into()),
            pc.map(|v| format!("{:.2}", v / o.cpu_ms)).unwrap_or_else(|| "-".into())
        );
        println!(
            "  (no PyTorch peer for the renderer, its backward and the correspondences: the reference rasteriser is CUDA-only; \
             the peer's wall excludes them, ours includes them)"
        );
    }
}
