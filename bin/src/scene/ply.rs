//! The Inria 3DGS PLY layout: read (binary little or big endian, or ASCII; properties
//! found by name, in any order, any scalar type) and write back bit-identical outside
//! the colour fields.
//!
//! Stored values are pre-activation (opacity logit, log scale, unnormalised quaternion
//! w,x,y,z). `f_rest` is channel-major: all R coefficients, then G, then B. In memory the
//! SH coefficients are coefficient-major, `sh[(i * K + k) * 3 + c]` with K = (D+1)²,
//! which is what the kernels read.
use super::{read_file, write_atomic, Result, SceneError};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// PLY storage format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// `binary_little_endian` (what the Inria trainer writes).
    BinaryLe,
    /// `binary_big_endian`.
    BinaryBe,
    /// `ascii`.
    Ascii,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Ty {
    fn parse(s: &str) -> Option<Ty> {
        Some(match s {
            "char" | "int8" => Ty::I8,
            "uchar" | "uint8" => Ty::U8,
            "short" | "int16" => Ty::I16,
            "ushort" | "uint16" => Ty::U16,
            "int" | "int32" => Ty::I32,
            "uint" | "uint32" => Ty::U32,
            "float" | "float32" => Ty::F32,
            "double" | "float64" => Ty::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Ty::I8 | Ty::U8 => 1,
            Ty::I16 | Ty::U16 => 2,
            Ty::I32 | Ty::U32 | Ty::F32 => 4,
            Ty::F64 => 8,
        }
    }
    fn decode(self, b: &[u8], le: bool) -> f64 {
        macro_rules! get {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b[..$n].try_into().unwrap();
                (if le { <$t>::from_le_bytes(a) } else { <$t>::from_be_bytes(a) }) as f64
            }};
        }
        match self {
            Ty::I8 => b[0] as i8 as f64,
            Ty::U8 => b[0] as f64,
            Ty::I16 => get!(i16, 2),
            Ty::U16 => get!(u16, 2),
            Ty::I32 => get!(i32, 4),
            Ty::U32 => get!(u32, 4),
            Ty::F32 => get!(f32, 4),
            Ty::F64 => get!(f64, 8),
        }
    }
}

#[derive(Debug, Clone)]
struct Prop {
    name: String,
    ty: Ty,
    /// Byte offset within a binary vertex record.
    offset: usize,
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Prop>,
    has_list: bool,
    stride: usize,
}

/// The original file, kept so that writing back changes only the colour fields.
#[derive(Debug, Clone)]
struct Raw {
    format: Format,
    bytes: Vec<u8>,
    /// Byte offset of the first vertex record (binary formats).
    vertex_start: usize,
    stride: usize,
    /// Byte offset within a record and type of f_dc_0..2 then f_rest_0..M-1.
    colour_fields: Vec<(usize, Ty)>,
}

/// A trained 3DGS scene as stored (pre-activation values).
#[derive(Debug, Clone)]
pub struct GaussianScene {
    /// The file it came from, if any.
    pub source: Option<PathBuf>,
    /// SH degree D (0..=3).
    pub sh_degree: u32,
    /// Means.
    pub positions: Vec<[f32; 3]>,
    /// Opacity logits.
    pub opacity: Vec<f32>,
    /// Log scales.
    pub scales: Vec<[f32; 3]>,
    /// Unnormalised quaternions (w, x, y, z).
    pub rotations: Vec<[f32; 4]>,
    /// SH coefficients, `[count, (D+1)², 3]` coefficient-major.
    pub sh: Vec<f32>,
    raw: Option<Raw>,
}

/// The standard f_rest counts for degrees 0..3.
const REST_COUNTS: [usize; 4] = [0, 9, 24, 45];

