//! Geometry-guided correspondences (grids, visibility, M_G) against a CPU reference
//! written from docs/method.md §5, on analytically rendered depth (a unit sphere).
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::method::gga::Correspondences;
use dstyle_kernels::render::splat::{CameraRow, CAMERA_STRIDE};
use dstyle_tests::{assert_nmse, assert_no_validation_errors, device};

type V3 = [f64; 3];

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
fn norm(a: V3) -> V3 {
    let l = dot(a, a).sqrt();
    [a[0] / l, a[1] / l, a[2] / l]
}

/// OpenCV-style camera (x right, y down, z forward) at `c` looking at `target`.
#[derive(Clone, Copy)]
struct Cam {
    r: [V3; 3],
    t: V3,
    fx: f64,
    fy: f64,
    w: usize,
    h: usize,
}

impl Cam {
    fn look_at(c: V3, target: V3, w: usize, h: usize, f: f64) -> Cam {
        let fwd = norm(sub(target, c));
        let right = norm(cross(fwd, [0.0, 0.0, 1.0]));
        let down = cross(fwd, right);
        let r = [right, down, fwd];
        let t = [-dot(r[0], c), -dot(r[1], c), -dot(r[2], c)];
        Cam { r, t, fx: f, fy: f * 1.1, w, h }
    }
    fn row(&self) -> CameraRow {
        let f = |v: V3| [v[0] as f32, v[1] as f32, v[2] as f32];
        CameraRow::from_pose(
            [f(self.r[0]), f(self.r[1]), f(self.r[2])],
            f(self.t),
            self.fx as f32,
            self.fy as f32,
            self.w as u32,
            self.h as u32,
        )
    }
    fn cx(&self) -> f64 {
        (self.w as f64 - 1.0) / 2.0
    }
    fn cy(&self) -> f64 {
        (self.h as f64 - 1.0) / 2.0
    }
    fn to_cam(self, x: V3) -> V3 {
        [dot(self.r[0], x) + self.t[0], dot(self.r[1], x) + self.t[1], dot(self.r[2], x) + self.t[2]]
    }
    fn to_world(self, xc: V3) -> V3 {
        let d = sub(xc, self.t);
        [0, 1, 2].map(|k| self.r[0][k] * d[0] + self.r[1][k] * d[1] + self.r[2][k] * d[2])
    }
    /// z-depth of the unit sphere at the origin, 0 where the ray misses.
    fn render_depth(&self) -> Vec<f32> {
        let c = self.to_world([0.0; 3]);
        let mut out = vec![0f32; self.w * self.h];
        for py in 0..self.h {
            for px in 0..self.w {
                let dc = [(px as f64 - self.cx()) / self.fx, (py as f64 - self.cy()) / self.fy, 1.0];
                let dw = sub(self.to_world(dc), c);
                // |c + s dw|² = 1
                let (a, b, cc) = (dot(dw, dw), 2.0 * dot(c, dw), dot(c, c) - 1.0);
                let disc = b * b - 4.0 * a * cc;
                if disc >= 0.0 {
                    let s = (-b - disc.sqrt()) / (2.0 * a);
                    if s > 0.0 {
                        out[py * self.w + px] = s as f32; // camera-space z of the hit (dc.z = 1)
                    }
                }
            }
        }
        out
    }
}

struct Reference {
    grid: Vec<f64>,
    vis: Vec<f32>,
    near_edge: Vec<bool>,
    mask: Vec<f32>,
}

