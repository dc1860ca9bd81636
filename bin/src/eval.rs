//! Geometric consistency of a set of renders (docs/method.md §8), computed from the known
//! geometry instead of optical flow.
//!
//! For camera pairs (i, i+1) (short range) and (i, i+7) (long range), in file order and
//! without wrapping around, the render of **source** camera i is warped into **target**
//! camera i+k and compared with the target's own render. The warp is *backward*, driven
//! by the target's depth, so it leaves no holes:
//!
//! 1. for every pixel p = (x, y) of the target with a valid depth z = D_t(p) (finite,
//!    positive; the host-side renders mark invalid depth with NaN, the device with 0),
//!    lift p to the world:
//!    X = C2W_t · ((x − cx)·z/fx, (y − cy)·z/fy, z) + centre_t, with the rasteriser's
//!    principal point cx = (W−1)/2, cy = (H−1)/2 and pixel centres at integers;
//! 2. transform X into the source camera (world-to-camera of i): (X_s, Y_s, z_s); require
//!    z_s > 1e-4 (as docs/method.md §5);
//! 3. project: u = fx_s·X_s/z_s + cx_s, v = fy_s·Y_s/z_s + cy_s; require (u, v) inside
//!    [0, W_s−1] × [0, H_s−1] (the bilinear footprint stays inside the image; 10⁻³ px of
//!    slack for rounding);
//! 4. occlusion test (docs/method.md §5's): the source's depth at the nearest pixel
//!    (round(u), round(v)) must be valid and |z_s − D_s| ≤ 1% of z_s, otherwise the
//!    point is hidden from (or not rendered by) the source and the pixel is not compared;
//! 5. sample the source colour bilinearly at (u, v) from the taps that pass the same
//!    depth test, their weights renormalised (the nearest tap always passes), so colour
//!    from across a depth edge (a silhouette, an occluder) does not mix into the sample.
//!    Testing every tap for validity instead would drop about a third of the pixels of a
//!    typical splatted surface, whose expected depth steps from splat to splat.
//!
//! Colours are clamped to [0, 1] (what the PNGs store) before sampling and comparing.
//! The RMSE of a pair is sqrt(Σ (warped − target)² / (3·valid)), over the valid pixels
//! and the three channels, in [0, 1] colour units. A pair with no valid pixel reports
//! `rmse: null` and a count of 0, never NaN. Per range, `mean_rmse` is the mean of the
//! pair RMSEs over the pairs that have valid pixels, and `pooled_rmse` the RMSE over all
//! their valid pixels together. A range whose offset is not below the camera count
//! (fewer than 2 cameras for short range, fewer than 8 for long range) is skipped, with
//! the reason in `skipped`.
//!
//! Cameras are used at the size of their view ([`Camera::resized`], focal lengths scale),
//! so views rendered at a working size other than the camera's own are handled.
use crate::render::RenderedView;
use crate::scene::{load_cameras, read_ply, resolve_scene, Camera, GaussianScene, SceneError};
use glam::{DMat3, DVec3};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Camera offset of the short-range pairs (i, i+1).
pub const SHORT_RANGE: usize = 1;
/// Camera offset of the long-range pairs (i, i+7).
pub const LONG_RANGE: usize = 7;
/// Relative depth tolerance of the occlusion test (docs/method.md §5).
pub const OCCLUSION_TOLERANCE: f64 = 0.01;
/// Smallest source-camera depth a warped point may have (docs/method.md §5).
pub const MIN_Z: f64 = 1e-4;
/// Slack in pixels on the inside-the-source test, for rounding at the image border.
const BORDER_SLACK: f64 = 1e-3;
/// Bilinear weights at or below this do not count as taps for the occlusion test (a
/// sample a rounding error off a pixel centre uses that pixel alone).
const TAP_EPSILON: f64 = 1e-6;

/// The direction and tests of the warp, in words (copied into every report).
pub const METHOD: &str = "backward warp: each target pixel (camera i+k) with valid rendered depth is lifted to the world \
with the target's depth and pose (pinhole, principal point ((W-1)/2, (H-1)/2), pixel centres at integers), projected into \
the source camera i (z > 1e-4, inside [0, W-1] x [0, H-1]), occlusion-tested against the source's rendered depth at the \
nearest pixel (|z - D_i| <= 1% of z), and the source colour is sampled bilinearly there from the taps passing the same test \
(weights renormalised); colours clamped to [0, 1]; \
rmse = sqrt(sum of squared differences / (3 * valid pixels))";

