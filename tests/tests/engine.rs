//! The engine: device, tensors, binding checks, the recorder's barriers, replays,
//! timeline timeouts, profiling, large tensors and the embedding path.
use dstyle_engine::{vk, DType, Device, DeviceOptions, EngineError, Graph, Spec, Tensor};
use dstyle_kernels::core::{fill, scale};
use dstyle_tests::{assert_no_validation_errors, device, Guarded};
use std::time::Duration;

#[test]
fn device_reports_limits_that_kernels_rely_on() {
    let d = device();
    let i = d.info();
    assert!(i.subgroup_size >= 1 && i.subgroup_size.is_power_of_two(), "{i:?}");
    assert!(i.max_storage_buffer_range >= 1 << 27, "{i:?}");
    assert!(i.max_workgroup_invocations >= 256);
    assert!(d.features().storage_f16, "f16 storage expected on lavapipe/NVIDIA");
    assert_no_validation_errors();
}

#[test]
fn upload_download_roundtrip_f32_f16_u32() {
    let d = device();
    let data: Vec<f32> = (0..1001).map(|i| i as f32 * 0.25 - 7.0).collect();
    let t = Tensor::new(d, "rt.f32", &[1001], DType::F32).unwrap();
    t.upload_f32(d, &data).unwrap();
    assert_eq!(t.download_f32(d).unwrap(), data);
    let h = Tensor::new(d, "rt.f16", &[1001], DType::F16).unwrap();
    h.upload_f32(d, &data).unwrap();
    assert_eq!(h.download_f32(d).unwrap(), data, "these values are exact in f16");
    let u = Tensor::new(d, "rt.u32", &[3], DType::U32).unwrap();
    u.upload_u32(d, &[1, u32::MAX, 7]).unwrap();
    assert_eq!(u.download_u32(d).unwrap(), vec![1, u32::MAX, 7]);
    let err = t.upload_f32(d, &data[..10]).unwrap_err().to_string();
    assert!(err.contains("rt.f32") && err.contains("10 values"), "{err}");
    assert_no_validation_errors();
}

/// A ping-pong chain: node i reads what node i-1 wrote (RAW) and overwrites what node
/// i-2 read (WAR). Every node needs a barrier before it; the answer is exact.
#[test]
fn chain_of_1000_dependent_nodes_gets_the_right_answer() {
    let d = device();
    let n = 4099;
    let a = Tensor::new(d, "chain.a", &[n], DType::F32).unwrap();
    let b = Tensor::new(d, "chain.b", &[n], DType::F32).unwrap();
    let mut g = Graph::new(d, "chain");
    fill(&mut g, "chain.init", &a, 0.0).unwrap();
    for i in 0..1000 {
        let (src, dst) = if i % 2 == 0 { (&a, &b) } else { (&b, &a) };
        scale(&mut g, &format!("chain.step.{i}"), src, dst, 1.0, 1.0).unwrap();
    }
    let exec = g.build().unwrap();
    assert_eq!(exec.barrier_count(), 1000, "one barrier before each step");
    exec.run().unwrap();
    let got = a.download_f32(d).unwrap();
    assert!(got.iter().all(|&v| v == 1000.0), "first {:?}", &got[..4]);
    assert_no_validation_errors();
}

#[test]
fn independent_nodes_get_no_barriers() {
    let d = device();
    let t = Tensor::new(d, "indep", &[64 * 10], DType::F32).unwrap();
    let mut g = Graph::new(d, "independent");
    for i in 0..10 {
        let v = t.view(&format!("indep.{i}"), i * 64, &[64]).unwrap();
        fill(&mut g, &format!("indep.fill.{i}"), &v, i as f32).unwrap();
    }
    // A reader of all of them needs exactly one barrier.
    let out = Tensor::new(d, "indep.out", &[640], DType::F32).unwrap();
    scale(&mut g, "indep.read", &t, &out, 2.0, 0.0).unwrap();
    let exec = g.build().unwrap();
    assert_eq!(exec.barrier_count(), 1);
    assert!(exec.barrier_before(10));
    exec.run().unwrap();
    let got = out.download_f32(d).unwrap();
    for i in 0..10 {
        assert!(got[i * 64..(i + 1) * 64].iter().all(|&v| v == 2.0 * i as f32));
    }
    assert_no_validation_errors();
}

