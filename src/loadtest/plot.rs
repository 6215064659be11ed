//! A dependency-free line chart as PNG: latency against achieved throughput, one point per load
//! level. Lines and markers are drawn with `tiny-skia` (already used by the renderer); text uses
//! the classic 5 x 7 pixel ASCII bitmap font embedded below, so no font file is needed.

use std::path::Path;

use super::{LevelReport, LoadMode};

use anyhow::Context;
use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Rect, Stroke, StrokeDash, Transform};

/// One data point; `label` (may be empty) is written next to it. Lines join consecutive points
/// of the same `group` only; group 0 is marked with circles, any other with squares.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub label: String,
    pub group: u32,
}

/// A polyline with markers, in the order of its points.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub color: [u8; 3],
    pub dashed: bool,
    /// Write the points' labels next to them.
    pub show_labels: bool,
    pub points: Vec<Point>,
}

/// Y axis scale.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YScale {
    Linear,
    Log,
    /// Log when all values are positive and span more than 30x, else linear.
    Auto,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    pub title: String,
    /// A second, smaller title line (configuration, model).
    pub subtitle: String,
    pub x_label: String,
    pub y_label: String,
    pub y_scale: YScale,
    pub series: Vec<Series>,
    /// Lines written under the legend (e.g. what the marker shapes mean).
    pub notes: Vec<String>,
}

pub const WIDTH: u32 = 1200;
pub const HEIGHT: u32 = 640;
const LEFT: f32 = 100.0;
/// Room for the legend right of the plot area.
const RIGHT: f32 = 300.0;
const TOP: f32 = 80.0;
const BOTTOM: f32 = 80.0;

