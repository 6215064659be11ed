//! Open-loop planning metrics: L2 displacement and collision rate, in both community
//! conventions (see `shared/reference/planning.md`):
//! - **ST-P3 / VAD** ("average up to t"): the value at k s is the mean of the per-step means
//!   up to step 2k.
//! - **UniAD** ("at t"): the value at k s is the per-step mean at step 2k.
//!
//! Collisions follow ST-P3's occupancy-grid check: a 200 x 200 grid at 0.5 m over
//! [-50, 50) m from the agents' future boxes; the ego footprint is an axis-aligned
//! 4.084 m x 1.85 m rectangle centred 0.5 m ahead of each waypoint (not rotated), whose cells are
//! computed once at the origin and shifted by `waypoint / 0.5 m`, truncated to integers (as
//! ST-P3's `astype(int32)`). A step counts when the prediction collides and the ground truth
//! does not. All coordinates are EGO frame (x forward, y left); ST-P3's LiDAR frame differs
//! only by an axis swap, which leaves the check unchanged.
//!
//! A stricter variant rotates the footprint with the trajectory heading and tests oriented-box
//! overlap against the agent boxes (BEV-Planner / SparseDrive style).

use crate::scene::{NUM_WAYPOINTS, Trajectory};

/// Grid cells per side.
pub const GRID: usize = 200;
/// Cell size, metres.
pub const CELL_M: f64 = 0.5;
/// Centre of cell 0, metres (ST-P3's `bx`).
const ORIGIN_M: f64 = -50.0 + CELL_M / 2.0;
/// The ego footprint (nuScenes ego, as ST-P3 / UniAD / VAD use): one definition, in
/// [`crate::scene`]; its centre is `EGO_FORWARD_OFFSET_M` ahead of the waypoint.
pub use crate::scene::{EGO_CENTRE_AHEAD_M as EGO_FORWARD_OFFSET_M, EGO_LENGTH_M, EGO_WIDTH_M};

/// An oriented box in the EGO frame (the crate's one oriented-box type).
pub use crate::scene::geometry::OBox as OrientedBox;

/// Per-step occupancy grids from the agents' future boxes; index `[step][row * GRID + col]`,
/// rows along EGO x, columns along EGO y.
pub struct Occupancy {
    grids: Vec<Vec<bool>>,
    boxes: Vec<Vec<OrientedBox>>,
}

fn cell_centre(i: usize) -> f64 {
    ORIGIN_M + CELL_M * i as f64
}

impl Occupancy {
    /// `boxes[step]` are the agents' boxes at step `step` (t = 0.5 * (step + 1) s).
    pub fn new(boxes: Vec<Vec<OrientedBox>>) -> Self {
        let grids = boxes
            .iter()
            .map(|step| {
                let mut g = vec![false; GRID * GRID];
                for b in step {
                    // Only scan the box's bounding square.
                    let r = 0.5 * b.length.hypot(b.width);
                    let lo = |c: f64| (((c - r - ORIGIN_M) / CELL_M).floor().max(0.0)) as usize;
                    let hi = |c: f64| {
                        (((c + r - ORIGIN_M) / CELL_M).ceil().max(0.0) as usize).min(GRID - 1)
                    };
                    let [x, y] = b.c;
                    if x + r < -50.0 || x - r > 50.0 || y + r < -50.0 || y - r > 50.0 {
                        continue;
                    }
                    for i in lo(x)..=hi(x) {
                        for j in lo(y)..=hi(y) {
                            if b.contains([cell_centre(i), cell_centre(j)]) {
                                g[i * GRID + j] = true;
                            }
                        }
                    }
                }
                g
            })
            .collect();
        Occupancy { grids, boxes }
    }

    pub fn steps(&self) -> usize {
        self.grids.len()
    }
}

/// The ego footprint's cells at the origin (grid indices), computed once.
fn footprint_cells() -> &'static [(i64, i64)] {
    static CELLS: std::sync::OnceLock<Vec<(i64, i64)>> = std::sync::OnceLock::new();
    CELLS.get_or_init(|| {
        let x0 = (-EGO_LENGTH_M / 2.0 + EGO_FORWARD_OFFSET_M - ORIGIN_M) / CELL_M;
        let x1 = (EGO_LENGTH_M / 2.0 + EGO_FORWARD_OFFSET_M - ORIGIN_M) / CELL_M;
        let y0 = (-EGO_WIDTH_M / 2.0 - ORIGIN_M) / CELL_M;
        let y1 = (EGO_WIDTH_M / 2.0 - ORIGIN_M) / CELL_M;
        let mut v = Vec::new();
        for i in (x0.ceil() as i64)..=(x1.floor() as i64) {
            for j in (y0.ceil() as i64)..=(y1.floor() as i64) {
                v.push((i, j));
            }
        }
        v
    })
}

