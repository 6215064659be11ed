//! The BEV-HD map image (paper, section 3.1): PCA colours of the BEV grid, resampled into the
//! ego-centric frame (ego at the centre, heading to the right, left up), with the vectorized HD
//! map drawn on top, and trajectory overlays for figures.
//!
//! Resampling goes through [`ImageFrame`] and [`ego_to_grid`], so a grid in any orientation
//! (forward-up HWC, BEVFusion's `(C, X, Y)`, ...) renders the same scene into the same image.
//! Bilinear weights are quantised to 1/256 and blended in integers: the blend is then exactly
//! symmetric under the axis swaps and mirrors between grid conventions, which is what makes two
//! orientations of one scene come out byte-identical rather than "equal up to float rounding".
//!
//! Map lines are stroked by [`super::stroke`] (distance coverage, the request path's largest
//! drawing cost otherwise); crossing fills, the ego box and figure overlays by tiny-skia.
//! Everything is deterministic: same input, same bytes (both are plain software rasterisers).

use std::time::Instant;

use tiny_skia::{FillRule, LineCap, LineJoin, Paint, Path, PathBuilder, Pixmap, Stroke, Transform};

use super::geometry::{ImageFrame, clip_segment, ego_to_grid};
use super::pca::{self, PcaBasis, PcaImage};
use super::stroke::{self, Scratch, Surface};
use super::tensor::validate_extent;
use super::{
    Bev, EGO_CENTRE_AHEAD_M, EGO_LENGTH_M, EGO_WIDTH_M, Extent, GridFrame, MapClass, MapElement,
    Scene, Waypoint,
};
use crate::error::{Error, Result};

/// Predicted trajectory colour (green, as in the paper's figures).
pub const PRED_COLOR: [u8; 3] = [40, 220, 60];
/// Ground-truth trajectory colour (orange, as in the paper's figures).
pub const GT_COLOR: [u8; 3] = [255, 150, 20];

/// Largest accepted image side: 72 x 72 patches of 28 px, far beyond what the VLM is fed.
pub const MAX_IMAGE_SIZE: u32 = 2016;
/// Qwen2.5-VL merges 2 x 2 patches of 14 px into one token: sides must be multiples of 28.
pub const PATCH: u32 = 28;

/// What image the planner sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderConfig {
    /// Side of the square image, pixels; a multiple of [`PATCH`] (`(S / 28)^2` VLM tokens).
    pub image_size: u32,
    /// EGO-frame area the image shows.
    pub extent: Extent,
}

impl Default for RenderConfig {
    /// 448 px (256 tokens) over +-50 m (the paper's range): 0.22 m per pixel.
    fn default() -> Self {
        RenderConfig {
            image_size: 448,
            extent: Extent::default(),
        }
    }
}

impl RenderConfig {
    /// `image_size` must be a positive multiple of 28 up to [`MAX_IMAGE_SIZE`]; `extent` finite
    /// with `min < max`.
    pub fn validate(&self) -> Result<()> {
        let s = self.image_size;
        if s == 0 || !s.is_multiple_of(PATCH) || s > MAX_IMAGE_SIZE {
            return Err(Error::config(
                "image_size",
                format!("{s} must be a positive multiple of {PATCH} up to {MAX_IMAGE_SIZE}"),
            ));
        }
        // A server setting, not a request field.
        validate_extent(&self.extent, "image_extent").map_err(|e| match e {
            Error::InvalidArgument { field, reason } => Error::config(field, reason),
            e => e,
        })
    }

    /// The pixel frame of images rendered with this configuration.
    pub fn frame(&self) -> ImageFrame {
        ImageFrame::new(self.image_size, self.extent)
    }
}

/// A rendered BEV-HD map and what it took.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub image: image::RgbImage,
    /// Per component, the fraction of the frame's variance the colours carry.
    pub explained_variance: [f32; 3],
    /// Whether a frozen PCA basis was used.
    pub frozen_pca: bool,
    /// Time spent in [`pca::project`].
    pub pca_ms: f64,
    /// Time spent resampling and drawing.
    pub render_ms: f64,
}

/// Stroke style of one map class. Widths are in metres so the map scales with the image.
struct Style {
    color: [u8; 3],
    width_m: f64,
}

/// The map palette, chosen to stand out against PCA colours and to stay clear of the
/// trajectory colours (green / orange):
/// - lane divider: white, 0.3 m
/// - road divider: yellow, 0.45 m
/// - road boundary: red, 0.6 m
/// - pedestrian crossing: blue outline 0.3 m, with a 35 % translucent blue fill (closed polygon)
/// - lane centerline: cyan, 0.2 m (thinnest: a guide, not a marking)
/// - stop line: magenta, 1.0 m (thick, so it reads as a barrier)
fn style(class: MapClass) -> Style {
    let (color, width_m) = match class {
        MapClass::LaneDivider => ([255, 255, 255], 0.3),
        MapClass::RoadDivider => ([255, 220, 0], 0.45),
        MapClass::RoadBoundary => ([235, 40, 40], 0.6),
        MapClass::PedCrossing => ([60, 140, 255], 0.3),
        MapClass::LaneCenterline => ([0, 220, 220], 0.2),
        MapClass::StopLine => ([255, 0, 200], 1.0),
    };
    Style { color, width_m }
}

/// The stroke colour of a map class in the BEV-HD map (for legends).
pub fn map_class_color(class: MapClass) -> [u8; 3] {
    style(class).color
}

/// Alpha of the pedestrian-crossing fill.
const CROSSING_FILL_ALPHA: u8 = 90;

/// Draw order: fills below lines, the thick stop lines on top.
const DRAW_ORDER: [MapClass; 6] = [
    MapClass::PedCrossing,
    MapClass::RoadBoundary,
    MapClass::RoadDivider,
    MapClass::LaneDivider,
    MapClass::LaneCenterline,
    MapClass::StopLine,
];

/// Renders the BEV-HD map: PCA of `scene.bev` (frozen `basis` when given), resampled bilinearly
/// into the ego-centric image (pixels outside the grid are black), the map polylines of
/// `scene.map` on top, and the ego box at the centre.
///
/// A decoded grid is projected with [`pca::project`]; a scene that kept the request's bytes
/// ([`Bev::Raw`]) with [`pca::project_raw`] when the basis is frozen (the same image), and is
/// decoded first for a per-frame fit.
pub fn render_bev_hd(
    scene: &Scene,
    basis: Option<&PcaBasis>,
    cfg: &RenderConfig,
) -> Result<Rendered> {
    cfg.validate()?;
    let t0 = Instant::now();
    let pca = match (&scene.bev, basis) {
        (Bev::Grid(g), _) => pca::project(g, basis)?,
        (Bev::Raw(r), Some(b)) => pca::project_raw(&r.view(), b)?,
        (Bev::Raw(r), None) => pca::project(&r.decode(), None)?,
    };
    let pca_ms = t0.elapsed().as_secs_f64() * 1e3;
    render_projected(&pca, pca_ms, &scene.bev.frame(), &scene.map, cfg)
}

