//! `dstyle-vk bench` on lavapipe: the kernel table and one whole iteration with the
//! small model, as JSON; every row timed, FLOPs counted, the unknown CPU peak reported as
//! such (no invented percentages), the attained rate measured and each row's share of it
//! consistent with the row, and bad arguments rejected.
use serde_json::Value;
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_dstyle-vk");

fn bench(args: &[&str]) -> Output {
    let out = Command::new(BIN).arg("bench").args(args).output().expect("run the dstyle-vk binary");
    eprintln!("$ dstyle-vk bench {}\n{}\n{}", args.join(" "), String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

#[test]
fn quick_kernels_report_every_op_with_flops_and_no_invented_peak() {
    let out = bench(&["--quick", "--what", "kernels", "--reps", "1", "--json"]);
    assert!(out.status.success());
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["peak"], Value::Null, "lavapipe is not in the table of known devices");
    assert_eq!(r["peak_note"], "unknown peak");
    // The attained rate is measured on every device; each row's share of it follows from
    // the row's own FLOPs and time.
    let att = r["attained_f32_tflops"].as_f64().expect("the attained f32 rate is measured");
    assert!(att.is_finite() && att > 0.0, "{att}");
    let rows = r["kernels"].as_array().unwrap();
    for op in ["gemm", "conv.fwd", "conv.bwd", "attention.fwd", "attention.bwd", "attention_gga.fwd", "attention_gga.bwd"] {
        assert!(rows.iter().any(|k| k["op"] == op), "{op} missing");
    }
    for k in rows {
        assert!(k["ms"].as_f64().unwrap() > 0.0 && k["gflop"].as_f64().unwrap() > 0.0, "{k}");
        assert!(k["pct_f32_peak"].is_null(), "{k}");
        let want = 100.0 * k["gflop"].as_f64().unwrap() * 1e9 / (k["ms"].as_f64().unwrap() * 1e-3) / (att * 1e12);
        let got = k["pct_f32_attained"].as_f64().unwrap();
        assert!((got - want).abs() <= 1e-9 * want.abs().max(1.0), "{k}: {got} vs {want}");
    }
    // The 256×64×64 GEMM is 2·256·64·64 FLOPs.
    let g = rows.iter().find(|k| k["op"] == "gemm" && k["shape"] == "256x64x64").unwrap();
    assert!((g["gflop"].as_f64().unwrap() - 2.0 * 256.0 * 64.0 * 64.0 * 1e-9).abs() < 1e-12, "{g}");
}

#[test]
fn quick_iteration_is_split_by_stage_with_memory_and_projection() {
    // The portable tier only: every tier's whole iteration is a cold JIT of its own
    // (all three took 175 s here); the tiled and coopmat iterations are checked against
    // the portable one in tests/tests/precision.rs.
    let args = [
        "--quick",
        "--what",
        "iteration",
        "--tier",
        "portable",
        "--f32",
        "--size",
        "64",
        "--gaussians",
        "500",
        "--warmup",
        "0",
        "--iters",
        "1",
        "--json",
    ];
    let out = bench(&args);
    assert!(out.status.success());
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    let its = r["iterations"].as_array().unwrap();
    assert_eq!(its.len(), 1, "one tier asked for");
    assert_eq!(its[0]["tier"], "portable");
    let it = &its[0]["report"];
    let s = it["s_per_iteration"].as_f64().unwrap();
    assert!(s > 0.0);
    assert!((it["projected_s_per_scene"].as_f64().unwrap() - 600.0 * s).abs() < 1e-6 * s.max(1.0));
    assert!(it["peak_device_bytes"].as_u64().unwrap() > 1 << 20);
    assert_eq!(it["dtype"], "f32");
    let stages = it["stages"].as_array().unwrap();
    let ms = |name: &str| stages.iter().find(|x| x["stage"] == name).unwrap_or_else(|| panic!("{name}"))["ms"].as_f64().unwrap();
    for st in ["render (splat forward)", "VAE forward", "UNet forward (GGA attn1)", "UNet backward", "splat backward", "Adam"] {
        assert!(ms(st) > 0.0, "stage {st} took no time");
    }
    let unet = stages.iter().find(|x| x["stage"] == "UNet forward (GGA attn1)").unwrap();
    assert!(unet["gflop"].as_f64().unwrap() > 0.0);
    assert!(unet["pct_f32_peak"].is_null());
    let att = r["attained_f32_tflops"].as_f64().unwrap();
    let want = 100.0 * unet["gflop"].as_f64().unwrap() * 1e9 / (unet["ms"].as_f64().unwrap() * 1e-3) / (att * 1e12);
    assert!((unet["pct_f32_attained"].as_f64().unwrap() - want).abs() <= 1e-9 * want.max(1.0), "{unet}");
    // Stages without FLOPs have no share.
    let adam = stages.iter().find(|x| x["stage"] == "Adam").unwrap();
    assert!(adam["pct_f32_attained"].is_null(), "{adam}");
}

#[test]
fn bad_bench_arguments_are_clear_errors() {
    let out = bench(&["--what", "iteration", "--size", "30"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("multiple of 64"));
    let out = bench(&["--what", "iteration", "--quick", "--model", "/nonexistent/sd15.safetensors"]);
    assert!(!out.status.success());
    let out = bench(&["--tier", "nope"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown kernel tier"));
}
