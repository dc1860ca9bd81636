//! Pictures and tables of a run (docs/method.md §7): the loss curve as CSV and as a PNG line
//! plot, and a before/after contact sheet with one row per camera. Everything is drawn
//! with the `image` crate and a small built-in 5×7 bitmap font (upper case, digits and
//! common punctuation), and written atomically ([`write_atomic`]).
use crate::render::{to_rgb8, write_png, RenderedView};
use crate::scene::{write_atomic, SceneError};
use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One logged iteration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossRow {
    /// Iteration number.
    pub iteration: u64,
    /// Total loss.
    pub loss: f64,
    /// Style term.
    pub loss_style: f64,
    /// Content term.
    pub loss_content: f64,
    /// Seconds since the start of the run.
    pub seconds: f64,
}

/// The CSV header line of [`write_loss_csv`].
pub const CSV_HEADER: &str = "iteration,loss,loss_style,loss_content,seconds";

fn bad(path: &Path, problem: impl Into<String>) -> SceneError {
    SceneError::Bad { file: path.to_path_buf(), problem: problem.into() }
}

/// The CSV text of `rows` (header, then one line per row; floats in Rust's shortest
/// round-trip form, so [`parse_loss_csv`] gives back the same bits; `NaN`/`inf` kept).
pub fn loss_csv(rows: &[LossRow]) -> String {
    let mut s = String::from(CSV_HEADER);
    s.push('\n');
    for r in rows {
        s += &format!("{},{},{},{},{}\n", r.iteration, r.loss, r.loss_style, r.loss_content, r.seconds);
    }
    s
}

/// Writes the loss log as CSV (`iteration,loss,loss_style,loss_content,seconds`).
pub fn write_loss_csv(path: &Path, rows: &[LossRow]) -> Result<(), SceneError> {
    Ok(write_atomic(path, loss_csv(rows).as_bytes())?)
}

/// Parses the CSV [`loss_csv`] writes. `path` only names the file in errors.
pub fn parse_loss_csv(path: &Path, text: &str) -> Result<Vec<LossRow>, SceneError> {
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim() == CSV_HEADER => {}
        other => return Err(bad(path, format!("not a loss CSV: first line {:?}, expected {CSV_HEADER:?}", other.map(|l| l.1)))),
    }
    let mut rows = vec![];
    for (n, line) in lines.filter(|(_, l)| !l.trim().is_empty()) {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let err = |what: &str| bad(path, format!("line {}: {what}: {line:?}", n + 1));
        if f.len() != 5 {
            return Err(err("expected 5 fields"));
        }
        let num = |i: usize| f[i].parse::<f64>().map_err(|_| err("not a number"));
        rows.push(LossRow {
            iteration: f[0].parse().map_err(|_| err("iteration is not a non-negative integer"))?,
            loss: num(1)?,
            loss_style: num(2)?,
            loss_content: num(3)?,
            seconds: num(4)?,
        });
    }
    Ok(rows)
}

/// Reads a loss CSV written by [`write_loss_csv`].
pub fn read_loss_csv(path: &Path) -> Result<Vec<LossRow>, SceneError> {
    let text = std::fs::read_to_string(path).map_err(|e| SceneError::Io { file: path.to_path_buf(), source: e })?;
    parse_loss_csv(path, &text)
}

// ---------------------------------------------------------------------------------------
// Font