/// Replays read the iteration from the replay counter; the command buffer is recorded
/// once; 100 replays are in flight at once.
#[test]
fn graph_replayed_100_times_without_rerecording() {
    let d = device();
    let acc = Tensor::new(d, "replay.acc", &[257], DType::F32).unwrap();
    acc.upload_f32(d, &vec![0.0; 257]).unwrap();
    let mut g = Graph::new(d, "replay");
    let counter = g.replay_counter().unwrap();
    scale(&mut g, "replay.inc", &acc, &acc, 1.0, 0.5).unwrap();
    let exec = g.build().unwrap();
    let mut last = 0;
    for _ in 0..100 {
        last = exec.submit().unwrap();
    }
    exec.wait(last, Duration::from_secs(60)).unwrap();
    assert_eq!(exec.recordings(), 1, "replays must not record");
    assert_eq!(counter.download_u32(d).unwrap(), vec![100]);
    assert!(acc.download_f32(d).unwrap().iter().all(|&v| v == 50.0));
    let prof = exec.profile().unwrap();
    assert_eq!(prof.nodes.len(), 2);
    assert_eq!(prof.nodes[0].name, "replay.inc");
    assert!(prof.nodes.iter().all(|n| n.ms >= 0.0 && n.ms.is_finite()));
    assert!(prof.to_string().contains("replay.inc"));
    assert_no_validation_errors();
}

#[test]
fn timeline_wait_that_times_out_is_reported() {
    let d = device();
    let never = d.last_submitted() + 1_000_000;
    let err = d.wait_value(never, Duration::from_millis(20), "a value nobody signals").unwrap_err();
    match &err {
        EngineError::Timeout { waited_ms, what } => {
            assert_eq!(*waited_ms, 20);
            assert!(what.contains("nobody signals"));
        }
        other => panic!("expected a timeout, got {other}"),
    }
    assert!(err.to_string().contains("timed out after 20 ms"));
    assert_no_validation_errors();
}

#[test]
fn bindings_are_checked_by_name_access_and_push_size() {
    let d = device();
    let k = d.kernel("core/unary", "", &[]).unwrap();
    let a = Tensor::new(d, "bind.a", &[8], DType::F32).unwrap();
    let o = Tensor::new(d, "bind.o", &[8], DType::F32).unwrap();
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    struct P {
        n: u32,
        alpha: f32,
        beta: f32,
    }
    let p = P { n: 8, alpha: 1.0, beta: 0.0 };
    let mut g = Graph::new(d, "bind");
    let e = g.dispatch("node.x", &k, [1, 1, 1], &p, &[("a", a.read()), ("wrong", o.write())]).unwrap_err().to_string();
    assert!(e.contains("node.x") && e.contains("core/unary") && e.contains("no binding 'wrong'"), "{e}");
    let e = g.dispatch("node.y", &k, [1, 1, 1], &p, &[("a", a.read()), ("out_", o.read())]).unwrap_err().to_string();
    assert!(e.contains("declared read-only but the shader may write"), "{e}");
    let e = g.dispatch("node.z", &k, [1, 1, 1], &p, &[("a", a.write()), ("out_", o.write())]).unwrap_err().to_string();
    assert!(e.contains("shader declares it readonly"), "{e}");
    let e = g.dispatch("node.w", &k, [1, 1, 1], &[1u32, 2], &[("a", a.read()), ("out_", o.write())]).unwrap_err().to_string();
    assert!(e.contains("push constants are 8 bytes, the shader's block is 12"), "{e}");
    let e = g.dispatch("node.v", &k, [1, 1, 1], &p, &[("a", a.read())]).unwrap_err().to_string();
    assert!(e.contains("binding 'out_' is not given"), "{e}");
    let e = d.kernel("core/reduce", "", &[("NOPE", Spec::U32(1))]).unwrap_err().to_string();
    assert!(e.contains("no specialization constant 'NOPE'"), "{e}");
    let e = d.kernel("core/nonexistent", "", &[]).unwrap_err().to_string();
    assert!(e.contains("not embedded"), "{e}");
    assert!(g.is_empty());
    assert_no_validation_errors();
}

