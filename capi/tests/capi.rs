//! The C API from C: the committed header is what cbindgen generates from src/lib.rs,
//! and the C example (examples/demo.c) — its own Vulkan instance (validation on) and
//! device, handed over, the demo job at a tiny size, the engine's semaphore waited on in
//! its own vkQueueSubmit2, then the job with an output folder cancelled (checkpoint),
//! resumed by a new job to the uninterrupted result and found finished by a third, and
//! the cancelled job run again to the same result from the state it kept in memory —
//! compiles with `cc` against libdstyle.so and runs clean.
use std::path::{Path, PathBuf};
use std::process::Command;

fn crate_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn generate() -> String {
    let dir = crate_dir();
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).expect("capi/cbindgen.toml");
    let mut out = Vec::new();
    cbindgen::Builder::new().with_crate(&dir).with_config(config).generate().expect("cbindgen generates the header").write(&mut out);
    String::from_utf8(out).unwrap()
}

#[test]
fn header_is_up_to_date() {
    let path = crate_dir().join("include/dstyle.h");
    let want = generate();
    if std::env::var("DSTYLE_BLESS").is_ok_and(|v| v == "1") {
        std::fs::write(&path, &want).unwrap();
    }
    let have = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        have == want,
        "capi/include/dstyle.h is not what cbindgen generates from capi/src/lib.rs: run `DSTYLE_BLESS=1 cargo test -p dstyle-capi --test capi header`"
    );
    for f in [
        "dstyle_engine_create",
        "dstyle_job_run",
        "dstyle_engine_timeline",
        "dstyle_last_error",
        "DSTYLE_FEATURE_SHADER_INT64",
        "DSTYLE_RESUME_AUTO",
    ] {
        assert!(want.contains(f), "{f} missing from the header");
    }
}

/// target/debug (or release), where cargo puts libdstyle.so.
fn lib_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().and_then(Path::parent).unwrap().to_path_buf()
}

#[test]
fn c_example_runs_the_demo_job_on_its_own_device() {
    let lib = lib_dir();
    assert!(
        lib.join("libdstyle.so").exists(),
        "libdstyle.so not in {}: `cargo test` builds only the rlib; run `cargo build -p dstyle-capi` first (scripts/test.sh does)",
        lib.display()
    );
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dstyle_demo_c");
    let inc = crate_dir().join("include");
    let src = crate_dir().join("examples/demo.c");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let o = Command::new(&cc)
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-o"])
        .arg(&out)
        .arg(&src)
        .arg(format!("-I{}", inc.display()))
        .arg(format!("-L{}", lib.display()))
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .args(["-ldstyle", "-lvulkan", "-lm"])
        .output()
        .unwrap_or_else(|e| panic!("running {cc}: {e} (install a C compiler: apt-get install gcc)"));
    assert!(o.status.success(), "compiling examples/demo.c failed:\n{}", String::from_utf8_lossy(&o.stderr));
    let work = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dstyle_demo_c_work");
    let _ = std::fs::remove_dir_all(&work);
    std::fs::create_dir_all(&work).unwrap();
    let t = std::time::Instant::now();
    let r = Command::new(&out).arg(&work).output().unwrap();
    let stdout = String::from_utf8_lossy(&r.stdout);
    let stderr = String::from_utf8_lossy(&r.stderr);
    eprintln!("{stdout}\n{stderr}\n(ran in {:.1} s)", t.elapsed().as_secs_f64());
    assert!(r.status.success(), "the C example failed ({:?})", r.status);
    for line in [
        "engine created",
        "iteration 3/3",
        "host submit waited on the engine timeline",
        "cancelled at iteration",
        "resumed from the checkpoint at iteration",
        "SH bit-identical to the uninterrupted job",
        "finished folder found: nothing ran",
        "continued in memory from iteration",
        "validation errors: 0",
    ] {
        assert!(stdout.contains(line), "missing '{line}' in the example's output");
    }
    // The folder the resumed job finished is the CLI's: run.json last, no checkpoint left.
    let run = work.join("run");
    let rj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(rj["iterations"], 3);
    assert!(rj["resumed_from"].as_u64().is_some_and(|r| (1..3).contains(&r)), "resumed_from: {}", rj["resumed_from"]);
    assert!(rj["model"].as_str().unwrap().contains("random"), "{}", rj["model"]);
    for f in ["point_cloud.ply", "cameras.json", "contact_sheet.png", "loss.csv"] {
        assert!(run.join(f).is_file(), "{f} missing from {}", run.display());
    }
    assert!(!run.join("checkpoint").exists() && !run.join("run.incomplete").exists());
}
