//! Named baseline planners. They need no model and no image: they serve while no VLM is
//! configured, they are the comparison rows in evaluation, and they are the explicit fallback
//! when a VLM output fails the kinematic check.

use super::{ModelTimings, PlanInput, PlanOutput, Planner, PlannerInfo};
use crate::Result;
use crate::scene::{
    Command, EgoStatus, MapClass, NUM_WAYPOINTS, Scene, Trajectory, WAYPOINT_DT, trajectory_from_xy,
};

/// Constant velocity: `p(t) = v * t` with the EGO-frame velocity from `ego_status`; a frame
/// without ego status is treated as standing still.
#[derive(Debug, Default, Clone, Copy)]
pub struct ConstantVelocity;

impl ConstantVelocity {
    pub const MODEL_ID: &'static str = "baseline/constant-velocity";

    pub fn trajectory(status: Option<&EgoStatus>) -> Trajectory {
        let v = status.map(|s| s.velocity).unwrap_or([0.0, 0.0]);
        trajectory_from_xy(std::array::from_fn(|i| {
            let t = WAYPOINT_DT * (i + 1) as f64;
            [v[0] * t, v[1] * t]
        }))
    }
}

impl Planner for ConstantVelocity {
    fn info(&self) -> PlannerInfo {
        PlannerInfo {
            model_id: Self::MODEL_ID.into(),
            kind: "constant_velocity".into(),
            waypoint_format: String::new(),
        }
    }

    fn plan(&self, input: &PlanInput<'_>) -> Result<PlanOutput> {
        Ok(PlanOutput {
            trajectory: Self::trajectory(input.scene.status.as_ref()),
            text: None,
            fallback: None,
            timings: ModelTimings::default(),
        })
    }
}

/// Lane following: projects the ego onto the best-matching lane centerline (near the ego,
/// pointing roughly forward) and travels along it at the current speed and longitudinal
/// acceleration (never reversing). Where several centerlines start under the ego (a junction's
/// exits overlap at its entry), the route command picks among them: the one ending farthest
/// left for `Left`, farthest right for `Right`, the least lateral for `Straight` or no command.
/// Without a usable centerline it is constant velocity.
#[derive(Debug, Default, Clone, Copy)]
pub struct LaneFollow;

/// Centerlines whose nearest point is farther than this from the ego are ignored (m).
const MAX_LATERAL_M: f64 = 3.0;
/// ... and so are those pointing more than this away from the ego heading (rad).
const MAX_HEADING_RAD: f64 = std::f64::consts::FRAC_PI_3;
/// Centerlines within this of the nearest one count as branches of the same lane (m).
const BRANCH_TOLERANCE_M: f64 = 0.5;
/// Arc length ahead at which branches are compared by their lateral position (m).
const BRANCH_LOOKAHEAD_M: f64 = 30.0;

impl LaneFollow {
    pub const MODEL_ID: &'static str = "baseline/lane-follow";

    /// Index of the segment and parameter of the point on `line` closest to the origin, with the
    /// distance and the segment's heading.
    fn closest(line: &[[f64; 2]]) -> Option<(usize, f64, f64, f64)> {
        let mut best: Option<(usize, f64, f64, f64)> = None;
        for (k, w) in line.windows(2).enumerate() {
            let (a, b) = (w[0], w[1]);
            let d = [b[0] - a[0], b[1] - a[1]];
            let len2 = d[0] * d[0] + d[1] * d[1];
            if len2 < 1e-12 {
                continue;
            }
            let u = (-(a[0] * d[0] + a[1] * d[1]) / len2).clamp(0.0, 1.0);
            let p = [a[0] + u * d[0], a[1] + u * d[1]];
            let dist = p[0].hypot(p[1]);
            if best.is_none_or(|b| dist < b.2) {
                best = Some((k, u, dist, d[1].atan2(d[0])));
            }
        }
        best
    }

    /// Point at arc length `s` ahead of `(seg, u)` along `line`, extrapolating the last segment.
    fn advance(line: &[[f64; 2]], seg: usize, u: f64, s: f64) -> [f64; 2] {
        let mut k = seg;
        let seg_len = |k: usize| {
            let (a, b) = (line[k], line[k + 1]);
            (b[0] - a[0]).hypot(b[1] - a[1])
        };
        let mut left = s + u * seg_len(k);
        loop {
            let l = seg_len(k);
            if left <= l || k + 2 >= line.len() {
                let (a, b) = (line[k], line[k + 1]);
                let f = if l > 0.0 { left / l } else { 0.0 };
                return [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])];
            }
            left -= l;
            k += 1;
        }
    }

    pub fn trajectory(scene: &Scene) -> Trajectory {
        let status = scene.status.unwrap_or_default();
        let speed = status.velocity[0].max(0.0).hypot(status.velocity[1]);
        let accel = status.acceleration[0];
        let candidates: Vec<_> = scene
            .map
            .iter()
            .filter(|e| e.class == MapClass::LaneCenterline)
            .filter_map(|e| Self::closest(&e.points).map(|c| (e, c)))
            .filter(|(_, c)| c.2 <= MAX_LATERAL_M && c.3.abs() <= MAX_HEADING_RAD)
            .collect();
        let Some(nearest) = candidates.iter().map(|(_, c)| c.2).min_by(f64::total_cmp) else {
            return ConstantVelocity::trajectory(scene.status.as_ref());
        };
        // Lateral position of each branch a fixed distance ahead; the command ranks them.
        let rank = |y: f64| match scene.command {
            Some(Command::Left) => -y,
            Some(Command::Right) => y,
            Some(Command::Straight) | None => y.abs(),
        };
        let Some((lane, (seg, u, _, _))) = candidates
            .iter()
            .filter(|(_, c)| c.2 <= nearest + BRANCH_TOLERANCE_M)
            .map(|&(e, c)| {
                (
                    rank(Self::advance(&e.points, c.0, c.1, BRANCH_LOOKAHEAD_M)[1]),
                    e,
                    c,
                )
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, e, c)| (e, c))
        else {
            return ConstantVelocity::trajectory(scene.status.as_ref());
        };
        let mut xy = [[0.0; 2]; NUM_WAYPOINTS];
        let mut s_prev = 0.0f64;
        for (i, p) in xy.iter_mut().enumerate() {
            let t = WAYPOINT_DT * (i + 1) as f64;
            // Distance travelled, clamped so the vehicle stops rather than reverses.
            let s = (speed * t + 0.5 * accel * t * t).max(s_prev);
            s_prev = s;
            *p = Self::advance(&lane.points, seg, u, s);
        }
        trajectory_from_xy(xy)
    }
}

