//! The small SD kernels on their own: token + position embedding (including a table
//! larger than one binding range, bound as two row ranges) and clamp with its gradient.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::embed::{clamp, clamp_backward, embedding};
use dstyle_tests::{assert_no_validation_errors, device, input, Guarded, Rng};

#[test]
fn embedding_reads_both_row_ranges_of_a_large_table() {
    let d = device();
    // SD1.5's f32 table: 49408 × 768 floats = 151 MB > 128 MiB of one binding on lavapipe.
    let (vocab, c, t) = (49408usize, 768usize, 7usize);
    let table: Vec<f32> = (0..vocab * c).map(|i| ((i % 1009) as f32) * 1e-3 + (i / c) as f32).collect();
    let pos_v: Vec<f32> = (0..t * c).map(|i| -(i as f32) * 1e-4).collect();
    let ids_v = [0u32, 1, 43_000, 49_406, 49_407, 21_845, 49_407];
    let tt = input("emb.table", &[vocab, c], DType::F32, &table);
    let pos = input("emb.pos", &[t, c], DType::F32, &pos_v);
    let ids = Tensor::new(d, "emb.ids", &[t], DType::U32).unwrap();
    ids.upload_u32(d, &ids_v).unwrap();
    let out = Guarded::new("emb.out", &[t, c], DType::F32);
    let mut g = Graph::new(d, "embedding");
    embedding(&mut g, "emb", &ids, &tt, &pos, &out.t).unwrap();
    g.build().unwrap().run().unwrap();
    let got = out.get();
    for (ti, &id) in ids_v.iter().enumerate() {
        for ch in 0..c {
            let want = table[id as usize * c + ch] + pos_v[ti * c + ch];
            assert_eq!(got[ti * c + ch], want, "token {ti} (id {id}) channel {ch}");
        }
    }
    assert_no_validation_errors();
}

#[test]
fn clamp_and_its_gradient() {
    let d = device();
    let mut rng = Rng::new(9);
    let n = 1031;
    let x: Vec<f32> = rng.vec(n, -6.0, 6.0);
    let dy: Vec<f32> = rng.vec(n, -1.0, 1.0);
    let tx = input("clamp.x", &[n], DType::F32, &x);
    let tdy = input("clamp.dy", &[n], DType::F32, &dy);
    let y = Guarded::new("clamp.y", &[n], DType::F32);
    let dx = Guarded::new("clamp.dx", &[n], DType::F32);
    let mut g = Graph::new(d, "clamp");
    clamp(&mut g, "clamp", &tx, &y.t, -4.0, 4.0).unwrap();
    clamp_backward(&mut g, "clamp.backward", &tx, &tdy, &dx.t, -4.0, 4.0).unwrap();
    g.build().unwrap().run().unwrap();
    let (gy, gdx) = (y.get(), dx.get());
    for i in 0..n {
        assert_eq!(gy[i], x[i].clamp(-4.0, 4.0));
        // The derivative of clamp: 1 inside [lo, hi], 0 outside (a finite difference of
        // the clamp at points away from the bounds gives exactly that).
        let inside = (-4.0..=4.0).contains(&x[i]);
        assert_eq!(gdx[i], if inside { dy[i] } else { 0.0 }, "element {i}");
    }
    assert!(x.iter().any(|v| v.abs() > 4.0) && x.iter().any(|v| v.abs() < 4.0));
    assert_no_validation_errors();
}
