//! The synthetic BEV feature tensor.
//!
//! A real BEV encoder's channels are dense, correlated features of a handful of underlying
//! semantic fields (road, markings, objects). We reproduce that structure directly:
//! 1. rasterise `K` semantic planes once, at grid resolution, on a canonical ego-frame grid
//!    (index `ix` along +x, `iy` along +y);
//! 2. every channel is a fixed linear mixture of the planes plus a per-channel bias (the same
//!    `C x K` matrix for every scene: derived from a constant seed and `C` alone, so a PCA basis
//!    fitted on many scenes is meaningful), plus i.i.d. Gaussian noise;
//! 3. each canonical cell is written to the cell of the configured layout whose centre is the
//!    same ego point (found with [`grid_to_ego`]), so both layouts describe the same scene
//!    value-for-value, noise included (noise is drawn in canonical order).
//!
//! The tensor therefore has rank `K` plus noise: PCA to three components finds the dominant
//! semantic directions, like the paper's 60-70 % explained variance on BEVFusion features.

use super::geom::{OBox, P2, dot, sub};
use super::rng::{Rng, derive};
use super::scenario::Built;
use super::{SynthConfig, SynthLayout};
use crate::proto;
use crate::scene::geometry::grid_to_ego;
use crate::scene::{AxisDir, DType};
use proto::MapClass;

/// Number of semantic planes.
pub const K: usize = 7;
/// Plane indices.
pub const DRIVABLE: usize = 0;
pub const DIVIDER: usize = 1;
pub const BOUNDARY: usize = 2;
pub const VEHICLE: usize = 3;
pub const PEDESTRIAN: usize = 4;
/// Pedestrian crossings (filled) and stop lines (thin).
pub const CROSSING: usize = 5;
/// Agent motion, as a detection head's velocity output would carry it: inside every agent's
/// box, `clamp(vx / 5 m/s, -3, 3)` with `vx` its EGO-frame forward velocity (0 standing, 2 at
/// +10 m/s, -2 oncoming at 10 m/s); 0 elsewhere.
///
/// Generator v3. In v2 the plane was `0.1 + 0.45 (1 + clamp(vx / 15, -1, 1))`: a standing car
/// 0.55, one at 10 m/s 0.85. Projected by the shipped PCA basis that difference moved a
/// vehicle's colour by 8 of 255 in red only (green and blue of every vehicle are clipped at 0
/// by the 1st-percentile `lo`): RGB (120, 0, 0) standing, (128, 0, 0) at 10 m/s. The picture
/// could not tell a stopped obstacle from a moving lead, so braking for it could only come
/// from the prompt or the scenario's layout. With v3 the same basis gives (107, 28, 14)
/// standing, (157, 0, 0) at +10 m/s and (56, 151, 74) oncoming (test
/// `agent_motion_is_visible_through_the_shipped_pca_basis`). Since v4 `vx` is the velocity at
/// t = 0 ([`BuiltAgent::velocity`](super::scenario::BuiltAgent)); v3 took the displacement over
/// the next 0.5 s, which carried up to 0.5 s of the agent's future acceleration, and drew
/// oncoming agents (negative values) as 0, i.e. standing (max-combined over the 0 background).
pub const MOTION: usize = 6;

/// The [`MOTION`] plane's value for an agent moving `vx` m/s along the ego's +x.
pub fn motion_value(vx: f64) -> f32 {
    (vx / 5.0).clamp(-3.0, 3.0) as f32
}

/// Seed of the fixed mixing matrix (changing it changes every dataset's features).
const MIX_SEED: u64 = 0xB5E7_5EED_0000_0001;

/// `K` semantic planes on the canonical `n x n` grid (`ix * n + iy`).
pub struct Planes {
    pub n: usize,
    pub cell: f64,
    pub half: f64,
    pub data: Vec<[f32; K]>,
}

impl Planes {
    fn new(n: usize, cell: f64) -> Self {
        Planes {
            n,
            cell,
            half: 0.5 * n as f64 * cell,
            data: vec![[0.0; K]; n * n],
        }
    }

    /// Fractional canonical index of an ego coordinate (cell centres at integers).
    fn idx(&self, c: f64) -> f64 {
        (c + self.half) / self.cell - 0.5
    }

    fn centre(&self, i: usize) -> f64 {
        -self.half + (i as f64 + 0.5) * self.cell
    }

    /// Values of the cell nearest to an ego point (`None` outside the grid).
    #[cfg(test)]
    pub fn at(&self, p: P2) -> Option<[f32; K]> {
        let (ix, iy) = (self.idx(p[0]).round(), self.idx(p[1]).round());
        let n = self.n as f64;
        if ix < 0.0 || iy < 0.0 || ix >= n || iy >= n {
            return None;
        }
        Some(self.data[ix as usize * self.n + iy as usize])
    }

