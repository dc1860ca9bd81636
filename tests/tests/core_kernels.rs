//! The first kernel families (fill, copy, elementwise, reductions, GEMM) against CPU
//! references written from the math, with guard regions, poisoned outputs and odd shapes.
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::core::gemm::{Gemm, GemmLoads, GemmPath};
use dstyle_kernels::core::reduce::{reduce_all, reduce_axis, ReduceOp};
use dstyle_kernels::core::{self, BinaryOp, Broadcast, Strided4};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device, input, round_f16, Guarded, Rng};

fn run(g: Graph) {
    g.build().unwrap().run().unwrap();
}

/// What an f32 value becomes when stored in a tensor of `dtype`.
fn stored(dtype: DType, v: &[f32]) -> Vec<f32> {
    if dtype == DType::F16 {
        round_f16(v)
    } else {
        v.to_vec()
    }
}

/// Elementwise results are one rounding away from the f64 reference: f32 needs only
/// ~1e-14; f16 storage rounds the output to 11 bits (relative 2^-11, NMSE ≲ 1e-7).
fn tol(dtype: DType) -> f64 {
    if dtype == DType::F16 {
        1e-6
    } else {
        1e-12
    }
}

#[test]
fn fill_odd_sizes_and_more_than_65535_workgroups() {
    let d = device();
    // 65,535 × 256 + 17 elements need a 2-D grid of workgroups.
    for &(n, dtype) in
        &[(1usize, DType::F32), (7, DType::F16), (1000, DType::F32), (65_535 * 256 + 17, DType::F32), (65_535 * 256 + 3, DType::F16)]
    {
        let out = Guarded::new("fill.out", &[n], dtype);
        let mut g = Graph::new(d, "fill");
        core::fill(&mut g, "fill", &out.t, -2.5).unwrap();
        run(g);
        let got = out.get();
        assert!(got.iter().all(|&v| v == -2.5), "fill n={n} {dtype:?}");
    }
    assert_no_validation_errors();
}

/// Every index decode of the copy (three divisions, by multiply and shifts in the kernel):
/// 4-D permutations with offsets, extents of 1 and of several hundred, against the
/// definition.
#[test]
fn strided_copy_permutes_four_dims() {
    let d = device();
    let mut rng = Rng::new(3);
    for shape in [[3usize, 5, 7, 11], [2, 1, 300, 3], [1, 4, 1, 129], [5, 2, 3, 1]] {
        let n: usize = shape.iter().product();
        let (so, dof) = (7usize, 5usize);
        let x = rng.vec(n + so, -1.0, 1.0);
        // Destination axes in the order (2, 0, 3, 1): a permutation mixing every axis.
        let order = [2usize, 0, 3, 1];
        let ds = order.map(|a| shape[a]);
        let dc = Strided4::contiguous(ds);
        let mut dst_stride = [0; 4];
        for (k, &a) in order.iter().enumerate() {
            dst_stride[a] = dc[k];
        }
        let s = Strided4 { shape, src_stride: Strided4::contiguous(shape), dst_stride, src_offset: so, dst_offset: dof };
        let src = input("copy.src", &[n + so], DType::F32, &x);
        let dst = Guarded::new("copy.dst", &[n + dof], DType::F32);
        let mut g = Graph::new(d, "copy4");
        core::copy_strided(&mut g, "copy.p", &src, &dst.t, &s).unwrap();
        run(g);
        let got = dst.get();
        let sc = Strided4::contiguous(shape);
        for i0 in 0..shape[0] {
            for i1 in 0..shape[1] {
                for i2 in 0..shape[2] {
                    for i3 in 0..shape[3] {
                        let si = so + i0 * sc[0] + i1 * sc[1] + i2 * sc[2] + i3 * sc[3];
                        let di = dof + i0 * dst_stride[0] + i1 * dst_stride[1] + i2 * dst_stride[2] + i3 * dst_stride[3];
                        assert_eq!(got[di], x[si], "{shape:?} at ({i0},{i1},{i2},{i3})");
                    }
                }
            }
        }
    }
    assert_no_validation_errors();
}

