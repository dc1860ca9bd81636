//! Scene and camera readers: round trips, the real files in tests/fixtures/real, and
//! every bad-input case (an error naming the file and the problem, never a panic).
use dstyle_vk::scene::colmap::read_colmap;
use dstyle_vk::scene::demo::{demo_cameras, demo_scene};
use dstyle_vk::scene::ply::parse_ply;
use dstyle_vk::scene::{load_cameras, read_cameras_json, read_ply, resolve_scene, select_cameras, write_cameras_json, Camera};
use std::path::{Path, PathBuf};

/// Files written by other tools (provenance: tests/fixtures/README.md).
const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/real");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dstyle-scene-tests-{}", std::process::id())).join(name);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A PLY with the given property names (all float) and rows, in a format.
fn make_ply(format: &str, names: &[&str], rows: &[Vec<f32>]) -> Vec<u8> {
    let mut h = format!("ply\nformat {format} 1.0\ncomment test\nelement vertex {}\n", rows.len());
    for n in names {
        h += &format!("property float {n}\n");
    }
    h += "end_header\n";
    let mut out = h.into_bytes();
    for r in rows {
        match format {
            "ascii" => out.extend(format!("{}\n", r.iter().map(|v| format!("{v:?}")).collect::<Vec<_>>().join(" ")).bytes()),
            "binary_big_endian" => r.iter().for_each(|v| out.extend(v.to_be_bytes())),
            _ => r.iter().for_each(|v| out.extend(v.to_le_bytes())),
        }
    }
    out
}

const BASE: [&str; 14] =
    ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"];

fn rows(n: usize) -> Vec<Vec<f32>> {
    (0..n).map(|i| (0..14).map(|j| if j == 10 { 1.0 } else { (i * 14 + j) as f32 * 0.125 - 3.0 }).collect()).collect()
}

fn expect_err(case: &str, bytes: Vec<u8>, needle: &str) {
    let p = Path::new("/data/case.ply");
    match parse_ply(p, bytes) {
        Ok(_) => panic!("{case}: accepted"),
        Err(e) => {
            let m = e.to_string();
            assert!(m.contains("/data/case.ply") && m.contains(needle), "{case}: message '{m}' lacks the file or '{needle}'");
        }
    }
}

#[test]
fn ply_round_trip_is_bit_identical_and_only_colours_change() {
    let dir = tmp("roundtrip");
    let s = demo_scene(5000);
    let p = dir.join("demo.ply");
    s.write_ply(&p).unwrap();
    let orig = std::fs::read(&p).unwrap();
    let r = read_ply(&p).unwrap();
    assert_eq!((r.len(), r.sh_degree), (s.len(), 3));
    assert!(r.sh == s.sh && r.positions == s.positions && r.rotations == s.rotations, "values changed on reading");
    assert!(r.to_ply_bytes().unwrap() == orig, "unchanged scene not written back bit-identical");
    // Change every colour: only colour bytes may differ; the values read back are the new ones.
    let mut m = r.clone();
    m.sh.iter_mut().for_each(|v| *v = -*v * 0.5 + 0.25);
    let out = m.to_ply_bytes().unwrap();
    assert_eq!(out.len(), orig.len());
    let header = orig.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let stride = 62 * 4;
    for (i, (a, b)) in orig.iter().zip(&out).enumerate() {
        let field = (i.saturating_sub(header) % stride) / 4;
        let colour = i >= header && (6..54).contains(&field);
        assert!(colour || a == b, "byte {i} (field {field}) outside the colours changed");
    }
    let back = parse_ply(&p, out).unwrap();
    assert!(back.sh == m.sh, "colours read back differ from those written");
}