    /// Even-odd scanline fill of a polygon (closed implicitly), combined with what is there by
    /// the larger magnitude: the max for the non-negative planes, and in the signed [`MOTION`]
    /// plane an oncoming agent's negative value over the 0 background (v3 took the max, which
    /// drew every oncoming agent as a standing one).
    fn fill_polygon(&mut self, plane: usize, poly: &[P2], value: f32) {
        if poly.len() < 3 {
            return;
        }
        let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
        for p in poly {
            x0 = x0.min(p[0]);
            x1 = x1.max(p[0]);
        }
        let n = self.n as i64;
        let ix0 = (self.idx(x0).ceil() as i64).max(0);
        let ix1 = (self.idx(x1).floor() as i64).min(n - 1);
        let mut ys: Vec<f64> = Vec::new();
        for ix in ix0..=ix1 {
            let x = self.centre(ix as usize);
            ys.clear();
            for i in 0..poly.len() {
                let a = poly[i];
                let b = poly[(i + 1) % poly.len()];
                if (a[0] <= x && x < b[0]) || (b[0] <= x && x < a[0]) {
                    ys.push(a[1] + (x - a[0]) / (b[0] - a[0]) * (b[1] - a[1]));
                }
            }
            ys.sort_by(f64::total_cmp);
            for pair in ys.chunks_exact(2) {
                let iy0 = (self.idx(pair[0]).ceil() as i64).max(0);
                let iy1 = (self.idx(pair[1]).floor() as i64).min(n - 1);
                for iy in iy0..=iy1 {
                    let v = &mut self.data[ix as usize * self.n + iy as usize][plane];
                    if value.abs() > v.abs() {
                        *v = value;
                    }
                }
            }
        }
    }

    /// A thin anti-aliased polyline: 1 within `core` metres of the line, fading to 0 one cell
    /// further out, max-combined.
    fn draw_polyline(&mut self, plane: usize, pts: &[P2]) {
        let core = (0.5 * self.cell).max(0.2);
        let reach = core + self.cell;
        let n = self.n as i64;
        for w in pts.windows(2) {
            let (a, b) = (w[0], w[1]);
            let ab = sub(b, a);
            let l2 = dot(ab, ab).max(1e-12);
            let ix0 = (self.idx(a[0].min(b[0]) - reach).floor() as i64).max(0);
            let ix1 = (self.idx(a[0].max(b[0]) + reach).ceil() as i64).min(n - 1);
            let iy0 = (self.idx(a[1].min(b[1]) - reach).floor() as i64).max(0);
            let iy1 = (self.idx(a[1].max(b[1]) + reach).ceil() as i64).min(n - 1);
            for ix in ix0..=ix1 {
                let x = self.centre(ix as usize);
                for iy in iy0..=iy1 {
                    let p = [x, self.centre(iy as usize)];
                    let f = (dot(sub(p, a), ab) / l2).clamp(0.0, 1.0);
                    let d = (p[0] - a[0] - f * ab[0]).hypot(p[1] - a[1] - f * ab[1]);
                    if d < reach {
                        let val = (((reach - d) / (reach - core)).min(1.0)) as f32;
                        let v = &mut self.data[ix as usize * self.n + iy as usize][plane];
                        *v = v.max(val);
                    }
                }
            }
        }
    }
}

/// Rasterises the scene's semantic planes at the current time (agents at t = 0).
pub fn rasterize(b: &Built, n: usize, cell: f64) -> Planes {
    let mut pl = Planes::new(n, cell);
    for poly in &b.drivable {
        pl.fill_polygon(DRIVABLE, poly, 1.0);
    }
    for poly in &b.crossings {
        pl.fill_polygon(CROSSING, poly, 1.0);
    }
    for (class, pts) in &b.lines {
        match class {
            MapClass::LaneDivider | MapClass::RoadDivider => pl.draw_polyline(DIVIDER, pts),
            MapClass::RoadBoundary => pl.draw_polyline(BOUNDARY, pts),
            MapClass::StopLine => pl.draw_polyline(CROSSING, pts),
            _ => {} // centerlines are not visible features
        }
    }
    for a in &b.agents {
        let bx = a.boxes[0];
        pl.fill_polygon(MOTION, &bx.corners(), motion_value(a.velocity[0]));
        match a.kind {
            proto::AgentKind::Pedestrian => {
                // At least two cells across so a 0.6 m pedestrian is never lost between centres.
                let m = 2.0 * cell;
                let grown = OBox {
                    length: bx.length.max(m),
                    width: bx.width.max(m),
                    ..bx
                };
                pl.fill_polygon(PEDESTRIAN, &grown.corners(), 1.0);
            }
            _ => pl.fill_polygon(VEHICLE, &bx.corners(), 1.0),
        }
    }
    pl
}