/// A tensor larger than `maxStorageBufferRange` is bound in ranges by the op; binding it
/// whole is a clear error.
#[test]
fn tensor_larger_than_one_binding_range() {
    let d = device();
    let max = d.info().max_storage_buffer_range as usize;
    let n = max / 4 + 4099;
    let t = Tensor::new(d, "big", &[n], DType::F32).unwrap();
    let mut g = Graph::new(d, "big");
    fill(&mut g, "big.fill", &t, 3.0).unwrap();
    assert!(g.len() >= 2, "the fill must be split");
    let k = d.kernel("core/fill", "", &[]).unwrap();
    let e = g.dispatch("big.whole", &k, [1, 1, 1], &[n as u32, 0u32], &[("out_", t.write())]).unwrap_err().to_string();
    assert!(e.contains("'big'") && e.contains("maxStorageBufferRange"), "{e}");
    g.build().unwrap().run().unwrap();
    let got = t.download_f32(d).unwrap();
    assert!(got.iter().all(|&v| v == 3.0));
    assert_no_validation_errors();
}

#[test]
fn device_selector_errors_list_the_devices() {
    let e = Device::new(&DeviceOptions { selector: Some("no-such-gpu-xyz".into()), validation: Some(false), ..Default::default() })
        .unwrap_err()
        .to_string();
    assert!(e.contains("no-such-gpu-xyz") && e.contains("available: 0:"), "{e}");
}

#[test]
fn views_are_checked() {
    let t = Tensor::new(device(), "v", &[10], DType::F32).unwrap();
    let e = t.view("v.bad", 8, &[3]).unwrap_err().to_string();
    assert!(e.contains("'v'") && e.contains("v.bad"), "{e}");
    assert!(t.reshape(&[3, 3]).is_err());
    assert_eq!(t.reshape(&[2, 5]).unwrap().shape(), &[2, 5]);
}

// The embedding path (a host's instance, device and queue) is tested in `embed.rs`.

#[test]
fn guarded_tensors_catch_out_of_bounds_writes() {
    // The harness itself must be able to fail: write past the view on purpose.
    let d = device();
    let gt = Guarded::new("oob", &[16], DType::F32);
    let wider = gt.whole.view("oob.wider", 0, &[gt.whole.len()]).unwrap();
    let mut g = Graph::new(d, "oob");
    fill(&mut g, "oob.fill", &wider, 0.0).unwrap();
    g.build().unwrap().run().unwrap();
    let r = std::panic::catch_unwind(|| gt.check_guards());
    assert!(r.is_err(), "an overwritten guard must be detected");
}

/// The validation layer really reports errors into the log the tests check.
#[test]
fn validation_layer_catches_an_invalid_call() {
    let d = Device::new(&DeviceOptions { validation: Some(true), ..Default::default() }).unwrap();
    assert_eq!(d.validation().error_count(), 0);
    // A zero-sized buffer violates VUID-VkBufferCreateInfo-size-00912.
    let ci = vk::BufferCreateInfo::default().size(0).usage(vk::BufferUsageFlags::STORAGE_BUFFER);
    // SAFETY: deliberately invalid for the layer to catch; the result is destroyed if made.
    unsafe {
        if let Ok(b) = d.raw().create_buffer(&ci, None) {
            d.raw().destroy_buffer(b, None);
        }
    }
    assert!(d.validation().error_count() > 0, "the layer must report the zero-sized buffer");
    assert!(d.validation().messages().iter().any(|m| m.contains("size")));
}

