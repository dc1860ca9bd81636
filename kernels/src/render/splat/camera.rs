//! The camera table row: the one definition of the 32 floats per camera that the
//! rasteriser (`glsl/render/splat/preprocess.comp`, `sh_backward.comp`) and the geometry-guided
//! correspondences (`glsl/method/gga/geometry.comp`) read.
//!
//! Layout (float offsets; the GLSL names are in `glsl/render/splat/splat_common.glsl`, and a test
//! below checks that both sides agree):
//!
//! | floats | field | GLSL constant |
//! |---|---|---|
//! | `0..12` | world-to-view rows with the translation as 4th column, `[r₀ t₀ r₁ t₁ r₂ t₂]` (x_view = R x_world + t) | `CAM_VIEW` |
//! | `12..15` | camera centre in world coordinates (15 is padding) | `CAM_CENTRE` |
//! | `16, 17` | focal lengths fx, fy in pixels at the render size | `CAM_FOCAL` |
//! | `18, 19` | tan(fov/2) along x, y (= W / 2fx, H / 2fy) | `CAM_TAN_FOV` |
//! | `20, 21` | render width, height in pixels | `CAM_SIZE` |
//! | `22..32` | zero (room to grow without changing the stride) | |
//!
//! The principal point is not stored: every reader takes the image centre in the
//! rasteriser's pixel-centre convention, cx = (W−1)/2, cy = (H−1)/2.
use bytemuck::{Pod, Zeroable};

/// Floats per camera-table row.
pub const CAMERA_STRIDE: usize = 32;
/// Float offset of the world-to-view rows `[r₀ t₀ r₁ t₁ r₂ t₂]`.
pub const CAM_VIEW: usize = 0;
/// Float offset of the camera centre.
pub const CAM_CENTRE: usize = 12;
/// Float offset of fx, fy.
pub const CAM_FOCAL: usize = 16;
/// Float offset of tan(fov/2) along x, y.
pub const CAM_TAN_FOV: usize = 18;
/// Float offset of the render width, height.
pub const CAM_SIZE: usize = 20;

/// One row of the camera table, laid out exactly as the shaders read it (see the module
/// docs). Build it with [`CameraRow::new`] or [`CameraRow::from_pose`]; upload rows with
/// [`CameraRow::table`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct CameraRow {
    /// World-to-view rotation rows, each followed by its translation component.
    pub view: [[f32; 4]; 3],
    /// Camera centre in world coordinates.
    pub centre: [f32; 3],
    _pad0: f32,
    /// fx, fy in pixels at the render size.
    pub focal: [f32; 2],
    /// tan(fov/2) along x and y.
    pub tan_fov: [f32; 2],
    /// Render width and height in pixels.
    pub size: [f32; 2],
    _pad1: [f32; CAMERA_STRIDE - 22],
}

impl CameraRow {
    /// The row of a camera with world-to-view rotation `r` (rows) and translation `t`
    /// (x_view = r x + t), centre `centre`, focal lengths in pixels at the render size
    /// `width`×`height`.
    pub fn new(r: [[f32; 3]; 3], t: [f32; 3], centre: [f32; 3], fx: f32, fy: f32, width: u32, height: u32) -> CameraRow {
        let view = std::array::from_fn(|i| [r[i][0], r[i][1], r[i][2], t[i]]);
        CameraRow {
            view,
            centre,
            _pad0: 0.0,
            focal: [fx, fy],
            tan_fov: [width as f32 / (2.0 * fx), height as f32 / (2.0 * fy)],
            size: [width as f32, height as f32],
            _pad1: [0.0; CAMERA_STRIDE - 22],
        }
    }

