//! COLMAP sparse models (`cameras.{bin,txt}`, `images.{bin,txt}`), PINHOLE and
//! SIMPLE_PINHOLE only. Distorted models are refused: the 3DGS pipeline expects
//! undistorted images. Like the Inria loader, the principal point is taken as the image
//! centre (the rasteriser's convention), and images are ordered by name.
use super::cameras::Camera;
use super::{read_file, Result, SceneError};
use glam::{DMat3, DQuat, DVec3, DVec4};
use std::collections::HashMap;
use std::path::Path;

const MODELS: [(&str, usize); 11] = [
    ("SIMPLE_PINHOLE", 3),
    ("PINHOLE", 4),
    ("SIMPLE_RADIAL", 4),
    ("RADIAL", 5),
    ("OPENCV", 8),
    ("OPENCV_FISHEYE", 8),
    ("FULL_OPENCV", 12),
    ("FOV", 5),
    ("SIMPLE_RADIAL_FISHEYE", 4),
    ("RADIAL_FISHEYE", 5),
    ("THIN_PRISM_FISHEYE", 12),
];

struct Intrinsics {
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
}

struct Image {
    qvec: [f64; 4],
    tvec: [f64; 3],
    camera_id: i64,
    name: String,
}

fn intrinsics(file: &Path, id: i64, model: &str, w: u64, h: u64, params: &[f64]) -> Result<Intrinsics> {
    let (fx, fy) = match model {
        "SIMPLE_PINHOLE" => (params[0], params[0]),
        "PINHOLE" => (params[0], params[1]),
        other => {
            return Err(SceneError::bad(
                file,
                format!("camera {id} uses the {other} model, which has lens distortion; undistort the images first (colmap image_undistorter) to get PINHOLE cameras"),
            ))
        }
    };
    if w == 0 || h == 0 || w > u32::MAX as u64 || h > u32::MAX as u64 || !(fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite()) {
        return Err(SceneError::bad(file, format!("camera {id}: bad size {w}×{h} or focal length {fx}, {fy}")));
    }
    Ok(Intrinsics { width: w as u32, height: h as u32, fx, fy })
}

/// A little-endian reader that names the file when it runs out.
struct Reader<'a> {
    file: &'a Path,
    b: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if self.b.len() - self.pos < n {
            return Err(SceneError::bad(self.file, format!("truncated at byte {}", self.pos)));
        }
        let s = &self.b[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn count(&mut self, each: usize) -> Result<usize> {
        let n = self.u64()?;
        if n > ((self.b.len() - self.pos) / each.max(1)) as u64 {
            return Err(SceneError::bad(
                self.file,
                format!("declares {n} records, more than the file can hold: truncated or not a COLMAP file"),
            ));
        }
        Ok(n as usize)
    }
}

fn cameras_bin(file: &Path) -> Result<HashMap<i64, Intrinsics>> {
    let b = read_file(file)?;
    let mut r = Reader { file, b: &b, pos: 0 };
    let n = r.count(24)?;
    let mut out = HashMap::new();
    for _ in 0..n {
        let id = r.i32()? as i64;
        let model = r.i32()?;
        let (name, np) =
            *MODELS.get(model as usize).ok_or_else(|| SceneError::bad(file, format!("camera {id}: unknown model id {model}")))?;
        let (w, h) = (r.u64()?, r.u64()?);
        let params: Vec<f64> = (0..np).map(|_| r.f64()).collect::<Result<_>>()?;
        out.insert(id, intrinsics(file, id, name, w, h, &params)?);
    }
    Ok(out)
}

fn images_bin(file: &Path) -> Result<Vec<Image>> {
    let b = read_file(file)?;
    let mut r = Reader { file, b: &b, pos: 0 };
    let n = r.count(64)?;
    let mut out = vec![];
    for _ in 0..n {
        let _id = r.i32()?;
        let qvec = [r.f64()?, r.f64()?, r.f64()?, r.f64()?];
        let tvec = [r.f64()?, r.f64()?, r.f64()?];
        let camera_id = r.i32()? as i64;
        let start = r.pos;
        let end = b[start..].iter().position(|&c| c == 0).ok_or_else(|| SceneError::bad(file, "truncated image name"))?;
        let name = String::from_utf8_lossy(&b[start..start + end]).into_owned();
        r.pos = start + end + 1;
        let np = r.count(24)?;
        r.take(np * 24)?;
        out.push(Image { qvec, tvec, camera_id, name });
    }
    Ok(out)
}

