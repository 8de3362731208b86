//! The study's pictures (PNG, drawn with plotters' bitmap backend and a
//! built-in 3 x 5 pixel font, since no system font is assumed):
//! * `ap_energy.png`: Sedan AP_3D at IoU 0.3 against log10 exact J/frame
//!   (first cost table) per configuration, numbered in table order (ANN
//!   black, T = 1 blue, 2 orange, 3 green); the Pareto front (no other
//!   configuration has both less energy and more AP) joined in yellow;
//! * `layers_energy.png`: per layer, log10 J/frame, exact (green) and the
//!   paper convention (red) for the focus configuration;
//! * `firing_rate.png`: firing rate per layer, one line per step (step 1
//!   blue, 2 orange, 3 green, ...), focus configuration;
//! * `spike_heatmap.png`: BEV (y up, x right) heatmap of one layer's spike
//!   counts (summed over z, channels and steps) on one frame, re-run once
//!   with spikes recorded.
//!
//! The focus configuration is `snn-t3-r0.8-mean` when present, else the
//! last SNN configuration. Every file is written atomically.

use std::path::Path;

use plotters::prelude::*;

use crate::boxes::ObjClass;
use crate::error::{Error, Result, Setting};
use crate::eval::Metric;
use crate::graph::{PopId, PopKind};
use crate::study::runner::StudyInputs;
use crate::study::tables::{ConfigSummary, StudySummary};

const W: u32 = 800;
const H: u32 = 520;
const BG: RGBColor = RGBColor(255, 255, 255);
const INK: RGBColor = RGBColor(30, 30, 30);
const GRIDC: RGBColor = RGBColor(225, 225, 225);
const SERIES: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// The plots' text: capitals of the shared pixel font (`viz::glyph`).
fn glyph(c: char) -> [u8; 5] {
    crate::viz::glyph(c.to_ascii_uppercase()).unwrap_or([0; 5])
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

fn derr(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::io(path, std::io::Error::other(format!("drawing failed: {e}")))
}

fn text(a: &Area, s: &str, x: i32, y: i32, px: i32, c: &RGBColor, path: &Path) -> Result<()> {
    let mut cx = x;
    for ch in s.chars() {
        for (row, bits) in glyph(ch).iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    let x0 = cx + col * px;
                    let y0 = y + row as i32 * px;
                    a.draw(&Rectangle::new(
                        [(x0, y0), (x0 + px - 1, y0 + px - 1)],
                        c.filled(),
                    ))
                    .map_err(|e| derr(path, e))?;
                }
            }
        }
        cx += 4 * px;
    }
    Ok(())
}

/// A 2-pixel line through `pts` with a filled dot of radius `dot` on each.
fn polyline(a: &Area, pts: Vec<(i32, i32)>, dot: i32, c: &RGBColor, path: &Path) -> Result<()> {
    a.draw(&PathElement::new(pts.clone(), c.stroke_width(2)))
        .map_err(|e| derr(path, e))?;
    for p in pts {
        a.draw(&Circle::new(p, dot, c.filled()))
            .map_err(|e| derr(path, e))?;
    }
    Ok(())
}

fn text_w(s: &str, px: i32) -> i32 {
    s.chars().count() as i32 * 4 * px
}

/// A plot frame: data ranges mapped to the pixel box inside margins.
struct Frame {
    x: (f64, f64),
    y: (f64, f64),
    l: i32,
    r: i32,
    t: i32,
    b: i32,
}

