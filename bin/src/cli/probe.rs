//! `dstyle-vk probe`: the single-view Attention-Aware Loss of an image against a style
//! and a content image, with its gradient (docs/method.md §3–§4, no geometry guidance).
use super::Global;
use anyhow::Context;
use dstyle_vk::engine::{DType, Graph, Tensor};
use dstyle_vk::io::write_safetensors;
use dstyle_vk::kernels::nn::sample::{resize, Resize};
use dstyle_vk::sd::images::load_rgb;
use dstyle_vk::sd::probe::build_probe;
use dstyle_vk::sd::Sd15;
use dstyle_vk::stylize::stages::profile_split;
use dstyle_vk::stylize::Precision;
use std::path::PathBuf;
use std::time::Instant;

/// Options of `probe`.
#[derive(Debug, clap::Args)]
pub struct ProbeArgs {
    /// Stable Diffusion 1.5 weights: a diffusers folder (unet/, vae/, text_encoder/) or a
    /// single-file LDM checkpoint (*.safetensors); without it, the Hugging Face cache.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Single-file checkpoints: UNet attention heads (default 8, SD1.5), which the
    /// tensor shapes cannot tell.
    #[arg(long)]
    unet_heads: Option<usize>,
    /// Single-file checkpoints: text-encoder attention heads (default width / 64).
    #[arg(long)]
    clip_heads: Option<usize>,
    /// The rendered image whose loss is probed (single-view form).
    #[arg(long, required_unless_present = "scene", conflicts_with = "scene")]
    image: Option<PathBuf>,
    /// The content image (single-view form).
    #[arg(long, required_unless_present = "scene", conflicts_with = "scene")]
    content: Option<PathBuf>,
    /// The style image.
    #[arg(long)]
    style: PathBuf,
    /// Working size (a multiple of 64): images are resized to size×size.
    #[arg(long, default_value_t = 512)]
    size: usize,
    /// Self-attention layers used, as a range `a..b` or a list `0,3,5`.
    #[arg(long, default_value = "0..16")]
    layers: String,
    /// λ, the weight of the content term.
    #[arg(long, default_value_t = 0.1)]
    content_weight: f32,
    /// Output safetensors file.
    #[arg(long)]
    out: PathBuf,
    /// Activation precision of the VAE and the UNet, f32 or f16 (default: the device's,
    /// as `info` shows: f16 on GPUs with 16-bit storage and f16 arithmetic, f32 on CPU
    /// devices such as lavapipe).
    #[arg(long, value_name = "f32|f16")]
    precision: Option<Precision>,
    /// The multi-view form (`--scene …`): geometry-guided attention over rendered views.
    #[command(flatten)]
    mv: super::probe_mv::MultiViewArgs,
}

pub fn probe(g: &Global, a: &ProbeArgs) -> anyhow::Result<()> {
    let usage = |what: &str, reason: String| dstyle_vk::sd::SdError::Config { file: what.into(), reason };
    if a.size == 0 || a.size % 64 != 0 {
        return Err(usage("--size", format!("{} is not a positive multiple of 64", a.size)).into());
    }
    let layers = super::parse_layers(&a.layers).map_err(|e| usage("--layers", format!("{e:#}")))?;
    let model = dstyle_vk::sd::locate_sd15(a.model.as_deref())?;
    let opts = dstyle_vk::sd::ldm::LdmOptions { unet_heads: a.unet_heads, clip_heads: a.clip_heads, ..Default::default() };
    if a.mv.scene.is_some() {
        let load = |dev: &dstyle_vk::engine::Device| -> anyhow::Result<Sd15> {
            let dtype = a.precision.unwrap_or_else(|| Precision::default_for(dev)).dtype();
            Ok(Sd15::load_with(dev, &model, dtype, &opts)?)
        };
        return super::probe_mv::probe_multiview(g, &a.mv, load, &a.style, a.size, layers, a.content_weight, &a.out);
    }
    let (image, content) = (a.image.clone().context("--image")?, a.content.clone().context("--content")?);
    let imgs = [("render", &image, Resize::Bilinear), ("content", &content, Resize::Bilinear), ("style", &a.style, Resize::Bicubic)];
    let loaded = imgs.iter().map(|(_, p, _)| load_rgb(p)).collect::<Result<Vec<_>, _>>()?;
    let dev = g.open_device()?;
    let t0 = Instant::now();
    let precision = a.precision.unwrap_or_else(|| Precision::default_for(&dev));
    let sd = Sd15::load_with(&dev, &model, precision.dtype(), &opts)?;
    println!("model: {} ({precision} activations)", model.display());
    let t_load = t0.elapsed();
    let s = a.size;
    let mut graph = Graph::new(&dev, "probe");
    let mut resized = vec![];
    for ((name, _, mode), img) in imgs.iter().zip(&loaded) {
        let src = Tensor::new(&dev, &format!("{name}.file"), &[1, 3, img.height, img.width], DType::F32)?;
        src.upload_f32(&dev, &img.data)?;
        let dst = Tensor::new(&dev, &format!("{name}.resized"), &[1, 3, s, s], DType::F32)?;
        resize(&mut graph, &format!("{name}.resize"), *mode, &src, &dst)?;
        resized.push(dst.reshape(&[3, s, s])?);
    }
    let out = build_probe(&mut graph, &sd, &resized[0], &resized[1], &resized[2], &layers, a.content_weight)?;
    let t1 = Instant::now();
    let exec = graph.build()?;
    exec.run()?;
    let t_run = t1.elapsed();
    let loss = out.loss.total.download_f32(&dev)?[0];
    let mut tensors = vec![
        ("loss".to_string(), vec![1], vec![loss]),
        ("loss_style".into(), vec![layers.len()], out.loss.loss_style.download_f32(&dev)?),
        ("loss_content".into(), vec![layers.len()], out.loss.loss_content.download_f32(&dev)?),
        ("latent".into(), out.latent.shape().to_vec(), out.latent.download_f32(&dev)?),
        ("grad_image".into(), vec![3, s, s], out.grad_image.download_f32(&dev)?),
    ];
    for (i, t) in &out.taps {
        tensors.push((format!("tap.{i}"), t.shape().to_vec(), t.download_f32(&dev)?));
    }
    write_safetensors(&a.out, &tensors)?;
    println!("loss {loss:.6}  (layers {:?}, content weight {})", layers, a.content_weight);
    println!("weights loaded in {:.2} s; graph built and run in {:.2} s; {}", t_load.as_secs_f64(), t_run.as_secs_f64(), exec.memory());
    for (k, ms) in profile_split(&exec)? {
        println!("  {k:<34} {ms:>10.1} ms");
    }
    println!("wrote {}", a.out.display());
    Ok(())
}