/// Bad input to [`consistency`].
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Not one view per camera.
    #[error("{views} rendered views for {cameras} cameras: consistency needs exactly one view per camera, in camera order")]
    CountMismatch {
        /// Views given.
        views: usize,
        /// Cameras given.
        cameras: usize,
    },
    /// No view has a single valid depth pixel: the cameras see nothing of the scene.
    #[error("none of the {cameras} cameras sees any of the scene (every render is empty): do the cameras belong to this scene?")]
    NothingVisible {
        /// Cameras given.
        cameras: usize,
    },
    /// A view's buffers do not fit its size, or hold non-finite colour.
    #[error("view {index} (camera '{name}'): {problem}")]
    BadView {
        /// Index of the view.
        index: usize,
        /// Its camera's image name.
        name: String,
        /// What is wrong.
        problem: String,
    },
}

/// Why target pixels were not compared.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rejections {
    /// The target's rendered depth is invalid there (background).
    pub no_target_depth: u64,
    /// The lifted point is behind (or at) the source camera.
    pub behind_source: u64,
    /// It projects outside the source image.
    pub outside_source: u64,
    /// The source's depth at the nearest pixel is invalid.
    pub no_source_depth: u64,
    /// The source sees something else there (occlusion test failed).
    pub occluded: u64,
}

/// One warped pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairReport {
    /// Source camera index (its render is warped).
    pub source: usize,
    /// Target camera index (the warp lands in its image).
    pub target: usize,
    /// Source camera's image name.
    pub source_name: String,
    /// Target camera's image name.
    pub target_name: String,
    /// Target pixels (width × height of the target view).
    pub target_pixels: u64,
    /// Pixels that passed every test and were compared.
    pub valid_pixels: u64,
    /// RMSE over the valid pixels in [0, 1] colour units; `None` (JSON null) when there are none.
    pub rmse: Option<f64>,
    /// Sum of squared differences over the valid pixels and channels (for pooling).
    pub sum_squared_error: f64,
    /// Why the other pixels were not compared.
    pub rejected: Rejections,
}

/// All pairs of one camera offset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RangeReport {
    /// `"short"` or `"long"`.
    pub name: String,
    /// The camera offset k of the pairs (i, i+k).
    pub offset: usize,
    /// Why the range was not measured (too few cameras), or `None`.
    pub skipped: Option<String>,
    /// The pairs, in order of i.
    pub pairs: Vec<PairReport>,
    /// Pairs with at least one valid pixel.
    pub pairs_measured: usize,
    /// Valid pixels over all pairs.
    pub valid_pixels: u64,
    /// Mean of the per-pair RMSEs over the measured pairs; `None` when none was measured.
    pub mean_rmse: Option<f64>,
    /// RMSE over every valid pixel of every pair together; `None` when there are none.
    pub pooled_rmse: Option<f64>,
}

/// The geometric consistency of a set of views (docs/method.md §8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConsistencyReport {
    /// How the warp is done ([`METHOD`]).
    pub method: String,
    /// Relative depth tolerance of the occlusion test.
    pub occlusion_tolerance: f64,
    /// Number of cameras (and views).
    pub cameras: usize,
    /// Pairs (i, i+1).
    pub short_range: RangeReport,
    /// Pairs (i, i+7).
    pub long_range: RangeReport,
}

/// A pinhole camera at a given image size, in f64.
#[derive(Debug, Clone, Copy)]
struct Pinhole {
    w2c: DMat3,
    t: DVec3,
    c2w: DMat3,
    centre: DVec3,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    width: usize,
    height: usize,
}

impl Pinhole {
    fn new(cam: &Camera, width: u32, height: u32) -> Pinhole {
        let c = cam.resized(width, height);
        let (w2c, t) = c.world_to_camera();
        Pinhole {
            w2c,
            t,
            c2w: c.camera_to_world(),
            centre: c.centre(),
            fx: c.fx,
            fy: c.fy,
            cx: (width as f64 - 1.0) / 2.0,
            cy: (height as f64 - 1.0) / 2.0,
            width: width as usize,
            height: height as usize,
        }
    }

    /// World point of pixel (x, y) at z-depth `z`.
    fn lift(&self, x: f64, y: f64, z: f64) -> DVec3 {
        self.c2w * DVec3::new((x - self.cx) * z / self.fx, (y - self.cy) * z / self.fy, z) + self.centre
    }