#[test]
fn real_donut_ply_reads_in_its_own_property_order_and_round_trips() {
    let p = Path::new(REAL).join("donut_mipsplatting_fused.ply");
    let s = read_ply(&p).unwrap();
    assert_eq!((s.len(), s.sh_degree, s.sh_coeffs()), (45_624, 0, 1));
    let c: [f64; 3] = [0, 1, 2].map(|k| s.positions.iter().map(|q| q[k] as f64).sum::<f64>() / s.len() as f64);
    assert!((c[0] - 0.004).abs() < 0.03 && (c[1] - 0.014).abs() < 0.03 && (c[2] - 0.05).abs() < 0.03, "centre {c:?}");
    assert!(s.to_ply_bytes().unwrap() == std::fs::read(&p).unwrap(), "round trip of the real file differs");
}

#[test]
fn real_cameras_json_reads() {
    let p = Path::new(REAL).join("mipnerf360_616x409_cameras.json");
    let cams = read_cameras_json(&p).unwrap();
    assert_eq!(cams.len(), 193);
    assert_eq!((cams[0].width, cams[0].height, cams[0].img_name.as_str()), (616, 409, "_DSC8679"));
    let half = cams[0].scaled(0.5);
    assert_eq!((half.width, half.height), (308, 205));
    assert!((half.fx - cams[0].fx * 308.0 / 616.0).abs() < 1e-9);
    let sel = select_cameras(&cams, "2,0..2,_DSC8679").unwrap();
    assert_eq!(sel.iter().map(|c| c.id).collect::<Vec<_>>(), vec![2, 0, 1, 0]);
    assert!(select_cameras(&cams, "500").unwrap_err().contains("500"));
    assert!(select_cameras(&cams, "nope").unwrap_err().contains("nope"));
}

#[test]
fn ply_formats_and_orders_the_format_allows_are_read_correctly() {
    let r = rows(5);
    let le = parse_ply(Path::new("le.ply"), make_ply("binary_little_endian", &BASE, &r)).unwrap();
    let be = parse_ply(Path::new("be.ply"), make_ply("binary_big_endian", &BASE, &r)).unwrap();
    let ascii = parse_ply(Path::new("a.ply"), make_ply("ascii", &BASE, &r)).unwrap();
    // Reversed property order: the same scene.
    let rev_names: Vec<&str> = BASE.iter().rev().copied().collect();
    let rev_rows: Vec<Vec<f32>> = r.iter().map(|x| x.iter().rev().copied().collect()).collect();
    let rev = parse_ply(Path::new("rev.ply"), make_ply("binary_little_endian", &rev_names, &rev_rows)).unwrap();
    for (what, s) in [("big endian", &be), ("ascii", &ascii), ("reordered", &rev)] {
        assert!(
            s.positions == le.positions && s.sh == le.sh && s.opacity == le.opacity && s.scales == le.scales && s.rotations == le.rotations,
            "{what} differs"
        );
    }
    assert_eq!(le.positions[1], [11.0 * 0.125 - 3.0 + 0.125 * 3.0, 14.0 * 0.125 - 3.0 + 0.125, 14.0 * 0.125 - 3.0 + 0.25]);
    // Big endian writes back in big endian, bit-identical.
    let bytes = make_ply("binary_big_endian", &BASE, &r);
    assert!(parse_ply(Path::new("be.ply"), bytes.clone()).unwrap().to_ply_bytes().unwrap() == bytes);
    // Degree 1 from 9 f_rest, channel-major: f_rest_0..2 are R's coefficients 1..3.
    let mut names: Vec<String> = BASE.iter().map(|s| s.to_string()).collect();
    names.extend((0..9).map(|i| format!("f_rest_{i}")));
    let nr: Vec<&str> = names.iter().map(String::as_str).collect();
    let rr: Vec<Vec<f32>> = r.iter().map(|x| x.iter().copied().chain((0..9).map(|i| 100.0 + i as f32)).collect()).collect();
    let d1 = parse_ply(Path::new("d1.ply"), make_ply("binary_little_endian", &nr, &rr)).unwrap();
    assert_eq!(d1.sh_degree, 1);
    // sh[(k) * 3 + c]: coefficient 1 of G is f_rest_3, coefficient 3 of B is f_rest_8.
    assert_eq!((d1.sh[3 + 1], d1.sh[3 * 3 + 2]), (103.0, 108.0));
}