#[test]
fn strided_copy_transposes() {
    let d = device();
    let mut rng = Rng::new(1);
    for &(r, c) in &[(1usize, 1usize), (7, 13), (64, 97)] {
        let x = rng.vec(r * c, -1.0, 1.0);
        let src = input("copy.src", &[r, c], DType::F32, &x);
        let dst = Guarded::new("copy.dst", &[c, r], DType::F32);
        let mut g = Graph::new(d, "copy");
        let s = Strided4 { shape: [1, 1, r, c], src_stride: [0, 0, c, 1], dst_stride: [0, 0, 1, r], src_offset: 0, dst_offset: 0 };
        core::copy_strided(&mut g, "copy.t", &src, &dst.t, &s).unwrap();
        run(g);
        let got = dst.get();
        for i in 0..r {
            for j in 0..c {
                assert_eq!(got[j * r + i], x[i * c + j], "transpose {r}x{c} at ({i},{j})");
            }
        }
    }
    let src = Tensor::new(d, "copy.small", &[4], DType::F32).unwrap();
    let dst = Tensor::new(d, "copy.dst2", &[4], DType::F32).unwrap();
    let mut g = Graph::new(d, "copy.bad");
    let s = Strided4 {
        shape: [1, 1, 2, 3],
        src_stride: Strided4::contiguous([1, 1, 2, 3]),
        dst_stride: [0, 0, 0, 0],
        src_offset: 0,
        dst_offset: 0,
    };
    let e = core::copy_strided(&mut g, "copy.bad", &src, &dst, &s).unwrap_err().to_string();
    assert!(e.contains("copy.small") && e.contains("exceeds"), "{e}");
    assert_no_validation_errors();
}

#[test]
fn elementwise_ops_match_the_math() {
    let d = device();
    let mut rng = Rng::new(2);
    for dtype in [DType::F32, DType::F16] {
        // Even sizes take the `pairs` variants in f32 where the portable kernels read by
        // address (CPU devices); odd ones the bound kernels.
        for &n in &[1usize, 97, 98, 1_000_003, 1_000_002] {
            let a = stored(dtype, &rng.vec(n, -2.0, 2.0));
            let b = stored(dtype, &rng.vec(n, -2.0, 2.0));
            let ta = input("ew.a", &[n], dtype, &a);
            let tb = input("ew.b", &[n], dtype, &b);
            let add = Guarded::new("ew.add", &[n], dtype);
            let mul = Guarded::new("ew.mul", &[n], dtype);
            let sc = Guarded::new("ew.scale", &[n], dtype);
            let y = input("ew.y", &[n], dtype, &b);
            let mut g = Graph::new(d, "elementwise");
            core::add(&mut g, "ew.add", &ta, &tb, &add.t).unwrap();
            core::mul(&mut g, "ew.mul", &ta, &tb, &mul.t).unwrap();
            core::scale(&mut g, "ew.scale", &ta, &sc.t, -0.5, 0.25).unwrap();
            core::axpy(&mut g, "ew.axpy", 3.0, &ta, &y).unwrap();
            run(g);
            let case = |op: &str| format!("{op} n={n} {dtype:?}");
            let want = |f: &dyn Fn(f64, f64) -> f64| -> Vec<f64> { a.iter().zip(&b).map(|(&x, &z)| f(x as f64, z as f64)).collect() };
            assert_nmse(&case("add"), &add.get(), &want(&|x, z| x + z), tol(dtype));
            assert_nmse(&case("mul"), &mul.get(), &want(&|x, z| x * z), tol(dtype));
            assert_nmse(&case("scale"), &sc.get(), &want(&|x, _| -0.5 * x + 0.25), tol(dtype));
            assert_nmse(&case("axpy"), &y.download_f32(d).unwrap(), &want(&|x, z| 3.0 * x + z), tol(dtype));
        }
    }
    assert_no_validation_errors();
}

