//! Weight loading: small safetensors files generated here (F32, F16, BF16, I32; split
//! over two files; truncated; corrupt), the path cursor, dtype conversion to the device
//! dtype, and errors that name the tensor, the file and both shapes.
use dstyle_engine::DType;
use dstyle_tests::{assert_no_validation_errors, device};
use dstyle_vk::weights::{VarBuilder, WeightError, WeightFiles};
use safetensors::tensor::TensorView;
use safetensors::Dtype;
use std::path::{Path, PathBuf};

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dstyle-weights-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write(path: &Path, tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) {
    let views: Vec<(String, TensorView)> =
        tensors.iter().map(|(n, dt, s, b)| (n.to_string(), TensorView::new(*dt, s.clone(), b).unwrap())).collect();
    std::fs::write(path, safetensors::serialize(views, None).unwrap()).unwrap();
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn values(n: usize) -> Vec<f32> {
    // Values exact in f16 and bf16 (small multiples of 1/8), so conversions are exact.
    (0..n).map(|i| (i as f32 - 7.0) * 0.125).collect()
}

/// A two-file diffusers-like layout: conv_in in one file, a resnet in the other.
fn model(d: &Path) {
    let v = values(4 * 3 * 3 * 3);
    let f16: Vec<u8> = values(4).iter().flat_map(|x| half::f16::from_f32(*x).to_le_bytes()).collect();
    let bf16: Vec<u8> = values(6).iter().flat_map(|x| half::bf16::from_f32(*x).to_le_bytes()).collect();
    write(
        &d.join("diffusion_pytorch_model-00001.safetensors"),
        &[("conv_in.weight", Dtype::F32, vec![4, 3, 3, 3], f32_bytes(&v)), ("conv_in.bias", Dtype::F16, vec![4], f16)],
    );
    write(
        &d.join("diffusion_pytorch_model-00002.safetensors"),
        &[
            ("down_blocks.0.resnets.1.norm1.weight", Dtype::BF16, vec![6], bf16),
            ("down_blocks.0.resnets.1.time_emb_proj.step", Dtype::I32, vec![1], vec![1, 0, 0, 0]),
        ],
    );
}

#[test]
fn loads_f32_f16_bf16_through_the_path_cursor() {
    let d = dir("ok");
    model(&d);
    let files = WeightFiles::open_dir(&d).unwrap();
    let vb = VarBuilder::new(&files, device(), DType::F32);
    let w = vb.get("conv_in.weight", &[4, 3, 3, 3]).unwrap();
    assert_eq!(w.name(), "conv_in.weight");
    assert_eq!(w.download_f32(device()).unwrap(), values(108));
    let b = vb.get("conv_in.bias", &[4]).unwrap();
    assert_eq!(b.download_f32(device()).unwrap(), values(4), "f16 file → f32 device");
    let r = vb.pp("down_blocks").pp(0).pp("resnets").pp(1);
    let n = r.get("norm1.weight", &[6]).unwrap();
    assert_eq!(n.name(), "down_blocks.0.resnets.1.norm1.weight");
    assert_eq!(n.download_f32(device()).unwrap(), values(6), "bf16 file → f32 device");
    assert!(r.contains("norm1.weight") && !r.contains("norm2.weight"));
    // f32 and bf16 files into f16 device tensors.
    let vh = VarBuilder::new(&files, device(), DType::F16);
    let wh = vh.get("conv_in.weight", &[4, 3, 3, 3]).unwrap();
    assert_eq!(wh.dtype(), DType::F16);
    assert_eq!(wh.download_f32(device()).unwrap(), values(108));
    let nh = vh.pp("down_blocks.0.resnets.1").get("norm1.weight", &[6]).unwrap();
    assert_eq!(nh.download_f32(device()).unwrap(), values(6));
    assert_eq!(r.get_host("norm1.weight", &[6]).unwrap(), values(6));
    assert_no_validation_errors();
}

#[test]
fn missing_wrong_shape_and_wrong_dtype_are_errors_naming_tensor_and_file() {
    let d = dir("bad");
    model(&d);
    let files = WeightFiles::open_dir(&d).unwrap();
    let vb = VarBuilder::new(&files, device(), DType::F32);
    let r = vb.pp("down_blocks").pp(0).pp("resnets").pp(1);

    let e = r.get("norm2.weight", &[6]).unwrap_err();
    assert!(matches!(e, WeightError::Missing { .. }), "{e}");
    let m = e.to_string();
    assert!(m.contains("'down_blocks.0.resnets.1.norm2.weight'") && m.contains("00002.safetensors"), "{m}");
    assert!(m.contains("norm1.weight"), "the hint lists what is there: {m}");

    let m = vb.get("conv_in.weight", &[4, 3, 1, 1]).unwrap_err().to_string();
    assert!(
        m.contains("'conv_in.weight'") && m.contains("00001.safetensors") && m.contains("[4, 3, 3, 3]") && m.contains("[4, 3, 1, 1]"),
        "{m}"
    );

    let m = r.get("time_emb_proj.step", &[1]).unwrap_err().to_string();
    assert!(m.contains("time_emb_proj.step") && m.contains("I32") && m.contains("00002.safetensors"), "{m}");
}

#[test]
fn truncated_corrupt_duplicate_and_empty_inputs_are_errors() {
    let d = dir("files");
    let good = d.join("good.safetensors");
    write(&good, &[("a.weight", Dtype::F32, vec![2, 8], f32_bytes(&values(16)))]);
    let bytes = std::fs::read(&good).unwrap();

    let cut = d.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() - 5]).unwrap();
    let e = WeightFiles::open(std::slice::from_ref(&cut)).unwrap_err();
    assert!(matches!(e, WeightError::Invalid { .. }), "{e}");
    let m = e.to_string();
    assert!(m.contains("cut.safetensors") && m.contains("truncated"), "{m}");

    let junk = d.join("junk.safetensors");
    let mut j = bytes.clone();
    j[9] = b'#'; // inside the JSON header
    std::fs::write(&junk, &j).unwrap();
    let m = WeightFiles::open(&[junk]).unwrap_err().to_string();
    assert!(m.contains("junk.safetensors") && m.contains("not a valid safetensors"), "{m}");

    let tiny = d.join("tiny.safetensors");
    std::fs::write(&tiny, [1u8, 2, 3]).unwrap();
    assert!(WeightFiles::open(&[tiny]).unwrap_err().to_string().contains("tiny.safetensors"));

    let copy = d.join("copy.safetensors");
    std::fs::copy(&good, &copy).unwrap();
    let m = WeightFiles::open(&[good.clone(), copy]).unwrap_err().to_string();
    assert!(m.contains("'a.weight'") && m.contains("good.safetensors") && m.contains("copy.safetensors"), "{m}");

    let missing = d.join("nope.safetensors");
    let m = WeightFiles::open(&[missing]).unwrap_err().to_string();
    assert!(m.contains("nope.safetensors"), "{m}");

    let empty = dir("empty");
    let m = WeightFiles::open_dir(&empty).unwrap_err().to_string();
    assert!(m.contains("no .safetensors file"), "{m}");
}