/// The rest of [`render_bev_hd`] once the PCA image `pca` of a grid in orientation `grid` is
/// there (`pca_ms`: what computing it took, reported back): resampling, map, ego box.
pub fn render_projected(
    pca: &PcaImage,
    pca_ms: f64,
    grid: &GridFrame,
    map: &[MapElement],
    cfg: &RenderConfig,
) -> Result<Rendered> {
    render_with(pca, pca_ms, grid, map, cfg, true)
}

/// [`render_projected`] with every map element drawn on the whole image, one after the other
/// on the calling thread, as before the lines were drawn by bands (issue 16). The same bytes
/// (tested); kept as the baseline of `benches/scene_pipeline.rs`, not used by the service.
#[doc(hidden)]
pub fn render_projected_reference(
    pca: &PcaImage,
    grid: &GridFrame,
    map: &[MapElement],
    cfg: &RenderConfig,
) -> Result<Rendered> {
    render_with(pca, 0.0, grid, map, cfg, false)
}

fn render_with(
    pca: &PcaImage,
    pca_ms: f64,
    grid: &GridFrame,
    map: &[MapElement],
    cfg: &RenderConfig,
    bands: bool,
) -> Result<Rendered> {
    cfg.validate()?;
    let t1 = Instant::now();
    let frame = cfg.frame();
    let mut pixmap = Pixmap::new(cfg.image_size, cfg.image_size)
        .ok_or_else(|| Error::Internal("cannot allocate the image".into()))?;
    resample(pca, grid, &frame, pixmap.data_mut());
    let canvas = Canvas::new(&frame);
    let mut scratch = Scratch::default();
    if bands {
        // Crossings first (DRAW_ORDER), on the whole image: their fill is tiny-skia's.
        for el in map.iter().filter(|e| e.class == DRAW_ORDER[0]) {
            canvas.draw_element(&mut pixmap, el.class, &el.points, &mut scratch);
        }
        // Then the lines in DRAW_ORDER, by bands of image rows in parallel: a stroke gives
        // the same bytes band by band as on the whole image, and each band keeps the order.
        // Each line's visible runs in pixels, clipped once rather than once per band.
        let mut runs: Vec<(Vec<[f64; 2]>, f64, [u8; 3])> = Vec::new();
        for el in DRAW_ORDER[1..]
            .iter()
            .flat_map(|&c| map.iter().filter(move |e| e.class == c))
        {
            let (width, color) = canvas.pen_of(el.class);
            canvas.visible_runs(&el.points, |run| runs.push((run.to_vec(), width, color)));
        }
        let (w, h) = (frame.width as usize, frame.height as usize);
        use rayon::prelude::*;
        pixmap
            .data_mut()
            .par_chunks_mut(w * 4 * RESAMPLE_BAND)
            .enumerate()
            .for_each_init(Scratch::default, |scratch, (band, rgba)| {
                let mut img = Surface {
                    rgba,
                    width: w,
                    height: h,
                    row0: band * RESAMPLE_BAND,
                };
                for (run, width, color) in &runs {
                    stroke::stroke(&mut img, run, *width, *color, scratch);
                }
            });
    } else {
        for class in DRAW_ORDER {
            for el in map.iter().filter(|e| e.class == class) {
                canvas.draw_element(&mut pixmap, class, &el.points, &mut scratch);
            }
        }
    }
    canvas.draw_ego(&mut pixmap);
    let image = pixmap_to_rgb(&pixmap);
    let render_ms = t1.elapsed().as_secs_f64() * 1e3;
    Ok(Rendered {
        image,
        explained_variance: pca.explained_variance,
        frozen_pca: pca.frozen,
        pca_ms,
        render_ms,
    })
}

/// Draws a trajectory like the paper's figures: an anti-aliased polyline from the ego origin
/// through the waypoints, with a dot on each waypoint ([`PRED_COLOR`] for predictions,
/// [`GT_COLOR`] for ground truth). Uses `img`'s own size with `cfg.extent`; non-finite
/// waypoints are skipped.
pub fn draw_trajectory(
    img: &mut image::RgbImage,
    cfg: &RenderConfig,
    traj: &[Waypoint],
    color: [u8; 3],
) {
    let frame = ImageFrame {
        width: img.width(),
        height: img.height(),
        extent: cfg.extent,
    };
    let Some(mut pixmap) = rgb_to_pixmap(img) else {
        return;
    };
    let canvas = Canvas::new(&frame);
    let pts: Vec<[f64; 2]> = std::iter::once([0.0, 0.0])
        .chain(traj.iter().map(|w| [w.x, w.y]))
        .collect();
    let paint = solid(color, 255);
    let width = canvas.px(0.45).max(1.5);
    let (w, h) = (pixmap.width() as usize, pixmap.height() as usize);
    canvas.stroke_run(
        &mut Surface::whole(pixmap.data_mut(), w, h),
        &pts,
        width,
        color,
        &mut Scratch::default(),
    );
    let r = canvas.px(0.6).max(2.0) as f32;
    for p in &pts[1..] {
        if let Some([u, v]) = canvas.to_px(*p).filter(|&uv| canvas.visible(uv, r as f64))
            && let Some(c) = PathBuilder::from_circle(u as f32, v as f32, r)
        {
            pixmap.fill_path(&c, &paint, FillRule::Winding, Transform::identity(), None);
        }
    }
    *img = pixmap_to_rgb(&pixmap);
}

/// PNG bytes of `img` (fast deflate: the image is sent per request; size matters less than
/// latency).
pub fn encode_png(img: &image::RgbImage) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| Error::Internal(format!("PNG encoding: {e}")))?;
    Ok(out)
}

/// Where one image axis samples one grid axis: the two neighbouring cells and the weight of the
/// second in 1/256, or nothing outside the grid.
#[derive(Clone, Copy)]
struct Tap {
    i0: usize,
    i1: usize,
    w: u32,
}

/// `t` is a fractional cell index (integers are cell centres) on an axis of `n` cells. Cells
/// cover `[-0.5, n - 0.5]`; the outer half cells are clamped to the edge value.
fn tap(t: f64, n: usize) -> Option<Tap> {
    if !(t >= -0.5 && t <= n as f64 - 0.5) {
        return None;
    }
    let f = t.floor();
    let w = ((t - f) * 256.0).round() as u32;
    let last = n as f64 - 1.0;
    Some(Tap {
        i0: f.clamp(0.0, last) as usize,
        i1: (f + 1.0).clamp(0.0, last) as usize,
        w,
    })
}

