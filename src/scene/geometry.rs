//! The crate's one geometry module. Frames and transforms: GLOBAL <-> EGO with the ego pose,
//! EGO <-> BEV grid cells, and EGO <-> image pixels of the ego-centric BEV-HD map (ego at the
//! centre, heading right, left up); 2-D primitives shared by the renderer, the metrics and the
//! scene generator: points, oriented boxes and their overlap test, segment / polyline clipping.

use super::{AxisDir, Extent, GridFrame, Pose};

/// A 2-D point or vector, metres.
pub type P2 = [f64; 2];

pub fn sub(a: P2, b: P2) -> P2 {
    [a[0] - b[0], a[1] - b[1]]
}

pub fn dot(a: P2, b: P2) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

pub fn dist(a: P2, b: P2) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

pub fn lerp(a: P2, b: P2, f: f64) -> P2 {
    [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]
}

/// Norm of a quaternion `[w, x, y, z]`.
pub fn quat_norm(q: [f64; 4]) -> f64 {
    (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt()
}

/// Rotation matrix (row-major) of a unit quaternion `[w, x, y, z]`.
pub fn quat_to_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let [w, x, y, z] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Unit quaternion for a pure yaw (rotation about +z), `[w, x, y, z]`.
pub fn quat_from_yaw(yaw: f64) -> [f64; 4] {
    [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
}

/// Yaw (heading about +z, counter-clockwise from GLOBAL +x) of a unit quaternion.
pub fn yaw_of(q: [f64; 4]) -> f64 {
    let m = quat_to_matrix(q);
    m[1][0].atan2(m[0][0])
}

/// GLOBAL point (x, y) -> EGO frame (x forward, y left). The point is taken at the ego's height,
/// so pitch and roll do not shift it; the result is the ground-plane projection.
pub fn global_to_ego(pose: &Pose, p: [f64; 2]) -> [f64; 2] {
    let m = quat_to_matrix(pose.rotation);
    let d = [p[0] - pose.translation[0], p[1] - pose.translation[1], 0.0];
    // R^T d
    [
        m[0][0] * d[0] + m[1][0] * d[1] + m[2][0] * d[2],
        m[0][1] * d[0] + m[1][1] * d[1] + m[2][1] * d[2],
    ]
}

/// EGO point (x forward, y left) on the ground plane -> GLOBAL (x, y).
pub fn ego_to_global(pose: &Pose, p: [f64; 2]) -> [f64; 2] {
    let m = quat_to_matrix(pose.rotation);
    [
        m[0][0] * p[0] + m[0][1] * p[1] + pose.translation[0],
        m[1][0] * p[0] + m[1][1] * p[1] + pose.translation[1],
    ]
}

/// Maps a fractional index along one grid axis to an EGO coordinate and back.
/// `dir` is where increasing index points; `n` cells span `[min, max]`.
fn axis_index_to_coord(dir: AxisDir, ext: &Extent, n: usize, i: f64) -> f64 {
    let (lo, hi) = if dir.is_x() {
        (ext.x_min, ext.x_max)
    } else {
        (ext.y_min, ext.y_max)
    };
    let cell = (hi - lo) / n as f64;
    match dir {
        AxisDir::Forward | AxisDir::Left => lo + (i + 0.5) * cell,
        AxisDir::Backward | AxisDir::Right => hi - (i + 0.5) * cell,
    }
}

fn axis_coord_to_index(dir: AxisDir, ext: &Extent, n: usize, c: f64) -> f64 {
    let (lo, hi) = if dir.is_x() {
        (ext.x_min, ext.x_max)
    } else {
        (ext.y_min, ext.y_max)
    };
    let cell = (hi - lo) / n as f64;
    match dir {
        AxisDir::Forward | AxisDir::Left => (c - lo) / cell - 0.5,
        AxisDir::Backward | AxisDir::Right => (hi - c) / cell - 0.5,
    }
}

/// Centre of grid cell `(row, col)` (fractional allowed) in the EGO frame.
pub fn grid_to_ego(frame: &GridFrame, rows: usize, cols: usize, row: f64, col: f64) -> [f64; 2] {
    let a = axis_index_to_coord(frame.row_dir, &frame.extent, rows, row);
    let b = axis_index_to_coord(frame.col_dir, &frame.extent, cols, col);
    if frame.row_dir.is_x() { [a, b] } else { [b, a] }
}

/// EGO point -> fractional `(row, col)` in the grid, where integer values are cell centres.
/// Requires `row_dir` and `col_dir` to be perpendicular (validated at decode time).
pub fn ego_to_grid(frame: &GridFrame, rows: usize, cols: usize, p: [f64; 2]) -> [f64; 2] {
    let (pr, pc) = if frame.row_dir.is_x() {
        (p[0], p[1])
    } else {
        (p[1], p[0])
    };
    [
        axis_coord_to_index(frame.row_dir, &frame.extent, rows, pr),
        axis_coord_to_index(frame.col_dir, &frame.extent, cols, pc),
    ]
}

/// The ego-centric image: `size x size` pixels showing `extent`; column grows with EGO x
/// (heading points right), row grows with -y (left is up). The ego sits at the image centre when
/// the extent is symmetric.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageFrame {
    pub width: u32,
    pub height: u32,
    pub extent: Extent,
}

impl ImageFrame {
    pub fn new(size: u32, extent: Extent) -> Self {
        ImageFrame {
            width: size,
            height: size,
            extent,
        }
    }

    /// Metres per pixel along image columns (EGO x).
    pub fn metres_per_pixel(&self) -> f64 {
        (self.extent.x_max - self.extent.x_min) / self.width as f64
    }

    /// EGO (x, y) -> continuous pixel coordinates `(u, v)` = (column, row); pixel `(i, j)` covers
    /// `[i, i+1) x [j, j+1)`, so its centre is at `(i + 0.5, j + 0.5)`.
    pub fn ego_to_pixel(&self, p: [f64; 2]) -> [f64; 2] {
        let e = &self.extent;
        [
            (p[0] - e.x_min) / (e.x_max - e.x_min) * self.width as f64,
            (e.y_max - p[1]) / (e.y_max - e.y_min) * self.height as f64,
        ]
    }

    /// Continuous pixel coordinates -> EGO (x, y).
    pub fn pixel_to_ego(&self, uv: [f64; 2]) -> [f64; 2] {
        let e = &self.extent;
        [
            e.x_min + uv[0] / self.width as f64 * (e.x_max - e.x_min),
            e.y_max - uv[1] / self.height as f64 * (e.y_max - e.y_min),
        ]
    }
}

/// Splits a polyline into the runs that lie inside the square `|x|, |y| <= half`, cutting each
/// crossing segment exactly at the square's edge (Liang-Barsky). Runs with fewer than 2 points
/// are dropped.
pub fn clip_polyline(pts: &[P2], half: f64) -> Vec<Vec<P2>> {
    let mut runs: Vec<Vec<P2>> = Vec::new();
    let mut cur: Vec<P2> = Vec::new();
    for w in pts.windows(2) {
        match clip_segment(w[0], w[1], [-half, -half, half, half]) {
            Some((t0, t1)) => {
                let (a, b) = (lerp(w[0], w[1], t0), lerp(w[0], w[1], t1));
                let (cut_start, cut_end) = (t0 > 0.0, t1 < 1.0);
                if cut_start || cur.is_empty() {
                    if cur.len() >= 2 {
                        runs.push(std::mem::take(&mut cur));
                    }
                    cur.clear();
                    cur.push(a);
                }
                cur.push(b);
                if cut_end {
                    runs.push(std::mem::take(&mut cur));
                }
            }
            None => {
                if cur.len() >= 2 {
                    runs.push(std::mem::take(&mut cur));
                }
                cur.clear();
            }
        }
    }
    if cur.len() >= 2 {
        runs.push(cur);
    }
    runs.retain(|r| r.len() >= 2 && dist(r[0], r[r.len() - 1]) > 1e-6);
    runs
}

/// Liang-Barsky: the parameter range `[t0, t1]` of segment `a -> b` inside `rect`
/// (`[x0, y0, x1, y1]`), if any. The one clipping routine of the renderer and the generator.
pub fn clip_segment(a: P2, b: P2, rect: [f64; 4]) -> Option<(f64, f64)> {
    let d = sub(b, a);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-d[0], a[0] - rect[0]),
        (d[0], rect[2] - a[0]),
        (-d[1], a[1] - rect[1]),
        (d[1], rect[3] - a[1]),
    ] {
        if p.abs() < 1e-15 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

/// An oriented rectangle: centre, heading, length (along heading), width.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OBox {
    pub c: P2,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

impl OBox {
    /// Corners, counter-clockwise starting front-left.
    pub fn corners(&self) -> [P2; 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        let f = [c * hl, s * hl];
        let l = [-s * hw, c * hw];
        let p = self.c;
        [
            [p[0] + f[0] + l[0], p[1] + f[1] + l[1]],
            [p[0] - f[0] + l[0], p[1] - f[1] + l[1]],
            [p[0] - f[0] - l[0], p[1] - f[1] - l[1]],
            [p[0] + f[0] - l[0], p[1] + f[1] - l[1]],
        ]
    }

    /// The box grown by `m` metres on every side.
    pub fn inflate(&self, m: f64) -> OBox {
        OBox {
            length: self.length + 2.0 * m,
            width: self.width + 2.0 * m,
            ..*self
        }
    }

    /// Whether `p` lies inside (or on the edge of) the box.
    pub fn contains(&self, p: P2) -> bool {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (p[0] - self.c[0], p[1] - self.c[1]);
        let a = dx * c + dy * s;
        let b = -dx * s + dy * c;
        a.abs() <= self.length / 2.0 && b.abs() <= self.width / 2.0
    }

    /// Separating-axis test for two oriented rectangles (touching counts as overlap).
    pub fn overlaps(&self, o: &OBox) -> bool {
        if dist(self.c, o.c) > 0.5 * (self.length.hypot(self.width) + o.length.hypot(o.width)) {
            return false;
        }
        let (a, b) = (self.corners(), o.corners());
        for yaw in [self.yaw, o.yaw] {
            for axis in [[yaw.cos(), yaw.sin()], [-yaw.sin(), yaw.cos()]] {
                let (amin, amax) = project(&a, axis);
                let (bmin, bmax) = project(&b, axis);
                if amax < bmin || bmax < amin {
                    return false;
                }
            }
        }
        true
    }
}

fn project(c: &[P2; 4], axis: P2) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for p in c {
        let v = dot(*p, axis);
        lo = lo.min(v);
        hi = hi.max(v);
    }
    (lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9
    }

    #[test]
    fn forward_point_lands_right_of_centre() {
        let f = ImageFrame::new(448, Extent::default());
        let uv = f.ego_to_pixel([20.0, 0.0]);
        // 448 px over 100 m: 4.48 px/m; centre column 224; +20 m -> 224 + 89.6
        assert!((uv[0] - 313.6).abs() < 1e-9, "{uv:?}");
        assert!((uv[1] - 224.0).abs() < 1e-9);
        assert_eq!(uv[0].floor() as u32, 313);
    }

    #[test]
    fn left_point_lands_above_centre() {
        let f = ImageFrame::new(448, Extent::default());
        let uv = f.ego_to_pixel([0.0, 10.0]);
        assert!((uv[0] - 224.0).abs() < 1e-9);
        assert!((uv[1] - (224.0 - 44.8)).abs() < 1e-9, "{uv:?}");
        assert!(close(f.pixel_to_ego(uv), [0.0, 10.0]));
    }

    #[test]
    fn rotated_pose_moves_global_points() {
        // Ego at (100, 200) heading +90 deg (facing GLOBAL +y).
        let pose = Pose {
            translation: [100.0, 200.0, 1.0],
            rotation: quat_from_yaw(std::f64::consts::FRAC_PI_2),
        };
        // 10 m north of the ego is 10 m ahead; 5 m east is 5 m to the right.
        assert!(close(global_to_ego(&pose, [100.0, 210.0]), [10.0, 0.0]));
        assert!(close(global_to_ego(&pose, [105.0, 200.0]), [0.0, -5.0]));
        let g = ego_to_global(&pose, [3.0, -4.0]);
        assert!(close(global_to_ego(&pose, g), [3.0, -4.0]));
        assert!((yaw_of(pose.rotation) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn grid_mappings_agree_for_both_conventions() {
        let ext = Extent::default();
        let up = GridFrame::forward_up(ext);
        let bf = GridFrame::bevfusion(ext);
        // Forward-up: row 0 is the front row, col 0 the leftmost column.
        assert!(close(grid_to_ego(&up, 200, 200, 0.0, 0.0), [49.75, 49.75]));
        // BEVFusion: row 0 is the leftmost (x_lidar = -50), col 0 the rearmost.
        assert!(close(grid_to_ego(&bf, 200, 200, 0.0, 0.0), [-49.75, 49.75]));
        for f in [up, bf] {
            let rc = ego_to_grid(&f, 200, 200, [12.3, -4.5]);
            assert!(close(grid_to_ego(&f, 200, 200, rc[0], rc[1]), [12.3, -4.5]));
        }
    }
}
