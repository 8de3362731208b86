//! Bird's-eye-view pictures drawn with plotters.
//!
//! Contract: [`render_bev`] draws the ROI's x-y plane (x forward = up, y left
//! = left) at `scale` pixels per metre: a heatmap of the points' power (per
//! 0.4 m BEV cell the strongest point, log scale, inferno-like colours),
//! range rings every 10 m and the +-53 degree field of view, ground-truth
//! boxes in green, detections in red with their score as a bar and as digits.
//! Text uses a built-in 3 x 5 pixel font (digits, `.`, `-`, `m`), so no system
//! font is needed. Boxes are in the radar frame. [`write_bev_png`] writes the
//! PNG atomically. Detection files are JSON, either
//! `{"detections": [{"class": "Sedan", "x": .., "y": .., "z": .., "l": ..,
//! "w": .., "h": .., "yaw": .., "score": ..}, ..]}` or a bare array of such
//! objects; `class` is `Sedan`, `Bus or Truck` or `BusOrTruck`.

use std::path::Path;

use plotters::prelude::*;
use serde::Deserialize;

use crate::boxes::Box3d;
use crate::data::points::Points;
use crate::data::roi::Roi;
use crate::detect::decode::Detection;
use crate::error::{Error, Result};

#[derive(Deserialize)]
#[serde(untagged)]
enum DetectionFile {
    Wrapped { detections: Vec<Detection> },
    Bare(Vec<Detection>),
}

/// Parses a detections JSON text (see the module docs).
pub fn parse_detections(text: &str, path: &Path) -> Result<Vec<Detection>> {
    let file: DetectionFile = serde_json::from_str(text).map_err(|e| {
        Error::format(
            path,
            format!("not a detections file (`{{\"detections\": [...]}}` or `[...]`): {e}"),
        )
    })?;
    let dets = match file {
        DetectionFile::Wrapped { detections } => detections,
        DetectionFile::Bare(v) => v,
    };
    for (i, d) in dets.iter().enumerate() {
        let b = d.bbox;
        let vals = [b.x, b.y, b.z, b.l, b.w, b.h, b.yaw, d.score];
        if vals.iter().any(|v| !v.is_finite()) {
            return Err(Error::format(
                path,
                format!("detection {i}: non-finite value"),
            ));
        }
    }
    Ok(dets)
}

/// Reads a detections JSON file.
pub fn read_detections(path: &Path) -> Result<Vec<Detection>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_detections(&text, path)
}

/// Picture options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevOptions {
    pub roi: Roi,
    /// Pixels per metre.
    pub scale: u32,
    /// Detections at or below this score are not drawn.
    pub min_score: f64,
}

impl Default for BevOptions {
    fn default() -> Self {
        BevOptions {
            roi: Roi::WIDE,
            scale: 8,
            min_score: 0.0,
        }
    }
}

// Margins around the plot, pixels.
const ML: i32 = 30;
const MR: i32 = 40;
const MT: i32 = 18;
const MB: i32 = 22;

const BG: RGBColor = RGBColor(10, 10, 18);
const GRID: RGBColor = RGBColor(70, 70, 90);
const GT: RGBColor = RGBColor(60, 240, 110);
const DET: RGBColor = RGBColor(255, 70, 70);
const TEXT: RGBColor = RGBColor(220, 220, 230);

/// The project's 3 x 5 pixel font (so no system font is needed), one row
/// per 3-bit value (MSB = left): digits, capitals, punctuation, and a
/// lowercase `m` for metres. `None` for characters it does not draw.
pub(crate) fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 2, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'm' => [0, 0, 7, 7, 5],
        ' ' => [0, 0, 0, 0, 0],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '+' => [0, 2, 7, 2, 0],
        '=' => [0, 7, 0, 7, 0],
        '/' => [1, 1, 2, 4, 4],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        ':' => [0, 2, 0, 2, 0],
        '_' => [0, 0, 0, 0, 7],
        '%' => [5, 1, 2, 4, 5],
        _ => return None,
    })
}

/// Width in pixels of `s` drawn at pixel size `px`.
fn text_width(s: &str, px: i32) -> i32 {
    s.chars().count() as i32 * 4 * px - px
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

fn draw_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::io(path, std::io::Error::other(format!("drawing failed: {e}")))
}

fn draw_text(
    area: &Area,
    s: &str,
    x: i32,
    y: i32,
    px: i32,
    color: &RGBColor,
    path: &Path,
) -> Result<()> {
    let mut cx = x;
    for c in s.chars() {
        if let Some(g) = glyph(c) {
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        let x0 = cx + col * px;
                        let y0 = y + row as i32 * px;
                        for dy in 0..px {
                            for dx in 0..px {
                                area.draw_pixel((x0 + dx, y0 + dy), color)
                                    .map_err(|e| draw_err(path, e))?;
                            }
                        }
                    }
                }
            }
        }
        cx += 4 * px;
    }
    Ok(())
}

