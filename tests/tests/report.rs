//! Run report pictures: the loss CSV round trip, the loss plot (size, curves where the data
//! puts them, axis choice, labels), and the before/after contact sheet.
use dstyle_vk::render::RenderedView;
use dstyle_vk::report::{
    before_after_sheet, draw_text, loss_plot, read_loss_csv, text_width, write_before_after_sheet, write_loss_csv, write_loss_png, LossRow,
    PlotLayout, YScale, CONTENT_COLOUR, LOSS_COLOUR, SHEET_THUMB_WIDTH, STYLE_COLOUR,
};
use image::RgbImage;
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dstyle-report-tests-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

/// A decreasing run: the style term falls from 8 to ~0.01, content from 0.9 to 0.3.
fn decreasing(n: u64) -> Vec<LossRow> {
    (0..n)
        .map(|i| {
            let t = i as f64;
            let style = 8.0 * (-t / 60.0).exp() + 0.01;
            let content = 0.3 + 0.6 * (-t / 100.0).exp();
            LossRow { iteration: i, loss: style + 0.1 * content, loss_style: style, loss_content: content, seconds: t * 0.25 }
        })
        .collect()
}

#[test]
fn loss_csv_round_trips_bit_for_bit() {
    let mut rows = decreasing(50);
    rows[3].loss = 0.1 + 0.2;
    rows[4].loss_style = 1e-300;
    rows[5].loss_content = f64::NAN;
    rows[6].seconds = 123456.789012345;
    let p = tmp("loss.csv");
    write_loss_csv(&p, &rows).unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    assert!(text.starts_with("iteration,loss,loss_style,loss_content,seconds\n"), "{text}");
    assert_eq!(text.lines().count(), 51);
    let back = read_loss_csv(&p).unwrap();
    assert_eq!(back.len(), rows.len());
    for (a, b) in rows.iter().zip(&back) {
        let bits = |r: &LossRow| [r.loss, r.loss_style, r.loss_content, r.seconds].map(f64::to_bits);
        assert_eq!((a.iteration, bits(a)), (b.iteration, bits(b)));
    }
    std::fs::write(&p, "iter,loss\n0,1\n").unwrap();
    let e = read_loss_csv(&p).unwrap_err().to_string();
    assert!(e.contains("loss.csv") && e.contains("not a loss CSV"), "{e}");
    std::fs::write(&p, "iteration,loss,loss_style,loss_content,seconds\n0,1,2,3,4\n1,x,2,3,4\n").unwrap();
    let e = read_loss_csv(&p).unwrap_err().to_string();
    assert!(e.contains("line 3") && e.contains("not a number"), "{e}");
}

fn is(img: &RgbImage, x: i64, y: i64, c: [u8; 3]) -> bool {
    x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() && img.get_pixel(x as u32, y as u32).0 == c
}

/// Some pixel of colour `c` within `r` pixels of (x, y).
fn near(img: &RgbImage, (x, y): (f64, f64), c: [u8; 3], r: i64) -> bool {
    let (x, y) = (x.round() as i64, y.round() as i64);
    (-r..=r).any(|dy| (-r..=r).any(|dx| is(img, x + dx, y + dy, c)))
}

/// Mean row of colour `c` in column `x`, inside the plot and outside the legend.
fn column_mean_y(img: &RgbImage, l: &PlotLayout, x: u32, c: [u8; 3]) -> Option<f64> {
    let ys: Vec<u32> = (l.plot[1]..=l.plot[3])
        .filter(|&y| !(x >= l.legend[0] && x <= l.legend[2] && y >= l.legend[1] && y <= l.legend[3]))
        .filter(|&y| img.get_pixel(x, y).0 == c)
        .collect();
    (!ys.is_empty()).then(|| ys.iter().sum::<u32>() as f64 / ys.len() as f64)
}