/// Classic 5 x 7 font, ASCII 0x20..=0x7E; five column bytes per glyph, bit 0 is the top row.
const FONT: [[u8; 5]; 95] = [
    [0x00, 0x00, 0x00, 0x00, 0x00], // ' '
    [0x00, 0x00, 0x5F, 0x00, 0x00], // !
    [0x00, 0x07, 0x00, 0x07, 0x00], // "
    [0x14, 0x7F, 0x14, 0x7F, 0x14], // #
    [0x24, 0x2A, 0x7F, 0x2A, 0x12], // $
    [0x23, 0x13, 0x08, 0x64, 0x62], // %
    [0x36, 0x49, 0x55, 0x22, 0x50], // &
    [0x00, 0x05, 0x03, 0x00, 0x00], // '
    [0x00, 0x1C, 0x22, 0x41, 0x00], // (
    [0x00, 0x41, 0x22, 0x1C, 0x00], // )
    [0x08, 0x2A, 0x1C, 0x2A, 0x08], // *
    [0x08, 0x08, 0x3E, 0x08, 0x08], // +
    [0x00, 0x50, 0x30, 0x00, 0x00], // ,
    [0x08, 0x08, 0x08, 0x08, 0x08], // -
    [0x00, 0x60, 0x60, 0x00, 0x00], // .
    [0x20, 0x10, 0x08, 0x04, 0x02], // /
    [0x3E, 0x51, 0x49, 0x45, 0x3E], // 0
    [0x00, 0x42, 0x7F, 0x40, 0x00], // 1
    [0x42, 0x61, 0x51, 0x49, 0x46], // 2
    [0x21, 0x41, 0x45, 0x4B, 0x31], // 3
    [0x18, 0x14, 0x12, 0x7F, 0x10], // 4
    [0x27, 0x45, 0x45, 0x45, 0x39], // 5
    [0x3C, 0x4A, 0x49, 0x49, 0x30], // 6
    [0x01, 0x71, 0x09, 0x05, 0x03], // 7
    [0x36, 0x49, 0x49, 0x49, 0x36], // 8
    [0x06, 0x49, 0x49, 0x29, 0x1E], // 9
    [0x00, 0x36, 0x36, 0x00, 0x00], // :
    [0x00, 0x56, 0x36, 0x00, 0x00], // ;
    [0x08, 0x14, 0x22, 0x41, 0x00], // <
    [0x14, 0x14, 0x14, 0x14, 0x14], // =
    [0x00, 0x41, 0x22, 0x14, 0x08], // >
    [0x02, 0x01, 0x51, 0x09, 0x06], // ?
    [0x32, 0x49, 0x79, 0x41, 0x3E], // @
    [0x7E, 0x11, 0x11, 0x11, 0x7E], // A
    [0x7F, 0x49, 0x49, 0x49, 0x36], // B
    [0x3E, 0x41, 0x41, 0x41, 0x22], // C
    [0x7F, 0x41, 0x41, 0x22, 0x1C], // D
    [0x7F, 0x49, 0x49, 0x49, 0x41], // E
    [0x7F, 0x09, 0x09, 0x09, 0x01], // F
    [0x3E, 0x41, 0x49, 0x49, 0x7A], // G
    [0x7F, 0x08, 0x08, 0x08, 0x7F], // H
    [0x00, 0x41, 0x7F, 0x41, 0x00], // I
    [0x20, 0x40, 0x41, 0x3F, 0x01], // J
    [0x7F, 0x08, 0x14, 0x22, 0x41], // K
    [0x7F, 0x40, 0x40, 0x40, 0x40], // L
    [0x7F, 0x02, 0x0C, 0x02, 0x7F], // M
    [0x7F, 0x04, 0x08, 0x10, 0x7F], // N
    [0x3E, 0x41, 0x41, 0x41, 0x3E], // O
    [0x7F, 0x09, 0x09, 0x09, 0x06], // P
    [0x3E, 0x41, 0x51, 0x21, 0x5E], // Q
    [0x7F, 0x09, 0x19, 0x29, 0x46], // R
    [0x46, 0x49, 0x49, 0x49, 0x31], // S
    [0x01, 0x01, 0x7F, 0x01, 0x01], // T
    [0x3F, 0x40, 0x40, 0x40, 0x3F], // U
    [0x1F, 0x20, 0x40, 0x20, 0x1F], // V
    [0x3F, 0x40, 0x38, 0x40, 0x3F], // W
    [0x63, 0x14, 0x08, 0x14, 0x63], // X
    [0x07, 0x08, 0x70, 0x08, 0x07], // Y
    [0x61, 0x51, 0x49, 0x45, 0x43], // Z
    [0x00, 0x7F, 0x41, 0x41, 0x00], // [
    [0x02, 0x04, 0x08, 0x10, 0x20], // backslash
    [0x00, 0x41, 0x41, 0x7F, 0x00], // ]
    [0x04, 0x02, 0x01, 0x02, 0x04], // ^
    [0x40, 0x40, 0x40, 0x40, 0x40], // _
    [0x00, 0x01, 0x02, 0x04, 0x00], // `
    [0x20, 0x54, 0x54, 0x54, 0x78], // a
    [0x7F, 0x48, 0x44, 0x44, 0x38], // b
    [0x38, 0x44, 0x44, 0x44, 0x20], // c
    [0x38, 0x44, 0x44, 0x48, 0x7F], // d
    [0x38, 0x54, 0x54, 0x54, 0x18], // e
    [0x08, 0x7E, 0x09, 0x01, 0x02], // f
    [0x0C, 0x52, 0x52, 0x52, 0x3E], // g
    [0x7F, 0x08, 0x04, 0x04, 0x78], // h
    [0x00, 0x44, 0x7D, 0x40, 0x00], // i
    [0x20, 0x40, 0x44, 0x3D, 0x00], // j
    [0x7F, 0x10, 0x28, 0x44, 0x00], // k
    [0x00, 0x41, 0x7F, 0x40, 0x00], // l
    [0x7C, 0x04, 0x18, 0x04, 0x78], // m
    [0x7C, 0x08, 0x04, 0x04, 0x78], // n
    [0x38, 0x44, 0x44, 0x44, 0x38], // o
    [0x7C, 0x14, 0x14, 0x14, 0x08], // p
    [0x08, 0x14, 0x14, 0x18, 0x7C], // q
    [0x7C, 0x08, 0x04, 0x04, 0x08], // r
    [0x48, 0x54, 0x54, 0x54, 0x20], // s
    [0x04, 0x3F, 0x44, 0x40, 0x20], // t
    [0x3C, 0x40, 0x40, 0x20, 0x7C], // u
    [0x1C, 0x20, 0x40, 0x20, 0x1C], // v
    [0x3C, 0x40, 0x30, 0x40, 0x3C], // w
    [0x44, 0x28, 0x10, 0x28, 0x44], // x
    [0x0C, 0x50, 0x50, 0x50, 0x3C], // y
    [0x44, 0x64, 0x54, 0x4C, 0x44], // z
    [0x00, 0x08, 0x36, 0x41, 0x00], // {
    [0x00, 0x00, 0x7F, 0x00, 0x00], // |
    [0x00, 0x41, 0x36, 0x08, 0x00], // }
    [0x08, 0x04, 0x08, 0x10, 0x08], // ~
];