/// Transients with disjoint lifetimes share memory; the answer is unchanged and the
/// reuse is synchronised (the planner's aliasing shows up as hazards).
#[test]
fn planner_shares_memory_between_disjoint_lifetimes() {
    let d = device();
    let n = 1000;
    let ts: Vec<Tensor> = (0..10).map(|i| Tensor::transient(d, &format!("plan.t{i}"), &[n], DType::F32)).collect();
    let e = ts[0].download_f32(d).unwrap_err().to_string();
    assert!(e.contains("plan.t0") && e.contains("no memory until its graph is built"), "{e}");
    let out = Tensor::new(d, "plan.out", &[n], DType::F32).unwrap();
    let mut g = Graph::new(d, "plan");
    fill(&mut g, "plan.fill", &ts[0], 1.0).unwrap();
    for i in 0..9 {
        scale(&mut g, &format!("plan.step.{i}"), &ts[i], &ts[i + 1], 2.0, 0.0).unwrap();
    }
    scale(&mut g, "plan.final", &ts[9], &out, 1.0, 1.0).unwrap();
    let exec = g.build().unwrap();
    let m = exec.memory();
    assert_eq!(m.transient_count, 10);
    assert_eq!(m.transient_bytes, 10 * 4000);
    // At most two are alive at once (t_i and t_{i+1}): two 256-byte-aligned slots.
    assert_eq!(m.arena_bytes, 2 * 4096, "{m}");
    assert!(m.persistent_bytes >= 4000 && m.peak_bytes() == m.persistent_bytes + m.arena_bytes);
    exec.run().unwrap();
    assert!(out.download_f32(d).unwrap().iter().all(|&v| v == 513.0));
    // A transient belongs to one graph.
    let mut g2 = Graph::new(d, "plan.again");
    scale(&mut g2, "plan.again", &ts[0], &out, 1.0, 0.0).unwrap();
    let e = g2.build().unwrap_err().to_string();
    assert!(e.contains("plan.t0") && e.contains("another graph"), "{e}");
    assert_no_validation_errors();
}

/// A graph of `nodes` GEMMs of `n`³, chained through one output (each node overwrites it).
fn slow_graph(d: &Device, name: &str, nodes: usize, n: usize) -> dstyle_engine::Exec {
    let a = Tensor::new(d, &format!("{name}.a"), &[n, n], DType::F32).unwrap();
    let c = Tensor::new(d, &format!("{name}.c"), &[n, n], DType::F32).unwrap();
    a.upload_f32(d, &vec![0.5; n * n]).unwrap();
    let mut g = Graph::new(d, name);
    for i in 0..nodes {
        dstyle_kernels::core::gemm::Gemm::new(n, n, n).record(&mut g, &format!("{name}.gemm.{i}"), &a, &a, &c).unwrap();
    }
    g.build().unwrap()
}

#[test]
fn wait_outlasts_its_timeout_while_nodes_keep_completing() {
    // The timeout bounds the time without progress, not the whole replay: a replay five
    // times longer than the timeout, made of 40 nodes that each take a fortieth of it,
    // must be waited for (a CPU driver's first run can be long while making progress).
    let d = device();
    let exec = slow_graph(d, "progress", 40, 192);
    let v = exec.submit().unwrap();
    exec.wait(v, Duration::from_secs(600)).unwrap(); // warm-up: pipeline JIT
    let t0 = std::time::Instant::now();
    let v = exec.submit().unwrap();
    exec.wait(v, Duration::from_secs(600)).unwrap();
    let whole = t0.elapsed();
    let timeout = whole / 5;
    let t1 = std::time::Instant::now();
    let v = exec.submit().unwrap();
    exec.wait(v, timeout).unwrap_or_else(|e| panic!("a progressing replay of ~{whole:?} failed with timeout {timeout:?}: {e}"));
    // Meaningful only if this replay really outlasted the timeout.
    let took = t1.elapsed();
    assert!(took > timeout, "replay took {took:?}, not longer than the timeout {timeout:?}: the test proves nothing");
    assert_no_validation_errors();
}

