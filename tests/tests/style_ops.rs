//! The small device-side ops of the stylisation iteration (`kernels::style`) against
//! their definitions: the view schedule, history rows, the brightness guard (docs/method.md §6),
//! cached-row gathers and the latent noise; and the host-side schedule orders.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::method::style::{brightness_guard, gather_rows, noise, record_row, schedule_views, GuardConfig, BRIGHTNESS_BINS};
use dstyle_tests::{assert_no_validation_errors, device, Guarded, Rng};
use dstyle_vk::scene::demo::demo_cameras;
use dstyle_vk::stylize::{make_schedule, ViewOrder};

/// torch.quantile's default (linear interpolation between order statistics).
fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    let pos = q * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

#[test]
fn schedule_and_history_follow_the_device_step() {
    let d = device();
    let (slots, rows) = (3usize, 4usize);
    let sched: Vec<u32> = (0..(slots * rows) as u32).map(|i| 100 + i).collect();
    let st = Tensor::new(d, "t.schedule", &[rows, slots], DType::U32).unwrap();
    st.upload_u32(d, &sched).unwrap();
    let step = Tensor::new(d, "t.step", &[1], DType::U32).unwrap();
    let views = Guarded::new("t.views", &[slots], DType::U32);
    let src = Tensor::new(d, "t.src", &[2], DType::F32).unwrap();
    let hist = Tensor::new_readback(d, "t.hist", &[rows, 5], DType::F32).unwrap();
    hist.upload_f32(d, &[-1.0; 20]).unwrap();
    let mut g = Graph::new(d, "t.sched");
    schedule_views(&mut g, "schedule", &st, &step, &views.t).unwrap();
    record_row(&mut g, "record", &src, &step, &hist, 2, 0).unwrap();
    let exec = g.build().unwrap();
    for t in [0u32, 2, 3, 7] {
        step.upload_u32(d, &[t]).unwrap();
        src.upload_f32(d, &[t as f32, 10.0 + t as f32]).unwrap();
        exec.run().unwrap();
        let row = (t as usize).min(rows - 1);
        views.check_guards();
        assert_eq!(views.t.download_u32(d).unwrap(), sched[row * slots..(row + 1) * slots], "step {t}");
    }
    // Rows 0, 2, 3 written at columns 2..4; step 7 is past the end and writes nothing.
    let h = hist.read_mapped_f32().unwrap();
    for (r, want) in [(0usize, Some(0.0)), (1, None), (2, Some(2.0)), (3, Some(3.0))] {
        let row = &h[r * 5..(r + 1) * 5];
        match want {
            Some(t) => assert_eq!(row, &[-1.0, -1.0, t, 10.0 + t, -1.0], "row {r}"),
            None => assert_eq!(row, &[-1.0; 5], "row {r}"),
        }
    }
    assert_no_validation_errors();
}

#[test]
fn brightness_guard_matches_the_percentile_rule() {
    let d = device();
    let (n, h, w) = (4usize, 24usize, 20usize);
    let hw = h * w;
    let mut rng = Rng::new(5);
    let cfg = GuardConfig::default();
    let img = Tensor::new(d, "t.img", &[n, 3, h, w], DType::F32).unwrap();
    let step = Tensor::new(d, "t.step", &[1], DType::U32).unwrap();
    let hist = Tensor::new(d, "t.hist", &[n, BRIGHTNESS_BINS], DType::U32).unwrap();
    let out = Tensor::new(d, "t.out", &[2], DType::F32).unwrap();
    let sh = Guarded::new("t.sh", &[7, 4, 3], DType::F32);
    // More elements than the scale's grid has invocations (1024 workgroups of 256): its
    // grid-stride loop takes two trips for the tail, an odd length besides.
    let big = Guarded::new("t.big", &[300_007], DType::F32);
    let mut g = Graph::new(d, "t.guard");
    brightness_guard(&mut g, "guard", &img, &step, &hist, &out, &[&sh.t, &big.t], &cfg).unwrap();
    let exec = g.build().unwrap();
    // Bright views (statistic above 0.9), dim views, black backgrounds, values beyond [0, 1].
    for (case, bright, it) in
        [("bright, iteration 1", 0.97, 1u32), ("dim", 0.6, 5), ("bright, iteration 300", 0.97, 300), ("bright, 299", 0.95, 299)]
    {
        let mut px = vec![0f32; n * 3 * hw];
        for v in 0..n {
            for p in 0..hw {
                if p % 5 == 0 {
                    continue; // black background pixels are not counted
                }
                let base = bright * (0.8 + 0.1 * v as f32);
                for c in 0..3 {
                    px[(v * 3 + c) * hw + p] = base * rng.uniform(0.8, 1.25);
                }
            }
        }
        img.upload_f32(d, &px).unwrap();
        step.upload_u32(d, &[it]).unwrap();
        let sh0 = rng.vec(sh.t.len(), -1.0, 1.0);
        sh.t.upload_f32(d, &sh0).unwrap();
        let big0 = rng.vec(big.t.len(), -1.0, 1.0);
        big.t.upload_f32(d, &big0).unwrap();
        exec.run().unwrap();
        // CPU reference from the definition.
        let mut per_view: Vec<f64> = (0..n)
            .map(|v| {
                let mut b: Vec<f64> = (0..hw)
                    .map(|p| (0..3).map(|c| (px[(v * 3 + c) * hw + p] as f64).clamp(0.0, 1.0)).sum::<f64>() / 3.0)
                    .filter(|&b| b > 0.0)
                    .collect();
                quantile(&mut b, 0.85)
            })
            .collect();
        let stat = quantile(&mut per_view, 0.85);
        let fire = (1..=299).contains(&it) && stat > 0.9;
        let got = out.download_f32(d).unwrap();
        // Histogram placement: within one bin (1/4096) of the exact percentile.
        assert!((got[0] as f64 - stat).abs() <= 1.5 / BRIGHTNESS_BINS as f64, "{case}: statistic {} vs {stat}", got[0]);
        assert_eq!(got[1], if fire { 0.8 } else { 1.0 }, "{case}: factor (statistic {stat})");
        let sh1 = sh.get();
        let f = if fire { 0.8f32 } else { 1.0 };
        assert!(sh0.iter().zip(&sh1).all(|(a, b)| (a * f - b).abs() <= 1e-7), "{case}: SH not scaled by {f}");
        let big1 = big.get();
        assert!(big0.iter().zip(&big1).all(|(a, b)| (a * f).to_bits() == b.to_bits()), "{case}: the large parameter not scaled by {f}");
    }
    assert_no_validation_errors();
}