/// Inferno-like colour map, `t` in [0, 1].
fn colormap(t: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 5] = [
        (0.0, 0.0, 4.0),
        (87.0, 16.0, 110.0),
        (188.0, 55.0, 84.0),
        (249.0, 142.0, 9.0),
        (252.0, 255.0, 164.0),
    ];
    let t = t.clamp(0.0, 1.0) * 4.0;
    let i = (t.floor() as usize).min(3);
    let f = t - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    RGBColor(
        (a.0 + (b.0 - a.0) * f) as u8,
        (a.1 + (b.1 - a.1) * f) as u8,
        (a.2 + (b.2 - a.2) * f) as u8,
    )
}

fn box_corners(b: &Box3d) -> [(f64, f64); 4] {
    let (s, c) = b.yaw.sin_cos();
    let (hl, hw) = (b.l / 2.0, b.w / 2.0);
    [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]
        .map(|(u, v)| (b.x + c * u - s * v, b.y + s * u + c * v))
}

/// Image size in pixels for the options.
pub fn bev_size(opts: &BevOptions) -> (u32, u32) {
    let s = opts.scale as f64;
    let pw = ((opts.roi.y[1] - opts.roi.y[0]) * s).round() as i32;
    let ph = ((opts.roi.x[1] - opts.roi.x[0]) * s).round() as i32;
    ((pw + ML + MR) as u32, (ph + MT + MB) as u32)
}