/// The grid taps of every image column and row. The maps from pixels to grid indices are
/// separable (grid axes are EGO axes): image column u -> EGO x, image row v -> EGO y.
#[allow(clippy::type_complexity)]
fn taps(
    pca: &PcaImage,
    grid: &GridFrame,
    frame: &ImageFrame,
) -> (Vec<Option<Tap>>, Vec<Option<Tap>>) {
    let (rows, cols) = (pca.rows, pca.cols);
    let row_from_x = grid.row_dir.is_x();
    let col_taps = (0..frame.width)
        .map(|u| {
            let x = frame.pixel_to_ego([u as f64 + 0.5, 0.0])[0];
            let rc = ego_to_grid(grid, rows, cols, [x, 0.0]);
            if row_from_x {
                tap(rc[0], rows)
            } else {
                tap(rc[1], cols)
            }
        })
        .collect();
    let row_taps = (0..frame.height)
        .map(|v| {
            let y = frame.pixel_to_ego([0.0, v as f64 + 0.5])[1];
            let rc = ego_to_grid(grid, rows, cols, [0.0, y]);
            if row_from_x {
                tap(rc[1], cols)
            } else {
                tap(rc[0], rows)
            }
        })
        .collect();
    (col_taps, row_taps)
}

/// Resamples the PCA image into `out` (RGBA, opaque). The maps from pixels to grid indices are
/// separable (grid axes are EGO axes), so one tap table per image axis suffices.
fn resample(pca: &PcaImage, grid: &GridFrame, frame: &ImageFrame, out: &mut [u8]) {
    let cols = pca.cols;
    let row_from_x = grid.row_dir.is_x();
    let (col_taps, row_taps) = taps(pca, grid, frame);
    let rgb = &pca.rgb;
    let w = frame.width as usize;
    // The blend is separable and exact in integers: with weights a (the grid axis that is fixed
    // along an image row) and b (the one that varies along it),
    // s = (256 - a) * ((256 - b) p00 + b p01) + a * ((256 - b) p10 + b p11)
    //   = (256 - a) * H[i0][u] + a * H[i1][u],  H[j][u] = (256 - b_u) P[j][c0_u] + b_u P[j][c1_u],
    // so each grid line an image row falls between is first resampled along the row once
    // (the gathers, once per grid line instead of once per image row), then every image row
    // blends two such lines element by element (contiguous, vectorized): the same sums as the
    // four-tap form, with no rounding in between, so the same bytes. `H` fits `u16`
    // (<= 256 * 255) and holds RGBA, alpha 255 * 256, so the row blend writes the opaque
    // alpha too.
    let (stride_vary, stride_fixed) = if row_from_x {
        (cols * 3, 3) // image columns move along grid rows; image rows fix a column
    } else {
        (3, cols * 3)
    };
    // Per image column: the two source offsets along the varying axis and their weights
    // (both 0 outside the grid: black).
    let cols_w: Vec<(usize, usize, u32, u32)> = col_taps
        .iter()
        .map(|t| match t {
            Some(t) => (t.i0 * stride_vary, t.i1 * stride_vary, 256 - t.w, t.w),
            None => (0, 0, 0, 0),
        })
        .collect();
    const OPAQUE: u16 = 255 * 256;
    // Bands of image rows in parallel on the current rayon pool (each row depends only on
    // the taps and the PCA image, so the bytes do not depend on the thread count).
    use rayon::prelude::*;
    out.par_chunks_mut(w * 4 * RESAMPLE_BAND)
        .enumerate()
        .for_each(|(band, out_rows)| {
            let taps = &row_taps[band * RESAMPLE_BAND..][..out_rows.len() / (w * 4)];
            // The grid lines this band's rows fall between.
            let Some((j0, j1)) = taps.iter().flatten().fold(None, |r, t| {
                let (lo, hi) = r.unwrap_or((t.i0, t.i1));
                Some((lo.min(t.i0), hi.max(t.i1)))
            }) else {
                fill_black(out_rows);
                return;
            };
            let mut lines = vec![0u16; (j1 - j0 + 1) * w * 4];
            for (j, line) in (j0..=j1).zip(lines.chunks_exact_mut(w * 4)) {
                let src = &rgb[j * stride_fixed..];
                for (px, &(c0, c1, b0, b1)) in line.chunks_exact_mut(4).zip(&cols_w) {
                    let (p0, p1) = (&src[c0..c0 + 3], &src[c1..c1 + 3]);
                    for k in 0..3 {
                        px[k] = (b0 * p0[k] as u32 + b1 * p1[k] as u32) as u16;
                    }
                    px[3] = OPAQUE;
                }
            }
            for (out_row, tap) in out_rows.chunks_exact_mut(w * 4).zip(taps) {
                match tap {
                    Some(t) => {
                        let line = |j: usize| &lines[(j - j0) * w * 4..][..w * 4];
                        blend_lines(out_row, line(t.i0), line(t.i1), 256 - t.w, t.w);
                    }
                    None => fill_black(out_row),
                }
            }
        });
}

/// Opaque black RGBA (pixels outside the grid).
fn fill_black(rgba: &mut [u8]) {
    for px in rgba.chunks_exact_mut(4) {
        px.copy_from_slice(&[0, 0, 0, 255]);
    }
}

/// `out = (a0 h0 + a1 h1 + 2^15) >> 16` element by element (`a0 + a1 = 256`).
fn blend_lines(out: &mut [u8], h0: &[u16], h1: &[u16], a0: u32, a1: u32) {
    #[inline(always)]
    fn body(out: &mut [u8], h0: &[u16], h1: &[u16], a0: u32, a1: u32) {
        for ((o, &x), &y) in out.iter_mut().zip(h0).zip(h1) {
            *o = ((a0 * x as u32 + a1 * y as u32 + 32768) >> 16) as u8;
        }
    }
    crate::kernels::multiversion!(body(out: &mut [u8], h0: &[u16], h1: &[u16], a0: u32, a1: u32) -> ())
}

/// Image rows per parallel task of [`resample`].
const RESAMPLE_BAND: usize = 32;

fn solid(color: [u8; 3], alpha: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(color[0], color[1], color[2], alpha);
    p.anti_alias = true;
    p
}

/// EGO metres -> pixels, with clipping to the image (plus a margin wider than any stroke, so
/// clipped ends stay invisible). Clipping here, in `f64`, keeps far-away or huge coordinates
/// from reaching the rasteriser as imprecise `f32`.
struct Canvas {
    frame: ImageFrame,
    /// Pixels per metre (mean of both axes, for widths).
    ppm: f64,
    margin: f64,
}

