//! A picture a person can read: the BEV-HD map upscaled, the other agents' boxes and their
//! futures, plan vs ground truth, a scale bar, a legend of the map classes, the scene's facts
//! (status, command, L2, fallback with its reason) and, beside it, the exact model input.
//!
//! It is for people only: nothing here feeds a planner. The map is the very image the planner
//! was given (same bytes as `Render`), upscaled (bilinear) to [`VIEW_SIZE`] so the PCA colours
//! are exactly the model's, with the overlays drawn at the high resolution; the panel shows the
//! model input again at its own resolution.

use tiny_skia::{FillRule, Paint, PathBuilder, Pixmap, Stroke, Transform};

use super::geometry::ImageFrame;
use super::render::{self, GT_COLOR, PRED_COLOR, RenderConfig};
use super::{Extent, MapClass, Waypoint};
use crate::error::Result;

/// Side of the upscaled map, pixels.
pub const VIEW_SIZE: u32 = 728;
/// Width of the panel right of the map (legend, facts, model input).
const PANEL_W: u32 = 300;
/// Text scale: 5 x 7 glyphs drawn at this many pixels per dot.
const TEXT_SCALE: u32 = 2;
const CHAR_W: u32 = 6 * TEXT_SCALE;
const LINE_H: u32 = 10 * TEXT_SCALE;

const VEHICLE_FILL: [u8; 3] = [245, 245, 245];
const PEDESTRIAN_FILL: [u8; 3] = [170, 90, 255];
const FUTURE_COLOR: [u8; 3] = [20, 20, 20];
const FALLBACK_COLOR: [u8; 3] = [230, 30, 30];
const PANEL_BG: [u8; 3] = [28, 28, 32];
const TEXT_COLOR: [u8; 3] = [235, 235, 235];

/// An agent as the debug view draws it: boxes at t = 0.5, 1.0, ... s (EGO frame).
#[derive(Debug, Clone, PartialEq)]
pub struct AgentFuture {
    pub pedestrian: bool,
    /// `(x, y, yaw, length, width)` per future step.
    pub boxes: Vec<[f64; 5]>,
}

/// Everything the debug view shows.
#[derive(Debug, Clone, Default)]
pub struct DebugView {
    /// Heading line (scene id, planner).
    pub title: String,
    /// The plan that was returned (after any fallback).
    pub plan: Option<Vec<Waypoint>>,
    pub ground_truth: Option<Vec<Waypoint>>,
    pub agents: Vec<AgentFuture>,
    /// Why the planner fell back to the baseline, if it did.
    pub fallback: Option<String>,
    /// Extra fact lines (scenario, latency, ...).
    pub notes: Vec<String>,
}

/// Agents of a scene record, for the view.
pub fn agents_of(rec: &crate::proto::SceneRecord) -> Vec<AgentFuture> {
    rec.agents
        .iter()
        .map(|a| AgentFuture {
            pedestrian: a.kind == crate::proto::AgentKind::Pedestrian as i32,
            boxes: a
                .boxes
                .iter()
                .map(|b| [b.x, b.y, b.yaw, b.length, b.width])
                .collect(),
        })
        .collect()
}