impl Frame {
    fn new(x: (f64, f64), y: (f64, f64)) -> Frame {
        let pad = |(a, b): (f64, f64)| if b > a { (a, b) } else { (a - 0.5, a + 0.5) };
        Frame {
            x: pad(x),
            y: pad(y),
            l: 80,
            r: W as i32 - 30,
            t: 50,
            b: H as i32 - 60,
        }
    }
    fn px(&self, x: f64, y: f64) -> (i32, i32) {
        let fx = (x - self.x.0) / (self.x.1 - self.x.0);
        let fy = (y - self.y.0) / (self.y.1 - self.y.0);
        (
            self.l + (fx * (self.r - self.l) as f64).round() as i32,
            self.b - (fy * (self.b - self.t) as f64).round() as i32,
        )
    }
    /// Axes, five ticks per axis with labels, a title and axis names.
    fn axes(&self, a: &Area, title: &str, xl: &str, yl: &str, path: &Path) -> Result<()> {
        for i in 0..=4 {
            let f = i as f64 / 4.0;
            let xv = self.x.0 + f * (self.x.1 - self.x.0);
            let yv = self.y.0 + f * (self.y.1 - self.y.0);
            let (x, _) = self.px(xv, self.y.0);
            let (_, y) = self.px(self.x.0, yv);
            a.draw(&PathElement::new(vec![(x, self.t), (x, self.b)], GRIDC))
                .map_err(|e| derr(path, e))?;
            a.draw(&PathElement::new(vec![(self.l, y), (self.r, y)], GRIDC))
                .map_err(|e| derr(path, e))?;
            let xs = tick(xv);
            let ys = tick(yv);
            text(a, &xs, x - text_w(&xs, 2) / 2, self.b + 8, 2, &INK, path)?;
            text(a, &ys, self.l - 8 - text_w(&ys, 2), y - 5, 2, &INK, path)?;
        }
        a.draw(&PathElement::new(
            vec![(self.l, self.t), (self.l, self.b), (self.r, self.b)],
            INK.stroke_width(2),
        ))
        .map_err(|e| derr(path, e))?;
        text(a, title, self.l, 14, 3, &INK, path)?;
        text(
            a,
            xl,
            (self.l + self.r) / 2 - text_w(xl, 2) / 2,
            self.b + 32,
            2,
            &INK,
            path,
        )?;
        text(a, yl, 6, self.t - 22, 2, &INK, path)?;
        Ok(())
    }
}

fn tick(v: f64) -> String {
    if v.abs() >= 100.0 || v == v.round() {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

fn render(path: &Path, draw: impl FnOnce(&Area) -> Result<()>) -> Result<()> {
    use image::ImageEncoder;
    let mut rgb = vec![0u8; W as usize * H as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (W, H)).into_drawing_area();
        root.fill(&BG).map_err(|e| derr(path, e))?;
        draw(&root)?;
        root.present().map_err(|e| derr(path, e))?;
    }
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(&rgb, W, H, image::ColorType::Rgb8)
        .map_err(|e| derr(path, e))?;
    crate::io::write_atomic(path, &png)
}

fn range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    v.filter(|x| x.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        })
}

/// The configuration the per-layer plots show.
pub fn focus(s: &StudySummary) -> Option<&ConfigSummary> {
    s.configurations
        .iter()
        .find(|c| c.configuration.key == "snn-t3-r0.8-mean")
        .or_else(|| s.configurations.iter().rev().find(|c| !c.configuration.ann))
}

/// Indices of the Pareto-optimal points (minimise x, maximise y).
pub fn pareto(points: &[(f64, f64)]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..points.len())
        .filter(|&i| {
            !points.iter().enumerate().any(|(j, q)| {
                j != i
                    && q.0 <= points[i].0
                    && q.1 >= points[i].1
                    && (q.0 < points[i].0 || q.1 > points[i].1)
            })
        })
        .collect();
    idx.sort_by(|&a, &b| points[a].0.total_cmp(&points[b].0));
    idx
}

fn ap_energy(s: &StudySummary, path: &Path) -> Result<()> {
    let pts: Vec<(f64, f64)> = s
        .configurations
        .iter()
        .map(|c| {
            let j = c.energy.first().map_or(f64::NAN, |e| e.exact_j);
            let ap =
                c.ap.get(ObjClass::Sedan, Metric::ThreeD, 0.3)
                    .unwrap_or(0.0);
            (j.log10(), ap)
        })
        .collect();
    let (x0, x1) = range(pts.iter().map(|p| p.0));
    let (y0, y1) = range(pts.iter().map(|p| p.1));
    let fr = Frame::new(
        (x0 - 0.1, x1 + 0.1),
        ((y0 - 5.0).max(0.0), (y1 + 5.0).min(100.0)),
    );
    render(path, |a| {
        fr.axes(
            a,
            "AP VS ENERGY (PARETO FRONT IN YELLOW)",
            "LOG10 J/FRAME (EXACT)",
            "SEDAN AP3D %",
            path,
        )?;
        let front = pareto(&pts);
        let line: Vec<(i32, i32)> = front.iter().map(|&i| fr.px(pts[i].0, pts[i].1)).collect();
        a.draw(&PathElement::new(
            line,
            RGBColor(230, 190, 0).stroke_width(3),
        ))
        .map_err(|e| derr(path, e))?;
        for (i, (p, c)) in pts.iter().zip(&s.configurations).enumerate() {
            let (x, y) = fr.px(p.0, p.1);
            let col = if c.configuration.ann {
                INK
            } else {
                SERIES[(c.configuration.steps - 1) % SERIES.len()]
            };
            a.draw(&Circle::new((x, y), 5, col.filled()))
                .map_err(|e| derr(path, e))?;
            let lab = format!("{}", i + 1);
            text(a, &lab, x + 7, y - 6, 2, &INK, path)?;
        }
        // Legend: number = configuration order in study.md.
        let mut ly = fr.t + 6;
        for (i, c) in s.configurations.iter().enumerate().take(32) {
            let lab = format!("{} {}", i + 1, c.configuration.key);
            text(a, &lab, fr.r - text_w(&lab, 2) - 6, ly, 2, &INK, path)?;
            ly += 13;
        }
        Ok(())
    })
}

