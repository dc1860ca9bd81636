//! Prefix sums and the radix sort against CPU references: `sort_unstable` on
//! (key, original index) pairs, which is what a stable sort of (key, index) must equal.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::render::sort::{scan_u32, sort_pairs, RadixSort, ScatterVariant};
use dstyle_tests::{assert_no_validation_errors, device, Rng};

/// Uploads 64-bit keys as lo/hi tensors (poisoned slack after `n` when `extra` > 0).
fn upload_keys(name: &str, keys: &[u64], extra: usize) -> (Tensor, Tensor, Tensor) {
    let d = device();
    let n = keys.len() + extra;
    let mk = |what: &str, v: Vec<u32>| {
        let t = Tensor::new(d, &format!("{name}.{what}"), &[n.max(1)], DType::U32).unwrap();
        let mut v = v;
        v.resize(n.max(1), 0xDEAD_BEEF);
        t.upload_u32(d, &v).unwrap();
        t
    };
    (
        mk("lo", keys.iter().map(|&k| k as u32).collect()),
        mk("hi", keys.iter().map(|&k| (k >> 32) as u32).collect()),
        mk("vals", (0..keys.len() as u32).collect()),
    )
}

fn check_sorted(case: &str, keys: &[u64], key_bits: u32) {
    check_sorted_with(case, keys, key_bits, None)
}

fn check_sorted_with(case: &str, keys: &[u64], key_bits: u32, variant: Option<ScatterVariant>) {
    let d = device();
    let n = keys.len();
    let (lo, hi, vals) = upload_keys(case, keys, 0);
    let (lo, hi, vals) = if n == 0 {
        (lo.view("lo0", 0, &[0]).unwrap(), hi.view("hi0", 0, &[0]).unwrap(), vals.view("v0", 0, &[0]).unwrap())
    } else {
        (lo, hi, vals)
    };
    let mut g = Graph::new(d, case);
    match variant {
        None => sort_pairs(&mut g, case, &lo, &hi, &vals, key_bits).unwrap(),
        Some(v) => {
            let count = Tensor::new(d, "count", &[1], DType::U32).unwrap();
            count.upload_u32(d, &[n as u32]).unwrap();
            let sort = RadixSort::new(d, case, n).unwrap().with_variant(v);
            sort.record(&mut g, case, &lo, &hi, &vals, &count, key_bits).unwrap();
        }
    }
    g.build().unwrap().run().unwrap();
    let mut want: Vec<(u64, u32)> = keys.iter().copied().zip(0u32..).collect();
    want.sort_unstable();
    let glo = lo.download_u32(d).unwrap();
    let ghi = hi.download_u32(d).unwrap();
    let gv = vals.download_u32(d).unwrap();
    for (i, &(k, v)) in want.iter().enumerate() {
        let got = ((ghi[i] as u64) << 32) | glo[i] as u64;
        assert!(got == k && gv[i] == v, "{case}: element {i} of {n}: got ({got:#x}, {}), want ({k:#x}, {v})", gv[i]);
    }
}

fn key_sets(n: usize, seed: u64) -> Vec<(&'static str, Vec<u64>)> {
    let mut rng = Rng::new(seed);
    let random: Vec<u64> = (0..n).map(|_| rng.next_u64()).collect();
    let mut sorted = random.clone();
    sorted.sort_unstable();
    let reverse: Vec<u64> = sorted.iter().rev().copied().collect();
    vec![
        ("random", random),
        ("all_equal", vec![0x0123_4567_89AB_CDEF; n]),
        ("sorted", sorted),
        ("reverse", reverse),
        ("max_value", vec![u64::MAX; n]),
    ]
}

#[test]
fn sort_equals_sort_unstable_small_and_odd_sizes() {
    for n in [0usize, 1, 7, (1 << 16) + 3] {
        for (what, keys) in key_sets(n, n as u64) {
            check_sorted(&format!("sort.{what}.{n}"), &keys, 64);
        }
    }
    assert_no_validation_errors();
}