/// Renders the debug view: `model_input` (the BEV-HD map image over `extent`) upscaled to
/// [`VIEW_SIZE`] with the overlays, and the panel.
pub fn render_debug_view(
    model_input: &image::RgbImage,
    extent: Extent,
    v: &DebugView,
) -> Result<image::RgbImage> {
    let cfg = RenderConfig {
        image_size: VIEW_SIZE,
        extent,
    };
    super::tensor::validate_extent(&extent, "image_extent")?;
    let mut map = image::imageops::resize(
        model_input,
        VIEW_SIZE,
        VIEW_SIZE,
        image::imageops::FilterType::Triangle,
    );
    let frame = cfg.frame();
    if let Some(mut pm) = super::render::rgb_to_pixmap(&map) {
        let ppm = 1.0 / frame.metres_per_pixel();
        for a in &v.agents {
            draw_agent(&mut pm, &frame, ppm, a);
        }
        map = super::render::pixmap_to_rgb(&pm);
    }
    if let Some(gt) = &v.ground_truth {
        render::draw_trajectory(&mut map, &cfg, gt, GT_COLOR);
    }
    if let Some(p) = &v.plan {
        let color = if v.fallback.is_some() {
            FALLBACK_COLOR
        } else {
            PRED_COLOR
        };
        render::draw_trajectory(&mut map, &cfg, p, color);
    }
    scale_bar(&mut map, &frame);
    if v.fallback.is_some() {
        for t in 0..5 {
            rect_outline(
                &mut map,
                t,
                t,
                VIEW_SIZE - 2 * t,
                VIEW_SIZE - 2 * t,
                FALLBACK_COLOR,
            );
        }
    }

    let mut out = image::RgbImage::from_pixel(VIEW_SIZE + PANEL_W, VIEW_SIZE, image::Rgb(PANEL_BG));
    image::imageops::replace(&mut out, &map, 0, 0);
    panel(&mut out, model_input, v);
    Ok(out)
}

/// Writes the debug view as a PNG.
pub fn write_debug_view(
    path: &std::path::Path,
    model_input: &image::RgbImage,
    extent: Extent,
    v: &DebugView,
) -> anyhow::Result<()> {
    let img = render_debug_view(model_input, extent, v)?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(path, render::encode_png(&img)?)?;
    Ok(())
}

/// Writes the debug view of a scene record: its ground truth and agents, `plan` (after any
/// fallback; `fallback` is the reason), the record's status and command, L2 against the ground
/// truth, and `notes`.
pub fn write_record_view(
    path: &std::path::Path,
    model_input: &image::RgbImage,
    extent: Extent,
    rec: &crate::proto::SceneRecord,
    plan: Option<&[Waypoint]>,
    fallback: Option<String>,
    mut notes: Vec<String>,
) -> anyhow::Result<()> {
    let gt = crate::api::trajectory_from_proto(&rec.ground_truth, "ground_truth")
        .ok()
        .map(|t| t.to_vec());
    let mut facts = vec![format!("scenario {}", rec.scenario)];
    if let Some(req) = &rec.request {
        if let Some(st) = &req.ego_status {
            facts.push(format!(
                "v {:.1} m/s a {:.1} m/s2 yaw {:.2}",
                st.velocity_x, st.acceleration_x, st.yaw_rate
            ));
        }
        let cmd = crate::proto::DrivingCommand::try_from(req.command)
            .map(|c| {
                c.as_str_name()
                    .trim_start_matches("DRIVING_COMMAND_")
                    .to_string()
            })
            .unwrap_or_else(|_| "?".into());
        facts.push(format!("command {cmd}"));
    }
    if let (Some(p), Some(g)) = (plan, &gt)
        && p.len() == g.len()
        && !p.is_empty()
    {
        let l2: Vec<f64> = p
            .iter()
            .zip(g)
            .map(|(a, b)| (a.x - b.x).hypot(a.y - b.y))
            .collect();
        facts.push(format!(
            "L2 1/2/3 s {:.2} {:.2} {:.2} m",
            l2[1.min(l2.len() - 1)],
            l2[3.min(l2.len() - 1)],
            l2[l2.len() - 1]
        ));
    }
    // Collisions on the ST-P3 occupancy grid (the metric's check), for the plan and the GT.
    if let Some(p) = plan
        && let Ok(t) = <[Waypoint; crate::scene::NUM_WAYPOINTS]>::try_from(p)
    {
        let occ = crate::eval::occupancy(rec);
        let hits = crate::eval::metrics::collisions_grid(&t, &occ);
        let first = hits.iter().position(|&h| h);
        facts.push(match first {
            Some(k) => format!("PLAN COLLIDES AT {:.1} S", 0.5 * (k + 1) as f64),
            None => "plan collision-free".to_string(),
        });
    }
    facts.append(&mut notes);
    let v = DebugView {
        title: rec.scene_id.clone(),
        plan: plan.map(|p| p.to_vec()),
        ground_truth: gt,
        agents: agents_of(rec),
        fallback,
        notes: facts,
    };
    write_debug_view(path, model_input, extent, &v)
}