impl Canvas {
    fn new(frame: &ImageFrame) -> Self {
        let e = &frame.extent;
        let ppm = 0.5
            * (frame.width as f64 / (e.x_max - e.x_min)
                + frame.height as f64 / (e.y_max - e.y_min));
        Canvas {
            frame: *frame,
            ppm,
            margin: 8.0 + 2.0 * ppm,
        }
    }

    /// A length in metres as pixels.
    fn px(&self, metres: f64) -> f64 {
        metres * self.ppm
    }

    fn to_px(&self, p: [f64; 2]) -> Option<[f64; 2]> {
        let uv = self.frame.ego_to_pixel(p);
        (uv[0].is_finite() && uv[1].is_finite()).then_some(uv)
    }

    fn visible(&self, uv: [f64; 2], r: f64) -> bool {
        uv[0] >= -r
            && uv[1] >= -r
            && uv[0] <= self.frame.width as f64 + r
            && uv[1] <= self.frame.height as f64 + r
    }

    /// Clip rectangle `(x0, y0, x1, y1)` in pixels.
    fn clip(&self) -> [f64; 4] {
        [
            -self.margin,
            -self.margin,
            self.frame.width as f64 + self.margin,
            self.frame.height as f64 + self.margin,
        ]
    }

    /// Map lines (and crossing outlines) go through [`stroke::stroke`]; the crossings' fill
    /// through tiny-skia.
    fn draw_element(
        &self,
        pixmap: &mut Pixmap,
        class: MapClass,
        points: &[[f64; 2]],
        scratch: &mut Scratch,
    ) {
        let (w, h) = (pixmap.width() as usize, pixmap.height() as usize);
        if class == MapClass::PedCrossing && points.len() >= 3 {
            let (width, color) = self.pen_of(class);
            let poly: Vec<[f64; 2]> = points.iter().filter_map(|&p| self.to_px(p)).collect();
            let mut clipped = clip_polygon(&poly, self.clip());
            if let Some(path) = path_of(&clipped, true) {
                let fill = solid(color, CROSSING_FILL_ALPHA);
                pixmap.fill_path(&path, &fill, FillRule::Winding, Transform::identity(), None);
                clipped.push(clipped[0]);
                let mut img = Surface::whole(pixmap.data_mut(), w, h);
                stroke::stroke(&mut img, &clipped, width, color, scratch);
            }
        } else {
            let mut img = Surface::whole(pixmap.data_mut(), w, h);
            self.stroke_polyline(&mut img, points, class, scratch);
        }
    }

    /// A map line in its class's style into `img` (the whole image or a band).
    fn stroke_polyline(
        &self,
        img: &mut Surface<'_>,
        points: &[[f64; 2]],
        class: MapClass,
        scratch: &mut Scratch,
    ) {
        let (width, color) = self.pen_of(class);
        self.stroke_run(img, points, width, color, scratch);
    }

    /// A map class's stroke: width in pixels (at least 1) and colour.
    fn pen_of(&self, class: MapClass) -> (f64, [u8; 3]) {
        let s = style(class);
        (self.px(s.width_m).max(1.0), s.color)
    }

    /// Strokes the visible runs of an EGO-frame polyline.
    fn stroke_run(
        &self,
        img: &mut Surface<'_>,
        points: &[[f64; 2]],
        width: f64,
        color: [u8; 3],
        scratch: &mut Scratch,
    ) {
        self.visible_runs(points, |run| {
            stroke::stroke(img, run, width, color, scratch)
        });
    }