/// Both scatter variants (the device picks one; the other is checked here too).
#[test]
fn both_scatter_variants_sort_alike() {
    for v in [ScatterVariant::Subgroup, ScatterVariant::Serial] {
        for n in [1usize, 7, (1 << 16) + 3, 1_000_001] {
            for (what, keys) in key_sets(n, 40 + n as u64) {
                check_sorted_with(&format!("sort.{v:?}.{what}.{n}"), &keys, 64, Some(v));
            }
        }
        let mut rng = Rng::new(4);
        let keys: Vec<u64> = (0..77_777).map(|_| rng.next_u64() >> 20).collect();
        check_sorted_with(&format!("sort.{v:?}.44bits"), &keys, 44, Some(v));
    }
    assert_no_validation_errors();
}

/// More than 65,535 × 256 keys: 8,200 sort blocks and a histogram scan of 131 k entries
/// over 513 workgroups. Heavy on lavapipe: `cargo test -p dstyle-tests --test sort -- --ignored`.
#[test]
#[ignore]
fn sort_past_65535_workgroups_of_256() {
    let n = 65_535 * 256 + 4099;
    let mut rng = Rng::new(17);
    let keys: Vec<u64> = (0..n).map(|_| rng.next_u64()).collect();
    check_sorted("sort.huge", &keys, 64);
    assert_no_validation_errors();
}

/// 3·10^6 keys: 1,465 blocks per pass, a three-level histogram scan.
#[test]
fn sort_equals_sort_unstable_3_million() {
    let n = 3_000_000;
    for (what, keys) in key_sets(n, 3) {
        check_sorted(&format!("sort.{what}.{n}"), &keys, 64);
    }
    assert_no_validation_errors();
}

/// Splatting keys: tile id in the high word, only `key_bits` bits sorted (an odd number
/// of digit passes, so one identity pass is added).
#[test]
fn sort_of_partial_key_bits_tile_depth_keys() {
    let mut rng = Rng::new(9);
    let keys: Vec<u64> = (0..100_003).map(|_| ((rng.next_u64() % 700) << 32) | rng.uniform(0.2, 100.0).to_bits() as u64).collect();
    // 32 depth bits + 10 tile bits = 42 bits → 11 passes (odd).
    check_sorted("sort.tile_depth", &keys, 42);
    assert_no_validation_errors();
}

/// A sort by the high word's low bits only (`record_bits` from bit 32, the renderer's
/// tile-only sort of keys emitted in depth order): stable, so among equal tiles the pairs
/// keep their input order, low words included, whatever those hold. 10 tile bits: 3
/// digits, one identity pass added; and a first bit that leaves no zero digit above an
/// odd digit count is refused.
#[test]
fn sort_by_high_bits_only_is_stable() {
    let d = device();
    let mut rng = Rng::new(21);
    let n = 30_001;
    let keys: Vec<u64> = (0..n).map(|_| ((rng.next_u64() % 700) << 32) | (rng.next_u64() & 0xFFFF_FFFF)).collect();
    for variant in [ScatterVariant::Serial, ScatterVariant::Subgroup] {
        let (lo, hi, vals) = upload_keys("sort.bits", &keys, 0);
        let count = Tensor::new(d, "sort.bits.n", &[1], DType::U32).unwrap();
        count.upload_u32(d, &[n as u32]).unwrap();
        let sort = RadixSort::new(d, "sort.bits", n).unwrap().with_variant(variant);
        let mut g = Graph::new(d, "sort.bits");
        sort.record_bits(&mut g, "sort.bits", &lo, &hi, &vals, &count, 32, 42).unwrap();
        assert!(sort.record_bits(&mut g, "sort.bad", &lo, &hi, &vals, &count, 4, 64).is_err());
        g.build().unwrap().run().unwrap();
        let mut want: Vec<(u64, u32)> = keys.iter().copied().zip(0u32..).collect();
        want.sort_by_key(|&(k, _)| k >> 32);
        let (glo, ghi, gv) = (lo.download_u32(d).unwrap(), hi.download_u32(d).unwrap(), vals.download_u32(d).unwrap());
        for (i, &(k, v)) in want.iter().enumerate() {
            let got = ((ghi[i] as u64) << 32) | glo[i] as u64;
            assert!(got == k && gv[i] == v, "{variant:?}: element {i}: got ({got:#x}, {}), want ({k:#x}, {v})", gv[i]);
        }
    }
    assert_no_validation_errors();
}