#[test]
fn a_replay_that_never_starts_is_a_timeout_naming_the_last_node() {
    // The replay waits on a host timeline semaphore that nobody signals until the wait
    // has failed: no node can complete, so the watchdog reports a hang.
    let d = device();
    let exec = slow_graph(d, "hang", 2, 16);
    // Once first, so no kernel is still to be compiled: a CPU driver's first replay may
    // spend minutes in one node's JIT, and its watchdog allows for that (`Exec::wait`).
    exec.run().unwrap();
    let mut ti = vk::SemaphoreTypeCreateInfo::default().semaphore_type(vk::SemaphoreType::TIMELINE).initial_value(0);
    let ci = vk::SemaphoreCreateInfo::default().push_next(&mut ti);
    // SAFETY: valid device; destroyed below after the replay completed.
    let sem = unsafe { d.raw().create_semaphore(&ci, None) }.unwrap();
    let v = exec.submit_after(&[(sem, 1)]).unwrap();
    let err = exec.wait(v, Duration::from_millis(300)).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, EngineError::Timeout { waited_ms: 300, .. }), "{msg}");
    assert!(msg.contains("graph 'hang'") && msg.contains("no progress") && msg.contains("last node that completed: none yet"), "{msg}");
    // Release it: the same replay then completes.
    let si = vk::SemaphoreSignalInfo::default().semaphore(sem).value(1);
    // SAFETY: valid semaphore; 1 is greater than its current value.
    unsafe { d.raw().signal_semaphore(&si) }.unwrap();
    exec.wait(v, Duration::from_secs(600)).unwrap();
    // SAFETY: the only submission waiting on it has completed.
    unsafe { d.raw().destroy_semaphore(sem, None) };
    assert_no_validation_errors();
}

/// With the warm-up on (`Graph::set_warmup`, `DSTYLE_WARMUP=on`), on CPU drivers (lavapipe
/// JIT-compiles at a pipeline's first dispatch) every kernel new to the device is compiled
/// at graph build, by a zero-workgroup dispatch per kernel
/// (`dstyle_engine::warmup`), reported kernel by kernel. The warm-up writes nothing (the
/// outputs keep their sentinel until the first replay), the replay is still right, and a
/// second graph of the same kernels compiles nothing.
#[test]
fn graph_build_warms_new_kernels_once_reporting_progress() {
    use dstyle_kernels::core::clamp::{clamp, clamp_backward};
    let d = device();
    if d.info().device_type != vk::PhysicalDeviceType::CPU {
        eprintln!("skipped: '{}' is not a CPU device (GPU drivers compile at pipeline creation)", d.info().name);
        return;
    }
    let n = 777;
    let xs: Vec<f32> = (0..n).map(|i| -2.0 + 4.0 * (i as f32 + 0.5) / n as f32).collect();
    let dys: Vec<f32> = (0..n).map(|i| 1.0 + (i % 7) as f32).collect();
    let t = |name: &str, v: &[f32]| {
        let t = Tensor::new(d, name, &[n], DType::F32).unwrap();
        t.upload_f32(d, v).unwrap();
        t
    };
    let (x, dy) = (t("warm.x", &xs), t("warm.dy", &dys));
    let (y, dx) = (t("warm.y", &vec![7.0; n]), t("warm.dx", &vec![7.0; n]));
    let build = |name: &str| {
        let mut g = Graph::new(d, name);
        g.set_warmup(Some(true));
        clamp(&mut g, &format!("{name}.clamp"), &x, &y, -1.0, 1.0).unwrap();
        clamp_backward(&mut g, &format!("{name}.clamp_bwd"), &x, &dy, &dx, -1.0, 1.0).unwrap();
        let mut calls = vec![];
        let exec = g.build_with(&mut |done, total| calls.push((done, total))).unwrap();
        (exec, calls)
    };
    let (exec, calls) = build("warm.first");
    assert_eq!(calls.first(), Some(&(0, 2)), "{calls:?}");
    assert_eq!(calls.last(), Some(&(2, 2)), "{calls:?}");
    assert!(calls.windows(2).all(|w| w[0].0 <= w[1].0 && w[0].1 == w[1].1), "{calls:?}");
    assert!(y.download_f32(d).unwrap().iter().chain(&dx.download_f32(d).unwrap()).all(|&v| v == 7.0), "the warm-up wrote");
    exec.run().unwrap();
    let (yv, dxv) = (y.download_f32(d).unwrap(), dx.download_f32(d).unwrap());
    for i in 0..n {
        assert_eq!(yv[i], xs[i].clamp(-1.0, 1.0), "y[{i}]");
        assert_eq!(dxv[i], if xs[i].abs() <= 1.0 { dys[i] } else { 0.0 }, "dx[{i}]");
    }
    let (_again, calls) = build("warm.second");
    assert!(calls.is_empty(), "kernels compiled twice: {calls:?}");
    assert_no_validation_errors();
}