#[test]
fn bad_ply_files_get_errors_naming_file_and_problem() {
    let good = make_ply("binary_little_endian", &BASE, &rows(4));
    let mut t = good.clone();
    t.truncate(good.len() - 7);
    expect_err("truncated", t, "truncated");
    expect_err("header only", good[..good.len() - 4 * 14 * 4].to_vec(), "truncated");
    let more = String::from_utf8_lossy(&good).replacen("element vertex 4", "element vertex 5", 1);
    let mut m = good.clone();
    m.splice(..more.find("end_header").unwrap(), more.as_bytes()[..more.find("end_header").unwrap()].iter().copied());
    expect_err("count too high", m, "truncated");
    let fewer = good.windows(16).position(|w| w == b"element vertex 4").unwrap();
    let mut f = good.clone();
    f[fewer + 15] = b'3';
    expect_err("count too low", f, "bytes after");
    let mut names = BASE.to_vec();
    names[6] = "opacitx";
    expect_err("missing property", make_ply("binary_little_endian", &names, &rows(4)), "missing vertex property 'opacity'");
    let mut nan = rows(4);
    nan[2][8] = f32::NAN;
    expect_err("NaN", make_ply("binary_little_endian", &BASE, &nan), "vertex 2: property 'scale_1'");
    let mut inf = rows(4);
    inf[3][0] = f32::INFINITY;
    expect_err("Inf", make_ply("ascii", &BASE, &inf), "not finite");
    let mut names: Vec<String> = BASE.iter().map(|s| s.to_string()).collect();
    names.extend((0..5).map(|i| format!("f_rest_{i}")));
    let nr: Vec<&str> = names.iter().map(String::as_str).collect();
    let rr: Vec<Vec<f32>> = rows(2).into_iter().map(|x| x.into_iter().chain([0.0; 5]).collect()).collect();
    expect_err("odd f_rest count", make_ply("binary_little_endian", &nr, &rr), "5 f_rest");
    expect_err("not a PLY", b"hello world".to_vec(), "not a PLY");
    expect_err("empty", vec![], "not a PLY");
    expect_err("no end_header", b"ply\nformat ascii 1.0\n".to_vec(), "end_header");
    expect_err("zero vertices", make_ply("binary_little_endian", &BASE, &[]), "0 vertices");
    let mut zero_q = rows(3);
    zero_q[1][10..14].fill(0.0);
    expect_err("zero quaternion", make_ply("binary_little_endian", &BASE, &zero_q), "quaternion");
    let a = String::from_utf8(make_ply("ascii", &BASE, &rows(2))).unwrap().replace("0.125", "zebra");
    expect_err("ascii garbage", a.into_bytes(), "not a number");
    let bad_fmt = String::from_utf8_lossy(&good).replacen("binary_little_endian", "binary_middle_endian", 1);
    expect_err("unknown format", bad_fmt.as_bytes().to_vec(), "unknown format");
    // Every prefix of a valid file fails cleanly (no panic, the file named).
    for cut in (0..good.len()).step_by(13) {
        assert!(parse_ply(Path::new("/data/case.ply"), good[..cut].to_vec()).is_err(), "prefix {cut} accepted");
    }
    let e = read_ply(Path::new("/nonexistent/x.ply")).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/x.ply"), "{e}");
}

fn write_colmap_txt(dir: &Path, cams: &[Camera], model: &str) {
    let mut c = String::from("# Camera list\n");
    let mut im = String::from("# Image list\n");
    for (i, cam) in cams.iter().enumerate() {
        match model {
            "SIMPLE_PINHOLE" => c += &format!("{} SIMPLE_PINHOLE {} {} {} 10 10\n", i + 1, cam.width, cam.height, cam.fx),
            "PINHOLE" => c += &format!("{} PINHOLE {} {} {} {} 10 10\n", i + 1, cam.width, cam.height, cam.fx, cam.fy),
            m => c += &format!("{} {m} {} {} {} 10 10 0.1\n", i + 1, cam.width, cam.height, cam.fx),
        }
        let (q, t) = pose(cam);
        im += &format!("{} {} {} {} {} {} {} {} {} {}.png\n\n", i + 1, q[0], q[1], q[2], q[3], t[0], t[1], t[2], i + 1, cam.img_name);
    }
    std::fs::write(dir.join("cameras.txt"), c).unwrap();
    std::fs::write(dir.join("images.txt"), im).unwrap();
}