/// docs/method.md §5 from the math, in f64.
fn reference(cams: &[Cam], depth: &[Vec<f32>], res: usize, occlusion: bool) -> Reference {
    let n = cams.len();
    let (w, h) = (cams[0].w, cams[0].h);
    let rr = res * res;
    let mut grid = vec![0f64; n * n * rr * 2];
    let mut vis = vec![0f32; n * n * rr];
    let mut near_edge = vec![false; n * n * rr];
    let nearest = |v: usize, p: [f64; 2]| -> f64 {
        let x = ((p[0] + 0.5).floor() as i64).clamp(0, w as i64 - 1) as usize;
        let y = ((p[1] + 0.5).floor() as i64).clamp(0, h as i64 - 1) as usize;
        depth[v][y * w + x] as f64
    };
    for b in 0..n {
        for j in 0..n {
            for y in 0..res {
                for x in 0..res {
                    let i = ((b * n + j) * res + y) * res + x;
                    let p = if res == 1 {
                        [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0]
                    } else {
                        [x as f64 * (w as f64 - 1.0) / (res as f64 - 1.0), y as f64 * (h as f64 - 1.0) / (res as f64 - 1.0)]
                    };
                    if b == j {
                        grid[2 * i] = 2.0 * p[0] / (w as f64 - 1.0) - 1.0;
                        grid[2 * i + 1] = 2.0 * p[1] / (h as f64 - 1.0) - 1.0;
                        vis[i] = 1.0;
                        continue;
                    }
                    let (cb, cj) = (&cams[b], &cams[j]);
                    let d = nearest(b, p);
                    if d <= 0.0 {
                        continue;
                    }
                    let xw = cb.to_world([d * (p[0] - cb.cx()) / cb.fx, d * (p[1] - cb.cy()) / cb.fy, d]);
                    let xj = cj.to_cam(xw);
                    if xj[2] <= 1e-4 {
                        continue;
                    }
                    let u = cj.fx * xj[0] / xj[2] + cj.cx();
                    let v = cj.fy * xj[1] / xj[2] + cj.cy();
                    let g = [2.0 * u / (cj.w as f64 - 1.0) - 1.0, 2.0 * v / (cj.h as f64 - 1.0) - 1.0];
                    near_edge[i] = g.iter().any(|c| (c.abs() - 1.0).abs() < 1e-4);
                    if g.iter().any(|c| c.abs() > 1.0) {
                        continue;
                    }
                    if occlusion {
                        let dj = nearest(j, [u, v]);
                        // Depth test: rounding of (u, v) to a pixel can flip at pixel borders.
                        let slack = (xj[2] - dj).abs() - 0.01 * xj[2];
                        near_edge[i] |= slack.abs() < 1e-4;
                        if dj <= 0.0 || slack > 0.0 {
                            continue;
                        }
                    }
                    grid[2 * i] = g[0];
                    grid[2 * i + 1] = g[1];
                    vis[i] = 1.0;
                }
            }
        }
    }
    let mut mask = vec![1f32; n * rr];
    for b in 0..n {
        for t in 0..rr {
            if (0..b).any(|j| vis[(b * n + j) * rr + t] != 0.0) {
                mask[b * rr + t] = 0.0;
            }
        }
    }
    Reference { grid, vis, near_edge, mask }
}

struct GpuOut {
    grid: Vec<f32>,
    vis: Vec<f32>,
    mask: Vec<f32>,
}

fn run_gpu(cams: &[Cam], depth: &[Vec<f32>], res: usize, occlusion: bool) -> GpuOut {
    let d = device();
    let n = cams.len();
    // The table holds more cameras than views, in another order: views index into it.
    let mut table: Vec<f32> = vec![];
    let order: Vec<usize> = (0..n).rev().collect();
    table.extend_from_slice(&[9.0; CAMERA_STRIDE]); // an unused row first
    for &c in &order {
        table.extend_from_slice(&cams[c].row().to_floats());
    }
    let view_idx: Vec<u32> = (0..n).map(|v| 1 + order.iter().position(|&c| c == v).unwrap() as u32).collect();
    let cam_t = Tensor::new(d, "gga.cameras", &[n + 1, CAMERA_STRIDE], DType::F32).unwrap();
    cam_t.upload_f32(d, &table).unwrap();
    let views = Tensor::new(d, "gga.views", &[n], DType::U32).unwrap();
    views.upload_u32(d, &view_idx).unwrap();
    let (w, h) = (cams[0].w, cams[0].h);
    let dt = Tensor::new(d, "gga.depth", &[n, h, w], DType::F32).unwrap();
    dt.upload_f32(d, &depth.concat()).unwrap();
    let mut g = Graph::new(d, "gga");
    let c = Correspondences::persistent(&g, "gga.64", n, res).unwrap();
    // Poison the outputs: every element must be written.
    for t in [&c.grid, &c.visible, &c.mask] {
        t.upload_f32(d, &vec![f32::NAN; t.len()]).unwrap();
    }
    c.record(&mut g, "gga.64", &cam_t, &views, &dt, occlusion).unwrap();
    g.build().unwrap().run().unwrap();
    GpuOut { grid: c.grid.download_f32(d).unwrap(), vis: c.visible.download_f32(d).unwrap(), mask: c.mask.download_f32(d).unwrap() }
}

fn compare(case: &str, cams: &[Cam], res: usize, occlusion: bool) -> (GpuOut, Reference) {
    let depth: Vec<Vec<f32>> = cams.iter().map(|c| c.render_depth()).collect();
    let gpu = run_gpu(cams, &depth, res, occlusion);
    let r = reference(cams, &depth, res, occlusion);
    assert!(gpu.grid.iter().chain(&gpu.vis).chain(&gpu.mask).all(|v| v.is_finite()), "{case}: unwritten or NaN outputs");
    let mut mismatches = 0;
    let (mut got, mut want) = (vec![], vec![]);
    for i in 0..r.vis.len() {
        if gpu.vis[i] != r.vis[i] {
            assert!(r.near_edge[i], "{case}: visibility differs at {i} away from any threshold");
            mismatches += 1;
        } else if r.vis[i] != 0.0 {
            got.extend_from_slice(&gpu.grid[2 * i..2 * i + 2]);
            want.extend_from_slice(&r.grid[2 * i..2 * i + 2]);
        }
    }
    assert!(mismatches * 100 <= r.vis.len(), "{case}: {mismatches} threshold flips");
    // f32 pose algebra on O(1) coordinates: relative error ~1e-6, NMSE ≪ 1e-9.
    if !want.is_empty() {
        assert_nmse(case, &got, &want, 1e-9);
    }
    if mismatches == 0 {
        assert_eq!(gpu.mask, r.mask, "{case}: M_G");
    }
    (gpu, r)
}