/// ST-P3-style collision per step.
pub fn collisions_grid(traj: &Trajectory, occ: &Occupancy) -> [bool; NUM_WAYPOINTS] {
    let cells = footprint_cells();
    std::array::from_fn(|t| {
        let Some(g) = occ.grids.get(t) else {
            return false;
        };
        let (si, sj) = (traj[t].x / CELL_M, traj[t].y / CELL_M);
        cells.iter().any(|&(i, j)| {
            // Float shift then truncation toward zero, then clipping, as ST-P3 does.
            let r = ((i as f64 + si) as i64).clamp(0, GRID as i64 - 1) as usize;
            let c = ((j as f64 + sj) as i64).clamp(0, GRID as i64 - 1) as usize;
            g[r * GRID + c]
        })
    })
}

/// Stricter check: the footprint rotated with the heading of the trajectory (from the previous
/// point; the first step from the origin), tested against the oriented agent boxes.
pub fn collisions_oriented(traj: &Trajectory, occ: &Occupancy) -> [bool; NUM_WAYPOINTS] {
    std::array::from_fn(|t| {
        let Some(boxes) = occ.boxes.get(t) else {
            return false;
        };
        let prev = if t == 0 {
            [0.0, 0.0]
        } else {
            [traj[t - 1].x, traj[t - 1].y]
        };
        let (dx, dy) = (traj[t].x - prev[0], traj[t].y - prev[1]);
        let yaw = if dx.hypot(dy) > 1e-3 {
            dy.atan2(dx)
        } else {
            0.0
        };
        let ego = OrientedBox {
            c: [
                traj[t].x + EGO_FORWARD_OFFSET_M * yaw.cos(),
                traj[t].y + EGO_FORWARD_OFFSET_M * yaw.sin(),
            ],
            yaw,
            length: EGO_LENGTH_M,
            width: EGO_WIDTH_M,
        };
        boxes.iter().any(|b| ego.overlaps(b))
    })
}

/// L2 error per step.
pub fn l2_errors(pred: &Trajectory, gt: &Trajectory) -> [f64; NUM_WAYPOINTS] {
    std::array::from_fn(|t| (pred[t].x - gt[t].x).hypot(pred[t].y - gt[t].y))
}

/// Values at 1 s, 2 s, 3 s and their average, in both conventions.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Horizons {
    /// ST-P3 / VAD: mean of the per-step values up to t.
    pub stp3: [f64; 4],
    /// UniAD: the per-step value at t.
    pub uniad: [f64; 4],
}

impl Horizons {
    /// From per-step means `m[0..6]` (steps at 0.5 .. 3.0 s).
    pub fn from_steps(m: &[f64; NUM_WAYPOINTS]) -> Self {
        let mut stp3 = [0.0; 4];
        let mut uniad = [0.0; 4];
        for k in 1..=3 {
            let n = 2 * k;
            stp3[k - 1] = m[..n].iter().sum::<f64>() / n as f64;
            uniad[k - 1] = m[n - 1];
        }
        stp3[3] = (stp3[0] + stp3[1] + stp3[2]) / 3.0;
        uniad[3] = (uniad[0] + uniad[1] + uniad[2]) / 3.0;
        Horizons { stp3, uniad }
    }
}

/// Accumulates L2 and collisions over samples.
#[derive(Debug, Clone, Default)]
pub struct Accumulator {
    pub n: usize,
    l2_sum: [f64; NUM_WAYPOINTS],
    col: [usize; NUM_WAYPOINTS],
    col_oriented: [usize; NUM_WAYPOINTS],
}

/// Summary of an [`Accumulator`].
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Summary {
    pub samples: usize,
    pub l2: Horizons,
    /// Collision rate (fraction of samples), ST-P3 grid check.
    pub collision: Horizons,
    /// Collision rate with the heading-rotated footprint and oriented agent boxes.
    pub collision_oriented: Horizons,
}

