//! Cameras: the Inria `cameras.json`, resolution scaling and subsets.
//!
//! Conventions (Inria / COLMAP): camera axes x right, y down, z forward; `rotation` is
//! camera-to-world, its rows as written by the Inria trainer; the principal point is the
//! image centre, (W−1)/2, (H−1)/2 in pixel-centre coordinates.
use super::{read_file, write_atomic, Result, SceneError};
use glam::{DMat3, DVec3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One pinhole camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Index in the file.
    pub id: i64,
    /// Image name (no extension in Inria files).
    pub img_name: String,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Camera centre in world coordinates (as stored; [`Camera::centre`] for the vector).
    pub position: [f64; 3],
    /// Camera-to-world rotation, rows, as stored ([`Camera::camera_to_world`] for the matrix).
    pub rotation: [[f64; 3]; 3],
    /// Focal length in pixels along x.
    pub fx: f64,
    /// Focal length in pixels along y.
    pub fy: f64,
}

impl Camera {
    /// Camera-to-world rotation (the matrix whose rows `rotation` holds; its columns are
    /// the camera's right, down and forward axes in world coordinates).
    pub fn camera_to_world(&self) -> DMat3 {
        // glam matrices are built from columns: the stored rows are the transpose's columns.
        DMat3::from_cols_array_2d(&self.rotation).transpose()
    }

    /// Camera centre in world coordinates.
    pub fn centre(&self) -> DVec3 {
        DVec3::from_array(self.position)
    }

    /// World-to-camera rotation and translation: x_cam = R x_world + t, R = C2Wᵀ,
    /// t = −R · centre.
    pub fn world_to_camera(&self) -> (DMat3, DVec3) {
        let r = self.camera_to_world().transpose();
        (r, -(r * self.centre()))
    }

    /// The camera at another resolution (focal lengths scale with it).
    pub fn resized(&self, width: u32, height: u32) -> Camera {
        let mut c = self.clone();
        c.fx *= width as f64 / self.width as f64;
        c.fy *= height as f64 / self.height as f64;
        c.width = width;
        c.height = height;
        c
    }

    /// The camera with its resolution multiplied by `s` (rounded, at least 1 pixel).
    pub fn scaled(&self, s: f64) -> Camera {
        let w = ((self.width as f64 * s).round() as u32).max(1);
        let h = ((self.height as f64 * s).round() as u32).max(1);
        self.resized(w, h)
    }

    fn validate(&self, file: &Path, i: usize) -> Result<()> {
        let bad = |p: &str| Err(SceneError::bad(file, format!("camera {i} ('{}'): {p}", self.img_name)));
        if self.width == 0 || self.height == 0 {
            return bad("zero width or height");
        }
        let finite = self.position.iter().chain(self.rotation.iter().flatten()).all(|v| v.is_finite());
        if !finite || !self.fx.is_finite() || !self.fy.is_finite() {
            return bad("non-finite values");
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return bad("focal lengths must be positive");
        }
        // Rows orthonormal: R Rᵀ = I (to the precision cameras.json files are written with).
        let rows = self.rotation.map(DVec3::from_array);
        for (a, ra) in rows.iter().enumerate() {
            for (b, rb) in rows.iter().enumerate() {
                let want = if a == b { 1.0 } else { 0.0 };
                if (ra.dot(*rb) - want).abs() > 1e-3 {
                    return bad("'rotation' is not a rotation matrix (rows not orthonormal)");
                }
            }
        }
        Ok(())
    }
}

/// Reads an Inria `cameras.json`.
pub fn read_cameras_json(path: &Path) -> Result<Vec<Camera>> {
    let bytes = read_file(path)?;
    let cams: Vec<Camera> = serde_json::from_slice(&bytes).map_err(|e| SceneError::bad(path, format!("not an Inria cameras.json: {e}")))?;
    if cams.is_empty() {
        return Err(SceneError::bad(path, "no cameras"));
    }
    for (i, c) in cams.iter().enumerate() {
        c.validate(path, i)?;
    }
    Ok(cams)
}

/// Writes cameras as an Inria `cameras.json`.
pub fn write_cameras_json(path: &Path, cams: &[Camera]) -> Result<()> {
    let s = serde_json::to_string_pretty(cams).map_err(|e| SceneError::bad(path, e.to_string()))?;
    Ok(write_atomic(path, s.as_bytes())?)
}

/// Picks cameras by a comma-separated list of indices, `a..b` index ranges, or image
/// names (`"0,3,10..12,_DSC8679"`), in the order given.
pub fn select_cameras(cams: &[Camera], spec: &str) -> std::result::Result<Vec<Camera>, String> {
    let mut out = vec![];
    for part in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        if let Some((a, b)) = part.split_once("..") {
            if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                if a >= b || b > cams.len() {
                    return Err(format!("camera range {part} is empty or past the {} cameras", cams.len()));
                }
                out.extend_from_slice(&cams[a..b]);
                continue;
            }
        }
        if let Some(c) = cams.iter().find(|c| c.img_name == part) {
            out.push(c.clone());
        } else if let Ok(i) = part.parse::<usize>() {
            out.push(cams.get(i).ok_or_else(|| format!("camera index {i} is past the {} cameras", cams.len()))?.clone());
        } else {
            return Err(format!("no camera named '{part}'"));
        }
    }
    if out.is_empty() {
        return Err("the camera selection is empty".into());
    }
    Ok(out)
}