fn layers_energy(c: &ConfigSummary, path: &Path) -> Result<()> {
    let table = c
        .energy
        .first()
        .map(|e| e.table.clone())
        .unwrap_or_default();
    let nf = c.frames as f64;
    let mut exact = Vec::new();
    let mut est = Vec::new();
    for (p, l) in c.layers.iter().enumerate().skip(1) {
        let e: f64 = l
            .per_step
            .iter()
            .map(|s| {
                s.exact_j
                    .get(&table)
                    .map_or(0.0, |v| v.iter().map(|i| i.joules).sum::<f64>())
            })
            .sum::<f64>()
            / nf;
        let q: f64 = l
            .per_step
            .iter()
            .map(|s| s.paper_j.get(&table).copied().unwrap_or(0.0))
            .sum::<f64>()
            / nf;
        exact.push((p as f64, e.log10()));
        est.push((p as f64, q.log10()));
    }
    let (y0, y1) = range(exact.iter().chain(&est).map(|p| p.1));
    let y_label = "LOG10 J/FRAME  EXACT GREEN  PAPER RED";
    layer_plot(
        c,
        path,
        "ENERGY PER LAYER",
        y_label,
        (y0 - 0.2, y1 + 0.2),
        |a, fr| {
            for (series, col) in [(&exact, SERIES[2]), (&est, SERIES[3])] {
                let pts: Vec<(i32, i32)> = series
                    .iter()
                    .filter(|p| p.1.is_finite())
                    .map(|p| fr.px(p.0, p.1))
                    .collect();
                polyline(a, pts, 4, &col, path)?;
            }
            Ok(())
        },
    )
}

/// A plot over the layers in graph order (x from 1 to n - 1: population 0,
/// the voxel input, is left out), titled `{what} {configuration key}`;
/// `draw` adds the series inside its frame.
fn layer_plot(
    c: &ConfigSummary,
    path: &Path,
    what: &str,
    y_label: &str,
    y_range: (f64, f64),
    draw: impl FnOnce(&Area, &Frame) -> Result<()>,
) -> Result<()> {
    let fr = Frame::new((1.0, (c.layers.len().max(2) - 1) as f64), y_range);
    render(path, |a| {
        let title = format!("{what} {}", c.configuration.key);
        fr.axes(a, &title, "LAYER (GRAPH ORDER)", y_label, path)?;
        draw(a, &fr)
    })
}

fn firing_rate(c: &ConfigSummary, path: &Path) -> Result<()> {
    let steps = c.configuration.steps;
    let series: Vec<Vec<(f64, f64)>> = (0..steps)
        .map(|t| {
            c.layers
                .iter()
                .enumerate()
                .skip(1)
                .map(|(p, l)| (p as f64, l.per_step[t].firing_rate))
                .collect()
        })
        .collect();
    let (_, y1) = range(series.iter().flatten().map(|p| p.1));
    let y_range = (0.0, y1.max(1e-6) * 1.1);
    layer_plot(
        c,
        path,
        "FIRING RATE",
        "SPIKES / NEURON / STEP",
        y_range,
        |a, fr| {
            for (t, s) in series.iter().enumerate() {
                let col = SERIES[t % SERIES.len()];
                let pts: Vec<(i32, i32)> = s.iter().map(|p| fr.px(p.0, p.1)).collect();
                polyline(a, pts, 3, &col, path)?;
                text(
                    a,
                    &format!("STEP {}", t + 1),
                    fr.r - 70,
                    fr.t + 10 + 14 * t as i32,
                    2,
                    &col,
                    path,
                )?;
            }
            Ok(())
        },
    )
}