/// 5×7 glyphs, one string per row, `#` set.
const GLYPHS: &[(char, [&str; 7])] = &[
    ('0', [".###.", "#...#", "#..##", "#.#.#", "##..#", "#...#", ".###."]),
    ('1', ["..#..", ".##..", "..#..", "..#..", "..#..", "..#..", ".###."]),
    ('2', [".###.", "#...#", "....#", "...#.", "..#..", ".#...", "#####"]),
    ('3', ["#####", "...#.", "..#..", "...#.", "....#", "#...#", ".###."]),
    ('4', ["...#.", "..##.", ".#.#.", "#..#.", "#####", "...#.", "...#."]),
    ('5', ["#####", "#....", "####.", "....#", "....#", "#...#", ".###."]),
    ('6', ["..##.", ".#...", "#....", "####.", "#...#", "#...#", ".###."]),
    ('7', ["#####", "....#", "...#.", "..#..", ".#...", ".#...", ".#..."]),
    ('8', [".###.", "#...#", "#...#", ".###.", "#...#", "#...#", ".###."]),
    ('9', [".###.", "#...#", "#...#", ".####", "....#", "...#.", ".##.."]),
    ('A', [".###.", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"]),
    ('B', ["####.", "#...#", "#...#", "####.", "#...#", "#...#", "####."]),
    ('C', [".###.", "#...#", "#....", "#....", "#....", "#...#", ".###."]),
    ('D', ["###..", "#..#.", "#...#", "#...#", "#...#", "#..#.", "###.."]),
    ('E', ["#####", "#....", "#....", "####.", "#....", "#....", "#####"]),
    ('F', ["#####", "#....", "#....", "####.", "#....", "#....", "#...."]),
    ('G', [".###.", "#...#", "#....", "#.###", "#...#", "#...#", ".####"]),
    ('H', ["#...#", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"]),
    ('I', [".###.", "..#..", "..#..", "..#..", "..#..", "..#..", ".###."]),
    ('J', ["..###", "...#.", "...#.", "...#.", "...#.", "#..#.", ".##.."]),
    ('K', ["#...#", "#..#.", "#.#..", "##...", "#.#..", "#..#.", "#...#"]),
    ('L', ["#....", "#....", "#....", "#....", "#....", "#....", "#####"]),
    ('M', ["#...#", "##.##", "#.#.#", "#.#.#", "#...#", "#...#", "#...#"]),
    ('N', ["#...#", "#...#", "##..#", "#.#.#", "#..##", "#...#", "#...#"]),
    ('O', [".###.", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."]),
    ('P', ["####.", "#...#", "#...#", "####.", "#....", "#....", "#...."]),
    ('Q', [".###.", "#...#", "#...#", "#...#", "#.#.#", "#..#.", ".##.#"]),
    ('R', ["####.", "#...#", "#...#", "####.", "#.#..", "#..#.", "#...#"]),
    ('S', [".####", "#....", "#....", ".###.", "....#", "....#", "####."]),
    ('T', ["#####", "..#..", "..#..", "..#..", "..#..", "..#..", "..#.."]),
    ('U', ["#...#", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."]),
    ('V', ["#...#", "#...#", "#...#", "#...#", "#...#", ".#.#.", "..#.."]),
    ('W', ["#...#", "#...#", "#...#", "#.#.#", "#.#.#", "#.#.#", ".#.#."]),
    ('X', ["#...#", "#...#", ".#.#.", "..#..", ".#.#.", "#...#", "#...#"]),
    ('Y', ["#...#", "#...#", ".#.#.", "..#..", "..#..", "..#..", "..#.."]),
    ('Z', ["#####", "....#", "...#.", "..#..", ".#...", "#....", "#####"]),
    (' ', [".....", ".....", ".....", ".....", ".....", ".....", "....."]),
    ('.', [".....", ".....", ".....", ".....", ".....", ".##..", ".##.."]),
    (',', [".....", ".....", ".....", ".....", ".##..", "..#..", ".#..."]),
    ('-', [".....", ".....", ".....", ".###.", ".....", ".....", "....."]),
    ('+', [".....", "..#..", "..#..", "#####", "..#..", "..#..", "....."]),
    ('_', [".....", ".....", ".....", ".....", ".....", ".....", "#####"]),
    (':', [".....", ".##..", ".##..", ".....", ".##..", ".##..", "....."]),
    ('/', ["....#", "....#", "...#.", "..#..", ".#...", "#....", "#...."]),
    ('(', ["...#.", "..#..", ".#...", ".#...", ".#...", "..#..", "...#."]),
    (')', [".#...", "..#..", "...#.", "...#.", "...#.", "..#..", ".#..."]),
    ('[', [".###.", ".#...", ".#...", ".#...", ".#...", ".#...", ".###."]),
    (']', [".###.", "...#.", "...#.", "...#.", "...#.", "...#.", ".###."]),
    ('%', ["##..#", "##..#", "...#.", "..#..", ".#...", "#..##", "#..##"]),
    ('=', [".....", ".....", "#####", ".....", "#####", ".....", "....."]),
    ('#', [".#.#.", ".#.#.", "#####", ".#.#.", "#####", ".#.#.", ".#.#."]),
    ('|', ["..#..", "..#..", "..#..", "..#..", "..#..", "..#..", "..#.."]),
    ('\'', ["..#..", "..#..", ".....", ".....", ".....", ".....", "....."]),
];

/// Any other character: an empty box.
const UNKNOWN: [&str; 7] = ["#####", "#...#", "#...#", "#...#", "#...#", "#...#", "#####"];

fn glyph(c: char) -> &'static [&'static str; 7] {
    let c = c.to_ascii_uppercase();
    GLYPHS.iter().find(|(g, _)| *g == c).map_or(&UNKNOWN, |(_, rows)| rows)
}

/// Width in pixels of `text` at `scale` (6 pixels per character, the last without its gap).
pub fn text_width(text: &str, scale: u32) -> u32 {
    (text.chars().count() as u32 * 6).saturating_sub(1) * scale
}

/// Height in pixels of a line of text at `scale`.
pub fn text_height(scale: u32) -> u32 {
    7 * scale
}

/// Draws `text` with its top-left corner at (x, y), clipped to the image.
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, colour: [u8; 3]) {
    let s = scale as i64;
    for (i, c) in text.chars().enumerate() {
        let g = glyph(c);
        for (row, bits) in g.iter().enumerate() {
            for (col, b) in bits.bytes().enumerate() {
                if b != b'#' {
                    continue;
                }
                let (px, py) = (x + (i as i64 * 6 + col as i64) * s, y + row as i64 * s);
                fill_rect(img, px, py, s, s, colour);
            }
        }
    }
}

fn fill_rect(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, colour: [u8; 3]) {
    let (iw, ih) = (img.width() as i64, img.height() as i64);
    for yy in y.max(0)..(y + h).min(ih) {
        for xx in x.max(0)..(x + w).min(iw) {
            img.put_pixel(xx as u32, yy as u32, Rgb(colour));
        }
    }
}

// ---------------------------------------------------------------------------------------
// Loss plot

/// Colour of the total-loss curve.
pub const LOSS_COLOUR: [u8; 3] = [40, 40, 40];
/// Colour of the style-term curve.
pub const STYLE_COLOUR: [u8; 3] = [31, 119, 180];
/// Colour of the content-term curve.
pub const CONTENT_COLOUR: [u8; 3] = [230, 110, 0];
const GRID: [u8; 3] = [225, 225, 225];
const AXIS: [u8; 3] = [0, 0, 0];
const TEXT: [u8; 3] = [20, 20, 20];

/// The vertical axis of the loss plot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum YScale {
    /// Logarithmic when every value is positive and they span more than a factor of 30.
    Auto,
    /// Linear.
    Linear,
    /// Logarithmic (non-positive values are left out of the curves).
    Log,
}

/// Where the loss plot put things: enough to map a data point to its pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlotLayout {
    /// The plotting area, pixels `[x0, y0, x1, y1]` (inclusive).
    pub plot: [u32; 4],
    /// The legend box, pixels `[x0, y0, x1, y1]` (inclusive), inside the plotting area.
    pub legend: [u32; 4],
    /// Iteration range of the horizontal axis.
    pub x_range: [f64; 2],
    /// Value range of the vertical axis (the values, not their logarithms).
    pub y_range: [f64; 2],
    /// Whether the vertical axis is logarithmic.
    pub log_y: bool,
}

impl PlotLayout {
    /// The pixel position of `(iteration, value)`.
    pub fn to_pixel(&self, iteration: f64, value: f64) -> (f64, f64) {
        let [x0, y0, x1, y1] = self.plot.map(|v| v as f64);
        let f = |v: f64| if self.log_y { v.log10() } else { v };
        let tx = (iteration - self.x_range[0]) / (self.x_range[1] - self.x_range[0]);
        let ty = (f(value) - f(self.y_range[0])) / (f(self.y_range[1]) - f(self.y_range[0]));
        (x0 + tx * (x1 - x0), y1 - ty * (y1 - y0))
    }
}

/// "Nice" tick values (1, 2, 5 × 10^k steps) covering [lo, hi]; returns (step, ticks)
/// with the first tick ≤ lo and the last ≥ hi.
fn nice_ticks(lo: f64, hi: f64, target: usize, min_step: f64) -> (f64, Vec<f64>) {
    let raw = ((hi - lo) / target.max(1) as f64).max(min_step).max(1e-300);
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    let step = (if f < 1.5 {
        1.0
    } else if f < 3.0 {
        2.0
    } else if f < 7.0 {
        5.0
    } else {
        10.0
    }) * mag;
    let step = step.max(min_step);
    let (a, b) = ((lo / step + 1e-9).floor() as i64, (hi / step - 1e-9).ceil() as i64);
    let b = b.max(a + 1);
    (step, (a..=b).map(|k| k as f64 * step).collect())
}

/// A tick label: plain decimals for moderate magnitudes, `1.5E-4` style otherwise.
fn fmt_tick(v: f64, step: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e6).contains(&a) {
        let s = format!("{v:.1e}").to_uppercase();
        return s.replace(".0E", "E");
    }
    let dec = (-(step.abs().log10().floor())).max(0.0) as usize;
    format!("{v:.dec$}")
}

fn draw_line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), colour: [u8; 3], thick: i64) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        let (x, y) = (x.round() as i64, y.round() as i64);
        fill_rect(img, x - thick / 2, y - thick / 2, thick, thick, colour);
    }
}