#[test]
fn gather_rows_from_chunked_tables_and_noise_statistics() {
    let d = device();
    let (len, cams) = (37usize, 5usize);
    let table: Vec<f32> = (0..cams * len).map(|i| i as f32).collect();
    // Two chunks: cameras 0..3 and 3..5.
    let c0 = Tensor::new(d, "t.c0", &[3, len], DType::F32).unwrap();
    c0.upload_f32(d, &table[..3 * len]).unwrap();
    let c1 = Tensor::new(d, "t.c1", &[2, len], DType::F32).unwrap();
    c1.upload_f32(d, &table[3 * len..]).unwrap();
    let views = Tensor::new(d, "t.views", &[3], DType::U32).unwrap();
    views.upload_u32(d, &[4, 0, 3]).unwrap();
    let out = Guarded::new("t.out", &[3, len], DType::F32);
    let step = Tensor::new(d, "t.step", &[1], DType::U32).unwrap();
    let eps = Tensor::new(d, "t.eps", &[1 << 16], DType::F32).unwrap();
    let mut g = Graph::new(d, "t.gather");
    gather_rows(&mut g, "gather", &[(0, c0), (3, c1)], &views, &out.t).unwrap();
    noise(&mut g, "noise", &step, &eps, 42, 0.5).unwrap();
    let exec = g.build().unwrap();
    exec.run().unwrap();
    let got = out.get();
    for (s, cam) in [4usize, 0, 3].iter().enumerate() {
        assert_eq!(got[s * len..(s + 1) * len], table[cam * len..(cam + 1) * len], "slot {s}");
    }
    let e0 = eps.download_f32(d).unwrap();
    let mean = e0.iter().map(|&x| x as f64).sum::<f64>() / e0.len() as f64;
    let var = e0.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / e0.len() as f64;
    // σ = 0.5: mean within 5 standard errors of 0, variance within 3% of 0.25.
    assert!(mean.abs() < 5.0 * 0.5 / (e0.len() as f64).sqrt(), "noise mean {mean}");
    assert!((var - 0.25).abs() < 0.03 * 0.25, "noise variance {var}");
    // The same step gives the same noise; another step other noise.
    exec.run().unwrap();
    assert_eq!(eps.download_f32(d).unwrap(), e0);
    step.upload_u32(d, &[1]).unwrap();
    exec.run().unwrap();
    let e1 = eps.download_f32(d).unwrap();
    let same = e0.iter().zip(&e1).filter(|(a, b)| a == b).count();
    assert!(same < 10, "{same} equal draws between iterations");
    assert_no_validation_errors();
}

#[test]
fn schedules_cover_the_cameras() {
    let cams = demo_cameras(10, 32, 32);
    let seq = make_schedule(&cams, 4, 5, ViewOrder::Sequential, 0);
    assert_eq!(&seq[..8], &[0, 1, 2, 3, 4, 5, 6, 7]);
    assert_eq!(&seq[8..12], &[8, 9, 0, 1]);
    for order in [ViewOrder::Shuffle, ViewOrder::Neighbors] {
        let s = make_schedule(&cams, 4, 30, order, 3);
        assert_eq!(s.len(), 120);
        for row in s.chunks(4) {
            let mut r = row.to_vec();
            r.sort_unstable();
            r.dedup();
            assert_eq!(r.len(), 4, "{order:?}: repeated view in a row {row:?}");
            assert!(row.iter().all(|&v| v < 10));
        }
        let mut seen = [false; 10];
        s.iter().for_each(|&v| seen[v as usize] = true);
        assert!(seen.iter().all(|&b| b), "{order:?} never schedules some camera");
        assert_eq!(s, make_schedule(&cams, 4, 30, order, 3), "{order:?} is not reproducible");
    }
    // Neighbours: the ring's nearest cameras of anchor 0 are 1 and 9, then 2 and 8.
    let nb = make_schedule(&cams, 3, 1, ViewOrder::Neighbors, 0);
    let mut rest = nb[1..].to_vec();
    rest.sort_unstable();
    assert_eq!(nb[0], 0);
    assert_eq!(rest, vec![1, 9]);
}