/// Per-channel bias on an NCHW tensor: b[(i / (H·W)) % C].
#[test]
fn broadcast_bias_per_channel() {
    let d = device();
    let mut rng = Rng::new(3);
    let (n, c, hw) = (2usize, 5usize, 13usize);
    let x = rng.vec(n * c * hw, -1.0, 1.0);
    let bias = rng.vec(c, -1.0, 1.0);
    let tx = input("bc.x", &[n, c, hw], DType::F32, &x);
    let tb = input("bc.bias", &[c], DType::F32, &bias);
    let out = Guarded::new("bc.out", &[n, c, hw], DType::F32);
    let mut g = Graph::new(d, "broadcast");
    core::binary(&mut g, "bc", BinaryOp::AddScaled, &tx, &tb, &out.t, 1.0, 1.0, Some(Broadcast { len: c, div: hw })).unwrap();
    run(g);
    let want: Vec<f64> = (0..x.len()).map(|i| x[i] as f64 + bias[(i / hw) % c] as f64).collect();
    assert_nmse("bias", &out.get(), &want, 1e-12);
    // The broadcasts the pair kernel takes on CPU devices (even planes of an even channel
    // count; a linear layer's bias over an even width, rows ending mid-workgroup) and the
    // ones it leaves to the elementwise kernel (odd lengths), add and mul.
    for (rows, len, div, op) in [
        (3usize, 4usize, 12usize, BinaryOp::AddScaled),
        (2, 4, 2, BinaryOp::Mul),
        (2, 3, 2, BinaryOp::Mul),
        (37, 6, 1, BinaryOp::AddScaled),
        (41, 10, 1, BinaryOp::Mul),
        (4, 5, 1, BinaryOp::AddScaled),
    ] {
        let n = rows * len * div;
        let x = rng.vec(n, -1.0, 1.0);
        let bias = rng.vec(len, -1.0, 1.0);
        let tx = input("bc2.x", &[n], DType::F32, &x);
        let tb = input("bc2.b", &[len], DType::F32, &bias);
        let out = Guarded::new("bc2.out", &[n], DType::F32);
        let mut g = Graph::new(d, "broadcast2");
        core::binary(&mut g, "bc2", op, &tx, &tb, &out.t, 0.5, 2.0, Some(Broadcast { len, div })).unwrap();
        run(g);
        let want: Vec<f64> = (0..n)
            .map(|i| {
                let (a, b) = (x[i] as f64, bias[(i / div) % len] as f64);
                match op {
                    BinaryOp::AddScaled => 0.5 * a + 2.0 * b,
                    BinaryOp::Mul => 0.5 * a * b,
                }
            })
            .collect();
        assert_nmse(&format!("broadcast rows {rows} len {len} div {div} {op:?}"), &out.get(), &want, 1e-12);
    }
    let mut g = Graph::new(d, "broadcast.bad");
    let e = core::binary(&mut g, "bc.bad", BinaryOp::AddScaled, &tx, &tb, &out.t, 1.0, 1.0, Some(Broadcast { len: 4, div: hw }))
        .unwrap_err()
        .to_string();
    assert!(e.contains("bc.bias"), "{e}");
    assert_no_validation_errors();
}

#[test]
fn reductions_all_and_along_an_axis() {
    let d = device();
    let mut rng = Rng::new(4);
    for dtype in [DType::F32, DType::F16] {
        // 1_000_003 takes the two-pass path (chunks, then partials).
        for &n in &[1usize, 7, 4099, 1_000_003] {
            let x = stored(dtype, &rng.vec(n, -1.0, 1.0));
            let tx = input("red.x", &[n], dtype, &x);
            let s = Guarded::new("red.sum", &[1], DType::F32);
            let m = Guarded::new("red.max", &[1], DType::F32);
            let mut g = Graph::new(d, "reduce");
            reduce_all(&mut g, "red.sum", ReduceOp::Sum, &tx, &s.t).unwrap();
            reduce_all(&mut g, "red.max", ReduceOp::Max, &tx, &m.t).unwrap();
            run(g);
            let want: f64 = x.iter().map(|&v| v as f64).sum();
            let abs: f64 = x.iter().map(|&v| v.abs() as f64).sum();
            let got = s.get()[0] as f64;
            // f32 summation error grows like n·eps in the worst case relative to Σ|x|.
            assert!((got - want).abs() <= 1e-6 * abs.max(1.0), "sum n={n} {dtype:?}: {got} vs {want}");
            let wmax = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(m.get()[0], wmax, "max n={n} {dtype:?}");
        }
    }
    // Along the middle axis of [3, 1001, 5] and a long axis with a short outer.
    for &(o, a, i) in &[(3usize, 1001usize, 5usize), (2, 70_001, 1), (1, 1, 9)] {
        let x = rng.vec(o * a * i, -1.0, 1.0);
        let tx = input("axis.x", &[o, a, i], DType::F32, &x);
        let out = Guarded::new("axis.out", &[o, i], DType::F32);
        let mx = Guarded::new("axis.max", &[o, i], DType::F32);
        let mut g = Graph::new(d, "reduce.axis");
        reduce_axis(&mut g, "axis.sum", ReduceOp::Sum, &tx, [o, a, i], &out.t).unwrap();
        reduce_axis(&mut g, "axis.max", ReduceOp::Max, &tx, [o, a, i], &mx.t).unwrap();
        run(g);
        let mut want = vec![0f64; o * i];
        let mut wmax = vec![f32::NEG_INFINITY; o * i];
        for oo in 0..o {
            for aa in 0..a {
                for ii in 0..i {
                    let v = x[(oo * a + aa) * i + ii];
                    want[oo * i + ii] += v as f64;
                    wmax[oo * i + ii] = wmax[oo * i + ii].max(v);
                }
            }
        }
        // Sums of ~a values of magnitude ≤1: f32 relative error well under 1e-6.
        assert_nmse(&format!("axis sum {o}x{a}x{i}"), &out.get(), &want, 1e-10);
        assert_eq!(mx.get(), wmax, "axis max {o}x{a}x{i}");
    }
    assert_no_validation_errors();
}