/// A device of its own (validation on): its kernels have never run on it, whatever the
/// other tests of this binary ran on the shared one (they run in parallel, in any order).
fn fresh_device() -> Device {
    Device::new(&DeviceOptions { validation: Some(true), ..Default::default() }).expect("a second device")
}

/// A graph of `reduce_all` on 4096 × 0.25, not warmed at build: its first replay compiles
/// at first dispatch on a CPU driver.
fn cold_sum(d: &Device, name: &str) -> (dstyle_engine::Exec, Tensor, usize) {
    use dstyle_kernels::core::reduce::{reduce_all, ReduceOp};
    let n = 4096;
    let x = Tensor::new(d, &format!("{name}.x"), &[n], DType::F32).unwrap();
    x.upload_f32(d, &vec![0.25; n]).unwrap();
    let out = Tensor::new(d, &format!("{name}.sum"), &[1], DType::F32).unwrap();
    let mut g = Graph::new(d, name);
    g.set_warmup(Some(false));
    reduce_all(&mut g, &format!("{name}.sum"), ReduceOp::Sum, &x, &out).unwrap();
    (g.build().unwrap(), out, n)
}

/// A CPU driver compiles a kernel at its first dispatch, a node that can take minutes
/// without a progress mark. The first replay of a graph whose kernels never ran is
/// therefore not failed by a host-wait timeout shorter than that compile (here 1 ms: any
/// node of it takes longer); the bound is then `DSTYLE_COMPILE_TIMEOUT_S` (`Exec::wait`).
#[test]
fn first_replay_of_never_run_kernels_outlasts_a_short_timeout() {
    let d = &fresh_device();
    if d.info().device_type != vk::PhysicalDeviceType::CPU {
        eprintln!("skipped: '{}' is not a CPU device (GPU drivers compile at pipeline creation)", d.info().name);
        return;
    }
    let (exec, out, n) = cold_sum(d, "cold");
    let t0 = std::time::Instant::now();
    let v = exec.submit().unwrap();
    exec.wait(v, Duration::from_millis(1)).unwrap_or_else(|e| panic!("the compiling first replay failed: {e}"));
    assert!(t0.elapsed() > Duration::from_millis(1), "the replay took under the timeout: the test proves nothing");
    assert_eq!(out.download_f32(d).unwrap()[0], 0.25 * n as f32);
    assert_eq!(d.validation().error_count(), 0, "{:#?}", d.validation().messages());
}