#[test]
fn loss_plot_puts_the_curves_where_the_data_says() {
    let rows = decreasing(301);
    let p = tmp("loss.png");
    write_loss_png(&p, &rows, 640, 400).unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (640, 400));
    let (mem, l) = loss_plot(&rows, 640, 400, YScale::Auto).unwrap();
    assert_eq!(mem.as_raw(), img.as_raw(), "the PNG is the drawn plot");
    // 8 down to 0.01 spans almost three decades: a log axis by default.
    assert!(l.log_y && l.y_range[0] <= 0.01 && l.y_range[1] >= 8.1, "{l:?}");
    assert!(l.x_range[0] <= 0.0 && l.x_range[1] >= 300.0, "{l:?}");
    // Every series passes through its first, middle and last points.
    for (name, colour, get) in [
        ("style", STYLE_COLOUR, (|r: &LossRow| r.loss_style) as fn(&LossRow) -> f64),
        ("content", CONTENT_COLOUR, |r: &LossRow| r.loss_content),
    ] {
        for r in [&rows[0], &rows[150], &rows[300]] {
            let px = l.to_pixel(r.iteration as f64, get(r));
            assert!(near(&img, px, colour, 2), "{name} at iteration {}: no curve pixel near {px:?}", r.iteration);
        }
    }
    // Decreasing data: a curve's left end is higher on the image than its right end (the
    // style curve runs under the total's at the start, so the total and content are used).
    for (name, colour) in [("loss", LOSS_COLOUR), ("content", CONTENT_COLOUR)] {
        let first = column_mean_y(&img, &l, l.plot[0] + 2, colour).unwrap();
        let last = column_mean_y(&img, &l, l.plot[2] - 2, colour).unwrap();
        assert!(first + 20.0 < last, "{name}: left end at row {first}, right end at {last}");
    }
    // The total is drawn on top of the others.
    let px = l.to_pixel(0.0, rows[0].loss);
    assert!(near(&img, px, LOSS_COLOUR, 2));
    // The legend shows all three colours; tick labels are drawn left of and below the plot.
    let legend_has = |c: [u8; 3]| (l.legend[1]..=l.legend[3]).any(|y| (l.legend[0]..=l.legend[2]).any(|x| img.get_pixel(x, y).0 == c));
    assert!(legend_has(STYLE_COLOUR) && legend_has(CONTENT_COLOUR) && legend_has(LOSS_COLOUR));
    let dark = |x0: u32, x1: u32, y0: u32, y1: u32| {
        (y0..y1).flat_map(|y| (x0..x1).map(move |x| (x, y))).filter(|&(x, y)| img.get_pixel(x, y).0[0] < 60).count()
    };
    assert!(dark(0, l.plot[0] - 6, l.plot[1], l.plot[3]) > 50, "no y tick labels");
    assert!(dark(l.plot[0], l.plot[2], l.plot[3] + 7, 400) > 50, "no x tick labels");
}

#[test]
fn loss_plot_axis_choice_and_odd_data() {
    // A narrow range stays linear; ticks cover the data.
    let rows: Vec<LossRow> = (0..20)
        .map(|i| LossRow { iteration: i * 10, loss: 2.0 - i as f64 * 0.01, loss_style: 1.5, loss_content: 1.2, seconds: i as f64 })
        .collect();
    let (_, l) = loss_plot(&rows, 320, 200, YScale::Auto).unwrap();
    assert!(!l.log_y && l.y_range[0] <= 1.2 && l.y_range[1] >= 2.0, "{l:?}");
    let (_, l) = loss_plot(&rows, 320, 200, YScale::Log).unwrap();
    assert!(l.log_y);
    // Non-finite values, a single row, no rows and zero values on a log axis all draw.
    let mut odd = decreasing(10);
    odd[4].loss = f64::NAN;
    odd[5].loss_style = f64::INFINITY;
    odd[6].loss_content = 0.0;
    for rows in [odd.clone(), odd[..1].to_vec(), vec![]] {
        for s in [YScale::Auto, YScale::Linear, YScale::Log] {
            let (img, l) = loss_plot(&rows, 200, 150, s).unwrap();
            assert_eq!(img.dimensions(), (200, 150));
            assert!(l.y_range[0] < l.y_range[1] && l.x_range[0] < l.x_range[1]);
        }
    }
    assert!(loss_plot(&odd, 100, 50, YScale::Auto).is_err());
    let e = write_loss_png(&tmp("tiny.png"), &odd, 10, 10).unwrap_err().to_string();
    assert!(e.contains("tiny.png") && e.contains("10x10"), "{e}");
}

