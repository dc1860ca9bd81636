//! Single-file LDM checkpoints: the small SD1.5-layout fixture in both layouts
//! (tests/fixtures/sd, diffusers; tests/fixtures/sd_ldm/model.safetensors, written from it
//! by tests/golden/gen_ldm.py) gives bit-identical results; the configurations inferred
//! from the LDM shapes are the fixture's `config.json` ones; bad checkpoints of both
//! layouts give errors naming the tensor and the file.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device};
use dstyle_vk::sd::clip::empty_prompt_tokens;
use dstyle_vk::sd::config::{ClipConfig, UNetConfig, VaeConfig};
use dstyle_vk::sd::ldm::{infer_configs, LdmOptions, LdmTable};
use dstyle_vk::sd::probe::build_probe;
use dstyle_vk::sd::Sd15;
use dstyle_vk::weights::{VarBuilder, WeightFiles};
use safetensors::tensor::TensorView;
use safetensors::SafeTensors;
use std::path::{Path, PathBuf};

const S: usize = 128;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}
fn diffusers_dir() -> PathBuf {
    fixtures().join("sd")
}
fn ldm_file() -> PathBuf {
    fixtures().join("sd_ldm").join("model.safetensors")
}
/// The fixture's CLIP has 2 heads at width 16, which its shapes cannot tell.
fn opts() -> LdmOptions {
    LdmOptions { clip_heads: Some(2), ..LdmOptions::default() }
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dstyle-ldm-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Rewrites the safetensors file `src` to `dst`: `edit` sees each (name, shape) and
/// returns None to drop the tensor, or the new (name, shape) (new data are zeros when
/// the shape changes).
fn rewrite(src: &Path, dst: &Path, edit: impl Fn(&str, &[usize]) -> Option<(String, Vec<usize>)>) {
    let bytes = std::fs::read(src).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut data = vec![];
    for (name, view) in st.tensors() {
        let Some((n, shape)) = edit(&name, view.shape()) else { continue };
        let raw = if shape == view.shape() {
            view.data().to_vec()
        } else {
            vec![0u8; shape.iter().product::<usize>() * view.dtype().bitsize() / 8]
        };
        data.push((n, view.dtype(), shape, raw));
    }
    let views: Vec<(String, TensorView)> =
        data.iter().map(|(n, dt, s, b)| (n.clone(), TensorView::new(*dt, s.clone(), b).unwrap())).collect();
    std::fs::write(dst, safetensors::serialize(views, None).unwrap()).unwrap();
}

/// A copy of the diffusers fixture whose UNet file is rewritten by `edit`.
fn diffusers_copy(name: &str, edit: impl Fn(&str, &[usize]) -> Option<(String, Vec<usize>)>) -> PathBuf {
    let d = tmp(name);
    for c in ["unet", "vae", "text_encoder"] {
        std::fs::create_dir_all(d.join(c)).unwrap();
        for e in std::fs::read_dir(diffusers_dir().join(c)).unwrap().flatten() {
            std::fs::copy(e.path(), d.join(c).join(e.file_name())).unwrap();
        }
    }
    let unet = d.join("unet").join("diffusion_pytorch_model.safetensors");
    rewrite(&diffusers_dir().join("unet").join("diffusion_pytorch_model.safetensors"), &unet, edit);
    d
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.download_f32(device()).unwrap().iter().map(|v| v.to_bits()).collect()
}

fn text_embedding(sd: &Sd15) -> Vec<u32> {
    let d = device();
    let ids = Tensor::new(d, "ids", &[77], DType::U32).unwrap();
    ids.upload_u32(d, &empty_prompt_tokens()).unwrap();
    let h = sd.clip.config.hidden_size;
    let out = Tensor::new(d, "text", &[77, h], DType::F32).unwrap();
    let mut g = Graph::new(d, "text");
    sd.clip.forward(&mut g, "text_encoder", &ids, Some(&out)).unwrap();
    g.build().unwrap().run().unwrap();
    bits(&out)
}

struct Results {
    text: Vec<u32>,
    latent: Vec<u32>,
    taps: Vec<Vec<u32>>,
    loss: Vec<u32>,
    loss_terms: Vec<u32>,
    grad_image: Vec<u32>,
}

fn probe(sd: &Sd15) -> Results {
    let d = device();
    let golden = WeightFiles::open(&[diffusers_dir().join("golden.safetensors")]).unwrap();
    let gv = VarBuilder::new(&golden, d, DType::F32);
    let img = |name: &str| {
        let t = Tensor::new(d, name, &[3, S, S], DType::F32).unwrap();
        t.upload_f32(d, &gv.get_host(name, &[3, S, S]).unwrap()).unwrap();
        t
    };
    let (render, content, style) = (img("image.render"), img("image.content"), img("image.style"));
    let mut g = Graph::new(d, "probe");
    let out = build_probe(&mut g, sd, &render, &content, &style, &(0..16).collect::<Vec<_>>(), 0.1).unwrap();
    g.build().unwrap().run().unwrap();
    // Sanity: this is the golden model (the full tolerances are in sd_probe.rs).
    let l = S / 8;
    let want: Vec<f64> = gv.get_host("latent", &[4, l, l]).unwrap().iter().map(|&v| v as f64).collect();
    assert_nmse("latent", &out.latent.download_f32(d).unwrap(), &want, 1e-8);
    let mut loss_terms = bits(&out.loss.loss_style);
    loss_terms.extend(bits(&out.loss.loss_content));
    Results {
        text: text_embedding(sd),
        latent: bits(&out.latent),
        taps: out.taps.iter().map(|(_, t)| bits(t)).collect(),
        loss: bits(&out.loss.total),
        loss_terms,
        grad_image: bits(&out.grad_image),
    }
}

/// The same stored values reach the device in both layouts (same dtypes, same bytes; the
/// VAE's 1×1-conv projections are the same bytes as the linear weights), and the graph is
/// the same, so every output is bit-identical, not merely close.
#[test]
fn diffusers_folder_and_single_file_give_bit_identical_results() {
    let d = device();
    let a = Sd15::load(d, &diffusers_dir(), DType::F32).unwrap();
    let b = Sd15::load_with(d, &ldm_file(), DType::F32, &opts()).unwrap();
    let (ra, rb) = (probe(&a), probe(&b));
    assert!(ra.text == rb.text, "text embedding differs");
    assert!(ra.latent == rb.latent, "latent differs");
    assert_eq!(ra.taps.len(), 16);
    for (i, (x, y)) in ra.taps.iter().zip(&rb.taps).enumerate() {
        assert!(x == y, "tap.{i} differs");
    }
    assert!(ra.loss == rb.loss && ra.loss_terms == rb.loss_terms, "loss differs");
    assert!(ra.grad_image == rb.grad_image, "grad_image differs");
    assert_no_validation_errors();
}

#[test]
fn inferred_configs_are_the_fixture_configs() {
    let files = WeightFiles::open(&[ldm_file()]).unwrap();
    let c = infer_configs(&files, &ldm_file(), &opts()).unwrap();
    let dir = diffusers_dir();
    let want_u = UNetConfig::from_file(&dir.join("unet").join("config.json")).unwrap();
    let want_v = VaeConfig::from_file(&dir.join("vae").join("config.json")).unwrap();
    let want_c = ClipConfig::from_file(&dir.join("text_encoder").join("config.json")).unwrap();
    assert_eq!(format!("{:?}", c.unet), format!("{want_u:?}"));
    assert_eq!(format!("{:?}", c.vae), format!("{want_v:?}"));
    assert_eq!(format!("{:?}", c.clip), format!("{want_c:?}"));
    assert_eq!(c.clip_root, "cond_stage_model.transformer.text_model");
    // Without the override the CLIP head count cannot be inferred at width 16 (not a
    // multiple of 64): a clear error, naming the file.
    let e = infer_configs(&files, &ldm_file(), &LdmOptions::default()).unwrap_err().to_string();
    assert!(e.contains("head count") && e.contains("model.safetensors"), "{e}");
    // The full SD1.5 widths give the SD1.5 defaults: 768/64 = 12 CLIP heads.
    let t = LdmTable::new(&UNetConfig::default(), &VaeConfig::default(), "cond_stage_model.transformer.text_model");
    use dstyle_vk::sd::ldm::Component::*;
    for (c, diffusers, ldm) in [
        (Unet, "down_blocks.0.resnets.0.norm1.weight", "model.diffusion_model.input_blocks.1.0.in_layers.0.weight"),
        (Unet, "down_blocks.2.downsamplers.0.conv.bias", "model.diffusion_model.input_blocks.9.0.op.bias"),
        (Unet, "up_blocks.0.upsamplers.0.conv.weight", "model.diffusion_model.output_blocks.2.1.conv.weight"),
        (Unet, "up_blocks.1.upsamplers.0.conv.weight", "model.diffusion_model.output_blocks.5.2.conv.weight"),
        (Unet, "up_blocks.3.attentions.2.proj_out.weight", "model.diffusion_model.output_blocks.11.1.proj_out.weight"),
        (Unet, "mid_block.resnets.1.time_emb_proj.weight", "model.diffusion_model.middle_block.2.emb_layers.1.weight"),
        (Unet, "time_embedding.linear_2.bias", "model.diffusion_model.time_embed.2.bias"),
        (Vae, "encoder.down_blocks.1.resnets.0.conv_shortcut.weight", "first_stage_model.encoder.down.1.block.0.nin_shortcut.weight"),
        (Vae, "encoder.mid_block.attentions.0.to_out.0.weight", "first_stage_model.encoder.mid.attn_1.proj_out.weight"),
        (Vae, "encoder.conv_norm_out.bias", "first_stage_model.encoder.norm_out.bias"),
        (Clip, "text_model.final_layer_norm.weight", "cond_stage_model.transformer.text_model.final_layer_norm.weight"),
    ] {
        assert_eq!(t.ldm_name(c, diffusers).name, ldm, "{diffusers}");
    }
    assert!(t.ldm_name(Vae, "encoder.mid_block.attentions.0.to_q.weight").conv1x1_as_linear);
    assert!(!t.ldm_name(Vae, "encoder.mid_block.attentions.0.to_q.bias").conv1x1_as_linear);
}

/// Some LDM files store the text encoder as `cond_stage_model.transformer.*` without
/// `text_model.`: detected, same text embedding.
#[test]
fn clip_keys_without_text_model_load_the_same() {
    let d = device();
    let f = tmp("no-text-model").join("model.safetensors");
    rewrite(&ldm_file(), &f, |n, s| {
        Some((n.replace("cond_stage_model.transformer.text_model.", "cond_stage_model.transformer."), s.to_vec()))
    });
    let files = WeightFiles::open(std::slice::from_ref(&f)).unwrap();
    assert_eq!(infer_configs(&files, &f, &opts()).unwrap().clip_root, "cond_stage_model.transformer");
    let a = Sd15::load_with(d, &ldm_file(), DType::F32, &opts()).unwrap();
    let b = Sd15::load_with(d, &f, DType::F32, &opts()).unwrap();
    assert!(text_embedding(&a) == text_embedding(&b));
    assert_no_validation_errors();
}

fn load_err(path: &Path) -> String {
    match Sd15::load_with(device(), path, DType::F32, &opts()) {
        Ok(_) => panic!("{} loaded", path.display()),
        Err(e) => {
            println!("{}: {e}", path.display());
            e.to_string()
        }
    }
}

#[test]
fn missing_tensor_in_either_layout_names_tensor_and_file() {
    // Single file: the message names the LDM tensor, the file and the diffusers name.
    let f = tmp("ldm-missing").join("cut.safetensors");
    let gone = "model.diffusion_model.output_blocks.4.1.transformer_blocks.0.attn1.to_q.weight";
    rewrite(&ldm_file(), &f, |n, s| (n != gone).then(|| (n.to_string(), s.to_vec())));
    let e = load_err(&f);
    assert!(e.contains(&format!("tensor '{gone}' is missing")) && e.contains("cut.safetensors"), "{e}");
    assert!(e.contains("up_blocks.1.attentions.1.transformer_blocks.0.attn1.to_q.weight"), "{e}");
    // Diffusers folder.
    let gone = "up_blocks.1.attentions.1.transformer_blocks.0.attn1.to_q.weight";
    let dir = diffusers_copy("diffusers-missing", |n, s| (n != gone).then(|| (n.to_string(), s.to_vec())));
    let e = load_err(&dir);
    assert!(e.contains(&format!("tensor '{gone}' is missing")) && e.contains("unet/diffusion_pytorch_model.safetensors"), "{e}");
}

#[test]
fn wrong_shape_in_either_layout_names_tensor_file_and_shapes() {
    let f = tmp("ldm-shape").join("bad.safetensors");
    let t = "first_stage_model.encoder.mid.attn_1.k.weight";
    rewrite(&ldm_file(), &f, |n, s| Some((n.to_string(), if n == t { vec![32, 16, 1, 1] } else { s.to_vec() })));
    let e = load_err(&f);
    assert!(e.contains(&format!("tensor '{t}'")) && e.contains("bad.safetensors"), "{e}");
    assert!(e.contains("encoder.mid_block.attentions.0.to_k.weight") && e.contains("[32, 16, 1, 1]") && e.contains("[32, 32]"), "{e}");
    let t = "down_blocks.1.resnets.0.conv1.weight";
    let dir = diffusers_copy("diffusers-shape", |n, s| Some((n.to_string(), if n == t { vec![32, 32, 1, 1] } else { s.to_vec() })));
    let e = load_err(&dir);
    assert!(e.contains(&format!("tensor '{t}'")) && e.contains("unet/diffusion_pytorch_model.safetensors"), "{e}");
    assert!(e.contains("[32, 32, 1, 1]") && e.contains("[32, 32, 3, 3]"), "{e}");
}

#[test]
fn unknown_layouts_are_errors_naming_the_file() {
    // A safetensors file with neither key family.
    let d = tmp("unknown");
    let f = d.join("other.safetensors");
    rewrite(&ldm_file(), &f, |n, s| {
        n.starts_with("model.diffusion_model.input_blocks.0.0.").then(|| (n.replace("model.diffusion_model.", "net."), s.to_vec()))
    });
    let e = load_err(&f);
    assert!(e.contains("other.safetensors") && e.contains("unknown layout"), "{e}");
    // One component of a diffusers model passed as a single file.
    let e = load_err(&diffusers_dir().join("unet").join("diffusion_pytorch_model.safetensors"));
    assert!(e.contains("unknown layout") && e.contains("diffusers folder"), "{e}");
    // Only some LDM families.
    let f = d.join("unet-only.safetensors");
    rewrite(&ldm_file(), &f, |n, s| n.starts_with("model.diffusion_model.").then(|| (n.to_string(), s.to_vec())));
    let e = load_err(&f);
    assert!(e.contains("unet-only.safetensors") && e.contains("first_stage_model") && e.contains("cond_stage_model"), "{e}");
    // A folder that is not a diffusers model.
    let e = load_err(&d);
    assert!(e.contains("text_encoder") && e.contains(d.to_str().unwrap()), "{e}");
    // A path that does not exist.
    let e = load_err(&d.join("nothing.safetensors"));
    assert!(e.contains("nothing.safetensors") && e.contains("no such file"), "{e}");
}

#[test]
fn truncated_files_in_either_layout_are_errors_naming_the_file() {
    let f = tmp("ldm-trunc").join("half.safetensors");
    let bytes = std::fs::read(ldm_file()).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
    let e = load_err(&f);
    assert!(e.contains("half.safetensors") && e.contains("truncated"), "{e}");
    let dir = diffusers_copy("diffusers-trunc", |n, s| Some((n.to_string(), s.to_vec())));
    let u = dir.join("unet").join("diffusion_pytorch_model.safetensors");
    let bytes = std::fs::read(&u).unwrap();
    std::fs::write(&u, &bytes[..bytes.len() - 100]).unwrap();
    let e = load_err(&dir);
    assert!(e.contains("unet/diffusion_pytorch_model.safetensors") && e.contains("truncated"), "{e}");
}

// ---- Model lookup for the CLI (sd/locate.rs), on temp folders.

/// A fake diffusers folder (`config.json` and a `.safetensors` in each part; contents
/// are not read by the lookup), or only `parts` of it.
fn fake_model(dir: &Path, parts: &[&str]) {
    for p in parts {
        std::fs::create_dir_all(dir.join(p)).unwrap();
        std::fs::write(dir.join(p).join("config.json"), "{}").unwrap();
        std::fs::write(dir.join(p).join("diffusion_pytorch_model.safetensors"), "").unwrap();
    }
}

const ALL: [&str; 3] = ["unet", "vae", "text_encoder"];

#[test]
fn locate_prefers_explicit_then_hub_cache_refs_main() {
    use dstyle_vk::sd::locate::{hub_cache_dirs, locate_sd15_in};
    let root = tmp("locate");
    // Explicit paths: a file, a diffusers folder, a hub repo folder; bad ones are errors.
    assert_eq!(locate_sd15_in(Some(&ldm_file()), &[]).unwrap(), ldm_file());
    assert_eq!(locate_sd15_in(Some(&diffusers_dir()), &[]).unwrap(), diffusers_dir());
    let e = locate_sd15_in(Some(&root.join("none")), &[]).unwrap_err().to_string();
    assert!(e.contains("none") && e.contains("no such file"), "{e}");
    let e = locate_sd15_in(Some(&root), &[]).unwrap_err().to_string();
    assert!(e.contains(root.to_str().unwrap()) && e.contains("unet/"), "{e}");

    // Hub cache: refs/main's snapshot wins over other complete ones.
    let cache = root.join("hub");
    let repo = cache.join("models--stable-diffusion-v1-5--stable-diffusion-v1-5");
    fake_model(&repo.join("snapshots").join("aaa"), &ALL);
    fake_model(&repo.join("snapshots").join("ccc"), &ALL);
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs").join("main"), "ccc\n").unwrap();
    let other = root.join("empty-cache");
    assert_eq!(locate_sd15_in(None, &[other.clone(), cache.clone()]).unwrap(), repo.join("snapshots").join("ccc"));
    assert_eq!(locate_sd15_in(Some(&repo), &[]).unwrap(), repo.join("snapshots").join("ccc"));
    // An incomplete refs/main snapshot (no vae/) falls back to a complete one.
    std::fs::write(repo.join("refs").join("main"), "ddd").unwrap();
    fake_model(&repo.join("snapshots").join("ddd"), &["unet", "text_encoder"]);
    assert_eq!(locate_sd15_in(None, std::slice::from_ref(&cache)).unwrap(), repo.join("snapshots").join("aaa"));
    // The runwayml repository with only the single-file checkpoint.
    let cache2 = root.join("hub2");
    let snap = cache2.join("models--runwayml--stable-diffusion-v1-5").join("snapshots").join("r1");
    fake_model(&snap, &["unet"]);
    std::fs::write(snap.join("v1-5-pruned-emaonly.safetensors"), "").unwrap();
    assert_eq!(locate_sd15_in(None, std::slice::from_ref(&cache2)).unwrap(), snap.join("v1-5-pruned-emaonly.safetensors"));
    // Both repos: the stable-diffusion-v1-5 one first, within the first cache folder.
    assert_eq!(locate_sd15_in(None, &[cache2.clone(), cache.clone()]).unwrap(), snap.join("v1-5-pruned-emaonly.safetensors"));

    // Nothing found: say what to download and where.
    let e = locate_sd15_in(None, std::slice::from_ref(&other)).unwrap_err().to_string();
    println!("{e}");
    assert!(e.contains(other.to_str().unwrap()), "{e}");
    assert!(
        e.contains(r#"huggingface-cli download stable-diffusion-v1-5/stable-diffusion-v1-5 --include "unet/*" "vae/*" "text_encoder/*""#),
        "{e}"
    );
    assert!(e.contains("--model"), "{e}");
    let e = locate_sd15_in(None, &[]).unwrap_err().to_string();
    assert!(e.contains("HF_HUB_CACHE") && e.contains("huggingface-cli download"), "{e}");

    // Cache folders from the environment, in order.
    let dirs = hub_cache_dirs(Some("/c".into()), Some("/h".into()), Some("/home/u".into()));
    assert_eq!(dirs, [PathBuf::from("/c"), PathBuf::from("/h/hub"), PathBuf::from("/home/u/.cache/huggingface/hub")]);
    assert_eq!(hub_cache_dirs(None, None, Some("/home/u".into())), [PathBuf::from("/home/u/.cache/huggingface/hub")]);
}