/// Work queued behind another graph's compiling first replay (on lavapipe: a download, or
/// a warm graph, of another thread) cannot start before that replay's compiles end, and
/// is not failed by a short timeout meanwhile (`Device::wait_value_patient`, `Exec::wait`).
/// The cold replay is held back by a host semaphore for 1 s, so whatever the driver's
/// cache holds, the queued work waits ≥ 1 s behind it: over 6× its 150 ms bound (which
/// leaves the queued fill itself time to run after the cold replay on a loaded machine).
#[test]
fn work_queued_behind_a_compiling_first_replay_outlasts_a_short_timeout() {
    use dstyle_engine::SemaphoreWait;
    let d = &fresh_device();
    if d.info().device_type != vk::PhysicalDeviceType::CPU {
        eprintln!("skipped: '{}' is not a CPU device (GPU drivers compile at pipeline creation)", d.info().name);
        return;
    }
    let warm_t = Tensor::new(d, "warm.t", &[64], DType::F32).unwrap();
    let mut g = Graph::new(d, "warm");
    fill(&mut g, "warm.fill", &warm_t, 2.0).unwrap();
    let warm = g.build().unwrap();
    warm.run().unwrap(); // compiled: its replays make progress marks at once
    let (cold, out, n) = cold_sum(d, "gated-cold");
    let mut ti = vk::SemaphoreTypeCreateInfo::default().semaphore_type(vk::SemaphoreType::TIMELINE).initial_value(0);
    let ci = vk::SemaphoreCreateInfo::default().push_next(&mut ti);
    // SAFETY: valid device; destroyed below after the replay waiting on it completed.
    let gate = unsafe { d.raw().create_semaphore(&ci, None) }.unwrap();
    let t0 = std::time::Instant::now();
    let v_cold = cold.submit_waiting(&[SemaphoreWait::timeline(gate, 1)]).unwrap();
    let v_warm = warm.submit().unwrap();
    let raw = d.raw().clone();
    let opener = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(1000));
        // SAFETY: valid semaphore; 1 is greater than its current value.
        unsafe { raw.signal_semaphore(&vk::SemaphoreSignalInfo::default().semaphore(gate).value(1)) }.unwrap();
    });
    warm.wait(v_warm, Duration::from_millis(150)).unwrap_or_else(|e| panic!("the replay queued behind a first replay failed: {e}"));
    assert!(t0.elapsed() >= Duration::from_millis(1000), "the queued replay finished before the gate opened");
    d.wait_value_patient(v_warm, Duration::from_millis(1), "the queued replay").unwrap();
    cold.wait(v_cold, Duration::from_secs(600)).unwrap();
    opener.join().unwrap();
    // SAFETY: the only submission waiting on it has completed.
    unsafe { d.raw().destroy_semaphore(gate, None) };
    assert_eq!(out.download_f32(d).unwrap()[0], 0.25 * n as f32);
    assert_eq!(warm_t.download_f32(d).unwrap(), vec![2.0; 64]);
    assert_eq!(d.validation().error_count(), 0, "{:#?}", d.validation().messages());
}

/// Graphs recorded and dropped on four threads at once, on one device, with the
/// validation layer on: the layer's table of command-buffer debug labels is guarded by
/// the engine (see `cb_labels_lock` in engine/src/device.rs). Without that guard this
/// crashed the process (a segfault in the layer or a corrupted heap) in 3 runs of 10.
#[test]
fn graphs_recorded_and_dropped_on_four_threads_at_once() {
    let d = device();
    let x = Tensor::new(d, "threads.x", &[64], DType::F32).unwrap();
    std::thread::scope(|s| {
        for t in 0..4usize {
            let x = &x;
            s.spawn(move || {
                // A window of live graphs, different per thread, so that command buffers
                // are freed while others are being recorded.
                let mut live = std::collections::VecDeque::new();
                for i in 0..6000 {
                    let mut g = Graph::new(d, &format!("threads.{t}.{i}"));
                    fill(&mut g, "fill", x, i as f32).unwrap();
                    live.push_back(g.build().unwrap());
                    if live.len() > 50 + 20 * t {
                        live.pop_front();
                    }
                }
            });
        }
    });
    // The device still works.
    let mut g = Graph::new(d, "threads.after");
    fill(&mut g, "fill", &x, 7.0).unwrap();
    g.build().unwrap().run().unwrap();
    assert!(x.download_f32(d).unwrap().iter().all(|&v| v == 7.0));
    assert_no_validation_errors();
}

