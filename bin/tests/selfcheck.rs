//! `dstyle-vk selfcheck` as the hardware gate, on lavapipe with the validation layer on:
//! `--quick --validate` passes every family and exits 0 with a JSON report naming each
//! one; a deliberately broken tolerance or reference (the `DSTYLE_SELFCHECK_INJECT` test
//! hook) makes it exit non-zero and names the failing rows; bad arguments are clear errors.
use serde_json::Value;
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_dstyle-vk");

fn selfcheck(args: &[&str], inject: Option<&str>) -> Output {
    let mut cmd = Command::new(BIN);
    cmd.args(["--validate", "selfcheck", "--quick"]).args(args).env_remove("DSTYLE_SELFCHECK_INJECT");
    if let Some(i) = inject {
        cmd.env("DSTYLE_SELFCHECK_INJECT", i);
    }
    let out = cmd.output().expect("run the dstyle-vk binary");
    eprintln!(
        "$ dstyle-vk selfcheck --quick {}\n{}\n{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn report(out: &Output) -> Value {
    serde_json::from_slice(&out.stdout).expect("selfcheck --json prints one JSON document")
}

#[test]
fn quick_selfcheck_passes_every_family_validation_clean() {
    let out = selfcheck(&["--json"], None);
    assert!(out.status.success(), "selfcheck --quick --validate failed");
    let r = report(&out);
    assert_eq!(r["validation"], true);
    let checks = r["checks"].as_array().unwrap();
    assert_eq!(r["failed"], 0);
    assert_eq!(r["passed"].as_u64().unwrap() as usize, checks.len());
    // Every family appears, forward and backward where it has both.
    let fams: Vec<&str> = checks.iter().map(|c| c["family"].as_str().unwrap()).collect();
    for want in [
        "gemm",
        "conv3x3s1.fwd",
        "conv3x3s1.bwd",
        "conv3x3s2.fwd",
        "conv3x3s2.bwd",
        "conv1x1.fwd",
        "conv1x1.bwd",
        "group_norm+silu.fwd",
        "group_norm+silu.bwd",
        "group_norm.fwd",
        "group_norm.bwd",
        "attention.fwd",
        "attention.bwd",
        "attention_gga.fwd",
        "attention_gga.bwd",
        "sort",
        "splat.fwd",
        "splat.bwd",
        "validation",
    ] {
        assert!(fams.contains(&want), "family {want} missing from {fams:?}");
    }
    for c in checks {
        assert_eq!(c["pass"], true, "{c}");
        let (e, tol) = (c["error"].as_f64().unwrap(), c["tol"].as_f64().unwrap());
        assert!(e <= tol, "{c}");
        assert!(!c["tier"].as_str().unwrap().is_empty() && !c["shape"].as_str().unwrap().is_empty(), "{c}");
    }
    // The tier-dependent families ran on every tier the device supports.
    let tiers: Vec<&str> = r["tiers"].as_array().unwrap().iter().map(|t| t.as_str().unwrap()).collect();
    assert!(!tiers.is_empty());
    for t in &tiers {
        assert!(checks.iter().any(|c| c["family"] == "gemm" && c["tier"] == *t), "no gemm row for tier {t}");
        assert!(checks.iter().any(|c| c["family"] == "conv3x3s2.bwd" && c["tier"] == *t), "no conv row for tier {t}");
    }
    // Real comparisons, not vacuous ones: the f32 GEMM's rounding error is > 0.
    let gemm = checks.iter().find(|c| c["family"] == "gemm" && c["dtype"] == "f32").unwrap();
    assert!(gemm["error"].as_f64().unwrap() > 0.0, "{gemm}");
}

#[test]
fn a_wrong_tolerance_fails_the_gate() {
    let out = selfcheck(&["--family", "gemm"], Some("tolerance=1e-30"));
    assert!(!out.status.success(), "a 1e-30 tolerance still passed");
    assert_eq!(out.status.code(), Some(1));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("FAIL"), "{text}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("checks failed"));
}

#[test]
fn a_wrong_reference_fails_only_its_family() {
    let out = selfcheck(&["--family", "group_norm", "--family", "sort", "--json"], Some("wrong-reference=sort"));
    assert_eq!(out.status.code(), Some(1), "a wrong sort reference passed");
    let r = report(&out);
    for c in r["checks"].as_array().unwrap() {
        let fam = c["family"].as_str().unwrap();
        assert_eq!(c["pass"], fam != "sort", "{c}");
    }
    let out = selfcheck(&["--family", "group_norm"], Some("wrong-reference=group_norm"));
    assert_eq!(out.status.code(), Some(1), "a wrong group-norm reference passed");
}

#[test]
fn bad_arguments_are_clear_errors() {
    let out = selfcheck(&["--family", "nope"], None);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown self-check family 'nope'"));
    let out = selfcheck(&["--tier", "warp-drive"], None);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown kernel tier 'warp-drive'"));
    let out = selfcheck(&["--family", "sort"], Some("tolerance=abc"));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("DSTYLE_SELFCHECK_INJECT"));
}