/// Draws the picture on `root` (sized by [`bev_size`]); `path` names the
/// destination in errors.
fn draw_bev(
    root: &Area,
    path: &Path,
    points: &Points,
    gt: &[Box3d],
    dets: &[Detection],
    opts: &BevOptions,
) -> Result<()> {
    let roi = opts.roi;
    let s = opts.scale.max(2) as f64;
    let (w, h) = bev_size(&BevOptions {
        scale: s as u32,
        ..*opts
    });
    let (pw, ph) = (w as i32 - ML - MR, h as i32 - MT - MB);
    let to_px = |x: f64, y: f64| -> (i32, i32) {
        (
            ML + ((roi.y[1] - y) * s).round() as i32,
            MT + ((roi.x[1] - x) * s).round() as i32,
        )
    };
    let e = |x| draw_err(path, x);
    root.fill(&BG).map_err(e)?;

    // Heatmap: the strongest point per BEV cell, log power.
    let v = roi.voxel;
    let nx = ((roi.x[1] - roi.x[0]) / v).round() as usize;
    let ny = ((roi.y[1] - roi.y[0]) / v).round() as usize;
    let mut cell = vec![f32::NEG_INFINITY; nx * ny];
    for r in points.rows() {
        let (x, y, p) = (r[0] as f64, r[1] as f64, r[3]);
        if !(roi.x[0]..roi.x[1]).contains(&x) || !(roi.y[0]..roi.y[1]).contains(&y) || p <= 0.0 {
            continue;
        }
        let ix = (((x - roi.x[0]) / v) as usize).min(nx - 1);
        let iy = (((y - roi.y[0]) / v) as usize).min(ny - 1);
        let c = &mut cell[ix * ny + iy];
        *c = c.max(p.log10());
    }
    let mut vals: Vec<f32> = cell.iter().copied().filter(|c| c.is_finite()).collect();
    let (lo, hi) = if vals.is_empty() {
        (0.0, 1.0)
    } else {
        vals.sort_by(|a, b| a.total_cmp(b));
        // The weakest kept cell to the 99.5th percentile, so that a few very
        // strong near-range cells do not darken everything else.
        let lo = vals[0] as f64;
        let hi = vals[(vals.len() * 995 / 1000).min(vals.len() - 1)] as f64;
        (lo, if hi > lo { hi } else { lo + 1.0 })
    };
    for ix in 0..nx {
        for iy in 0..ny {
            let c = cell[ix * ny + iy];
            if !c.is_finite() {
                continue;
            }
            let t = 0.3 + 0.7 * (c as f64 - lo) / (hi - lo);
            let x1 = roi.x[0] + (ix + 1) as f64 * v;
            let y1 = roi.y[0] + (iy + 1) as f64 * v;
            let (a, b) = (to_px(x1, y1), to_px(x1 - v, y1 - v));
            root.draw(&Rectangle::new(
                [a, (b.0 - 1, b.1 - 1)],
                colormap(t).filled(),
            ))
            .map_err(e)?;
        }
    }

    // Range rings and the field of view.
    let fov = crate::data::roi::AZIMUTH_FOV_DEG.to_radians();
    let far = roi.x[1].hypot(roi.y[1].abs().max(roi.y[0].abs()));
    for r in (10..=(far as i32)).step_by(10) {
        let pts: Vec<(i32, i32)> = (0..=120)
            .map(|k| {
                let a = -fov + 2.0 * fov * k as f64 / 120.0;
                to_px(r as f64 * a.cos(), r as f64 * a.sin())
            })
            .collect();
        root.draw(&PathElement::new(pts, GRID.stroke_width(1)))
            .map_err(e)?;
    }
    for a in [-fov, fov] {
        root.draw(&PathElement::new(
            vec![to_px(0.0, 0.0), to_px(far * a.cos(), far * a.sin())],
            GRID.stroke_width(1),
        ))
        .map_err(e)?;
    }

    // Boxes: outline plus a heading tick towards the front face.
    let draw_box = |b: &Box3d, color: &RGBColor| -> Result<()> {
        let c = box_corners(b);
        let mut pts: Vec<(i32, i32)> = c.iter().map(|&(x, y)| to_px(x, y)).collect();
        pts.push(pts[0]);
        root.draw(&PathElement::new(pts, color.stroke_width(2)))
            .map_err(e)?;
        let front = ((c[0].0 + c[3].0) / 2.0, (c[0].1 + c[3].1) / 2.0);
        root.draw(&PathElement::new(
            vec![to_px(b.x, b.y), to_px(front.0, front.1)],
            color.stroke_width(1),
        ))
        .map_err(e)?;
        Ok(())
    };
    for b in gt {
        draw_box(b, &GT)?;
    }
    for d in dets.iter().filter(|d| d.score > opts.min_score) {
        draw_box(&d.bbox, &DET)?;
        // Score: a bar 20 px long at score 1, and two decimals.
        let (cx, cy) = to_px(d.bbox.x, d.bbox.y);
        let (bx, by) = (cx + 8, cy - 6);
        let len = (d.score.clamp(0.0, 1.0) * 20.0).round() as i32;
        root.draw(&Rectangle::new(
            [(bx, by), (bx + 20, by + 3)],
            GRID.filled(),
        ))
        .map_err(e)?;
        root.draw(&Rectangle::new(
            [(bx, by), (bx + len.max(1), by + 3)],
            DET.filled(),
        ))
        .map_err(e)?;
        draw_text(
            root,
            &format!("{:.2}", d.score.clamp(0.0, 9.99)),
            bx,
            by - 7,
            1,
            &DET,
            path,
        )?;
    }

    // Margins are repainted, which clips whatever was drawn over them.
    for r in [
        [(0, 0), (w as i32, MT - 1)],
        [(0, MT + ph), (w as i32, h as i32)],
        [(0, 0), (ML - 1, h as i32)],
        [(ML + pw, 0), (w as i32, h as i32)],
    ] {
        root.draw(&Rectangle::new(r, BG.filled())).map_err(e)?;
    }
    root.draw(&Rectangle::new(
        [(ML - 1, MT - 1), (ML + pw, MT + ph)],
        GRID.stroke_width(1),
    ))
    .map_err(e)?;
    // Ticks: x (forward) on the left every 10 m, y along the bottom every 8 m.
    let mut x = (roi.x[0] / 10.0).ceil() * 10.0;
    while x <= roi.x[1] {
        let (_, py) = to_px(x, roi.y[1]);
        let t = format!("{}", x as i64);
        draw_text(root, &t, ML - 3 - text_width(&t, 1), py - 2, 1, &TEXT, path)?;
        root.draw(&PathElement::new(
            vec![(ML - 2, py), (ML, py)],
            TEXT.stroke_width(1),
        ))
        .map_err(e)?;
        x += 10.0;
    }
    let mut y = (roi.y[0] / 8.0).ceil() * 8.0;
    while y <= roi.y[1] {
        let (px, _) = to_px(roi.x[0], y);
        let t = format!("{}", y as i64);
        draw_text(
            root,
            &t,
            px - text_width(&t, 1) / 2,
            MT + ph + 5,
            1,
            &TEXT,
            path,
        )?;
        y += 8.0;
    }
    // Colour bar: log10 power from lo (bottom) to hi (top).
    let (bx, by0, by1) = (ML + pw + 6, MT + 12, MT + ph.min(300));
    for yy in by0..=by1 {
        let t = 0.3 + 0.7 * (by1 - yy) as f64 / (by1 - by0).max(1) as f64;
        root.draw(&Rectangle::new(
            [(bx, yy), (bx + 8, yy + 1)],
            colormap(t).filled(),
        ))
        .map_err(e)?;
    }
    // Labelled in log10 of the normalised power.
    draw_text(root, &format!("{hi:.1}"), bx - 4, by0 - 13, 2, &TEXT, path)?;
    draw_text(root, &format!("{lo:.1}"), bx - 4, by1 + 4, 2, &TEXT, path)?;
    root.present().map_err(e)?;
    Ok(())
}

/// Renders the picture and writes it to `out` as a PNG, atomically.
pub fn write_bev_png(
    out: &Path,
    points: &Points,
    gt: &[Box3d],
    dets: &[Detection],
    opts: &BevOptions,
) -> Result<()> {
    let png = render_png(out, points, gt, dets, opts)?;
    crate::io::write_atomic(out, &png)
}

/// Renders the picture as PNG bytes (`at` names the destination in errors).
pub fn render_png(
    at: &Path,
    points: &Points,
    gt: &[Box3d],
    dets: &[Detection],
    opts: &BevOptions,
) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let opts = BevOptions {
        scale: opts.scale.max(2),
        ..*opts
    };
    let (w, h) = bev_size(&opts);
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        draw_bev(&root, at, points, gt, dets, &opts)?;
    }
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(&rgb, w, h, image::ColorType::Rgb8)
        .map_err(|e| draw_err(at, e))?;
    Ok(png)
}