fn text_lines(file: &Path) -> Result<Vec<String>> {
    let b = read_file(file)?;
    let s = String::from_utf8(b).map_err(|_| SceneError::bad(file, "not a text file"))?;
    Ok(s.lines().filter(|l| !l.starts_with('#')).map(str::to_string).collect())
}

fn nums(file: &Path, ln: usize, words: &[&str]) -> Result<Vec<f64>> {
    words.iter().map(|w| w.parse::<f64>().map_err(|_| SceneError::bad(file, format!("record {ln}: '{w}' is not a number")))).collect()
}

fn cameras_txt(file: &Path) -> Result<HashMap<i64, Intrinsics>> {
    let mut out = HashMap::new();
    for (ln, l) in text_lines(file)?.iter().enumerate() {
        let w: Vec<&str> = l.split_whitespace().collect();
        if w.is_empty() {
            continue;
        }
        if w.len() < 4 {
            return Err(SceneError::bad(file, format!("record {ln}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")));
        }
        let id: i64 = w[0].parse().map_err(|_| SceneError::bad(file, format!("record {ln}: bad camera id '{}'", w[0])))?;
        let np =
            MODELS.iter().find(|m| m.0 == w[1]).ok_or_else(|| SceneError::bad(file, format!("camera {id}: unknown model '{}'", w[1])))?.1;
        let v = nums(file, ln, &w[2..])?;
        if v.len() != 2 + np {
            return Err(SceneError::bad(file, format!("camera {id}: {} parameters, the {} model has {np}", v.len() - 2, w[1])));
        }
        out.insert(id, intrinsics(file, id, w[1], v[0] as u64, v[1] as u64, &v[2..])?);
    }
    Ok(out)
}

fn images_txt(file: &Path) -> Result<Vec<Image>> {
    let lines = text_lines(file)?;
    let mut out = vec![];
    let mut i = 0;
    while i < lines.len() {
        let w: Vec<&str> = lines[i].split_whitespace().collect();
        if w.is_empty() {
            i += 1;
            continue;
        }
        if w.len() < 10 {
            return Err(SceneError::bad(file, format!("record {i}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")));
        }
        let v = nums(file, i, &w[1..9])?;
        let camera_id = w[8].parse::<i64>().map_err(|_| SceneError::bad(file, format!("record {i}: bad camera id")))?;
        out.push(Image { qvec: [v[0], v[1], v[2], v[3]], tvec: [v[4], v[5], v[6]], camera_id, name: w[9..].join(" ") });
        // The next line lists the 2D points (possibly empty).
        i += 2;
    }
    Ok(out)
}

/// Reads a COLMAP sparse model folder (binary preferred over text when both exist).
pub fn read_colmap(dir: &Path) -> Result<Vec<Camera>> {
    let (intr, images, images_file) = if dir.join("cameras.bin").is_file() {
        let f = dir.join("images.bin");
        (cameras_bin(&dir.join("cameras.bin"))?, images_bin(&f)?, f)
    } else {
        let f = dir.join("images.txt");
        (cameras_txt(&dir.join("cameras.txt"))?, images_txt(&f)?, f)
    };
    let mut images = images;
    images.sort_by(|a, b| a.name.cmp(&b.name));
    if images.is_empty() {
        return Err(SceneError::bad(&images_file, "no images"));
    }
    let mut cams = vec![];
    for (idx, im) in images.iter().enumerate() {
        let k = intr.get(&im.camera_id).ok_or_else(|| {
            SceneError::bad(&images_file, format!("image '{}' refers to camera {}, which cameras.* does not define", im.name, im.camera_id))
        })?;
        // qvec is (w, x, y, z); normalised here by division (not glam's multiply by the
        // reciprocal), which keeps the poses bit-identical to COLMAP's own qvec2rotmat.
        let q = DVec4::from_array(im.qvec);
        let nq = q.length();
        if !(nq > 0.0 && nq.is_finite()) || im.tvec.iter().any(|t| !t.is_finite()) {
            return Err(SceneError::bad(&images_file, format!("image '{}': bad pose", im.name)));
        }
        let q = q / nq;
        // World-to-camera rotation of the unit quaternion.
        let r = DMat3::from_quat(DQuat::from_xyzw(q.y, q.z, q.w, q.x));
        // Camera-to-world rotation = Rᵀ (stored as rows); centre = −Rᵀ t.
        let c2w = r.transpose();
        let position = (-(c2w * DVec3::from_array(im.tvec))).to_array();
        let rotation = r.to_cols_array_2d();
        let stem = Path::new(&im.name).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        cams.push(Camera { id: idx as i64, img_name: stem, width: k.width, height: k.height, position, rotation, fx: k.fx, fy: k.fy });
    }
    Ok(cams)
}