    /// Camera-space point of a world point.
    fn world_to_cam(&self, w: DVec3) -> DVec3 {
        self.w2c * w + self.t
    }
}

fn valid_depth(z: f32) -> bool {
    z.is_finite() && z > 0.0
}

/// The result of warping one view into another camera.
#[derive(Debug, Clone)]
pub struct Warped {
    /// Target width.
    pub width: u32,
    /// Target height.
    pub height: u32,
    /// The source colour warped into the target, planar `[3, H, W]`, clamped to [0, 1];
    /// NaN where not valid.
    pub colour: Vec<f32>,
    /// Per target pixel: passed every test.
    pub valid: Vec<bool>,
    /// Why the other pixels failed.
    pub rejected: Rejections,
}

/// Warps `source` (rendered from `source_cam`) into `target_cam` using the depth of
/// `target` (rendered from `target_cam`), as described in the module docs. The views'
/// buffers must fit their sizes ([`consistency`] checks this; here it panics).
pub fn warp(source: &RenderedView, source_cam: &Camera, target: &RenderedView, target_cam: &Camera) -> Warped {
    let s = Pinhole::new(source_cam, source.width, source.height);
    let t = Pinhole::new(target_cam, target.width, target.height);
    let (tw, th) = (t.width, t.height);
    let (sw, sh) = (s.width, s.height);
    let (thw, shw) = (tw * th, sw * sh);
    assert!(target.depth.len() == thw && target.colour.len() == 3 * thw, "target view buffers do not fit its size");
    assert!(source.depth.len() == shw && source.colour.len() == 3 * shw, "source view buffers do not fit its size");
    let mut colour = vec![f32::NAN; 3 * thw];
    let mut valid = vec![false; thw];
    let mut rej = Rejections::default();
    let src_c = |c: usize, x: usize, y: usize| source.colour[c * shw + y * sw + x].clamp(0.0, 1.0) as f64;
    for y in 0..th {
        for x in 0..tw {
            let p = y * tw + x;
            let z = target.depth[p];
            if !valid_depth(z) {
                rej.no_target_depth += 1;
                continue;
            }
            let q = s.world_to_cam(t.lift(x as f64, y as f64, z as f64));
            if q.z <= MIN_Z {
                rej.behind_source += 1;
                continue;
            }
            let u = s.fx * q.x / q.z + s.cx;
            let v = s.fy * q.y / q.z + s.cy;
            let (umax, vmax) = ((sw - 1) as f64, (sh - 1) as f64);
            if !(u >= -BORDER_SLACK && u <= umax + BORDER_SLACK && v >= -BORDER_SLACK && v <= vmax + BORDER_SLACK) {
                rej.outside_source += 1;
                continue;
            }
            let (u, v) = (u.clamp(0.0, umax), v.clamp(0.0, vmax));
            // Bilinear taps; at the last column/row the second tap has weight 0.
            let (x0, y0) = ((u.floor() as usize).min(sw.saturating_sub(2)), (v.floor() as usize).min(sh.saturating_sub(2)));
            let (x1, y1) = ((x0 + 1).min(sw - 1), (y0 + 1).min(sh - 1));
            let (ax, ay) = (u - x0 as f64, v - y0 as f64);
            // Occlusion test at the nearest pixel (docs/method.md §5): decides validity.
            let passes = |tx: usize, ty: usize| {
                let ds = source.depth[ty * sw + tx];
                valid_depth(ds).then(|| (q.z - ds as f64).abs() <= OCCLUSION_TOLERANCE * q.z)
            };
            match passes(u.round() as usize, v.round() as usize) {
                None => {
                    rej.no_source_depth += 1;
                    continue;
                }
                Some(false) => {
                    rej.occluded += 1;
                    continue;
                }
                Some(true) => {}
            }
            // The colour from the taps that pass the same test, weights renormalised, so
            // nothing from across a depth edge mixes in (the nearest tap always passes and
            // weighs at least 1/4).
            let taps = [(x0, y0, (1.0 - ax) * (1.0 - ay)), (x1, y0, ax * (1.0 - ay)), (x0, y1, (1.0 - ax) * ay), (x1, y1, ax * ay)];
            let (mut acc, mut wsum) = ([0.0f64; 3], 0.0f64);
            for &(tx, ty, wt) in taps.iter().filter(|t| t.2 > TAP_EPSILON) {
                if passes(tx, ty) == Some(true) {
                    wsum += wt;
                    for (c, a) in acc.iter_mut().enumerate() {
                        *a += wt * src_c(c, tx, ty);
                    }
                }
            }
            for (c, a) in acc.iter().enumerate() {
                colour[c * thw + p] = (a / wsum) as f32;
            }
            valid[p] = true;
        }
    }
    Warped { width: target.width, height: target.height, colour, valid, rejected: rej }
}