fn ring(n: usize, radius: f64, w: usize, h: usize) -> Vec<Cam> {
    (0..n)
        .map(|i| {
            let a = i as f64 * std::f64::consts::TAU / n as f64 * 0.35;
            Cam::look_at([radius * a.cos(), radius * a.sin(), 0.4], [0.0, 0.0, 0.0], w, h, 40.0)
        })
        .collect()
}

#[test]
fn grids_visibility_and_mask_match_the_math() {
    let cams = ring(4, 3.0, 37, 29);
    for &res in &[8usize, 5, 1] {
        let (gpu, _) = compare(&format!("ring res {res}"), &cams, res, false);
        let (n, rr) = (4, res * res);
        // b←b is the identity with v = 1; M_G of view 0 is all ones.
        for b in 0..n {
            for t in 0..rr {
                let i = (b * n + b) * rr + t;
                assert_eq!(gpu.vis[i], 1.0);
                let (x, y) = (t % res, t / res);
                let want =
                    if res == 1 { [0.0, 0.0] } else { [2.0 * x as f32 / (res - 1) as f32 - 1.0, 2.0 * y as f32 / (res - 1) as f32 - 1.0] };
                assert!((gpu.grid[2 * i] - want[0]).abs() < 1e-6 && (gpu.grid[2 * i + 1] - want[1]).abs() < 1e-6);
            }
        }
        assert!(gpu.mask[..rr].iter().all(|&m| m == 1.0));
        // Overlapping neighbours must see each other somewhere.
        assert!(gpu.vis[rr..2 * rr].contains(&1.0), "view 0 must see part of view 1 at res {res}");
    }
    assert_no_validation_errors();
}

#[test]
fn views_that_do_not_overlap_see_nothing() {
    // Two cameras back to back, each looking away from the other at the sphere... of
    // which only one sees it: the second looks into empty space.
    let a = Cam::look_at([3.0, 0.0, 0.0], [0.0, 0.0, 0.0], 21, 17, 30.0);
    let b = Cam::look_at([3.5, 0.0, 0.0], [10.0, 0.0, 0.0], 21, 17, 30.0);
    let (gpu, _) = compare("disjoint", &[a, b], 6, false);
    let rr = 36;
    assert!(gpu.vis[rr..2 * rr].iter().all(|&v| v == 0.0), "view 0 sees nothing of view 1");
    assert!(gpu.vis[2 * rr..3 * rr].iter().all(|&v| v == 0.0), "view 1 (no valid depth) sees nothing");
    assert!(gpu.mask.iter().all(|&m| m == 1.0), "nothing is covered: M_G keeps every pixel");
    assert_no_validation_errors();
}

#[test]
fn occlusion_test_removes_hidden_correspondences() {
    // Opposite cameras: without the depth test, the front of the sphere seen by one
    // projects inside the other's image although the other sees the back.
    let a = Cam::look_at([3.0, 0.0, 0.2], [0.0, 0.0, 0.0], 31, 31, 40.0);
    let b = Cam::look_at([-3.0, 0.0, 0.2], [0.0, 0.0, 0.0], 31, 31, 40.0);
    let (plain, _) = compare("opposite", &[a, b], 8, false);
    let (occl, _) = compare("opposite occlusion", &[a, b], 8, true);
    let rr = 64;
    let count = |v: &[f32]| v.iter().filter(|&&x| x == 1.0).count();
    assert!(count(&plain.vis[rr..2 * rr]) > 0, "without occlusion the hidden side is 'visible'");
    assert_eq!(count(&occl.vis[rr..2 * rr]), 0, "the depth test removes every hidden correspondence");
    assert_no_validation_errors();
}

#[test]
fn shape_errors_name_the_tensor() {
    let d = device();
    let g = Graph::new(d, "gga.bad");
    let c = Correspondences::transient(&g, "gga.bad", 2, 4);
    let cams = Tensor::new(d, "bad.cams", &[2, 15], DType::F32).unwrap();
    let views = Tensor::new(d, "bad.views", &[2], DType::U32).unwrap();
    let depth = Tensor::new(d, "bad.depth", &[2, 5, 5], DType::F32).unwrap();
    let mut g = g;
    let e = c.record(&mut g, "gga.bad", &cams, &views, &depth, false).unwrap_err().to_string();
    assert!(e.contains("bad.cams") && e.contains("[C, 32]"), "{e}");
}