/// The fixed `C x K` mixing matrix (row-major) and per-channel bias for `channels` channels.
pub fn mixing(channels: usize) -> (Vec<f32>, Vec<f32>) {
    let mut rng = Rng::new(derive(MIX_SEED, channels as u64));
    let m = (0..channels * K).map(|_| rng.normal() as f32).collect();
    let bias = (0..channels).map(|_| 0.3 * rng.normal() as f32).collect();
    (m, bias)
}

fn axis(d: AxisDir) -> proto::AxisDirection {
    match d {
        AxisDir::Forward => proto::AxisDirection::Forward,
        AxisDir::Backward => proto::AxisDirection::Backward,
        AxisDir::Left => proto::AxisDirection::Left,
        AxisDir::Right => proto::AxisDirection::Right,
    }
}

/// Mixes the planes into `cfg.channels` features, adds noise and encodes the tensor in the
/// configured layout and dtype.
pub fn encode(pl: &Planes, cfg: &SynthConfig, noise_seed: u64) -> proto::BevTensor {
    let n = pl.n;
    let c_n = cfg.channels;
    let frame = cfg.grid_frame();
    // Canonical cell -> layout cell (row * n + col), via the layout's own grid-to-ego map.
    let mut to_layout = vec![usize::MAX; n * n];
    for r in 0..n {
        for c in 0..n {
            let p = grid_to_ego(&frame, n, n, r as f64, c as f64);
            let ix = pl.idx(p[0]).round() as usize;
            let iy = pl.idx(p[1]).round() as usize;
            to_layout[ix * n + iy] = r * n + c;
        }
    }
    debug_assert!(to_layout.iter().all(|&v| v != usize::MAX));

    let size = cfg.dtype.size();
    let mut data = vec![0u8; n * n * c_n * size];
    let (m, bias) = mixing(c_n);
    let mut rng = Rng::new(noise_seed);
    let std = cfg.noise_std as f64;
    let mut feat = vec![0f32; c_n];
    let plane_stride = n * n;
    for (canon, planes) in pl.data.iter().enumerate() {
        for c in 0..c_n {
            let row = &m[c * K..(c + 1) * K];
            let mut v = bias[c];
            for k in 0..K {
                v += row[k] * planes[k];
            }
            feat[c] = v;
        }
        if std > 0.0 {
            for pair in feat.chunks_mut(2) {
                let (z0, z1) = rng.normal_pair();
                pair[0] += (std * z0) as f32;
                if pair.len() > 1 {
                    pair[1] += (std * z1) as f32;
                }
            }
        }
        let cell = to_layout[canon];
        for (c, &v) in feat.iter().enumerate() {
            let idx = match cfg.layout {
                SynthLayout::Bevfusion => c * plane_stride + cell,
                SynthLayout::ForwardUp => cell * c_n + c,
            };
            let o = idx * size;
            match cfg.dtype {
                DType::F32 => data[o..o + 4].copy_from_slice(&v.to_le_bytes()),
                DType::F16 => {
                    data[o..o + 2].copy_from_slice(&half::f16::from_f32(v).to_bits().to_le_bytes())
                }
                DType::BF16 => {
                    data[o..o + 2].copy_from_slice(&half::bf16::from_f32(v).to_bits().to_le_bytes())
                }
            }
        }
    }

    let (layout, shape) = match cfg.layout {
        SynthLayout::Bevfusion => (proto::Layout::Chw, vec![c_n as u32, n as u32, n as u32]),
        SynthLayout::ForwardUp => (proto::Layout::Hwc, vec![n as u32, n as u32, c_n as u32]),
    };
    let e = frame.extent;
    proto::BevTensor {
        data: data.into(),
        shape,
        dtype: match cfg.dtype {
            DType::F32 => proto::DType::DtypeF32,
            DType::F16 => proto::DType::DtypeF16,
            DType::BF16 => proto::DType::DtypeBf16,
        } as i32,
        layout: layout as i32,
        extent: Some(proto::Extent {
            x_min: e.x_min,
            x_max: e.x_max,
            y_min: e.y_min,
            y_max: e.y_max,
        }),
        row_direction: axis(frame.row_dir) as i32,
        col_direction: axis(frame.col_dir) as i32,
    }
}