/// Spike counts per BEV cell `[y][x]` of layer `pop` summed over z,
/// channels and steps.
pub fn spike_map(
    inputs: &StudyInputs,
    config: &crate::study::config::Configuration,
    frame: usize,
    pop: PopId,
) -> Result<(usize, usize, Vec<u64>)> {
    let f = &inputs.frames[frame];
    let plan = inputs.plan(config);
    let points = crate::data::points::read_points(&f.points_path)?;
    let mut opts = inputs.frame_options(config, 1);
    opts.run.record_spikes = true;
    let run = plan.run_points(&points, &opts, &format!("{},{}", f.seq, f.name))?;
    let g = plan.graph.pops[pop].grid;
    let mut m = vec![0u64; g.y * g.x];
    if let Some(rec) = &run.spikes {
        for step in &rec.per_pop[pop.index()] {
            for &s in step {
                let (site, _) = crate::engine::unpack(s);
                let [_, y, x] = g.coords(site);
                m[y * g.x + x] += 1;
            }
        }
    }
    Ok((g.y, g.x, m))
}

fn heatmap(inputs: &StudyInputs, s: &StudySummary, path: &Path) -> Result<()> {
    let Some(c) = focus(s) else { return Ok(()) };
    let graph = &inputs.plan(&c.configuration).graph;
    let pop = match &inputs.spec.heatmap_layer {
        Some(n) => graph
            .pop(n)
            .ok_or_else(|| Error::setting(Setting::HeatmapLayer, n, "not a layer of the model"))?,
        None => match graph
            .pops
            .iter()
            .position(|p| p.grid.z == 1 && matches!(p.kind, PopKind::Lif(_)))
        {
            Some(p) => PopId::new(p),
            None => return Ok(()),
        },
    };
    let frame = match &inputs.spec.heatmap_frame {
        Some(id) => {
            let id = id.trim_end_matches(".txt");
            inputs
                .frames
                .iter()
                .position(|f| format!("{},{}", f.seq, f.name.trim_end_matches(".txt")) == id)
                .ok_or_else(|| {
                    Error::setting(Setting::HeatmapFrame, id, "not a frame of the split")
                })?
        }
        None => 0,
    };
    let (ny, nx, m) = spike_map(inputs, &c.configuration, frame, pop)?;
    let max = m.iter().copied().max().unwrap_or(0).max(1) as f64;
    let f = &inputs.frames[frame];
    render(path, |a| {
        let title = format!(
            "SPIKES {} FRAME {} {} ({})",
            graph.pops[pop].name,
            f.seq,
            f.name.trim_end_matches(".txt"),
            c.configuration.key
        );
        text(a, &title, 20, 14, 2, &INK, path)?;
        let cell = ((W as i32 - 60) / nx as i32)
            .min((H as i32 - 100) / ny as i32)
            .max(1);
        let (ox, oy) = (30, 50);
        for y in 0..ny {
            for x in 0..nx {
                let v = m[y * nx + x] as f64 / max;
                let col = RGBColor(
                    (255.0 * v) as u8,
                    (80.0 * v) as u8,
                    (40.0 + 120.0 * (1.0 - v)) as u8,
                );
                // y up: row 0 at the bottom.
                let py = oy + (ny - 1 - y) as i32 * cell;
                let px = ox + x as i32 * cell;
                a.draw(&Rectangle::new(
                    [(px, py), (px + cell - 1, py + cell - 1)],
                    col.filled(),
                ))
                .map_err(|e| derr(path, e))?;
            }
        }
        let lab = format!("MAX {} SPIKES PER CELL", max as u64);
        text(a, &lab, 30, oy + ny as i32 * cell + 10, 2, &INK, path)?;
        Ok(())
    })
}

/// Writes every plot into `out`.
pub fn write_plots(inputs: &StudyInputs, s: &StudySummary, out: &Path) -> Result<()> {
    ap_energy(s, &out.join("ap_energy.png"))?;
    if let Some(c) = focus(s) {
        layers_energy(c, &out.join("layers_energy.png"))?;
        firing_rate(c, &out.join("firing_rate.png"))?;
    }
    heatmap(inputs, s, &out.join("spike_heatmap.png"))
}