/// COLMAP pose (world-to-camera quaternion w,x,y,z and translation) of a camera.
fn pose(cam: &Camera) -> ([f64; 4], [f64; 3]) {
    let (r, t) = cam.world_to_camera();
    // Rows of R: glam matrices are column-major.
    let (r, t) = (r.transpose().to_cols_array_2d(), t.to_array());
    let w = (1.0 + r[0][0] + r[1][1] + r[2][2]).max(1e-12).sqrt() / 2.0;
    ([w, (r[2][1] - r[1][2]) / (4.0 * w), (r[0][2] - r[2][0]) / (4.0 * w), (r[1][0] - r[0][1]) / (4.0 * w)], t)
}

fn write_colmap_bin(dir: &Path, cams: &[Camera], model_id: i32) {
    let mut c = (cams.len() as u64).to_le_bytes().to_vec();
    let mut im = (cams.len() as u64).to_le_bytes().to_vec();
    for (i, cam) in cams.iter().enumerate() {
        c.extend((i as i32 + 1).to_le_bytes());
        c.extend(model_id.to_le_bytes());
        c.extend((cam.width as u64).to_le_bytes());
        c.extend((cam.height as u64).to_le_bytes());
        let params: Vec<f64> = if model_id == 1 { vec![cam.fx, cam.fy, 10.0, 10.0] } else { vec![cam.fx, 10.0, 10.0, 0.1] };
        params.iter().for_each(|p| c.extend(p.to_le_bytes()));
        let (q, t) = pose(cam);
        im.extend((i as i32 + 1).to_le_bytes());
        q.iter().chain(&t).for_each(|v| im.extend(v.to_le_bytes()));
        im.extend((i as i32 + 1).to_le_bytes());
        im.extend(format!("{}.jpg\0", cam.img_name).bytes());
        im.extend(2u64.to_le_bytes());
        for _ in 0..2 {
            im.extend(1.5f64.to_le_bytes());
            im.extend(2.5f64.to_le_bytes());
            im.extend((-1i64).to_le_bytes());
        }
    }
    std::fs::write(dir.join("cameras.bin"), c).unwrap();
    std::fs::write(dir.join("images.bin"), im).unwrap();
}

fn same_cameras(a: &[Camera], b: &[Camera]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert_eq!((x.width, x.height, &x.img_name), (y.width, y.height, &y.img_name));
        let close = |p: f64, q: f64| (p - q).abs() < 1e-6;
        assert!(close(x.fx, y.fx) && close(x.fy, y.fy), "focal {} {} vs {} {}", x.fx, x.fy, y.fx, y.fy);
        assert!(x.position.iter().zip(&y.position).all(|(p, q)| close(*p, *q)), "{:?} vs {:?}", x.position, y.position);
        assert!(x.rotation.iter().flatten().zip(y.rotation.iter().flatten()).all(|(p, q)| close(*p, *q)));
    }
}

#[test]
fn colmap_text_and_binary_models_match_the_cameras_they_encode() {
    let mut cams = demo_cameras(5, 64, 48);
    for c in &mut cams {
        c.fy = c.fx * 1.01;
    }
    let d = tmp("colmap_txt");
    write_colmap_txt(&d, &cams, "PINHOLE");
    same_cameras(&read_colmap(&d).unwrap(), &cams);
    let d = tmp("colmap_bin/sparse/0");
    write_colmap_bin(&d, &cams, 1);
    // Found through the dataset folder too.
    same_cameras(&load_cameras(d.parent().unwrap().parent().unwrap()).unwrap(), &cams);
    let simple: Vec<Camera> = demo_cameras(3, 32, 32);
    let d = tmp("colmap_simple");
    write_colmap_txt(&d, &simple, "SIMPLE_PINHOLE");
    same_cameras(&read_colmap(&d).unwrap(), &simple);
}