#[test]
fn the_font_draws_digits_and_names_within_their_box() {
    let mut img = RgbImage::new(200, 20);
    let text = "0123456789.-+E VIEW_001";
    draw_text(&mut img, 2, 3, text, 1, [255, 255, 255]);
    let w = text_width(text, 1);
    let lit: Vec<(u32, u32)> = img.enumerate_pixels().filter(|p| p.2 .0[0] == 255).map(|p| (p.0, p.1)).collect();
    assert!(lit.iter().all(|&(x, y)| (2..2 + w).contains(&x) && (3..10).contains(&y)));
    // Every non-space glyph sets some pixels, and different digits differ.
    for i in 0..text.len() as u32 {
        let c = text.as_bytes()[i as usize];
        let n = lit.iter().filter(|&&(x, _)| (2 + 6 * i..2 + 6 * i + 5).contains(&x)).count();
        assert_eq!(n == 0, c == b' ', "glyph '{}' has {n} pixels", c as char);
    }
    let glyph = |i: u32| -> Vec<(u32, u32)> {
        lit.iter().filter(|p| (2 + 6 * i..2 + 6 * i + 5).contains(&p.0)).map(|p| (p.0 - 6 * i, p.1)).collect()
    };
    for a in 0..10 {
        for b in a + 1..10 {
            assert_ne!(glyph(a), glyph(b), "digits {a} and {b} look the same");
        }
    }
}

fn flat(w: u32, h: u32, c: [f32; 3]) -> RenderedView {
    let hw = (w * h) as usize;
    RenderedView { width: w, height: h, colour: c.iter().flat_map(|&v| vec![v; hw]).collect(), depth: vec![1.0; hw] }
}

#[test]
fn before_after_sheet_has_a_row_per_camera_with_downscaled_thumbnails() {
    let before = vec![flat(600, 400, [0.0, 0.0, 1.0]), flat(100, 80, [0.0, 1.0, 0.0]), flat(300, 300, [1.0, 1.0, 0.0])];
    let after = vec![flat(600, 400, [1.0, 0.0, 0.0]), flat(100, 80, [1.0, 0.0, 1.0]), flat(300, 300, [0.0, 1.0, 1.0])];
    let labels = ["view_000", "view_001", "_DSC8679"];
    let (img, cells) = before_after_sheet(&before, &after, &labels, SHEET_THUMB_WIDTH).unwrap();
    assert_eq!(cells.len(), 3);
    let p = tmp("sheet.png");
    write_before_after_sheet(&p, &before, &after, &labels).unwrap();
    let file = image::open(&p).unwrap().to_rgb8();
    assert_eq!(file.dimensions(), img.dimensions());
    assert_eq!(file.as_raw(), img.as_raw());
    // Two columns of at most SHEET_THUMB_WIDTH plus margins; rows below each other.
    assert!(img.width() <= 2 * SHEET_THUMB_WIDTH + 3 * 8, "{}", img.width());
    assert!(cells.windows(2).all(|w| w[0].0[1] < w[1].2[1] && w[1].2[1] < w[1].0[1]), "{cells:?}");
    // Thumbnail sizes: 600x400 -> 256x171, 100x80 kept, 300x300 -> 256x256.
    let sizes = [(256, 171), (100, 80), (256, 256)];
    let rgb = |c: [f32; 3]| c.map(|v| (v * 255.0) as u8);
    for (i, (cell, (w, h))) in cells.iter().zip(sizes).enumerate() {
        for (xy, view) in [(cell.0, &before[i]), (cell.1, &after[i])] {
            let want = rgb([0, 1, 2].map(|c| view.colour[c * (view.width * view.height) as usize]));
            // Inside the thumbnail: its colour; just past its size: not.
            for (x, y) in [(xy[0], xy[1]), (xy[0] + w - 1, xy[1] + h - 1), (xy[0] + w / 2, xy[1] + h / 2)] {
                assert_eq!(img.get_pixel(x, y).0, want, "row {i} at ({x}, {y})");
            }
            if xy[1] + h < img.height() {
                assert_ne!(img.get_pixel(xy[0], xy[1] + h).0, want, "row {i}: thumbnail taller than {h}");
            }
            assert_ne!(img.get_pixel(xy[0] + w, xy[1]).0, want, "row {i}: thumbnail wider than {w}");
        }
        // The camera name is drawn above the row.
        let (lx, ly) = (cell.2[0], cell.2[1]);
        let tw = text_width(labels[i], 2).min(img.width() - lx);
        let lit = (ly..ly + 14).flat_map(|y| (lx..lx + tw).map(move |x| (x, y))).filter(|&(x, y)| img.get_pixel(x, y).0[0] > 200).count();
        assert!(lit > 20, "row {i}: no label pixels");
        assert!(ly + 14 <= cell.0[1]);
    }
    let e = before_after_sheet(&before, &after[..2], &labels, 256).unwrap_err();
    assert!(e.contains("3 before views, 2 after views"), "{e}");
    let e = write_before_after_sheet(&tmp("bad.png"), &before, &after, &labels[..1]).unwrap_err().to_string();
    assert!(e.contains("bad.png") && e.contains("labels"), "{e}");
}