/// The count is read on the device: pairs past it stay untouched, and a count beyond the
/// capacity is clamped to it.
#[test]
fn sort_reads_the_count_from_the_device_and_leaves_the_rest() {
    let d = device();
    let mut rng = Rng::new(5);
    let keys: Vec<u64> = (0..5000).map(|_| rng.next_u64() >> 20).collect();
    let (lo, hi, vals) = upload_keys("sort.count", &keys, 0);
    let sort = RadixSort::new(d, "sort.count", 5000).unwrap();
    let count = Tensor::new(d, "sort.count.n", &[1], DType::U32).unwrap();
    count.upload_u32(d, &[3001]).unwrap();
    let mut g = Graph::new(d, "sort.count");
    sort.record(&mut g, "sort.count", &lo, &hi, &vals, &count, 44).unwrap();
    let exec = g.build().unwrap();
    // Replays with the count `n` and checks: the first min(n, 5000) keys sorted, the
    // rest untouched.
    let check = |n: u32, what: &str| {
        count.upload_u32(d, &[n]).unwrap();
        exec.run().unwrap();
        let glo = lo.download_u32(d).unwrap();
        let ghi = hi.download_u32(d).unwrap();
        let got: Vec<u64> = glo.iter().zip(&ghi).map(|(&l, &h)| ((h as u64) << 32) | l as u64).collect();
        let n = (n as usize).min(keys.len());
        let mut want = keys[..n].to_vec();
        want.sort_unstable();
        assert!(got[..n] == want[..], "{what}: the first {n} pairs are not sorted");
        assert!(got[n..] == keys[n..], "{what}: pairs past the count must stay");
    };
    check(3001, "count 3001");
    // A count over the capacity: clamped, the whole array is sorted (in place: the keys
    // are restored below).
    check(u32::MAX, "count over the capacity");
    // Then a smaller count again, on fresh keys: the blocks past it were full in the
    // last replay, and their histograms must read as empty now (stale counts there
    // would shift every offset after them).
    lo.upload_u32(d, &keys.iter().map(|&k| k as u32).collect::<Vec<_>>()).unwrap();
    hi.upload_u32(d, &keys.iter().map(|&k| (k >> 32) as u32).collect::<Vec<_>>()).unwrap();
    check(1000, "count 1000 after a larger one");
    assert_no_validation_errors();
}

fn check_scan(n: usize, inclusive: bool, seed: u64) {
    let d = device();
    let mut rng = Rng::new(seed);
    // Large values so the u32 sum wraps: the reference wraps too.
    let x: Vec<u32> = (0..n).map(|_| ((rng.next_u64() % 5000) as u32).wrapping_mul(if seed & 1 == 0 { 1 } else { 1_000_000 })).collect();
    let xt = Tensor::new(d, "scan.x", &[n.max(1)], DType::U32).unwrap();
    let mut xv = x.clone();
    xv.resize(n.max(1), 7);
    xt.upload_u32(d, &xv).unwrap();
    let xt = xt.view("scan.x", 0, &[n]).unwrap();
    // Output with a poisoned guard after it.
    let out = Tensor::new(d, "scan.out", &[n + 64], DType::U32).unwrap();
    out.upload_u32(d, &vec![0xA5A5_A5A5; n + 64]).unwrap();
    let o = out.view("scan.out", 0, &[n]).unwrap();
    let mut g = Graph::new(d, "scan");
    scan_u32(&mut g, "scan", &xt, &o, inclusive).unwrap();
    g.build().unwrap().run().unwrap();
    let got = out.download_u32(d).unwrap();
    let mut acc = 0u32;
    for i in 0..n {
        if inclusive {
            acc = acc.wrapping_add(x[i]);
        }
        assert_eq!(got[i], acc, "scan n={n} inclusive={inclusive}: element {i}");
        if !inclusive {
            acc = acc.wrapping_add(x[i]);
        }
    }
    assert!(got[n..].iter().all(|&v| v == 0xA5A5_A5A5), "guard after the output overwritten (n={n})");
}

#[test]
fn scan_inclusive_and_exclusive_odd_sizes() {
    for (i, n) in [0usize, 1, 7, 255, 256, 257, 65_539, 1_000_001].into_iter().enumerate() {
        check_scan(n, true, i as u64);
        check_scan(n, false, i as u64 + 1);
    }
    assert_no_validation_errors();
}

/// More than 65,535 workgroups of 256: the grid spills into y (groups_1d).
#[test]
fn scan_past_the_workgroup_count_limit() {
    check_scan(65_535 * 256 + 1000, true, 11);
    assert_no_validation_errors();
}