#[test]
fn max_propagates_nan() {
    let d = device();
    let mut x = vec![1.0f32; 5000];
    x[4321] = f32::NAN;
    let tx = input("nan.x", &[5000], DType::F32, &x);
    let out = Tensor::new(d, "nan.max", &[1], DType::F32).unwrap();
    let mut g = Graph::new(d, "nan");
    reduce_all(&mut g, "nan.max", ReduceOp::Max, &tx, &out).unwrap();
    run(g);
    assert!(out.download_f32(d).unwrap()[0].is_nan());
    assert_no_validation_errors();
}

fn gemm_ref(p: &Gemm, a: &[f32], b: &[f32], c0: &[f32]) -> Vec<f64> {
    let mut c: Vec<f64> = c0.iter().map(|&v| v as f64).collect();
    for bt in 0..p.batch {
        for i in 0..p.m {
            for j in 0..p.n {
                let mut s = 0f64;
                for k in 0..p.k {
                    let av = if p.trans_a { a[bt * p.stride_a + k * p.lda + i] } else { a[bt * p.stride_a + i * p.lda + k] };
                    let bv = if p.trans_b { b[bt * p.stride_b + j * p.ldb + k] } else { b[bt * p.stride_b + k * p.ldb + j] };
                    s += av as f64 * bv as f64;
                }
                let ci = bt * p.stride_c + i * p.ldc + j;
                c[ci] = p.alpha as f64 * s + if p.beta != 0.0 { p.beta as f64 * c[ci] } else { 0.0 };
            }
        }
    }
    c
}

fn check_gemm(p: Gemm, dtype: DType, seed: u64) {
    check_gemm_with(p, dtype, seed, None)
}

fn check_gemm_with(p: Gemm, dtype: DType, seed: u64, loads: Option<GemmLoads>) {
    let d = device();
    let mut rng = Rng::new(seed);
    let a_len = (p.batch - 1) * p.stride_a + if p.trans_a { p.k * p.lda } else { p.m * p.lda };
    let b_len = (p.batch - 1) * p.stride_b + if p.trans_b { p.n * p.ldb } else { p.k * p.ldb };
    let c_len = (p.batch - 1) * p.stride_c + p.m * p.ldc;
    let a = stored(dtype, &rng.vec(a_len, -1.0, 1.0));
    let b = stored(dtype, &rng.vec(b_len, -1.0, 1.0));
    let c0 = stored(dtype, &rng.vec(c_len, -1.0, 1.0));
    let ta = input("gemm.a", &[a_len], dtype, &a);
    let tb = input("gemm.b", &[b_len], dtype, &b);
    let c = Guarded::new("gemm.c", &[c_len], dtype);
    c.t.upload_f32(d, &c0).unwrap();
    let mut g = Graph::new(d, "gemm");
    match loads {
        Some(loads) => p.record_with(&mut g, "gemm", &ta, &tb, &c.t, GemmPath { loads, ..GemmPath::for_device(d) }).unwrap(),
        None => p.record(&mut g, "gemm", &ta, &tb, &c.t).unwrap(),
    }
    run(g);
    let want = gemm_ref(&p, &a, &b, &c0);
    // f32: summation-order rounding over K terms, NMSE ~ K·eps² ≪ 1e-10. f16 storage:
    // exact f16 inputs, f32 accumulation, then one f16 rounding of C (NMSE ≲ 1e-7).
    let tol = if dtype == DType::F16 { 1e-6 } else { 1e-10 };
    assert_nmse(&format!("gemm {p:?} {dtype:?} {loads:?}"), &c.get(), &want, tol);
}