    /// Like [`CameraRow::new`], with the centre derived from the pose (−rᵀt, in f32):
    /// for callers that hold only a world-to-view pose.
    pub fn from_pose(r: [[f32; 3]; 3], t: [f32; 3], fx: f32, fy: f32, width: u32, height: u32) -> CameraRow {
        let centre = std::array::from_fn(|k| -(r[0][k] * t[0] + r[1][k] * t[1] + r[2][k] * t[2]));
        CameraRow::new(r, t, centre, fx, fy, width, height)
    }

    /// The row as the table stores it.
    pub fn to_floats(&self) -> [f32; CAMERA_STRIDE] {
        bytemuck::cast(*self)
    }

    /// A `[rows.len(), CAMERA_STRIDE]` table, flattened for upload.
    pub fn table(rows: &[CameraRow]) -> Vec<f32> {
        bytemuck::cast_slice(rows).to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{offset_of, size_of};

    #[test]
    fn struct_offsets_match_the_documented_layout() {
        assert_eq!(size_of::<CameraRow>(), CAMERA_STRIDE * 4);
        assert_eq!(offset_of!(CameraRow, view), CAM_VIEW * 4);
        assert_eq!(offset_of!(CameraRow, centre), CAM_CENTRE * 4);
        assert_eq!(offset_of!(CameraRow, focal), CAM_FOCAL * 4);
        assert_eq!(offset_of!(CameraRow, tan_fov), CAM_TAN_FOV * 4);
        assert_eq!(offset_of!(CameraRow, size), CAM_SIZE * 4);
    }

    #[test]
    fn row_floats_sit_where_the_shaders_read_them() {
        let r = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]];
        let f = CameraRow::new(r, [10.0, 11.0, 12.0], [13.0, 14.0, 15.0], 50.0, 25.0, 200, 100).to_floats();
        assert_eq!(&f[CAM_VIEW..CAM_VIEW + 12], &[1.0, 2.0, 3.0, 10.0, 4.0, 5.0, 6.0, 11.0, 7.0, 8.0, 9.0, 12.0]);
        assert_eq!(&f[CAM_CENTRE..CAM_CENTRE + 3], &[13.0, 14.0, 15.0]);
        assert_eq!(&f[CAM_FOCAL..CAM_FOCAL + 2], &[50.0, 25.0]);
        assert_eq!(&f[CAM_TAN_FOV..CAM_TAN_FOV + 2], &[2.0, 2.0]);
        assert_eq!(&f[CAM_SIZE..CAM_SIZE + 2], &[200.0, 100.0]);
        assert!(f[15] == 0.0 && f[22..].iter().all(|&v| v == 0.0));
        // −rᵀt for a rotation about z by 90° and t = (1, 2, 3): the centre (−2, 1, −3) is
        // where the view's origin is (r·centre + t = 0).
        let rz = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        assert_eq!(CameraRow::from_pose(rz, [1.0, 2.0, 3.0], 1.0, 1.0, 1, 1).centre, [-2.0, 1.0, -3.0]);
    }

    /// The GLSL constants (`const uint NAME = Nu;` in splat_common.glsl) equal the Rust ones,
    /// so a change on one side without the other fails here instead of misreading cameras.
    #[test]
    fn glsl_offsets_agree() {
        let src = include_str!("../../../../glsl/render/splat/splat_common.glsl");
        let glsl = |name: &str| -> usize {
            let decl = format!("const uint {name} = ");
            let at = src.find(&decl).unwrap_or_else(|| panic!("splat_common.glsl does not declare {name}"));
            let rest = &src[at + decl.len()..];
            rest[..rest.find('u').unwrap()].trim().parse().unwrap()
        };
        for (name, v) in [
            ("CAM_STRIDE", CAMERA_STRIDE),
            ("CAM_VIEW", CAM_VIEW),
            ("CAM_CENTRE", CAM_CENTRE),
            ("CAM_FOCAL", CAM_FOCAL),
            ("CAM_TAN_FOV", CAM_TAN_FOV),
            ("CAM_SIZE", CAM_SIZE),
        ] {
            assert_eq!(glsl(name), v, "{name}");
        }
    }
}