/// Lower-case letters with descenders, redrawn over 9 rows (bit 8 is the lowest) so that they
/// sit on the baseline like the others instead of being squeezed into 7 rows.
fn descender(c: char) -> Option<[u16; 5]> {
    Some(match c {
        'g' => [0x138, 0x144, 0x144, 0x144, 0x0FC],
        'j' => [0x100, 0x100, 0x100, 0x0FD, 0x000],
        'p' => [0x1FC, 0x044, 0x044, 0x044, 0x038],
        'q' => [0x038, 0x044, 0x044, 0x044, 0x1FC],
        'y' => [0x13C, 0x140, 0x140, 0x120, 0x0FC],
        _ => return None,
    })
}

/// Column bitmaps of a character (bit 0 = top row), `?` for anything outside printable ASCII.
fn glyph(c: char) -> [u16; 5] {
    if let Some(g) = descender(c) {
        return g;
    }
    let i = c as u32;
    let cols = if (0x20..=0x7E).contains(&i) {
        FONT[(i - 0x20) as usize]
    } else {
        FONT[('?' as u32 - 0x20) as usize]
    };
    cols.map(u16::from)
}

/// Width in pixels of `text` at `scale` (6 font pixels per character, the last column blank).
pub fn text_width(text: &str, scale: f32) -> f32 {
    (text.chars().count() as f32 * 6.0 - 1.0).max(0.0) * scale
}

fn paint(rgb: [u8; 3]) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(Color::from_rgba8(rgb[0], rgb[1], rgb[2], 255));
    p.anti_alias = true;
    p
}

/// Writes `text` with its top-left corner at `(x, y)`; `vertical` writes bottom-to-top (rotated
/// a quarter turn counter-clockwise) with `(x, y)` the bottom-left corner.
fn draw_text(
    pm: &mut Pixmap,
    text: &str,
    x: f32,
    y: f32,
    scale: f32,
    rgb: [u8; 3],
    vertical: bool,
) {
    let mut p = paint(rgb);
    p.anti_alias = false;
    for (i, c) in text.chars().enumerate() {
        let cols = glyph(c);
        for (gx, col) in cols.iter().enumerate() {
            for gy in 0..9 {
                if col >> gy & 1 == 0 {
                    continue;
                }
                let u = (i * 6 + gx) as f32 * scale;
                let v = gy as f32 * scale;
                let (px, py) = if vertical {
                    (x + v, y - u - scale)
                } else {
                    (x + u, y + v)
                };
                if let Some(r) = Rect::from_xywh(px, py, scale, scale) {
                    pm.fill_rect(r, &p, Transform::identity(), None);
                }
            }
        }
    }
}

fn line(pm: &mut Pixmap, pts: &[(f32, f32)], rgb: [u8; 3], width: f32, dash: bool) {
    if pts.len() < 2 {
        return;
    }
    let mut pb = PathBuilder::new();
    pb.move_to(pts[0].0, pts[0].1);
    for &(x, y) in &pts[1..] {
        pb.line_to(x, y);
    }
    let Some(path) = pb.finish() else { return };
    let stroke = Stroke {
        width,
        dash: if dash {
            StrokeDash::new(vec![8.0, 5.0], 0.0)
        } else {
            None
        },
        ..Default::default()
    };
    pm.stroke_path(&path, &paint(rgb), &stroke, Transform::identity(), None);
}

fn marker(pm: &mut Pixmap, x: f32, y: f32, rgb: [u8; 3], square: bool) {
    let path = if square {
        Rect::from_xywh(x - 4.5, y - 4.5, 9.0, 9.0).map(PathBuilder::from_rect)
    } else {
        PathBuilder::from_circle(x, y, 4.5)
    };
    if let Some(c) = path {
        pm.fill_path(
            &c,
            &paint(rgb),
            FillRule::Winding,
            Transform::identity(),
            None,
        );
    }
}

/// `text` cut to at most `max_px` wide at `scale`, ending in `...` when cut.
fn fit(text: &str, max_px: f32, scale: f32) -> String {
    if text_width(text, scale) <= max_px {
        return text.to_string();
    }
    let keep = ((max_px / scale + 1.0) / 6.0) as usize;
    let mut s: String = text.chars().take(keep.saturating_sub(3)).collect();
    s.push_str("...");
    s
}