#[test]
fn colmap_distorted_and_broken_models_are_refused_clearly() {
    let cams = demo_cameras(2, 32, 32);
    let d = tmp("colmap_opencv");
    write_colmap_txt(&d, &cams, "SIMPLE_RADIAL");
    let e = read_colmap(&d).unwrap_err().to_string();
    assert!(e.contains("SIMPLE_RADIAL") && e.contains("undistort") && e.contains("cameras.txt"), "{e}");
    let d = tmp("colmap_bin_radial");
    write_colmap_bin(&d, &cams, 2);
    let e = read_colmap(&d).unwrap_err().to_string();
    assert!(e.contains("SIMPLE_RADIAL") && e.contains("undistort"), "{e}");
    let d = tmp("colmap_trunc");
    write_colmap_bin(&d, &cams, 1);
    let b = std::fs::read(d.join("images.bin")).unwrap();
    for cut in [0, 5, 40, b.len() - 3] {
        std::fs::write(d.join("images.bin"), &b[..cut]).unwrap();
        let e = read_colmap(&d).unwrap_err().to_string();
        assert!(e.contains("images.bin"), "cut {cut}: {e}");
    }
}

#[test]
fn cameras_json_round_trip_and_bad_files() {
    let d = tmp("json");
    let cams = demo_cameras(4, 100, 50);
    let p = d.join("cameras.json");
    write_cameras_json(&p, &cams).unwrap();
    assert_eq!(read_cameras_json(&p).unwrap(), cams);
    for (case, text, needle) in [
        ("not json", "{{{", "not an Inria cameras.json"),
        ("empty list", "[]", "no cameras"),
        ("missing field", r#"[{"id":0,"img_name":"a","width":4,"height":4,"position":[0,0,0],"fx":1,"fy":1}]"#, "rotation"),
        (
            "bad rotation",
            r#"[{"id":0,"img_name":"a","width":4,"height":4,"position":[0,0,0],"rotation":[[2,0,0],[0,1,0],[0,0,1]],"fx":1,"fy":1}]"#,
            "not a rotation",
        ),
        (
            "zero focal",
            r#"[{"id":0,"img_name":"a","width":4,"height":4,"position":[0,0,0],"rotation":[[1,0,0],[0,1,0],[0,0,1]],"fx":0,"fy":1}]"#,
            "focal",
        ),
    ] {
        let f = d.join(format!("{}.json", case.replace(' ', "_")));
        std::fs::write(&f, text).unwrap();
        let e = read_cameras_json(&f).unwrap_err().to_string();
        assert!(e.contains(f.to_str().unwrap()) && e.contains(needle), "{case}: {e}");
    }
}

#[test]
fn output_folder_picks_the_highest_iteration() {
    let d = tmp("outfolder");
    let s = demo_scene(100);
    for it in [7000, 30000, 900] {
        let p = d.join(format!("point_cloud/iteration_{it}"));
        std::fs::create_dir_all(&p).unwrap();
        s.write_ply(&p.join("point_cloud.ply")).unwrap();
    }
    write_cameras_json(&d.join("cameras.json"), &demo_cameras(2, 8, 8)).unwrap();
    let r = resolve_scene(&d).unwrap();
    assert!(r.ply.ends_with("point_cloud/iteration_30000/point_cloud.ply"), "{:?}", r.ply);
    assert_eq!(r.cameras.unwrap(), d.join("cameras.json"));
    let e = resolve_scene(&tmp("empty_folder")).unwrap_err().to_string();
    assert!(e.contains("not a 3DGS output folder"), "{e}");
}

#[test]
fn demo_scene_is_deterministic() {
    let a = demo_scene(3000).to_ply_bytes().unwrap();
    let b = demo_scene(3000).to_ply_bytes().unwrap();
    assert!(a == b);
    assert_eq!(demo_scene(3000).len(), 3000);
}