/// Where `eval` writes the debug view of its example of `scenario`: `<grid stem>_debug/`.
pub fn eval_debug_path(grid: &std::path::Path, scenario: &str) -> std::path::PathBuf {
    let stem = grid
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "eval".into());
    let safe: String = scenario
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    grid.with_file_name(format!("{stem}_debug"))
        .join(format!("{safe}.png"))
}

/// `<stem>_debug.png` next to `path`.
pub fn debug_path(path: &std::path::Path) -> std::path::PathBuf {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scene".into());
    path.with_file_name(format!("{stem}_debug.png"))
}

fn paint(color: [u8; 3], alpha: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(color[0], color[1], color[2], alpha);
    p.anti_alias = true;
    p
}

fn box_path(frame: &ImageFrame, b: &[f64; 5]) -> Option<tiny_skia::Path> {
    let [x, y, yaw, l, w] = *b;
    if !(x.is_finite() && y.is_finite() && yaw.is_finite() && l.is_finite() && w.is_finite()) {
        return None;
    }
    let e = &frame.extent;
    let reach = 0.5 * l.abs().max(w.abs()) + 1.0;
    if x < e.x_min - reach || x > e.x_max + reach || y < e.y_min - reach || y > e.y_max + reach {
        return None;
    }
    let (c, s) = (yaw.cos(), yaw.sin());
    let (hl, hw) = (0.5 * l.clamp(0.0, 50.0), 0.5 * w.clamp(0.0, 50.0));
    let mut pb = PathBuilder::new();
    for (i, (dl, dw)) in [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]
        .iter()
        .enumerate()
    {
        let p = [x + dl * c - dw * s, y + dl * s + dw * c];
        let [u, v] = frame.ego_to_pixel(p);
        if i == 0 {
            pb.move_to(u as f32, v as f32);
        } else {
            pb.line_to(u as f32, v as f32);
        }
    }
    pb.close();
    pb.finish()
}

fn draw_agent(pm: &mut Pixmap, frame: &ImageFrame, ppm: f64, a: &AgentFuture) {
    let fill = if a.pedestrian {
        PEDESTRIAN_FILL
    } else {
        VEHICLE_FILL
    };
    // Future path through the box centres, then the later boxes as fading outlines, then the
    // first box (0.5 s) filled.
    let centres: Vec<[f64; 2]> = a
        .boxes
        .iter()
        .filter(|b| b.iter().all(|v| v.is_finite()))
        .map(|b| frame.ego_to_pixel([b[0], b[1]]))
        .filter(|p| p[0].abs() < 1e5 && p[1].abs() < 1e5)
        .collect();
    let travelled: f64 = centres
        .windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum();
    // A standing agent has no path to draw (tiny-skia refuses zero-length strokes).
    if centres.len() >= 2 && travelled >= 1.0 {
        let mut pb = PathBuilder::new();
        pb.move_to(centres[0][0] as f32, centres[0][1] as f32);
        for p in &centres[1..] {
            pb.line_to(p[0] as f32, p[1] as f32);
        }
        if let Some(path) = pb.finish() {
            let st = Stroke {
                width: (0.25 * ppm).max(1.0) as f32,
                ..Stroke::default()
            };
            pm.stroke_path(&path, &paint(fill, 230), &st, Transform::identity(), None);
        }
    }
    let n = a.boxes.len();
    for (k, b) in a.boxes.iter().enumerate().rev() {
        let Some(path) = box_path(frame, b) else {
            continue;
        };
        if k == 0 {
            pm.fill_path(
                &path,
                &paint(fill, 235),
                FillRule::Winding,
                Transform::identity(),
                None,
            );
            let st = Stroke {
                width: 2.0,
                ..Stroke::default()
            };
            pm.stroke_path(
                &path,
                &paint(FUTURE_COLOR, 255),
                &st,
                Transform::identity(),
                None,
            );
        } else {
            let alpha = (200 - 150 * k / n.max(1)) as u8;
            let st = Stroke {
                width: 1.0,
                ..Stroke::default()
            };
            pm.stroke_path(
                &path,
                &paint(FUTURE_COLOR, alpha),
                &st,
                Transform::identity(),
                None,
            );
        }
    }
}