impl Accumulator {
    pub fn add(&mut self, pred: &Trajectory, gt: &Trajectory, occ: &Occupancy) {
        let e = l2_errors(pred, gt);
        let (cp, cg) = (collisions_grid(pred, occ), collisions_grid(gt, occ));
        let (op, og) = (collisions_oriented(pred, occ), collisions_oriented(gt, occ));
        for t in 0..NUM_WAYPOINTS {
            self.l2_sum[t] += e[t];
            self.col[t] += usize::from(cp[t] && !cg[t]);
            self.col_oriented[t] += usize::from(op[t] && !og[t]);
        }
        self.n += 1;
    }

    pub fn merge(&mut self, o: &Accumulator) {
        self.n += o.n;
        for t in 0..NUM_WAYPOINTS {
            self.l2_sum[t] += o.l2_sum[t];
            self.col[t] += o.col[t];
            self.col_oriented[t] += o.col_oriented[t];
        }
    }

    pub fn summary(&self) -> Summary {
        let n = self.n.max(1) as f64;
        let mean = |v: &[f64; NUM_WAYPOINTS]| v.map(|x| x / n);
        let rate = |v: &[usize; NUM_WAYPOINTS]| v.map(|x| x as f64 / n);
        Summary {
            samples: self.n,
            l2: Horizons::from_steps(&mean(&self.l2_sum)),
            collision: Horizons::from_steps(&rate(&self.col)),
            collision_oriented: Horizons::from_steps(&rate(&self.col_oriented)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::trajectory_from_xy;

    fn gt() -> Trajectory {
        trajectory_from_xy(std::array::from_fn(|k| [2.5 * (k + 1) as f64, 0.0]))
    }

    /// The worked example's prediction: GT shifted left by e = 0.1 .. 0.6 m.
    fn pred() -> Trajectory {
        trajectory_from_xy(std::array::from_fn(|k| {
            [2.5 * (k + 1) as f64, 0.1 * (k + 1) as f64]
        }))
    }

    fn obstacle() -> Occupancy {
        let b = OrientedBox {
            c: [13.0, 2.2],
            yaw: 0.0,
            length: 4.0,
            width: 2.0,
        };
        Occupancy::new(vec![vec![b]; NUM_WAYPOINTS])
    }

    fn close(a: [f64; 4], b: [f64; 4]) {
        for i in 0..4 {
            assert!((a[i] - b[i]).abs() < 1e-3, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn l2_worked_example_both_conventions() {
        let mut acc = Accumulator::default();
        acc.add(&pred(), &gt(), &Occupancy::new(vec![vec![]; NUM_WAYPOINTS]));
        let s = acc.summary();
        close(s.l2.uniad, [0.20, 0.40, 0.60, 0.40]);
        close(s.l2.stp3, [0.15, 0.25, 0.35, 0.25]);
    }

    #[test]
    fn collision_worked_example_both_conventions() {
        let occ = obstacle();
        assert_eq!(
            collisions_grid(&pred(), &occ),
            [false, false, false, false, true, true]
        );
        assert_eq!(collisions_grid(&gt(), &occ), [false; 6]);
        let mut acc = Accumulator::default();
        acc.add(&pred(), &gt(), &occ);
        let s = acc.summary();
        close(s.collision.uniad, [0.0, 0.0, 1.0, 1.0 / 3.0]);
        close(s.collision.stp3, [0.0, 0.0, 1.0 / 3.0, 1.0 / 9.0]);
    }

    #[test]
    fn gt_collisions_are_excluded() {
        let occ = obstacle();
        let mut acc = Accumulator::default();
        acc.add(&pred(), &pred(), &occ);
        assert_eq!(acc.summary().collision.uniad[2], 0.0);
    }

    #[test]
    fn oriented_boxes_overlap_test() {
        let a = OrientedBox {
            c: [0.0, 0.0],
            yaw: 0.0,
            length: 4.0,
            width: 2.0,
        };
        let mut b = a;
        b.c[0] = 3.9;
        assert!(a.overlaps(&b));
        b.c[0] = 4.1;
        assert!(!a.overlaps(&b));
        // Rotated 45 degrees: its corner reaches further.
        b.yaw = std::f64::consts::FRAC_PI_4;
        b.c[0] = 4.0;
        assert!(a.overlaps(&b));
        b.c[0] = 5.5;
        assert!(!a.overlaps(&b));
    }

    #[test]
    fn oriented_check_sees_the_side_swipe() {
        let occ = obstacle();
        let c = collisions_oriented(&pred(), &occ);
        assert!(c[5], "{c:?}");
        assert!(!collisions_oriented(&gt(), &occ).iter().any(|&x| x));
    }
}