/// The portable GEMM each way it reads A and B: storage-buffer bindings (every device)
/// and, where the device has buffer device addresses, the `bda` variants (the default on
/// CPU devices) with and without B as pairs, and the one-subgroup-per-rows tiling;
/// whichever the default is. `Address` takes the pairs where ldb is even and, with B
/// stored K × N, N too (130 columns: the last workgroup's first lane holds 2 of its 8;
/// 67 k's: the last one by elements), and A as pairs where it is stored M × K with an even
/// lda (66 k's) and batch stride; an odd ldb or batch stride the element loads.
#[test]
fn gemm_storage_buffer_and_address_loads() {
    let mut modes = vec![GemmLoads::Bound];
    if device().features().buffer_device_address {
        modes.extend([GemmLoads::Address, GemmLoads::AddressElems, GemmLoads::AddressRows(8), GemmLoads::AddressRows(3)]);
    }
    let mut seed = 200;
    for loads in modes {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            for (n, k) in [(131, 67), (130, 67), (131, 66)] {
                seed += 1;
                check_gemm_with(Gemm::new(97, n, k).transposed(ta, tb), DType::F32, seed, Some(loads));
            }
        }
        let p = padded_batched();
        check_gemm_with(p, DType::F32, seed + 10, Some(loads));
        // Even ldb and batch strides: pairs across a batch with gaps, alpha and beta; B
        // stored K x N with an even N, and N x K with an odd K (the last k by elements)
        // and an odd N.
        let p = Gemm { n: 46, stride_b: 29 * 50 + 4, ..padded_batched() };
        check_gemm_with(p, DType::F32, seed + 13, Some(loads));
        let p = Gemm { trans_b: true, stride_b: 45 * 50 + 2, ..padded_batched() };
        check_gemm_with(p, DType::F32, seed + 14, Some(loads));
        // A stored M x K with an even lda and batch stride: A as (k, k + 1) pairs too,
        // across a batch with gaps (29 k's: the last by elements), B either way.
        for trans_b in [false, true] {
            let stride_b = if trans_b { 45 * 50 + 2 } else { 29 * 50 + 4 };
            let p = Gemm { n: 46, lda: 32, stride_a: 33 * 32 + 2, trans_b, stride_b, ..padded_batched() };
            check_gemm_with(p, DType::F32, seed + 15 + u64::from(trans_b), Some(loads));
        }
        check_gemm_with(Gemm::new(1, 1, 1), DType::F32, seed + 11, Some(loads));
        check_gemm_with(Gemm::new(50, 70, 33).transposed(true, true).batched(2), DType::F16, seed + 12, Some(loads));
    }
    assert_no_validation_errors();
}

#[test]
fn gemm_odd_shapes_and_transposes() {
    let mut seed = 10;
    for &(m, n, k) in &[(1usize, 1usize, 1usize), (7, 13, 5), (64, 32, 17), (97, 131, 67)] {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            seed += 1;
            check_gemm(Gemm::new(m, n, k).transposed(ta, tb), DType::F32, seed);
        }
    }
    assert_no_validation_errors();
}

/// A batch of 3 with padded leading dimensions, gaps between the matrices, alpha and beta.
fn padded_batched() -> Gemm {
    let mut p = Gemm::new(33, 45, 29).batched(3);
    p.lda = 31;
    p.ldb = 50;
    p.ldc = 47;
    p.stride_a = 33 * 31 + 5;
    p.stride_b = 29 * 50 + 3;
    p.stride_c = 33 * 47 + 11;
    p.alpha = 0.5;
    p.beta = -1.5;
    p
}

#[test]
fn gemm_batched_strided_alpha_beta_and_f16() {
    let p = padded_batched();
    check_gemm(p, DType::F32, 100);
    // A shared across the batch (stride 0).
    let mut q = Gemm::new(20, 9, 40).batched(4);
    q.stride_a = 0;
    check_gemm(q, DType::F32, 101);
    check_gemm(Gemm::new(97, 131, 67), DType::F16, 102);
    check_gemm(Gemm::new(50, 70, 33).transposed(true, true).batched(2), DType::F16, 103);
    assert_no_validation_errors();
}

#[test]
fn gemm_shape_errors_name_the_tensor() {
    let d = device();
    let a = Tensor::new(d, "bad.a", &[10], DType::F32).unwrap();
    let b = Tensor::new(d, "bad.b", &[100], DType::F32).unwrap();
    let c = Tensor::new(d, "bad.c", &[100], DType::F32).unwrap();
    let mut g = Graph::new(d, "gemm.bad");
    let e = Gemm::new(10, 10, 10).record(&mut g, "gemm.bad", &a, &b, &c).unwrap_err().to_string();
    assert!(e.contains("bad.a") && e.contains("needs 100 elements"), "{e}");
    let h = Tensor::new(d, "bad.h", &[100], DType::F16).unwrap();
    let e = Gemm::new(10, 10, 10).record(&mut g, "gemm.mixed", &h, &b, &c).unwrap_err().to_string();
    assert!(e.contains("dtype"), "{e}");
}