/// Step of about `span / target` rounded to 1, 2 or 5 times a power of ten.
pub fn nice_step(span: f64, target: f64) -> f64 {
    let raw = (span / target).max(f64::MIN_POSITIVE);
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    let nice = if f <= 1.0 {
        1.0
    } else if f <= 2.0 {
        2.0
    } else if f <= 5.0 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

/// A tick label with as many decimals as the step needs.
pub fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil().clamp(0.0, 6.0) as usize
    };
    format!("{v:.decimals$}")
}

struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
}

impl Axis {
    fn frac(&self, v: f64) -> f64 {
        if self.log {
            (v.max(self.lo).log10() - self.lo.log10()) / (self.hi.log10() - self.lo.log10())
        } else {
            (v - self.lo) / (self.hi - self.lo)
        }
    }

    /// (value, label) of the ticks.
    fn ticks(&self) -> Vec<(f64, String)> {
        if self.log {
            let mut out = Vec::new();
            let mut decade = 10f64.powf(self.lo.log10().floor());
            while decade <= self.hi * 1.0001 {
                for m in [1.0, 2.0, 5.0] {
                    let v = decade * m;
                    if v >= self.lo * 0.9999 && v <= self.hi * 1.0001 {
                        out.push((v, tick_label(v, decade.min(1.0))));
                    }
                }
                decade *= 10.0;
            }
            out
        } else {
            let step = nice_step(self.hi - self.lo, 6.0);
            let mut out = Vec::new();
            let mut k = (self.lo / step).ceil();
            while k * step <= self.hi + step * 1e-9 {
                out.push((k * step, tick_label(k * step, step)));
                k += 1.0;
            }
            out
        }
    }
}

fn linear_axis(max: f64) -> Axis {
    let max = if max.is_finite() && max > 0.0 {
        max
    } else {
        1.0
    };
    let step = nice_step(max * 1.08, 6.0);
    Axis {
        lo: 0.0,
        hi: (max * 1.08 / step).ceil() * step,
        log: false,
    }
}