/// A 10 m (or 20 m on wide extents) scale bar in the bottom-left corner.
fn scale_bar(img: &mut image::RgbImage, frame: &ImageFrame) {
    let mpp = frame.metres_per_pixel();
    if !(mpp.is_finite() && mpp > 0.0) {
        return;
    }
    let metres = if 10.0 / mpp < 60.0 { 20.0 } else { 10.0 };
    let len = (metres / mpp).round().clamp(10.0, 400.0) as u32;
    let (x0, y0) = (16u32, VIEW_SIZE - 28);
    fill_rect(img, x0 - 4, y0 - 22, len + 8, 34, [0, 0, 0]);
    fill_rect(img, x0, y0, len, 6, [255, 255, 255]);
    fill_rect(img, x0, y0 - 6, 2, 12, [255, 255, 255]);
    fill_rect(img, x0 + len - 2, y0 - 6, 2, 12, [255, 255, 255]);
    text(img, x0, y0 - 20, &format!("{metres:.0} M"), [255, 255, 255]);
}

fn panel(img: &mut image::RgbImage, inp: &image::RgbImage, v: &DebugView) {
    let x0 = VIEW_SIZE + 12;
    let max_chars = ((PANEL_W - 24) / CHAR_W) as usize;
    let mut y = 10;
    {
        text(img, x0, y, "MODEL INPUT", TEXT_COLOR);
        y += LINE_H;
        let side = inp.width().min(PANEL_W - 24);
        let shown = if inp.width() > side {
            image::imageops::resize(inp, side, side, image::imageops::FilterType::Triangle)
        } else {
            inp.clone()
        };
        image::imageops::replace(img, &shown, x0 as i64, y as i64);
        y += shown.height() + 8;
    }
    for line in wrap(&v.title, max_chars) {
        text(img, x0, y, &line, TEXT_COLOR);
        y += LINE_H;
    }
    for note in &v.notes {
        for line in wrap(note, max_chars) {
            text(img, x0, y, &line, TEXT_COLOR);
            y += LINE_H;
        }
    }
    if let Some(reason) = &v.fallback {
        for line in wrap(&format!("FALLBACK: {reason}"), max_chars) {
            text(img, x0, y, &line, FALLBACK_COLOR);
            y += LINE_H;
        }
    }
    y += 6;
    let legend: [(&str, [u8; 3], bool); 12] = [
        (
            "LANE DIVIDER",
            render::map_class_color(MapClass::LaneDivider),
            false,
        ),
        (
            "ROAD DIVIDER",
            render::map_class_color(MapClass::RoadDivider),
            false,
        ),
        (
            "ROAD BOUNDARY",
            render::map_class_color(MapClass::RoadBoundary),
            false,
        ),
        (
            "PED CROSSING",
            render::map_class_color(MapClass::PedCrossing),
            false,
        ),
        (
            "LANE CENTERLINE",
            render::map_class_color(MapClass::LaneCenterline),
            false,
        ),
        (
            "STOP LINE",
            render::map_class_color(MapClass::StopLine),
            false,
        ),
        ("VEHICLE AT 0.5 S", VEHICLE_FILL, true),
        ("PEDESTRIAN AT 0.5 S", PEDESTRIAN_FILL, true),
        ("AGENT FUTURE TO 3 S", FUTURE_COLOR, false),
        ("PLAN", PRED_COLOR, false),
        ("GROUND TRUTH", GT_COLOR, false),
        ("FALLBACK PLAN", FALLBACK_COLOR, false),
    ];
    for (label, color, filled) in legend {
        if y + LINE_H > VIEW_SIZE {
            break;
        }
        if filled {
            fill_rect(img, x0, y + 1, 24, 12, [0, 0, 0]);
            fill_rect(img, x0 + 2, y + 3, 20, 8, color);
        } else {
            // A light backing so dark swatches (agent futures) stay visible on the panel.
            fill_rect(img, x0 - 1, y + 2, 26, 9, [150, 150, 150]);
            fill_rect(img, x0, y + 4, 24, 5, color);
        }
        text(img, x0 + 32, y, label, TEXT_COLOR);
        y += LINE_H;
    }
}