/// Warps view `i` into camera `j` and compares with view `j`.
pub fn pair(views: &[RenderedView], cameras: &[Camera], i: usize, j: usize) -> PairReport {
    let w = warp(&views[i], &cameras[i], &views[j], &cameras[j]);
    let hw = w.valid.len();
    let (mut sse, mut n) = (0.0f64, 0u64);
    for p in (0..hw).filter(|&p| w.valid[p]) {
        n += 1;
        for c in 0..3 {
            let d = w.colour[c * hw + p] as f64 - views[j].colour[c * hw + p].clamp(0.0, 1.0) as f64;
            sse += d * d;
        }
    }
    PairReport {
        source: i,
        target: j,
        source_name: cameras[i].img_name.clone(),
        target_name: cameras[j].img_name.clone(),
        target_pixels: hw as u64,
        valid_pixels: n,
        rmse: (n > 0).then(|| (sse / (3 * n) as f64).sqrt()),
        sum_squared_error: sse,
        rejected: w.rejected,
    }
}

fn check(views: &[RenderedView], cameras: &[Camera]) -> Result<(), EvalError> {
    if views.len() != cameras.len() {
        return Err(EvalError::CountMismatch { views: views.len(), cameras: cameras.len() });
    }
    for (index, (v, c)) in views.iter().zip(cameras).enumerate() {
        let bad = |problem: String| Err(EvalError::BadView { index, name: c.img_name.clone(), problem });
        let hw = v.width as usize * v.height as usize;
        if hw == 0 {
            return bad(format!("empty view ({}x{})", v.width, v.height));
        }
        if v.colour.len() != 3 * hw || v.depth.len() != hw {
            return bad(format!(
                "{}x{} view with {} colour and {} depth values (expected {} and {})",
                v.width,
                v.height,
                v.colour.len(),
                v.depth.len(),
                3 * hw,
                hw
            ));
        }
        if let Some(k) = v.colour.iter().position(|x| !x.is_finite()) {
            return bad(format!("non-finite colour value at element {k}"));
        }
        if c.width == 0 || c.height == 0 || !(c.fx > 0.0 && c.fy > 0.0) {
            return bad("camera with zero size or non-positive focal length".into());
        }
    }
    Ok(())
}

/// Fails with [`EvalError::NothingVisible`] when no view has a valid depth pixel (the
/// usual sign of cameras that belong to another scene, or of a wrong coordinate frame).
pub fn require_visible(views: &[RenderedView]) -> Result<(), EvalError> {
    if views.iter().all(|v| !v.depth.iter().any(|&z| valid_depth(z))) {
        return Err(EvalError::NothingVisible { cameras: views.len() });
    }
    Ok(())
}

/// Measures every pair of one offset (in parallel over the host's cores).
fn range(views: &[RenderedView], cameras: &[Camera], name: &str, k: usize) -> RangeReport {
    let n = cameras.len();
    let mut r = RangeReport {
        name: name.into(),
        offset: k,
        skipped: None,
        pairs: vec![],
        pairs_measured: 0,
        valid_pixels: 0,
        mean_rmse: None,
        pooled_rmse: None,
    };
    if n <= k {
        r.skipped = Some(format!("pairs (i, i+{k}) need at least {} cameras; there are {n}", k + 1));
        return r;
    }
    let idx: Vec<usize> = (0..n - k).collect();
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get()).min(idx.len()).max(1);
    let chunk = idx.len().div_ceil(threads);
    r.pairs = std::thread::scope(|sc| {
        let hs: Vec<_> =
            idx.chunks(chunk).map(|c| sc.spawn(move || c.iter().map(|&i| pair(views, cameras, i, i + k)).collect::<Vec<_>>())).collect();
        hs.into_iter().flat_map(|h| h.join().expect("warp thread panicked")).collect()
    });
    let measured: Vec<&PairReport> = r.pairs.iter().filter(|p| p.valid_pixels > 0).collect();
    r.pairs_measured = measured.len();
    r.valid_pixels = measured.iter().map(|p| p.valid_pixels).sum();
    if !measured.is_empty() {
        r.mean_rmse = Some(measured.iter().filter_map(|p| p.rmse).sum::<f64>() / measured.len() as f64);
        let sse: f64 = measured.iter().map(|p| p.sum_squared_error).sum();
        r.pooled_rmse = Some((sse / (3 * r.valid_pixels) as f64).sqrt());
    }
    r
}

