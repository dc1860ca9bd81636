//! The CLIP text encoder on the engine against diffusers/transformers golden values
//! (tests/golden/gen_sd.py: a small random-weight CLIPTextModel stored in fp16).
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device};
use dstyle_vk::sd::clip::{empty_prompt_tokens, ClipTextEncoder};
use dstyle_vk::sd::config::ClipConfig;
use dstyle_vk::weights::{VarBuilder, WeightFiles};
use std::path::PathBuf;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures").join("sd")
}

fn golden(name: &str, shape: &[usize]) -> Vec<f64> {
    let files = WeightFiles::open(&[fixtures().join("golden.safetensors")]).unwrap();
    let vb = VarBuilder::new(&files, device(), DType::F32);
    vb.get_host(name, shape).unwrap().iter().map(|&v| v as f64).collect()
}

#[test]
fn empty_prompt_embedding_matches_transformers() {
    let d = device();
    let dir = fixtures().join("text_encoder");
    let config = ClipConfig::from_file(&dir.join("config.json")).unwrap();
    let files = WeightFiles::open_dir(&dir).unwrap();
    let clip = ClipTextEncoder::load(&VarBuilder::new(&files, d, DType::F32), config.clone()).unwrap();
    let ids = Tensor::new(d, "clip.ids", &[77], DType::U32).unwrap();
    ids.upload_u32(d, &empty_prompt_tokens()).unwrap();
    let out = Tensor::new(d, "clip.out", &[77, config.hidden_size], DType::F32).unwrap();
    out.upload_f32(d, &vec![f32::NAN; out.len()]).unwrap();
    let mut g = Graph::new(d, "clip");
    clip.forward(&mut g, "text_encoder", &ids, Some(&out)).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap();
    assert!(exec.node_names().iter().any(|n| n == "text_encoder.encoder.layers.1.self_attn.attention"));
    let want = golden("text_embedding", &[77, config.hidden_size]);
    // Same fp16-exact weights in f32 on both sides; only summation order differs
    // through two layers and three LayerNorms: NMSE far below 1e-9.
    assert_nmse("CLIP last hidden state", &out.download_f32(d).unwrap(), &want, 1e-9);
    assert_no_validation_errors();
}

#[test]
fn bad_config_and_weights_are_clear_errors() {
    let d = device();
    let tmp = std::env::temp_dir().join(format!("dstyle-clip-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let cfg = tmp.join("config.json");
    std::fs::write(&cfg, r#"{"hidden_size": 10, "num_attention_heads": 3}"#).unwrap();
    let e = ClipConfig::from_file(&cfg).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("not a multiple"), "{e}");
    std::fs::write(&cfg, "{ not json").unwrap();
    assert!(ClipConfig::from_file(&cfg).unwrap_err().to_string().contains("invalid JSON"));
    // The real weights with a config that asks for another width: a shape error naming the tensor.
    let dir = fixtures().join("text_encoder");
    let mut config = ClipConfig::from_file(&dir.join("config.json")).unwrap();
    config.intermediate_size += 1;
    let files = WeightFiles::open_dir(&dir).unwrap();
    let e = ClipTextEncoder::load(&VarBuilder::new(&files, d, DType::F32), config).unwrap_err().to_string();
    assert!(e.contains("text_model.encoder.layers.0.mlp.fc1.weight") && e.contains("[25, 16]"), "{e}");
    let _ = std::fs::remove_dir_all(&tmp);
}