    /// Calls `f` with each run of an EGO-frame polyline that is visible (clipped to the
    /// image and its margin), in pixel coordinates.
    fn visible_runs(&self, points: &[[f64; 2]], mut f: impl FnMut(&[[f64; 2]])) {
        let rect = self.clip();
        let mut run: Vec<[f64; 2]> = Vec::new();
        let mut flush = |run: &mut Vec<[f64; 2]>| {
            if !run.is_empty() {
                f(run);
            }
            run.clear();
        };
        let mut open_end = false;
        for seg in points.windows(2) {
            let (Some(a), Some(b)) = (self.to_px(seg[0]), self.to_px(seg[1])) else {
                flush(&mut run);
                open_end = false;
                continue;
            };
            match clip_segment(a, b, rect) {
                Some((t0, t1)) => {
                    let lerp = |t: f64| [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
                    if !(open_end && t0 == 0.0) {
                        flush(&mut run);
                        run.push(lerp(t0));
                    }
                    run.push(lerp(t1));
                    open_end = t1 == 1.0;
                }
                None => {
                    flush(&mut run);
                    open_end = false;
                }
            }
        }
        flush(&mut run);
    }

    /// The ego footprint, heading right: a light box with a dark outline and a dark wedge in
    /// the front half pointing along +x.
    fn draw_ego(&self, pixmap: &mut Pixmap) {
        let (hx, hy) = (EGO_LENGTH_M / 2.0, EGO_WIDTH_M / 2.0);
        let cx = EGO_CENTRE_AHEAD_M;
        let body = [[cx - hx, hy], [cx + hx, hy], [cx + hx, -hy], [cx - hx, -hy]];
        let nose = [
            [cx + hx - 0.25, 0.0],
            [cx + 0.2, hy * 0.7],
            [cx + 0.2, -hy * 0.7],
        ];
        let to_px = |pts: &[[f64; 2]]| -> Vec<[f64; 2]> {
            pts.iter().filter_map(|&p| self.to_px(p)).collect()
        };
        let dark = solid([20, 20, 20], 255);
        if let Some(path) = path_of(&to_px(&body), true) {
            let light = solid([235, 235, 235], 255);
            pixmap.fill_path(
                &path,
                &light,
                FillRule::Winding,
                Transform::identity(),
                None,
            );
            pixmap.stroke_path(&path, &dark, &pen(1.0), Transform::identity(), None);
        }
        if let Some(path) = path_of(&to_px(&nose), true) {
            pixmap.fill_path(&path, &dark, FillRule::Winding, Transform::identity(), None);
        }
    }
}

/// [`stroke::stroke`] into a pixmap (opaque everywhere, so its premultiplied RGBA is RGBA).
#[cfg(test)]
fn draw_stroke(
    pixmap: &mut Pixmap,
    pts: &[[f64; 2]],
    width: f64,
    color: [u8; 3],
    scratch: &mut Scratch,
) {
    let (w, h) = (pixmap.width() as usize, pixmap.height() as usize);
    stroke::stroke(
        &mut Surface::whole(pixmap.data_mut(), w, h),
        pts,
        width,
        color,
        scratch,
    );
}

fn pen(width: f32) -> Stroke {
    Stroke {
        width,
        line_cap: LineCap::Round,
        line_join: LineJoin::Round,
        ..Stroke::default()
    }
}

fn path_of(pts: &[[f64; 2]], close: bool) -> Option<Path> {
    // A path of one point (or of one point repeated: a standing ego's plan) has no length:
    // stroking it draws nothing and tiny-skia reports a failed stroke.
    let first = pts.first()?.map(|c| c as f32);
    if pts.iter().all(|p| p.map(|c| c as f32) == first) {
        return None;
    }
    let mut pb = PathBuilder::new();
    pb.move_to(pts[0][0] as f32, pts[0][1] as f32);
    for p in &pts[1..] {
        pb.line_to(p[0] as f32, p[1] as f32);
    }
    if close {
        pb.close();
    }
    pb.finish()
}

/// Sutherland-Hodgman: `poly` (closed, implicit last edge) clipped to `rect`.
fn clip_polygon(poly: &[[f64; 2]], rect: [f64; 4]) -> Vec<[f64; 2]> {
    let mut out = poly.to_vec();
    // (axis, bound, keep the side where coordinate >= bound?)
    for (axis, bound, keep_ge) in [
        (0, rect[0], true),
        (0, rect[2], false),
        (1, rect[1], true),
        (1, rect[3], false),
    ] {
        let input = std::mem::take(&mut out);
        let inside = |p: &[f64; 2]| {
            if keep_ge {
                p[axis] >= bound
            } else {
                p[axis] <= bound
            }
        };
        for (i, cur) in input.iter().enumerate() {
            let prev = &input[(i + input.len() - 1) % input.len()];
            let cross = |a: &[f64; 2], b: &[f64; 2]| {
                let t = (bound - a[axis]) / (b[axis] - a[axis]);
                [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
            };
            match (inside(prev), inside(cur)) {
                (true, true) => out.push(*cur),
                (true, false) => out.push(cross(prev, cur)),
                (false, true) => {
                    out.push(cross(prev, cur));
                    out.push(*cur);
                }
                (false, false) => {}
            }
        }
    }
    out
}

pub(crate) fn rgb_to_pixmap(img: &image::RgbImage) -> Option<Pixmap> {
    let mut pm = Pixmap::new(img.width(), img.height())?;
    for (o, i) in pm
        .data_mut()
        .chunks_exact_mut(4)
        .zip(img.as_raw().chunks_exact(3))
    {
        o[..3].copy_from_slice(i);
        o[3] = 255;
    }
    Some(pm)
}

/// The pixmap is opaque everywhere (opaque background, source-over drawing), so premultiplied
/// RGBA is plain RGBA and the alpha byte can be dropped.
pub(crate) fn pixmap_to_rgb(pm: &Pixmap) -> image::RgbImage {
    use rayon::prelude::*;
    let src = pm.data();
    let mut data = vec![0u8; src.len() / 4 * 3];
    let band = (pm.width() as usize * RESAMPLE_BAND).max(1);
    data.par_chunks_mut(band * 3)
        .zip(src.par_chunks(band * 4))
        .for_each(|(out, rgba)| {
            for (o, p) in out.chunks_exact_mut(3).zip(rgba.chunks_exact(4)) {
                o.copy_from_slice(&p[..3]);
            }
        });
    image::RgbImage::from_raw(pm.width(), pm.height(), data)
        .unwrap_or_else(|| image::RgbImage::new(pm.width(), pm.height()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::geometry::grid_to_ego;

    /// The four-tap blend `resample` replaced (separable since issue 16), as the reference.
    fn resample_four_tap(pca: &PcaImage, grid: &GridFrame, frame: &ImageFrame, out: &mut [u8]) {
        let cols = pca.cols;
        let row_from_x = grid.row_dir.is_x();
        let (col_taps, row_taps) = taps(pca, grid, frame);
        let w = frame.width as usize;
        for (v, line) in out.chunks_exact_mut(w * 4).enumerate() {
            for (u, px) in line.chunks_exact_mut(4).enumerate() {
                let (Some(ty), Some(tx)) = (row_taps[v], col_taps[u]) else {
                    px.copy_from_slice(&[0, 0, 0, 255]);
                    continue;
                };
                let (tr, tc) = if row_from_x { (tx, ty) } else { (ty, tx) };
                let at = |r: usize, c: usize| (r * cols + c) * 3;
                let (wr, wc) = (tr.w, tc.w);
                let taps = [
                    (at(tr.i0, tc.i0), (256 - wr) * (256 - wc)),
                    (at(tr.i0, tc.i1), (256 - wr) * wc),
                    (at(tr.i1, tc.i0), wr * (256 - wc)),
                    (at(tr.i1, tc.i1), wr * wc),
                ];
                for (k, out) in px[..3].iter_mut().enumerate() {
                    let s: u32 = taps.iter().map(|&(p, w)| pca.rgb[p + k] as u32 * w).sum();
                    *out = ((s + 32768) >> 16) as u8;
                }
                px[3] = 255;
            }
        }
    }

    #[test]
    fn separable_resample_is_byte_identical_to_the_four_tap_blend() {
        let mut rng = crate::rng::SplitMix64::new(12);
        for (rows, cols) in [(200, 200), (37, 53), (1, 5)] {
            let pca = PcaImage {
                rows,
                cols,
                rgb: (0..rows * cols * 3)
                    .map(|_| ((rng.next_signed() + 1.0) * 127.9) as u8)
                    .collect(),
                explained_variance: [0.0; 3],
                frozen: true,
            };
            for grid in [
                GridFrame::forward_up(Extent::default()),
                GridFrame::bevfusion(Extent::square(40.0)),
                GridFrame {
                    extent: Extent::default(),
                    row_dir: AxisDir::Left,
                    col_dir: AxisDir::Backward,
                },
            ] {
                for size in [448u32, 112] {
                    let frame = ImageFrame::new(size, Extent::square(45.0));
                    let n = (size * size * 4) as usize;
                    let (mut a, mut b) = (vec![0u8; n], vec![0u8; n]);
                    resample(&pca, &grid, &frame, &mut a);
                    resample_four_tap(&pca, &grid, &frame, &mut b);
                    assert!(a == b, "{rows}x{cols} {grid:?} {size}");
                }
            }
        }
    }

    #[test]
    fn lines_drawn_by_bands_match_the_whole_image_drawn_in_order() {
        // The renderer draws the lines band by band in parallel; the same image drawn the way
        // it was before, every element in DRAW_ORDER on the whole pixmap, has the same bytes.
        let frame = GridFrame::forward_up(Extent::default());
        let map: Vec<MapElement> = (0..30)
            .map(|i| {
                let class = MapClass::ALL[i % MapClass::ALL.len()];
                let y0 = -45.0 + 3.1 * i as f64;
                let points = if class == MapClass::PedCrossing {
                    let x = -30.0 + 2.5 * i as f64;
                    vec![[x, y0], [x + 4.0, y0], [x + 4.0, y0 + 12.0], [x, y0 + 12.0]]
                } else {
                    (0..15)
                        .map(|k| {
                            let x = -55.0 + 8.0 * k as f64;
                            [x, y0 + 6.0 * (x / 13.0 + i as f64).sin()]
                        })
                        .collect()
                };
                MapElement { class, points }
            })
            .collect();
        let sc = scene(grid_in(frame, 40, 40, 8), map.clone());
        let cfg = RenderConfig::default();
        let got = render_bev_hd(&sc, None, &cfg).unwrap().image;
        let Bev::Grid(g) = &sc.bev else {
            unreachable!("a grid scene")
        };
        let pca = pca::project(g, None).unwrap();
        let want = render_projected_reference(&pca, &g.frame, &map, &cfg)
            .unwrap()
            .image;
        assert_eq!(max_diff(&got, &want), 0);
        assert_eq!(got.as_raw(), want.as_raw());
    }

    #[test]
    fn zero_length_paths_are_not_stroked() {
        assert!(path_of(&[], false).is_none());
        assert!(path_of(&[[3.0, 4.0]], false).is_none());
        assert!(path_of(&[[3.0, 4.0]; 7], false).is_none());
        assert!(path_of(&[[3.0, 4.0], [3.0, 4.5]], false).is_some());
    }

    /// The map's strokes ([`stroke::stroke`]) look like tiny-skia's stroker, which drew them
    /// before (and which the embedded model was trained on): random polylines of every map
    /// width over a PCA-like background: a pixel only one of them draws gets at most half
    /// coverage (the anti-aliased rim, where tiny-skia's 1 px strokes spread less), and the
    /// mean difference where either draws is a few levels (measured 3.3 of 255, max 120).
    #[test]
    fn map_strokes_match_tiny_skias_stroker() {
        let mut rng = crate::rng::Rng::new(7);
        let (w, h) = (448usize, 448usize);
        let (mut diff_sum, mut touched, mut max_diff) = (0u64, 0u64, 0u8);
        let mut scratch = Scratch::default();
        for case in 0..60 {
            let mut ours = Pixmap::new(w as u32, h as u32).unwrap();
            for (i, p) in ours.data_mut().chunks_exact_mut(4).enumerate() {
                let v = (i % 97) as u8;
                p.copy_from_slice(&[v, 80 + v / 2, 200 - v, 255]);
            }
            let before = ours.clone();
            let mut theirs = ours.clone();
            let n = 2 + (case % 20);
            let mut p = [rng.range(20.0, 428.0), rng.range(20.0, 428.0)];
            let mut pts = vec![p];
            for _ in 1..n {
                p = [
                    (p[0] + rng.range(-40.0, 40.0)).clamp(0.0, 448.0),
                    (p[1] + rng.range(-40.0, 40.0)).clamp(0.0, 448.0),
                ];
                pts.push(p);
            }
            // 0.2-1.0 m at 4.48 px/m, at least 1 px (as draw_element), and the thick stop line.
            let width = [1.0, 1.344, 2.016, 2.688, 4.48][case % 5];
            let color = [[255, 255, 255], [255, 220, 0], [235, 40, 40], [255, 0, 200]][case % 4];
            draw_stroke(&mut ours, &pts, width, color, &mut scratch);
            let path = path_of(&pts, false).unwrap();
            let paint = solid(color, 255);
            theirs.stroke_path(
                &path,
                &paint,
                &pen(width as f32),
                Transform::identity(),
                None,
            );
            for ((o, t), b) in ours
                .data()
                .chunks_exact(4)
                .zip(theirs.data().chunks_exact(4))
                .zip(before.data().chunks_exact(4))
            {
                if o == b && t == b {
                    continue;
                }
                touched += 1;
                for k in 0..3 {
                    let d = o[k].abs_diff(t[k]);
                    diff_sum += d as u64;
                    max_diff = max_diff.max(d);
                }
                // A pixel only one of them draws is at the rim (little coverage).
                if o == b || t == b {
                    let drawn = if o == b { t } else { o };
                    let dev = (0..3).map(|k| drawn[k].abs_diff(b[k])).max().unwrap();
                    let full = (0..3).map(|k| color[k].abs_diff(b[k])).max().unwrap();
                    assert!(
                        dev as u32 * 2 <= full as u32,
                        "case {case}: {dev} of {full}"
                    );
                }
            }
        }
        let mean = diff_sum as f64 / (3 * touched) as f64;
        assert!(
            mean < 5.0,
            "mean difference {mean:.2} over {touched} pixels"
        );
        assert!(max_diff < 140, "max difference {max_diff}");
    }

    use crate::scene::tensor::{self, RawTensor, TensorLimits};
    use crate::scene::{AxisDir, BevGrid, DType, Layout, MapElement};

    /// Smooth structured features of an EGO point: a few Gaussian blobs mixed into `c`
    /// channels, plus a deterministic ripple.
    fn features(p: [f64; 2], c: usize) -> Vec<f32> {
        let blobs = [
            ([15.0, 5.0], 8.0),
            ([-20.0, -10.0], 12.0),
            ([5.0, -25.0], 6.0),
            ([-5.0, 20.0], 10.0),
        ];
        let b: Vec<f64> = blobs
            .iter()
            .map(|(m, s)| {
                let d2 = (p[0] - m[0]).powi(2) + (p[1] - m[1]).powi(2);
                (-d2 / (2.0 * s * s)).exp()
            })
            .collect();
        (0..c)
            .map(|j| {
                let w = |k: usize| (((j * 31 + k * 17) % 13) as f64 - 6.0) / 6.0;
                let v = (0..4).map(|k| w(k) * b[k]).sum::<f64>()
                    + 0.05 * ((p[0] * 0.7 + j as f64).sin() * (p[1] * 0.3).cos());
                v as f32
            })
            .collect()
    }

    fn grid_in(frame: GridFrame, rows: usize, cols: usize, c: usize) -> BevGrid {
        let mut data = Vec::with_capacity(rows * cols * c);
        for r in 0..rows {
            for col in 0..cols {
                data.extend(features(
                    grid_to_ego(&frame, rows, cols, r as f64, col as f64),
                    c,
                ));
            }
        }
        BevGrid {
            rows,
            cols,
            channels: c,
            data,
            frame,
        }
    }

    fn scene(bev: BevGrid, map: Vec<MapElement>) -> Scene {
        Scene {
            bev: bev.into(),
            map,
            pose: None,
            status: None,
            command: None,
            timestamp_us: 0,
        }
    }

    /// An all-zero grid: its PCA image is black, so only the overlay shows.
    fn black_scene(map: Vec<MapElement>) -> Scene {
        let bev = BevGrid {
            rows: 10,
            cols: 10,
            channels: 4,
            data: vec![0.0; 400],
            frame: GridFrame::forward_up(Extent::default()),
        };
        scene(bev, map)
    }

    fn el(class: MapClass, points: &[[f64; 2]]) -> MapElement {
        MapElement {
            class,
            points: points.to_vec(),
        }
    }

    fn max_diff(a: &image::RgbImage, b: &image::RgbImage) -> u8 {
        a.as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(x, y)| x.abs_diff(*y))
            .max()
            .unwrap()
    }

    fn lit(img: &image::RgbImage, u: u32, v: u32) -> bool {
        img.get_pixel(u, v).0.iter().any(|&c| c > 60)
    }

    #[test]
    fn config_validation() {
        assert!(RenderConfig::default().validate().is_ok());
        for s in [0, 100, 2044, 2016 + 28] {
            let c = RenderConfig {
                image_size: s,
                ..Default::default()
            };
            assert!(c.validate().is_err(), "{s}");
        }
        assert!(
            RenderConfig {
                image_size: 2016,
                ..Default::default()
            }
            .validate()
            .is_ok()
        );
        let nan = RenderConfig {
            extent: Extent {
                x_max: f64::NAN,
                ..Extent::default()
            },
            ..Default::default()
        };
        assert!(nan.validate().is_err());
        assert!(render_bev_hd(&black_scene(vec![]), None, &nan).is_err());
    }

    #[test]
    fn forward_point_lands_on_column_313() {
        let s = black_scene(vec![el(
            MapClass::LaneDivider,
            &[[20.0, -1.0], [20.0, 1.0]],
        )]);
        let img = render_bev_hd(&s, None, &RenderConfig::default())
            .unwrap()
            .image;
        assert!(lit(&img, 313, 224), "{:?}", img.get_pixel(313, 224));
        assert!(!lit(&img, 310, 224) && !lit(&img, 317, 224));
        // The line is 2 m long: +-4.48 px around the centre row.
        assert!(lit(&img, 313, 220) && !lit(&img, 313, 232));
    }

    #[test]
    fn left_point_lands_above_the_centre() {
        let s = black_scene(vec![el(
            MapClass::RoadBoundary,
            &[[-1.0, 10.0], [1.0, 10.0]],
        )]);
        let img = render_bev_hd(&s, None, &RenderConfig::default())
            .unwrap()
            .image;
        // 224 - 44.8 = 179.2
        assert!(lit(&img, 224, 179), "{:?}", img.get_pixel(224, 179));
        assert!(!lit(&img, 224, 269) && !lit(&img, 224, 172));
        // Road boundary red.
        let p = img.get_pixel(224, 179).0;
        assert!(p[0] > 200 && p[1] < 80, "{p:?}");
    }

    #[test]
    fn ego_box_is_drawn_at_the_centre_pointing_right() {
        let img = render_bev_hd(&black_scene(vec![]), None, &RenderConfig::default())
            .unwrap()
            .image;
        // Body: light, 4.084 m x 1.85 m around x = 0.5 m (u = 226.2).
        assert!(lit(&img, 220, 224));
        // The dark nose wedge is in the front half.
        assert!(!lit(&img, 231, 224), "{:?}", img.get_pixel(231, 224));
        assert!(!lit(&img, 224, 232) && !lit(&img, 240, 224));
    }

    #[test]
    fn crossings_are_filled_and_clipped_lines_are_safe() {
        let s = black_scene(vec![
            el(
                MapClass::PedCrossing,
                &[[10.0, -4.0], [14.0, -4.0], [14.0, 4.0], [10.0, 4.0]],
            ),
            // Far outside, through the image, non-finite: clipped or skipped, no panic.
            el(MapClass::LaneCenterline, &[[-1e9, 30.0], [1e9, 30.0]]),
            el(
                MapClass::StopLine,
                &[[f64::NAN, 0.0], [40.0, -40.0], [40.0, 1e300]],
            ),
            el(MapClass::RoadDivider, &[[3.0, 3.0]]),
        ]);
        let img = render_bev_hd(&s, None, &RenderConfig::default())
            .unwrap()
            .image;
        // Inside the crossing (x = 12, y = 0 -> u = 277.8): translucent blue.
        let p = img.get_pixel(277, 224).0;
        assert!(p[2] > 10 && p[2] < 200 && p[2] > p[0], "{p:?}");
        // The centerline at y = 30 (v = 89.6) spans the whole width.
        assert!(lit(&img, 2, 89) && lit(&img, 445, 89));
        // The stop line from (40, -40) going up (x = 40 -> u = 403.2).
        assert!(lit(&img, 403, 300));
    }

    #[test]
    fn the_feature_map_lands_where_the_ego_frame_says() {
        // Channel 0 is 1 in a 4 m square around EGO (20, 10), 0 elsewhere; a hand-made basis
        // maps channel 0 to red 0..255.
        let basis = PcaBasis {
            mean: vec![0.0; 3],
            components: [
                vec![1.0, 0.0, 0.0],
                vec![0.0, 1.0, 0.0],
                vec![0.0, 0.0, 1.0],
            ],
            lo: [0.0; 3],
            hi: [1.0; 3],
        };
        for frame in [
            GridFrame::forward_up(Extent::default()),
            GridFrame::bevfusion(Extent::default()),
        ] {
            let mut g = grid_in(frame, 100, 100, 3);
            for r in 0..100 {
                for c in 0..100 {
                    let p = grid_to_ego(&frame, 100, 100, r as f64, c as f64);
                    let hot = (p[0] - 20.0).abs() < 2.0 && (p[1] - 10.0).abs() < 2.0;
                    g.data[(r * 100 + c) * 3..(r * 100 + c) * 3 + 3].copy_from_slice(&[
                        hot as u8 as f32,
                        0.0,
                        0.0,
                    ]);
                }
            }
            let img = render_bev_hd(&scene(g, vec![]), Some(&basis), &RenderConfig::default())
                .unwrap()
                .image;
            // (20, 10) -> (u, v) = (313.6, 179.2).
            assert_eq!(img.get_pixel(313, 179).0, [255, 0, 0], "{frame:?}");
            // Its mirrors across either axis stay dark.
            for (u, v) in [(313, 268), (134, 179), (134, 268)] {
                assert_eq!(img.get_pixel(u, v).0, [0, 0, 0], "{frame:?} ({u}, {v})");
            }
        }
    }

    #[test]
    fn pixels_outside_the_grid_are_black() {
        // A grid covering +-25 m in a +-50 m image.
        let g = grid_in(GridFrame::forward_up(Extent::square(25.0)), 50, 50, 16);
        let img = render_bev_hd(&scene(g, vec![]), None, &RenderConfig::default())
            .unwrap()
            .image;
        assert_eq!(img.get_pixel(5, 5).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(111, 300).0, [0, 0, 0]);
        let inside = (113..335)
            .flat_map(|u| (113..335).map(move |v| (u, v)))
            .filter(|&(u, v)| img.get_pixel(u, v).0 != [0, 0, 0])
            .count();
        assert!(inside > 40_000, "{inside}");
    }

    #[test]
    fn grid_orientation_does_not_change_the_image() {
        let ext = Extent::default();
        let c = 24;
        let up = grid_in(GridFrame::forward_up(ext), 200, 200, c);
        // BEVFusion (C, X, Y) tensor, sent as CHW bytes and decoded.
        let bf = grid_in(GridFrame::bevfusion(ext), 200, 200, c);
        let (bytes, shape) = tensor::encode(&bf, DType::F32, Layout::Chw);
        let bf = tensor::decode(
            &RawTensor {
                data: &bytes,
                shape: &shape,
                dtype: DType::F32,
                layout: Layout::Chw,
                frame: bf.frame,
            },
            &TensorLimits::default(),
        )
        .unwrap();
        let map = vec![el(MapClass::LaneDivider, &[[-30.0, 1.75], [30.0, 1.75]])];
        let cfg = RenderConfig::default();
        let (basis, _) = PcaBasis::fit([&up], 4096).unwrap();
        let a = render_bev_hd(&scene(up.clone(), map.clone()), Some(&basis), &cfg).unwrap();
        let b = render_bev_hd(&scene(bf.clone(), map.clone()), Some(&basis), &cfg).unwrap();
        assert_eq!(max_diff(&a.image, &b.image), 0, "frozen basis");
        assert!(a.image.as_raw().iter().any(|&v| v > 100));
        // Per-frame PCA samples cells in ego order, so it agrees too.
        let a = render_bev_hd(&scene(up, map.clone()), None, &cfg).unwrap();
        let b = render_bev_hd(&scene(bf, map), None, &cfg).unwrap();
        assert!(max_diff(&a.image, &b.image) <= 1, "per-frame");
        // And a mirrored, row-along-y grid as well.
        let odd = GridFrame {
            extent: ext,
            row_dir: AxisDir::Left,
            col_dir: AxisDir::Backward,
        };
        let g = grid_in(odd, 200, 200, c);
        let o = render_bev_hd(&scene(g, vec![]), Some(&basis), &cfg).unwrap();
        let u = render_bev_hd(
            &scene(grid_in(GridFrame::forward_up(ext), 200, 200, c), vec![]),
            Some(&basis),
            &cfg,
        )
        .unwrap();
        assert_eq!(max_diff(&o.image, &u.image), 0, "mirrored");
    }

    #[test]
    fn half_precision_inputs_render_like_f32() {
        let g = grid_in(GridFrame::forward_up(Extent::default()), 100, 100, 32);
        let map = vec![el(MapClass::RoadBoundary, &[[-40.0, -8.0], [40.0, -8.0]])];
        let cfg = RenderConfig::default();
        let (basis, _) = PcaBasis::fit([&g], 4096).unwrap();
        let via = |dtype: DType| {
            let (bytes, shape) = tensor::encode(&g, dtype, Layout::Hwc);
            tensor::decode(
                &RawTensor {
                    data: &bytes,
                    shape: &shape,
                    dtype,
                    layout: Layout::Hwc,
                    frame: g.frame,
                },
                &TensorLimits::default(),
            )
            .unwrap()
        };
        for b in [Some(&basis), None] {
            let f32_img = render_bev_hd(&scene(via(DType::F32), map.clone()), b, &cfg)
                .unwrap()
                .image;
            for dtype in [DType::F16, DType::BF16] {
                let img = render_bev_hd(&scene(via(dtype), map.clone()), b, &cfg)
                    .unwrap()
                    .image;
                let d = max_diff(&f32_img, &img);
                assert!(d <= 2, "{dtype:?}, frozen {}: max diff {d}", b.is_some());
            }
        }
    }

    #[test]
    fn rendering_is_deterministic() {
        let g = grid_in(GridFrame::bevfusion(Extent::default()), 64, 64, 16);
        let map = vec![
            el(
                MapClass::LaneDivider,
                &[[-30.0, 1.75], [0.0, 1.9], [30.0, 2.5]],
            ),
            el(
                MapClass::PedCrossing,
                &[[10.0, -4.0], [14.0, -4.0], [14.0, 4.0], [10.0, 4.0]],
            ),
        ];
        let s = scene(g, map);
        let cfg = RenderConfig::default();
        let a = render_bev_hd(&s, None, &cfg).unwrap();
        let b = render_bev_hd(&s, None, &cfg).unwrap();
        assert_eq!(a.image, b.image);
        assert_eq!(a.explained_variance, b.explained_variance);
        assert!(!a.frozen_pca);
        assert_eq!(encode_png(&a.image).unwrap(), encode_png(&b.image).unwrap());
    }

    #[test]
    fn trajectories_are_drawn_through_the_waypoints() {
        let cfg = RenderConfig::default();
        let mut img = image::RgbImage::new(448, 448);
        let traj = crate::scene::trajectory_from_xy([
            [2.0, 0.0],
            [4.0, 0.0],
            [6.0, 0.5],
            [8.0, 1.0],
            [10.0, 2.0],
            [12.0, 3.0],
        ]);
        draw_trajectory(&mut img, &cfg, &traj, PRED_COLOR);
        // Last waypoint (12, 3): u = 277.8, v = 210.6; a dot of radius 0.6 m.
        assert_eq!(img.get_pixel(277, 210).0, PRED_COLOR);
        // On the line between the origin and the first waypoint.
        assert_eq!(img.get_pixel(228, 224).0, PRED_COLOR);
        // Right of the origin only.
        assert_eq!(img.get_pixel(215, 224).0, [0, 0, 0]);
        draw_trajectory(&mut img, &cfg, &traj[..1], GT_COLOR);
        assert_eq!(img.get_pixel(233, 224).0, GT_COLOR);
        assert_eq!(img.get_pixel(277, 210).0, PRED_COLOR);
    }

    #[test]
    fn png_round_trips() {
        let s = black_scene(vec![el(MapClass::StopLine, &[[20.0, -3.0], [20.0, 3.0]])]);
        let img = render_bev_hd(&s, None, &RenderConfig::default())
            .unwrap()
            .image;
        let png = encode_png(&img).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let back = image::load_from_memory_with_format(&png, image::ImageFormat::Png)
            .unwrap()
            .to_rgb8();
        assert_eq!(back, img);
    }
}