/// Draws the chart.
pub fn render(chart: &Chart) -> anyhow::Result<image::RgbImage> {
    let mut pm = Pixmap::new(WIDTH, HEIGHT).context("allocating the chart")?;
    pm.fill(Color::WHITE);
    let (w, h) = (WIDTH as f32, HEIGHT as f32);
    let (x0, x1, y0, y1) = (LEFT, w - RIGHT, h - BOTTOM, TOP);
    let black = [20, 20, 20];
    let grey = [225, 225, 225];

    let finite = |f: fn(&Point) -> f64| {
        chart
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(f))
            .filter(|v| v.is_finite())
            .collect::<Vec<f64>>()
    };
    let xs = finite(|p| p.x);
    let ys = finite(|p| p.y);
    let max = |v: &[f64]| v.iter().copied().fold(f64::NAN, f64::max);
    let min = |v: &[f64]| v.iter().copied().fold(f64::NAN, f64::min);
    let xa = linear_axis(max(&xs));
    let (ylo, yhi) = (min(&ys), max(&ys));
    let log = match chart.y_scale {
        YScale::Linear => false,
        YScale::Log => ylo > 0.0,
        YScale::Auto => ylo > 0.0 && yhi / ylo > 30.0,
    };
    let ya = if log {
        Axis {
            lo: 10f64.powf(ylo.log10().floor()),
            hi: 10f64
                .powf(yhi.log10().ceil())
                .max(10f64.powf(ylo.log10().floor() + 1.0)),
            log: true,
        }
    } else {
        linear_axis(yhi)
    };
    let px = |v: f64| x0 + (x1 - x0) * xa.frac(v) as f32;
    let py = |v: f64| y0 + (y1 - y0) * ya.frac(v) as f32;

    // Grid, ticks and tick labels.
    for (v, label) in xa.ticks() {
        let x = px(v);
        line(&mut pm, &[(x, y0), (x, y1)], grey, 1.0, false);
        line(&mut pm, &[(x, y0), (x, y0 + 6.0)], black, 1.5, false);
        draw_text(
            &mut pm,
            &label,
            x - text_width(&label, 2.0) / 2.0,
            y0 + 12.0,
            2.0,
            black,
            false,
        );
    }
    for (v, label) in ya.ticks() {
        let y = py(v);
        line(&mut pm, &[(x0, y), (x1, y)], grey, 1.0, false);
        line(&mut pm, &[(x0 - 6.0, y), (x0, y)], black, 1.5, false);
        draw_text(
            &mut pm,
            &label,
            x0 - 10.0 - text_width(&label, 2.0),
            y - 7.0,
            2.0,
            black,
            false,
        );
    }
    line(&mut pm, &[(x0, y1), (x0, y0), (x1, y0)], black, 2.0, false);

    // Titles and axis labels.
    draw_text(
        &mut pm,
        &fit(&chart.title, w - 40.0, 3.0),
        20.0,
        14.0,
        3.0,
        black,
        false,
    );
    let sub = fit(&chart.subtitle, w - 40.0, 2.0);
    draw_text(&mut pm, &sub, 20.0, 46.0, 2.0, [90, 90, 90], false);
    let xl = &chart.x_label;
    draw_text(
        &mut pm,
        xl,
        (x0 + x1 - text_width(xl, 2.0)) / 2.0,
        h - 34.0,
        2.0,
        black,
        false,
    );
    let yl = if log {
        format!("{} (log scale)", chart.y_label)
    } else {
        chart.y_label.clone()
    };
    draw_text(
        &mut pm,
        &yl,
        18.0,
        (y0 + y1 + text_width(&yl, 2.0)) / 2.0,
        2.0,
        black,
        true,
    );

    // Series: lines per group, then markers, then labels on a white patch.
    for s in &chart.series {
        let pts: Vec<&Point> = s
            .points
            .iter()
            .filter(|p| p.x.is_finite() && p.y.is_finite())
            .collect();
        for run in pts.chunk_by(|a, b| a.group == b.group) {
            let xy: Vec<(f32, f32)> = run.iter().map(|p| (px(p.x), py(p.y))).collect();
            line(&mut pm, &xy, s.color, 2.5, s.dashed);
        }
        for p in &pts {
            marker(&mut pm, px(p.x), py(p.y), s.color, p.group != 0);
        }
    }
    let mut white = Paint::default();
    white.set_color(Color::from_rgba8(255, 255, 255, 200));
    for s in chart.series.iter().filter(|s| s.show_labels) {
        for p in s
            .points
            .iter()
            .filter(|p| p.x.is_finite() && p.y.is_finite())
        {
            let (lx, ly) = (px(p.x) + 7.0, py(p.y) - 22.0);
            let patch = Rect::from_xywh(lx - 2.0, ly - 2.0, text_width(&p.label, 2.0) + 4.0, 22.0);
            if let Some(r) = patch {
                pm.fill_rect(r, &white, Transform::identity(), None);
            }
            draw_text(&mut pm, &p.label, lx, ly, 2.0, s.color, false);
        }
    }

    // Legend, right of the plot area.
    let lx = x1 + 24.0;
    let room = w - lx - 10.0;
    let mut ly = y1;
    for s in &chart.series {
        line(
            &mut pm,
            &[(lx, ly + 7.0), (lx + 36.0, ly + 7.0)],
            s.color,
            2.5,
            s.dashed,
        );
        marker(&mut pm, lx + 18.0, ly + 7.0, s.color, false);
        let name = fit(&s.name, room - 46.0, 2.0);
        draw_text(&mut pm, &name, lx + 46.0, ly, 2.0, black, false);
        ly += 24.0;
    }
    ly += 12.0;
    for note in &chart.notes {
        let note = fit(note, room, 2.0);
        draw_text(&mut pm, &note, lx, ly, 2.0, [90, 90, 90], false);
        ly += 20.0;
    }

    let data: Vec<u8> = pm
        .pixels()
        .iter()
        .flat_map(|p| {
            let c = p.demultiply();
            [c.red(), c.green(), c.blue()]
        })
        .collect();
    image::RgbImage::from_raw(WIDTH, HEIGHT, data).context("converting the chart")
}

/// Renders the chart and writes it as PNG.
pub fn save_png(chart: &Chart, path: &Path) -> anyhow::Result<()> {
    render(chart)?
        .save_with_format(path, image::ImageFormat::Png)
        .with_context(|| format!("writing {}", path.display()))
}