/// The short- and long-range geometric consistency of `views`, rendered (colour and
/// depth) from `cameras` in the same order. See the module docs for the exact quantity.
pub fn consistency(views: &[RenderedView], cameras: &[Camera]) -> Result<ConsistencyReport, EvalError> {
    check(views, cameras)?;
    Ok(ConsistencyReport {
        method: METHOD.into(),
        occlusion_tolerance: OCCLUSION_TOLERANCE,
        cameras: cameras.len(),
        short_range: range(views, cameras, "short", SHORT_RANGE),
        long_range: range(views, cameras, "long", LONG_RANGE),
    })
}

fn fmt_rmse(r: Option<f64>) -> String {
    r.map_or("-".into(), |v| format!("{v:.5}"))
}

impl ConsistencyReport {
    /// Pretty-printed JSON (no NaN anywhere: missing values are `null`).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a consistency report always serialises")
    }

    /// Parses [`ConsistencyReport::to_json`]'s output.
    pub fn from_json(text: &str) -> Result<ConsistencyReport, String> {
        serde_json::from_str(text).map_err(|e| format!("not a consistency report: {e}"))
    }

    /// A plain-text table: one line per pair, then the per-range summary.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<6} {:>5} {:>5}  {:<20} {:<20} {:>10} {:>7} {:>9}\n",
            "range", "src", "dst", "source", "target", "valid px", "cover", "rmse"
        );
        for r in [&self.short_range, &self.long_range] {
            for p in &r.pairs {
                s += &format!(
                    "{:<6} {:>5} {:>5}  {:<20} {:<20} {:>10} {:>6.1}% {:>9}\n",
                    r.name,
                    p.source,
                    p.target,
                    trunc(&p.source_name, 20),
                    trunc(&p.target_name, 20),
                    p.valid_pixels,
                    100.0 * p.valid_pixels as f64 / p.target_pixels.max(1) as f64,
                    fmt_rmse(p.rmse)
                );
            }
        }
        for r in [&self.short_range, &self.long_range] {
            match &r.skipped {
                Some(why) => s += &format!("{} range (i, i+{}): skipped: {why}\n", r.name, r.offset),
                None => {
                    s += &format!(
                        "{} range (i, i+{}): mean rmse {} over {} of {} pairs with valid pixels, pooled rmse {}, {} valid pixels\n",
                        r.name,
                        r.offset,
                        fmt_rmse(r.mean_rmse),
                        r.pairs_measured,
                        r.pairs.len(),
                        fmt_rmse(r.pooled_rmse),
                        r.valid_pixels
                    )
                }
            }
        }
        s
    }
}

fn trunc(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.into()
    } else {
        s.chars().take(n - 1).chain(std::iter::once('~')).collect()
    }
}

/// A scene and its cameras as `eval` (and `render`) take them: `scene` is a PLY or a 3DGS
/// output folder; `cameras` a `cameras.json` or COLMAP model, by default the folder's
/// `cameras.json`. Returns the scene, the cameras and the cameras' file.
pub fn load_inputs(scene: &Path, cameras: Option<&Path>) -> Result<(GaussianScene, Vec<Camera>, PathBuf), SceneError> {
    let paths = resolve_scene(scene)?;
    let cam_path = cameras.map(Path::to_path_buf).or(paths.cameras.clone()).ok_or_else(|| SceneError::Bad {
        file: scene.to_path_buf(),
        problem: "no cameras.json next to the scene; pass --cameras (a cameras.json or a COLMAP sparse model)".into(),
    })?;
    let cams = load_cameras(&cam_path)?;
    let s = read_ply(&paths.ply)?;
    if s.is_empty() {
        return Err(SceneError::Bad { file: paths.ply, problem: "the scene has no Gaussians".into() });
    }
    Ok((s, cams, cam_path))
}