impl GaussianScene {
    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.positions.len()
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }
    /// SH coefficients per channel, (D+1)².
    pub fn sh_coeffs(&self) -> usize {
        ((self.sh_degree + 1) * (self.sh_degree + 1)) as usize
    }

    /// A scene built in memory (no original file; written in the Inria layout).
    pub fn new(
        sh_degree: u32,
        positions: Vec<[f32; 3]>,
        opacity: Vec<f32>,
        scales: Vec<[f32; 3]>,
        rotations: Vec<[f32; 4]>,
        sh: Vec<f32>,
    ) -> GaussianScene {
        let n = positions.len();
        let k = ((sh_degree + 1) * (sh_degree + 1)) as usize;
        assert!(sh_degree <= 3, "SH degree {sh_degree} > 3");
        assert!(
            opacity.len() == n && scales.len() == n && rotations.len() == n && sh.len() == n * k * 3,
            "GaussianScene::new: arrays of different lengths"
        );
        GaussianScene { source: None, sh_degree, positions, opacity, scales, rotations, sh, raw: None }
    }

    /// The file's bytes with the colour fields replaced by `self.sh`; everything else is
    /// the original bytes. Scenes without an original binary file (built in memory, or
    /// read from ASCII) are written fresh in the Inria binary little-endian layout.
    pub fn to_ply_bytes(&self) -> std::result::Result<Vec<u8>, String> {
        let k = self.sh_coeffs();
        match &self.raw {
            Some(raw) if raw.format != Format::Ascii => {
                let mut out = raw.bytes.clone();
                let le = raw.format == Format::BinaryLe;
                for i in 0..self.len() {
                    let rec = raw.vertex_start + i * raw.stride;
                    for (f, &(off, ty)) in raw.colour_fields.iter().enumerate() {
                        let v = self.sh[(i * k + colour_coeff(f, k)) * 3 + colour_channel(f, k)];
                        let dst = &mut out[rec + off..rec + off + ty.size()];
                        match (ty, le) {
                            (Ty::F32, true) => dst.copy_from_slice(&v.to_le_bytes()),
                            (Ty::F32, false) => dst.copy_from_slice(&v.to_be_bytes()),
                            (Ty::F64, true) => dst.copy_from_slice(&(v as f64).to_le_bytes()),
                            (Ty::F64, false) => dst.copy_from_slice(&(v as f64).to_be_bytes()),
                            _ => return Err(format!("colour field {f} is stored as {ty:?}, not float or double")),
                        }
                    }
                }
                Ok(out)
            }
            _ => Ok(self.fresh_ply_bytes()),
        }
    }

    fn fresh_ply_bytes(&self) -> Vec<u8> {
        let k = self.sh_coeffs();
        let rest = 3 * (k - 1);
        let mut h = format!("ply\nformat binary_little_endian 1.0\nelement vertex {}\n", self.len());
        let mut names: Vec<String> = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"].map(String::from).to_vec();
        names.extend((0..rest).map(|i| format!("f_rest_{i}")));
        names.extend(["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"].map(String::from));
        for n in &names {
            h += &format!("property float {n}\n");
        }
        h += "end_header\n";
        let mut out = h.into_bytes();
        out.reserve(self.len() * names.len() * 4);
        for i in 0..self.len() {
            let mut rec: Vec<f32> = self.positions[i].to_vec();
            rec.extend([0.0; 3]);
            for f in 0..3 + rest {
                rec.push(self.sh[(i * k + colour_coeff(f, k)) * 3 + colour_channel(f, k)]);
            }
            rec.push(self.opacity[i]);
            rec.extend(self.scales[i]);
            rec.extend(self.rotations[i]);
            for v in rec {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }

    /// Writes the scene (through a temporary file and a rename).
    pub fn write_ply(&self, path: &Path) -> Result<()> {
        let bytes = self.to_ply_bytes().map_err(|p| SceneError::bad(path, p))?;
        Ok(write_atomic(path, &bytes)?)
    }
}

/// Colour field f (0..3 = f_dc_c, then f_rest channel-major) → SH coefficient index.
fn colour_coeff(f: usize, k: usize) -> usize {
    if f < 3 {
        0
    } else {
        1 + (f - 3) % (k - 1)
    }
}
/// Colour field f → channel.
fn colour_channel(f: usize, k: usize) -> usize {
    if f < 3 {
        f
    } else {
        (f - 3) / (k - 1)
    }
}

struct Header {
    format: Format,
    elements: Vec<Element>,
    body_start: usize,
}

fn parse_header(path: &Path, bytes: &[u8]) -> Result<Header> {
    let bad = |p: String| SceneError::bad(path, p);
    if !bytes.starts_with(b"ply") {
        return Err(bad("not a PLY file (it does not start with 'ply')".into()));
    }
    let end = find(bytes, b"end_header").ok_or_else(|| bad("no 'end_header' line: not a PLY file, or truncated".into()))?;
    let mut body_start = end + b"end_header".len();
    if bytes.get(body_start) == Some(&b'\r') {
        body_start += 1;
    }
    if bytes.get(body_start) != Some(&b'\n') {
        return Err(bad("'end_header' is not followed by a newline".into()));
    }
    body_start += 1;
    let text = std::str::from_utf8(&bytes[..end]).map_err(|_| bad("the header is not text".into()))?;
    let mut format = None;
    let mut elements: Vec<Element> = vec![];
    for (ln, line) in text.lines().enumerate().skip(1) {
        let w: Vec<&str> = line.split_whitespace().collect();
        let lerr = |p: &str| bad(format!("header line {}: {p}: '{line}'", ln + 1));
        match w.first().copied() {
            None | Some("comment") | Some("obj_info") => {}
            Some("format") => {
                format = Some(match w.get(1).copied() {
                    Some("binary_little_endian") => Format::BinaryLe,
                    Some("binary_big_endian") => Format::BinaryBe,
                    Some("ascii") => Format::Ascii,
                    _ => return Err(lerr("unknown format")),
                })
            }
            Some("element") => {
                let (Some(name), Some(count)) = (w.get(1), w.get(2).and_then(|c| c.parse::<usize>().ok())) else {
                    return Err(lerr("malformed element line"));
                };
                elements.push(Element { name: name.to_string(), count, props: vec![], has_list: false, stride: 0 });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or_else(|| lerr("property before any element"))?;
                if w.get(1) == Some(&"list") {
                    el.has_list = true;
                    continue;
                }
                let (Some(ty), Some(name)) = (w.get(1).and_then(|t| Ty::parse(t)), w.get(2)) else {
                    return Err(lerr("malformed property line or unknown type"));
                };
                if el.props.iter().any(|p| p.name == *name) {
                    return Err(lerr("property given twice"));
                }
                el.props.push(Prop { name: name.to_string(), ty, offset: el.stride });
                el.stride += ty.size();
            }
            Some(_) => return Err(lerr("unknown header keyword")),
        }
    }
    let format = format.ok_or_else(|| bad("no 'format' line in the header".into()))?;
    Ok(Header { format, elements, body_start })
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Reads a 3DGS PLY.
pub fn read_ply(path: &Path) -> Result<GaussianScene> {
    let bytes = read_file(path)?;
    parse_ply(path, bytes)
}

/// Parses PLY bytes; `path` only names the file in errors.
pub fn parse_ply(path: &Path, bytes: Vec<u8>) -> Result<GaussianScene> {
    let bad = |p: String| SceneError::bad(path, p);
    let h = parse_header(path, &bytes)?;
    let vi = h.elements.iter().position(|e| e.name == "vertex").ok_or_else(|| bad("no 'element vertex' in the header".into()))?;
    let v = &h.elements[vi];
    if v.has_list {
        return Err(bad("the vertex element has a list property; a 3DGS PLY has only scalars".into()));
    }
    if v.count == 0 {
        return Err(bad("the header declares 0 vertices: no Gaussians".into()));
    }
    let by_name: HashMap<&str, usize> = v.props.iter().enumerate().map(|(i, p)| (p.name.as_str(), i)).collect();
    let need = |n: &str| by_name.get(n).copied().ok_or_else(|| bad(format!("missing vertex property '{n}'")));
    let mut base = vec![];
    for n in ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"] {
        base.push(need(n)?);
    }
    let rest = v.props.iter().filter(|p| p.name.starts_with("f_rest_")).count();
    let degree = REST_COUNTS
        .iter()
        .position(|&c| c == rest)
        .ok_or_else(|| bad(format!("{rest} f_rest properties: a 3DGS PLY has 0, 9, 24 or 45 (SH degree 0 to 3)")))?;
    let mut rest_idx = vec![];
    for i in 0..rest {
        rest_idx.push(need(&format!("f_rest_{i}"))?);
    }
    let k = (degree + 1) * (degree + 1);
    let n = v.count;
    let ncols = v.props.len();
    // One row of f64 values per vertex, then validated and moved into the scene.
    let mut rows: Vec<f64> = Vec::new();
    let mut vertex_start = 0;
    match h.format {
        Format::Ascii => {
            let text = std::str::from_utf8(&bytes[h.body_start..]).map_err(|_| bad("ASCII body is not text".into()))?;
            let mut lines = text.lines().filter(|l| !l.trim().is_empty());
            for e in &h.elements[..vi] {
                for _ in 0..e.count {
                    lines.next().ok_or_else(|| bad(format!("truncated: element '{}' ends early", e.name)))?;
                }
            }
            rows.reserve(n * ncols);
            for i in 0..n {
                let line = lines.next().ok_or_else(|| bad(format!("truncated: the header declares {n} vertices, the file holds {i}")))?;
                let vals: Vec<&str> = line.split_whitespace().collect();
                if vals.len() != ncols {
                    return Err(bad(format!("vertex {i} has {} values, the header declares {ncols} properties", vals.len())));
                }
                for (j, s) in vals.iter().enumerate() {
                    let x: f64 = s.parse().map_err(|_| bad(format!("vertex {i}: '{s}' is not a number ({})", v.props[j].name)))?;
                    rows.push(x);
                }
            }
            if vi + 1 == h.elements.len() && lines.next().is_some() {
                return Err(bad(format!("more data after the {n} vertices the header declares: wrong vertex count?")));
            }
        }
        Format::BinaryLe | Format::BinaryBe => {
            let le = h.format == Format::BinaryLe;
            let mut off = h.body_start;
            for e in &h.elements[..vi] {
                if e.has_list {
                    return Err(bad(format!("element '{}' before the vertices has a list property; not supported", e.name)));
                }
                off = off.saturating_add(e.count.saturating_mul(e.stride));
            }
            vertex_start = off;
            let avail = bytes.len().saturating_sub(off);
            let need_bytes = n.checked_mul(v.stride).ok_or_else(|| bad("vertex count overflows".into()))?;
            if avail < need_bytes {
                return Err(bad(format!(
                    "truncated: the header declares {n} vertices of {} bytes, the data holds {} complete ones",
                    v.stride,
                    avail / v.stride.max(1)
                )));
            }
            if vi + 1 == h.elements.len() && avail > need_bytes {
                return Err(bad(format!(
                    "{} bytes after the {n} vertices the header declares: wrong vertex count, or a mislabelled ASCII file?",
                    avail - need_bytes
                )));
            }
            rows.reserve(n * ncols);
            for i in 0..n {
                let rec = &bytes[off + i * v.stride..off + (i + 1) * v.stride];
                for p in &v.props {
                    rows.push(p.ty.decode(&rec[p.offset..], le));
                }
            }
        }
    }
    let get = |i: usize, c: usize| -> Result<f32> {
        let x = rows[i * ncols + c];
        if !x.is_finite() || (x as f32).is_infinite() {
            return Err(bad(format!("vertex {i}: property '{}' is {x} (not finite)", v.props[c].name)));
        }
        Ok(x as f32)
    };
    let mut s = GaussianScene {
        source: Some(path.to_path_buf()),
        sh_degree: degree as u32,
        positions: Vec::with_capacity(n),
        opacity: Vec::with_capacity(n),
        scales: Vec::with_capacity(n),
        rotations: Vec::with_capacity(n),
        sh: vec![0.0; n * k * 3],
        raw: None,
    };
    for i in 0..n {
        s.positions.push([get(i, base[0])?, get(i, base[1])?, get(i, base[2])?]);
        for c in 0..3 {
            s.sh[(i * k) * 3 + c] = get(i, base[3 + c])?;
        }
        s.opacity.push(get(i, base[6])?);
        s.scales.push([get(i, base[7])?, get(i, base[8])?, get(i, base[9])?]);
        s.rotations.push([get(i, base[10])?, get(i, base[11])?, get(i, base[12])?, get(i, base[13])?]);
        for (f, &c) in rest_idx.iter().enumerate() {
            s.sh[(i * k + colour_coeff(f + 3, k)) * 3 + colour_channel(f + 3, k)] = get(i, c)?;
        }
        let q = s.rotations[i];
        if q.iter().all(|&x| x == 0.0) {
            return Err(bad(format!("vertex {i}: the rotation quaternion is zero")));
        }
    }
    let colour_fields = base[3..6].iter().chain(&rest_idx).map(|&c| (v.props[c].offset, v.props[c].ty)).collect();
    s.raw = Some(Raw { format: h.format, bytes, vertex_start, stride: v.stride, colour_fields });
    Ok(s)
}