/// The latency-throughput chart of a sweep: p50 and p99 of OK responses, and p99 of all
/// responses, against achieved OK throughput; one point per level.
pub fn latency_chart(levels: &[LevelReport], subtitle: &str) -> Chart {
    let series = |name: &str,
                  color: [u8; 3],
                  dashed: bool,
                  labels: bool,
                  f: fn(&LevelReport) -> Option<f64>| Series {
        name: name.into(),
        color,
        dashed,
        show_labels: labels,
        points: levels
            .iter()
            .filter_map(|l| {
                f(l).map(|y| Point {
                    x: l.achieved_ok_rps,
                    y,
                    label: l.label.clone(),
                    group: match l.config.mode {
                        LoadMode::Closed { .. } => 0,
                        LoadMode::Open { .. } => 1,
                    },
                })
            })
            .collect(),
    };
    Chart {
        title: "Plan latency vs achieved throughput".into(),
        subtitle: subtitle.into(),
        x_label: "achieved throughput (OK responses / s)".into(),
        y_label: "latency (ms)".into(),
        y_scale: YScale::Auto,
        series: vec![
            series("p50 of OK", [31, 119, 180], false, false, |l| {
                l.latency_ok.p50_ms
            }),
            series("p99 of OK", [214, 39, 40], false, true, |l| {
                l.latency_ok.p99_ms
            }),
            series("p99 of all", [255, 127, 14], true, false, |l| {
                l.latency_all.p99_ms
            }),
        ],
        notes: vec![
            "circles: closed loop".into(),
            "  (c = concurrency)".into(),
            "squares: open loop".into(),
            "  (r = requests/s)".into(),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart(ys: &[f64]) -> Chart {
        Chart {
            title: "latency vs throughput".into(),
            subtitle: "test".into(),
            x_label: "achieved throughput (OK/s)".into(),
            y_label: "latency (ms)".into(),
            y_scale: YScale::Auto,
            series: vec![Series {
                name: "p50".into(),
                color: [200, 30, 30],
                dashed: false,
                show_labels: true,
                points: ys
                    .iter()
                    .enumerate()
                    .map(|(i, &y)| Point {
                        x: 10.0 * (i + 1) as f64,
                        y,
                        label: format!("c={}", 1 << i),
                        group: (i / 2) as u32,
                    })
                    .collect(),
            }],
            notes: vec!["circles: closed loop".into(), "squares: open loop".into()],
        }
    }

    fn red_pixels(img: &image::RgbImage) -> usize {
        img.pixels()
            .filter(|p| p[0] > 150 && p[1] < 100 && p[2] < 100)
            .count()
    }

    #[test]
    fn renders_series_axes_and_text() {
        let img = render(&chart(&[5.0, 6.0, 9.0, 20.0])).unwrap();
        assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
        assert!(red_pixels(&img) > 200, "the series is drawn");
        let dark = img.pixels().filter(|p| p[0] < 60 && p[1] < 60).count();
        assert!(dark > 2000, "axes and text are drawn ({dark})");
        // Empty and degenerate inputs still give an image.
        assert!(render(&chart(&[])).is_ok());
        assert!(render(&chart(&[f64::NAN, 0.0])).is_ok());
    }

    #[test]
    fn ticks_and_scales() {
        assert_eq!(nice_step(100.0, 5.0), 20.0);
        assert_eq!(nice_step(7.0, 6.0), 2.0);
        assert_eq!(nice_step(0.3, 6.0), 0.05);
        assert_eq!(tick_label(0.25, 0.05), "0.25");
        assert_eq!(tick_label(40.0, 20.0), "40");
        let a = linear_axis(93.0);
        assert!(a.hi >= 93.0 * 1.08 && a.hi <= 120.0);
        let t = a.ticks();
        assert_eq!(t.first().unwrap().0, 0.0);
        let l = Axis {
            lo: 1.0,
            hi: 1000.0,
            log: true,
        };
        let v: Vec<f64> = l.ticks().into_iter().map(|t| t.0).collect();
        assert_eq!(
            v,
            vec![1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0]
        );
        assert!((l.frac(10.0) - 1.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn glyphs_cover_printable_ascii() {
        assert_eq!(glyph('0'), [0x3E, 0x51, 0x49, 0x45, 0x3E]);
        assert_eq!(glyph('A'), [0x7E, 0x11, 0x11, 0x11, 0x7E]);
        assert_eq!(glyph('~'), FONT[94].map(u16::from));
        assert_eq!(glyph('p')[0], 0x1FC, "descenders reach below the baseline");
        assert_eq!(fit("abcdef", text_width("abcdef", 2.0), 2.0), "abcdef");
        assert_eq!(fit("abcdefghij", text_width("abcdef", 2.0), 2.0), "abc...");
        assert_eq!(glyph('é'), glyph('?'));
        assert_eq!(text_width("ab", 2.0), 22.0);
    }
}