/// Greedy word wrap to `width` characters (long words are cut).
fn wrap(s: &str, width: usize) -> Vec<String> {
    let width = width.max(1);
    let mut out = Vec::new();
    let mut cur = String::new();
    for word in s.split_whitespace() {
        let mut word: String = word.chars().collect();
        while word.chars().count() > width {
            if !cur.is_empty() {
                out.push(std::mem::take(&mut cur));
            }
            let head: String = word.chars().take(width).collect();
            word = word.chars().skip(width).collect();
            out.push(head);
        }
        if cur.is_empty() {
            cur = word;
        } else if cur.chars().count() + 1 + word.chars().count() <= width {
            cur.push(' ');
            cur.push_str(&word);
        } else {
            out.push(std::mem::replace(&mut cur, word));
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

fn fill_rect(img: &mut image::RgbImage, x: u32, y: u32, w: u32, h: u32, c: [u8; 3]) {
    for yy in y..(y + h).min(img.height()) {
        for xx in x..(x + w).min(img.width()) {
            img.put_pixel(xx, yy, image::Rgb(c));
        }
    }
}

fn rect_outline(img: &mut image::RgbImage, x: u32, y: u32, w: u32, h: u32, c: [u8; 3]) {
    if w == 0 || h == 0 {
        return;
    }
    fill_rect(img, x, y, w, 1, c);
    fill_rect(img, x, y + h - 1, w, 1, c);
    fill_rect(img, x, y, 1, h, c);
    fill_rect(img, x + w - 1, y, 1, h, c);
}

/// Draws `s` (upper-cased; unknown characters as '?') with the built-in 5 x 7 font.
fn text(img: &mut image::RgbImage, x: u32, y: u32, s: &str, c: [u8; 3]) {
    for (i, ch) in s.chars().enumerate() {
        let rows = glyph(ch.to_ascii_uppercase());
        let gx = x + i as u32 * CHAR_W;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..5u32 {
                if bits & (0x10 >> col) != 0 {
                    fill_rect(
                        img,
                        gx + col * TEXT_SCALE,
                        y + r as u32 * TEXT_SCALE,
                        TEXT_SCALE,
                        TEXT_SCALE,
                        c,
                    );
                }
            }
        }
    }
}

/// 5 x 7 glyph rows (bit 4 = leftmost column).
fn glyph(c: char) -> [u8; 7] {
    match c {
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [30, 17, 17, 17, 17, 17, 30],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 10, 4, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        ' ' => [0; 7],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        ',' => [0, 0, 0, 0, 12, 4, 8],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        '/' => [1, 1, 2, 4, 8, 16, 16],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        '[' => [14, 8, 8, 8, 8, 8, 14],
        ']' => [14, 2, 2, 2, 2, 2, 14],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        '=' => [0, 0, 31, 0, 31, 0, 0],
        '+' => [0, 4, 4, 31, 4, 4, 0],
        '_' => [0, 0, 0, 0, 0, 0, 31],
        '>' => [8, 4, 2, 1, 2, 4, 8],
        '<' => [2, 4, 8, 16, 8, 4, 2],
        '^' => [4, 10, 17, 0, 0, 0, 0],
        '\'' => [4, 4, 8, 0, 0, 0, 0],
        _ => [14, 17, 1, 2, 4, 0, 4],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene_and_record() -> (image::RgbImage, crate::proto::SceneRecord) {
        let rec = crate::synth::generate(
            crate::synth::ScenarioKind::StopObstacle,
            7,
            &crate::synth::SynthConfig::default(),
        );
        let scene = crate::api::scene_from_request(
            rec.request.as_ref().unwrap(),
            &crate::api::Limits::default(),
        )
        .unwrap();
        let cfg = RenderConfig {
            image_size: 224,
            extent: Extent::default(),
        };
        let img = render::render_bev_hd(&scene, None, &cfg).unwrap().image;
        (img, rec)
    }

    #[test]
    fn view_has_map_panel_agents_and_marks_fallback() {
        let (input, rec) = scene_and_record();
        let gt = crate::api::trajectory_from_proto(&rec.ground_truth, "gt").unwrap();
        let mut v = DebugView {
            title: rec.scene_id.clone(),
            plan: Some(gt.to_vec()),
            ground_truth: Some(gt.to_vec()),
            agents: agents_of(&rec),
            notes: vec!["speed 10.0 m/s".into()],
            ..Default::default()
        };
        assert!(!v.agents.is_empty());
        let ok = render_debug_view(&input, Extent::default(), &v).unwrap();
        assert_eq!((ok.width(), ok.height()), (VIEW_SIZE + PANEL_W, VIEW_SIZE));
        // The model input is shown unchanged in the panel.
        let (px, py) = (VIEW_SIZE + 12, 10 + LINE_H);
        for (x, y) in [(0, 0), (100, 50), (223, 223)] {
            assert_eq!(ok.get_pixel(px + x, py + y), input.get_pixel(x, y));
        }
        assert_ne!(ok.get_pixel(2, 2).0, FALLBACK_COLOR);
        v.fallback = Some("kinematics: jerk 40.0 m/s^3 at step 3 exceeds 15.0".into());
        let fb = render_debug_view(&input, Extent::default(), &v).unwrap();
        assert_eq!(fb.get_pixel(2, 2).0, FALLBACK_COLOR);
        if let Ok(dir) = std::env::var("BEVVLM_DEBUG_VIEW_OUT") {
            fb.save(std::path::Path::new(&dir).join("debug_view_test.png"))
                .unwrap();
        }
    }

    #[test]
    fn bad_numbers_do_not_panic() {
        let (input, _) = scene_and_record();
        let bad = Waypoint {
            x: f64::NAN,
            y: f64::INFINITY,
            t: 0.5,
        };
        let v = DebugView {
            title: "x".repeat(500),
            plan: Some(vec![bad; 6]),
            agents: vec![AgentFuture {
                pedestrian: false,
                boxes: vec![[f64::NAN, 1e300, 0.0, 4.0, 2.0], [1e9, 0.0, 0.0, 1e9, -3.0]],
            }],
            fallback: Some("é ünicode ✓".into()),
            ..Default::default()
        };
        render_debug_view(&input, Extent::default(), &v).unwrap();
        let tiny = image::RgbImage::new(1, 1);
        render_debug_view(&tiny, Extent::default(), &v).unwrap();
    }

    #[test]
    fn wrap_breaks_lines_and_long_words() {
        assert_eq!(wrap("ab cd ef", 5), vec!["ab cd", "ef"]);
        assert_eq!(wrap("abcdefgh", 3), vec!["abc", "def", "gh"]);
        assert!(wrap("", 3).is_empty());
    }
}