/// Timestamps per node, per stage and none: the same nodes either way; per stage, a run
/// of nodes with one tag reports its whole time on its last node (the others 0), so the
/// stage sums and the total stay whole; off, the profile is empty.
#[test]
fn timestamps_per_node_per_stage_or_none() {
    use dstyle_engine::Timestamps;
    let d = device();
    let t = Tensor::new(d, "ts.t", &[4096], DType::F32).unwrap();
    let build = |ts: Timestamps| {
        let mut g = Graph::new(d, "ts");
        g.set_timestamps(ts);
        g.set_stage(Some("a"));
        fill(&mut g, "a.0", &t, 1.0).unwrap();
        scale(&mut g, "a.1", &t, &t, 2.0, 0.0).unwrap();
        g.set_stage(Some("b"));
        scale(&mut g, "b.0", &t, &t, 2.0, 0.0).unwrap();
        scale(&mut g, "b.1", &t, &t, 2.0, 0.0).unwrap();
        g.set_stage(None);
        scale(&mut g, "c.0", &t, &t, 2.0, 0.0).unwrap();
        let exec = g.build().unwrap();
        exec.run().unwrap();
        assert_eq!(t.download_f32(d).unwrap()[7], 16.0);
        exec.profile().unwrap()
    };
    let names = |p: &dstyle_engine::Profile| p.nodes.iter().map(|n| n.name.clone()).collect::<Vec<_>>();
    let nodes = build(Timestamps::Nodes);
    let stages = build(Timestamps::Stages);
    assert_eq!(names(&nodes), ["a.0", "a.1", "b.0", "b.1", "c.0"]);
    assert_eq!(names(&stages), names(&nodes));
    assert!(nodes.nodes.iter().all(|n| n.ms >= 0.0 && n.ms.is_finite()));
    // Per stage: only each run's last node carries time.
    let ms: Vec<f64> = stages.nodes.iter().map(|n| n.ms).collect();
    assert_eq!((ms[0], ms[2]), (0.0, 0.0), "{ms:?}");
    assert!(ms.iter().all(|m| *m >= 0.0 && m.is_finite()), "{ms:?}");
    assert!(ms[1] + ms[3] + ms[4] > 0.0, "the stages' times must be read: {ms:?}");
    assert!(build(Timestamps::Off).nodes.is_empty());
    assert_no_validation_errors();
}

/// The benchmarks' shader aliases (`set_kernel_aliases`, examples/ab_kernels): a name
/// with no shader of its own builds the aliased shader while the alias is set, and is an
/// unknown shader again once it is cleared. (A name no other test asks for, since the
/// aliases are process-wide and the tests of a binary share threads.)
#[test]
fn kernel_aliases_redirect_a_shader_name_until_cleared() {
    let d = device();
    let name = "test/aliased_fill";
    assert!(matches!(d.kernel(name, "", &[]), Err(EngineError::NoShader { .. })));
    dstyle_engine::set_kernel_aliases(&[(name, "core/fill")]);
    let k = d.kernel(name, "", &[]);
    dstyle_engine::set_kernel_aliases(&[]);
    let k = k.expect("the alias builds core/fill");
    let direct = d.kernel("core/fill", "", &[]).unwrap();
    assert!(std::sync::Arc::ptr_eq(&k, &direct), "the aliased kernel is core/fill's (one cache entry)");
    assert!(matches!(d.kernel(name, "", &[]), Err(EngineError::NoShader { .. })));
    assert_no_validation_errors();
}