/// Draws the loss plot: total loss, style and content terms against the iteration, with
/// axes, numbered ticks, a grid and a legend. Non-finite values (and non-positive ones on
/// a log axis) break the curves instead of being drawn.
pub fn loss_plot(rows: &[LossRow], width: u32, height: u32, scale: YScale) -> Result<(RgbImage, PlotLayout), String> {
    if width < 160 || height < 120 || width > 16384 || height > 16384 {
        return Err(format!("loss plot size {width}x{height}: must be at least 160x120 and at most 16384 a side"));
    }
    let ts = if width >= 640 && height >= 360 { 2 } else { 1 };
    type Series = (&'static str, [u8; 3], fn(&LossRow) -> f64);
    let series: [Series; 3] =
        [("loss", LOSS_COLOUR, |r| r.loss), ("style", STYLE_COLOUR, |r| r.loss_style), ("content", CONTENT_COLOUR, |r| r.loss_content)];
    let values: Vec<f64> = rows.iter().flat_map(|r| series.iter().map(move |s| (s.2)(r))).filter(|v| v.is_finite()).collect();
    let positive: Vec<f64> = values.iter().copied().filter(|&v| v > 0.0).collect();
    let (vmin, vmax) = values.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let log_y = match scale {
        YScale::Linear => false,
        YScale::Log => !positive.is_empty(),
        YScale::Auto => !values.is_empty() && positive.len() == values.len() && vmax / vmin > 30.0,
    };
    // Vertical range and ticks.
    let (y_range, yticks, ystep): ([f64; 2], Vec<f64>, f64) = if log_y {
        let (pmin, pmax) = positive.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        let (a, mut b) = (pmin.log10().floor() as i32, pmax.log10().ceil() as i32);
        if b <= a {
            b = a + 1;
        }
        let every = ((b - a) as usize).div_ceil(8).max(1) as i32;
        let mut t: Vec<f64> = (a..=b).filter(|k| (k - a) % every == 0).map(|k| 10f64.powi(k)).collect();
        if b - a == 1 {
            t = vec![1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * 10f64.powi(a)).collect();
        }
        ([10f64.powi(a), 10f64.powi(b)], t, 0.0)
    } else {
        let (lo, hi) = if values.is_empty() {
            (0.0, 1.0)
        } else if vmax > vmin {
            (vmin, vmax)
        } else {
            let d = if vmin == 0.0 { 1.0 } else { vmin.abs() * 0.1 };
            (vmin - d, vmax + d)
        };
        let (step, t) = nice_ticks(lo, hi, 6, 0.0);
        ([t[0].min(lo), t.last().unwrap().max(hi)], t, step)
    };
    let ylabels: Vec<String> = yticks.iter().map(|&v| fmt_tick(v, if log_y { v } else { ystep })).collect();
    // Horizontal range and ticks (integers).
    let (imin, imax) = rows.iter().fold((u64::MAX, 0u64), |(a, b), r| (a.min(r.iteration), b.max(r.iteration)));
    let (xlo, xhi) = if rows.is_empty() {
        (0.0, 1.0)
    } else if imax > imin {
        (imin as f64, imax as f64)
    } else {
        (imin as f64, imin as f64 + 1.0)
    };
    let (xstep, xticks) = nice_ticks(xlo, xhi, 6, 1.0);
    let x_range = [xticks[0].min(xlo), xticks.last().unwrap().max(xhi)];
    // Margins.
    let ch = text_height(ts) as i64;
    let left = 10 + ylabels.iter().map(|l| text_width(l, ts)).max().unwrap_or(0) as i64 + 8;
    let right = 12 + text_width(&fmt_tick(x_range[1], xstep), ts) as i64 / 2;
    let top = 10 + ch + 8;
    let bottom = 6 + ch + 8 + ch + 8;
    let (x0, y0, x1, y1) = (left, top, width as i64 - 1 - right, height as i64 - 1 - bottom);
    if x1 - x0 < 40 || y1 - y0 < 40 {
        return Err(format!("loss plot size {width}x{height}: too small for its labels"));
    }
    let mut img = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    let mut layout = PlotLayout { plot: [x0 as u32, y0 as u32, x1 as u32, y1 as u32], legend: [0; 4], x_range, y_range, log_y };
    // Grid, ticks and labels.
    for (v, l) in yticks.iter().zip(&ylabels) {
        let (_, py) = layout.to_pixel(x_range[0], *v);
        let py = py.round() as i64;
        fill_rect(&mut img, x0, py, x1 - x0 + 1, 1, GRID);
        fill_rect(&mut img, x0 - 5, py, 5, 1, AXIS);
        draw_text(&mut img, x0 - 8 - text_width(l, ts) as i64, py - ch / 2, l, ts, TEXT);
    }
    for &v in &xticks {
        let (px, _) = layout.to_pixel(v, y_range[0]);
        let px = px.round() as i64;
        fill_rect(&mut img, px, y0, 1, y1 - y0 + 1, GRID);
        fill_rect(&mut img, px, y1 + 1, 1, 5, AXIS);
        let l = fmt_tick(v, xstep);
        draw_text(&mut img, px - text_width(&l, ts) as i64 / 2, y1 + 8, &l, ts, TEXT);
    }
    fill_rect(&mut img, x0 - 1, y0, 1, y1 - y0 + 2, AXIS);
    fill_rect(&mut img, x0 - 1, y1 + 1, x1 - x0 + 2, 1, AXIS);
    let xt = "iteration";
    draw_text(&mut img, (x0 + x1) / 2 - text_width(xt, ts) as i64 / 2, y1 + 8 + ch + 8, xt, ts, TEXT);
    let yt = if log_y { "loss (log scale)" } else { "loss" };
    draw_text(&mut img, 10, 10, yt, ts, TEXT);
    if rows.is_empty() {
        let t = "no data";
        draw_text(&mut img, (x0 + x1) / 2 - text_width(t, ts) as i64 / 2, (y0 + y1) / 2, t, ts, TEXT);
    }
    // Curves (style and content under the total).
    let thick = ts as i64 + 1;
    for (_, colour, get) in series.iter().rev() {
        let mut prev: Option<(f64, f64)> = None;
        for r in rows {
            let v = get(r);
            if !v.is_finite() || (log_y && v <= 0.0) {
                prev = None;
                continue;
            }
            let p = layout.to_pixel(r.iteration as f64, v);
            draw_line(&mut img, prev.unwrap_or(p), p, *colour, thick);
            prev = Some(p);
        }
    }
    // Legend, top right inside the plot.
    let sw = 16 * ts as i64;
    let lw = 8 + sw + 6 + series.iter().map(|s| text_width(s.0, ts)).max().unwrap() as i64 + 8;
    let lh = 6 + series.len() as i64 * (ch + 6);
    let (lx, ly) = (x1 - 6 - lw, y0 + 6);
    fill_rect(&mut img, lx, ly, lw, lh, [255, 255, 255]);
    for (x, y, w, h) in [(lx, ly, lw, 1), (lx, ly + lh - 1, lw, 1), (lx, ly, 1, lh), (lx + lw - 1, ly, 1, lh)] {
        fill_rect(&mut img, x, y, w, h, [160, 160, 160]);
    }
    for (k, (name, colour, _)) in series.iter().enumerate() {
        let ty = ly + 6 + k as i64 * (ch + 6);
        fill_rect(&mut img, lx + 8, ty + ch / 2 - thick / 2, sw, thick, *colour);
        draw_text(&mut img, lx + 8 + sw + 6, ty, name, ts, TEXT);
    }
    layout.legend = [lx as u32, ly as u32, (lx + lw - 1) as u32, (ly + lh - 1) as u32];
    Ok((img, layout))
}

/// Writes the loss plot as a `width`×`height` PNG, vertical axis chosen automatically
/// ([`YScale::Auto`]).
pub fn write_loss_png(path: &Path, rows: &[LossRow], width: u32, height: u32) -> Result<(), SceneError> {
    write_loss_png_scaled(path, rows, width, height, YScale::Auto)
}

/// [`write_loss_png`] with a chosen vertical scale.
pub fn write_loss_png_scaled(path: &Path, rows: &[LossRow], width: u32, height: u32, scale: YScale) -> Result<(), SceneError> {
    let (img, _) = loss_plot(rows, width, height, scale).map_err(|e| bad(path, e))?;
    write_png(path, width, height, img.as_raw())
}

// ---------------------------------------------------------------------------------------
// Before/after sheet

/// Default largest thumbnail width of the before/after sheet.
pub const SHEET_THUMB_WIDTH: u32 = 256;
const SHEET_BG: [u8; 3] = [32, 32, 32];
const SHEET_TEXT: [u8; 3] = [235, 235, 235];
/// Gap between and around the thumbnails, pixels.
pub const SHEET_MARGIN: u32 = 8;

fn thumbnail(v: &RenderedView, max_width: u32) -> RgbImage {
    let img = RgbImage::from_raw(v.width, v.height, to_rgb8(v)).expect("view buffer fits its size");
    if v.width <= max_width {
        return img;
    }
    let h = ((v.height as f64 * max_width as f64 / v.width as f64).round() as u32).max(1);
    image::imageops::resize(&img, max_width, h, image::imageops::FilterType::Triangle)
}

/// Where the sheet put row `i`'s thumbnails: `(before_xy, after_xy, label_xy)` top-left corners.
pub type SheetCell = ([u32; 2], [u32; 2], [u32; 2]);

/// The before/after contact sheet: a "before" and an "after" column, one row per camera
/// with its label above, thumbnails downscaled (triangle filter) to at most `max_width`
/// pixels wide (aspect kept; never upscaled). Returns the image and each row's cells.
pub fn before_after_sheet<S: AsRef<str>>(
    before: &[RenderedView],
    after: &[RenderedView],
    labels: &[S],
    max_width: u32,
) -> Result<(RgbImage, Vec<SheetCell>), String> {
    if before.len() != after.len() || before.len() != labels.len() {
        return Err(format!("{} before views, {} after views and {} labels: they must match", before.len(), after.len(), labels.len()));
    }
    if before.is_empty() {
        return Err("no views".into());
    }
    if max_width == 0 {
        return Err("thumbnail width 0".into());
    }
    for (i, v) in before.iter().chain(after).enumerate() {
        if v.width == 0 || v.height == 0 || v.colour.len() != 3 * (v.width * v.height) as usize {
            return Err(format!("view {} ({}x{}): colour buffer does not fit its size", i % before.len(), v.width, v.height));
        }
    }
    let thumbs: Vec<(RgbImage, RgbImage)> =
        before.iter().zip(after).map(|(b, a)| (thumbnail(b, max_width), thumbnail(a, max_width))).collect();
    let colw = thumbs.iter().map(|(b, a)| b.width().max(a.width())).max().unwrap();
    let ts = if colw >= 200 { 2 } else { 1 };
    let ch = text_height(ts);
    let m = SHEET_MARGIN;
    let width = 3 * m + 2 * colw;
    let header = m + ch + m / 2;
    let mut height = header;
    for (b, a) in &thumbs {
        height += m / 2 + ch + m / 2 + b.height().max(a.height());
    }
    height += m;
    let mut img = RgbImage::from_pixel(width, height, Rgb(SHEET_BG));
    draw_text(&mut img, m as i64, m as i64, "before", ts, SHEET_TEXT);
    draw_text(&mut img, (2 * m + colw) as i64, m as i64, "after", ts, SHEET_TEXT);
    let mut cells = vec![];
    let mut y = header;
    for ((b, a), label) in thumbs.iter().zip(labels) {
        let label_xy = [m, y + m / 2];
        // Clip long names to the sheet width.
        let max_chars = ((width - 2 * m) / (6 * ts)) as usize;
        let text: String = label.as_ref().chars().take(max_chars).collect();
        draw_text(&mut img, label_xy[0] as i64, label_xy[1] as i64, &text, ts, SHEET_TEXT);
        y += m / 2 + ch + m / 2;
        let (bx, ax) = (m, 2 * m + colw);
        image::imageops::replace(&mut img, b, bx as i64, y as i64);
        image::imageops::replace(&mut img, a, ax as i64, y as i64);
        cells.push(([bx, y], [ax, y], label_xy));
        y += b.height().max(a.height());
    }
    Ok((img, cells))
}

/// Writes the before/after sheet ([`before_after_sheet`], thumbnails at most
/// [`SHEET_THUMB_WIDTH`] wide) as a PNG.
pub fn write_before_after_sheet<S: AsRef<str>>(
    path: &Path,
    before: &[RenderedView],
    after: &[RenderedView],
    labels: &[S],
) -> Result<(), SceneError> {
    write_before_after_sheet_sized(path, before, after, labels, SHEET_THUMB_WIDTH)
}

/// [`write_before_after_sheet`] with a chosen largest thumbnail width.
pub fn write_before_after_sheet_sized<S: AsRef<str>>(
    path: &Path,
    before: &[RenderedView],
    after: &[RenderedView],
    labels: &[S],
    max_width: u32,
) -> Result<(), SceneError> {
    let (img, _) = before_after_sheet(before, after, labels, max_width).map_err(|e| bad(path, e))?;
    write_png(path, img.width(), img.height(), img.as_raw())
}