impl Planner for LaneFollow {
    fn info(&self) -> PlannerInfo {
        PlannerInfo {
            model_id: Self::MODEL_ID.into(),
            kind: "lane_follow".into(),
            waypoint_format: String::new(),
        }
    }

    fn plan(&self, input: &PlanInput<'_>) -> Result<PlanOutput> {
        Ok(PlanOutput {
            trajectory: Self::trajectory(input.scene),
            text: None,
            fallback: None,
            timings: ModelTimings::default(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{BevGrid, Extent, GridFrame, MapElement};

    fn scene(map: Vec<MapElement>, v: f64) -> Scene {
        Scene {
            bev: BevGrid {
                rows: 1,
                cols: 1,
                channels: 1,
                data: vec![0.0],
                frame: GridFrame::forward_up(Extent::default()),
            }
            .into(),
            map,
            pose: None,
            status: Some(EgoStatus {
                velocity: [v, 0.0],
                ..Default::default()
            }),
            command: None,
            timestamp_us: 0,
        }
    }

    #[test]
    fn constant_velocity_extrapolates() {
        let t = ConstantVelocity::trajectory(Some(&EgoStatus {
            velocity: [10.0, 1.0],
            ..Default::default()
        }));
        assert_eq!(t[5].t, 3.0);
        assert!((t[5].x - 30.0).abs() < 1e-12 && (t[5].y - 3.0).abs() < 1e-12);
        assert!((t[0].x - 5.0).abs() < 1e-12);
    }

    #[test]
    fn lane_follow_tracks_a_curved_centerline() {
        // A quarter circle of radius 20 m curving left, starting at the ego.
        let pts: Vec<[f64; 2]> = (0..=90)
            .map(|d| {
                let a = (d as f64).to_radians();
                [20.0 * a.sin(), 20.0 - 20.0 * a.cos()]
            })
            .collect();
        let s = scene(
            vec![MapElement {
                class: MapClass::LaneCenterline,
                points: pts,
            }],
            5.0,
        );
        let t = LaneFollow::trajectory(&s);
        for w in &t {
            let r = w.x.hypot(w.y - 20.0);
            assert!((r - 20.0).abs() < 0.05, "off the arc: {w:?}");
        }
        // 15 m of arc at 3 s: angle 0.75 rad.
        assert!((t[5].x - 20.0 * 0.75f64.sin()).abs() < 0.05);
    }

    /// A junction: three exits start at the ego; the command chooses the branch.
    #[test]
    fn lane_follow_takes_the_branch_the_command_asks_for() {
        let arc = |sign: f64| -> Vec<[f64; 2]> {
            (0..=90)
                .map(|d| {
                    let a = (d as f64).to_radians();
                    [15.0 * a.sin(), sign * (15.0 - 15.0 * a.cos())]
                })
                .collect()
        };
        let straight: Vec<[f64; 2]> = (0..=40).map(|i| [i as f64, 0.0]).collect();
        let lane = |points| MapElement {
            class: MapClass::LaneCenterline,
            points,
        };
        // The left and right exits come first so that a nearest-only choice would take one.
        let mut s = scene(vec![lane(arc(1.0)), lane(arc(-1.0)), lane(straight)], 8.0);
        let end_y = |s: &Scene| LaneFollow::trajectory(s)[5].y;
        s.command = Some(Command::Left);
        assert!(end_y(&s) > 5.0, "left: {}", end_y(&s));
        s.command = Some(Command::Right);
        assert!(end_y(&s) < -5.0, "right: {}", end_y(&s));
        s.command = Some(Command::Straight);
        assert!(end_y(&s).abs() < 1e-9);
        s.command = None;
        assert!(end_y(&s).abs() < 1e-9);
    }

    #[test]
    fn lane_follow_without_lanes_is_constant_velocity() {
        let s = scene(vec![], 4.0);
        assert_eq!(
            LaneFollow::trajectory(&s),
            ConstantVelocity::trajectory(s.status.as_ref())
        );
    }
}
