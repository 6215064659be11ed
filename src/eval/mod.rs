//! Evaluation of planners on a dataset, as in the paper: L2 and collision rate in both
//! conventions, unparseable outputs and fallbacks, latency percentiles, a per-scenario breakdown,
//! lateral manoeuvres by side, braking without cause on free roads, and the named baselines on
//! the same scenes.

pub mod ablation;
pub mod metrics;
pub mod report;

use std::collections::BTreeMap;

use crate::api;
use crate::proto::{self, SceneRecord};
use crate::scene::{NUM_WAYPOINTS, Trajectory};

use metrics::{Accumulator, Occupancy, OrientedBox, Summary};

/// Occupancy (vehicles and pedestrians, ST-P3 / VAD style) from a record's agent tracks.
pub fn occupancy(rec: &SceneRecord) -> Occupancy {
    let mut steps: Vec<Vec<OrientedBox>> = vec![Vec::new(); NUM_WAYPOINTS];
    for track in &rec.agents {
        for (k, b) in track.boxes.iter().take(NUM_WAYPOINTS).enumerate() {
            steps[k].push(OrientedBox {
                c: [b.x, b.y],
                yaw: b.yaw,
                length: b.length,
                width: b.width,
            });
        }
    }
    Occupancy::new(steps)
}

/// One planner's answer on one scene.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// `None` when the planner failed or its output could not be used.
    pub trajectory: Option<Trajectory>,
    pub fallback: bool,
    /// The model's text did not parse into six waypoints.
    pub unparseable: bool,
    pub latency_ms: f64,
}

impl Outcome {
    /// From a server (or in-process) response.
    pub fn from_response(r: &proto::PlanResponse, latency_ms: f64) -> Self {
        Outcome {
            trajectory: api::trajectory_from_proto(&r.waypoints, "waypoints").ok(),
            fallback: r.fallback,
            unparseable: r.fallback && r.fallback_reason.starts_with("unparseable"),
            latency_ms,
        }
    }
}

/// Accumulates one planner's results over a dataset.
#[derive(Debug, Default, Clone)]
pub struct Evaluation {
    pub overall: Accumulator,
    pub by_scenario: BTreeMap<String, Accumulator>,
    pub failures: usize,
    pub fallbacks: usize,
    pub unparseable: usize,
    pub latencies_ms: Vec<f64>,
    pub scenes: usize,
    /// Plans returned as the planner's own (no fallback) that step backwards while the ego
    /// drives forward (the kinematic check's rule); must be 0 for the VLM planner.
    pub accepted_backward: usize,
    /// Lateral manoeuvres only the picture shows ([`Lateral::of`]): scenes, plans that move
    /// to the ground truth's side, plans that move to the other side.
    pub lateral: [usize; 3],
    /// Free-road scenes ([`FreeRoad::of`]) and the plans among them that brake without cause.
    pub free_road: [usize; 2],
}

/// Whether a scene asks for a lateral manoeuvre the prompt does not give away (a curve, a lane
/// change: the ground truth ends >= [`Lateral::MIN_GT_M`] to one side while the route command
/// is not a turn), and which side a plan took.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lateral {
    /// Not such a scene.
    NotLateral,
    /// The plan ends >= [`Lateral::MIN_PLAN_M`] to the ground truth's side.
    RightSide,
    /// ... to the other side.
    WrongSide,
    /// Within [`Lateral::MIN_PLAN_M`] of straight ahead.
    Straight,
}

impl Lateral {
    pub const MIN_GT_M: f64 = 1.0;
    pub const MIN_PLAN_M: f64 = 0.5;

    pub fn of(plan: &Trajectory, gt: &Trajectory, command: i32) -> Lateral {
        use proto::DrivingCommand as C;
        let turn = command == C::Left as i32 || command == C::Right as i32;
        let g = gt[NUM_WAYPOINTS - 1].y;
        if turn || g.abs() < Self::MIN_GT_M {
            return Lateral::NotLateral;
        }
        let p = plan[NUM_WAYPOINTS - 1].y;
        if p.abs() < Self::MIN_PLAN_M {
            Lateral::Straight
        } else if (p > 0.0) == (g > 0.0) {
            Lateral::RightSide
        } else {
            Lateral::WrongSide
        }
    }
}

/// Braking without cause, the other side of the collision rate: in a scene whose ground truth
/// keeps its speed (a free road, whatever the scenario: the lead is far, the curve gentle),
/// whether the plan covers less than [`FreeRoad::SHORT_RATIO`] of the ground truth's distance
/// in the 3 s (phantom braking: a stop read into the picture that is not there).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FreeRoad {
    /// The ground truth brakes (its last 0.5 s slower than [`FreeRoad::KEEP_SPEED`] x its
    /// first), or starts below [`FreeRoad::MIN_SPEED_MPS`].
    NotFreeRoad,
    /// The plan covers at least [`FreeRoad::SHORT_RATIO`] of the ground truth's distance.
    Kept,
    /// It covers less: it brakes without cause.
    Short,
}

impl FreeRoad {
    pub const KEEP_SPEED: f64 = 0.9;
    pub const MIN_SPEED_MPS: f64 = 2.0;
    pub const SHORT_RATIO: f64 = 0.8;

    pub fn of(plan: &Trajectory, gt: &Trajectory) -> FreeRoad {
        let steps = |t: &Trajectory| -> [f64; NUM_WAYPOINTS] {
            std::array::from_fn(|k| {
                let (x0, y0) = if k == 0 {
                    (0.0, 0.0)
                } else {
                    (t[k - 1].x, t[k - 1].y)
                };
                (t[k].x - x0).hypot(t[k].y - y0)
            })
        };
        let g = steps(gt);
        let dt = crate::scene::WAYPOINT_DT;
        if g[0] / dt < Self::MIN_SPEED_MPS || g[NUM_WAYPOINTS - 1] < Self::KEEP_SPEED * g[0] {
            return FreeRoad::NotFreeRoad;
        }
        let p: f64 = steps(plan).iter().sum();
        if p < Self::SHORT_RATIO * g.iter().sum::<f64>() {
            FreeRoad::Short
        } else {
            FreeRoad::Kept
        }
    }
}

/// Summary of an [`Evaluation`], ready to print or serialise.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalSummary {
    pub planner: String,
    pub scenes: usize,
    pub overall: Summary,
    pub by_scenario: BTreeMap<String, Summary>,
    /// Scenes where the planner returned no trajectory (errors).
    pub failure_rate: f64,
    pub fallback_rate: f64,
    pub unparseable_rate: f64,
    /// Accepted (non-fallback) plans with a backward step while the ego drives forward.
    pub accepted_backward_steps: usize,
    /// Scenes with a lateral manoeuvre the prompt does not give away ([`Lateral`]), and the
    /// shares of them whose plan moved to the ground truth's side / to the other side (the
    /// rest went straight).
    pub lateral_scenes: usize,
    pub lateral_right_side_rate: f64,
    pub lateral_wrong_side_rate: f64,
    /// Scenes whose ground truth keeps its speed ([`FreeRoad`]), and the share of them whose
    /// plan brakes without cause (covers < 80 % of the ground truth's distance).
    pub free_road_scenes: usize,
    pub free_road_short_rate: f64,
    pub latency_ms_p50: f64,
    pub latency_ms_p90: f64,
    pub latency_ms_p99: f64,
    pub latency_ms_max: f64,
}

/// Whether `t` steps backwards by more than the kinematic check's default tolerance while the
/// ego of `rec` is not reversing (only the backward rule: every other limit is off).
pub fn has_backward_step(t: &Trajectory, rec: &SceneRecord) -> bool {
    use crate::planner::vlm::config::KinematicLimits;
    let st = rec.request.as_ref().and_then(|r| r.ego_status);
    let status = st.map(|s| crate::scene::EgoStatus {
        velocity: [s.velocity_x, s.velocity_y],
        acceleration: [s.acceleration_x, s.acceleration_y],
        yaw_rate: s.yaw_rate,
    });
    let lim = KinematicLimits {
        max_speed_mps: f64::INFINITY,
        max_accel_mps2: f64::INFINITY,
        max_lateral_step_m: f64::INFINITY,
        max_lateral_accel_mps2: f64::INFINITY,
        max_jerk_mps3: f64::INFINITY,
        ..KinematicLimits::default()
    };
    crate::planner::vlm::kinematics::check(t, status.as_ref(), &lim)
        .is_err_and(|e| e.contains("backward"))
}

/// Percentile of an unsorted sample (nearest rank).
pub fn percentile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * s.len() as f64).ceil().max(1.0) as usize;
    s[rank.min(s.len()) - 1]
}

impl Evaluation {
    /// Adds one scene. A failed plan counts in `failure_rate` and is scored as standing still
    /// (so failures cannot improve the L2 numbers by being skipped).
    pub fn add(&mut self, rec: &SceneRecord, occ: &Occupancy, out: &Outcome) -> crate::Result<()> {
        let gt = api::trajectory_from_proto(&rec.ground_truth, "ground_truth")?;
        self.scenes += 1;
        self.latencies_ms.push(out.latency_ms);
        self.fallbacks += usize::from(out.fallback);
        self.unparseable += usize::from(out.unparseable);
        let pred = match out.trajectory {
            Some(t) => {
                if !out.fallback && has_backward_step(&t, rec) {
                    self.accepted_backward += 1;
                }
                t
            }
            None => {
                self.failures += 1;
                crate::scene::trajectory_from_xy([[0.0, 0.0]; NUM_WAYPOINTS])
            }
        };
        if !rec.ground_truth_valid {
            return Ok(());
        }
        let command = rec.request.as_ref().map_or(0, |r| r.command);
        match Lateral::of(&pred, &gt, command) {
            Lateral::NotLateral => {}
            l => {
                self.lateral[0] += 1;
                self.lateral[1] += usize::from(l == Lateral::RightSide);
                self.lateral[2] += usize::from(l == Lateral::WrongSide);
            }
        }
        match FreeRoad::of(&pred, &gt) {
            FreeRoad::NotFreeRoad => {}
            f => {
                self.free_road[0] += 1;
                self.free_road[1] += usize::from(f == FreeRoad::Short);
            }
        }
        self.overall.add(&pred, &gt, occ);
        self.by_scenario
            .entry(rec.scenario.clone())
            .or_default()
            .add(&pred, &gt, occ);
        Ok(())
    }

    pub fn summary(&self, planner: &str) -> EvalSummary {
        let n = self.scenes.max(1) as f64;
        EvalSummary {
            planner: planner.to_string(),
            scenes: self.scenes,
            overall: self.overall.summary(),
            by_scenario: self
                .by_scenario
                .iter()
                .map(|(k, v)| (k.clone(), v.summary()))
                .collect(),
            failure_rate: self.failures as f64 / n,
            fallback_rate: self.fallbacks as f64 / n,
            unparseable_rate: self.unparseable as f64 / n,
            accepted_backward_steps: self.accepted_backward,
            lateral_scenes: self.lateral[0],
            lateral_right_side_rate: self.lateral[1] as f64 / self.lateral[0].max(1) as f64,
            lateral_wrong_side_rate: self.lateral[2] as f64 / self.lateral[0].max(1) as f64,
            free_road_scenes: self.free_road[0],
            free_road_short_rate: self.free_road[1] as f64 / self.free_road[0].max(1) as f64,
            latency_ms_p50: percentile(&self.latencies_ms, 50.0),
            latency_ms_p90: percentile(&self.latencies_ms, 90.0),
            latency_ms_p99: percentile(&self.latencies_ms, 99.0),
            latency_ms_max: self.latencies_ms.iter().copied().fold(0.0, f64::max),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), 50.0);
        assert_eq!(percentile(&v, 99.0), 99.0);
        assert_eq!(percentile(&v, 100.0), 100.0);
        assert_eq!(percentile(&[3.0], 90.0), 3.0);
        assert_eq!(percentile(&[], 90.0), 0.0);
    }

    #[test]
    fn lateral_manoeuvres_are_scored_by_side() {
        use proto::DrivingCommand as C;
        let t = |y6: f64| {
            crate::scene::trajectory_from_xy(std::array::from_fn(|k| {
                [
                    5.0 * (k + 1) as f64,
                    y6 * (k + 1) as f64 / NUM_WAYPOINTS as f64,
                ]
            }))
        };
        let s = C::Straight as i32;
        assert_eq!(Lateral::of(&t(3.0), &t(3.4), s), Lateral::RightSide);
        assert_eq!(Lateral::of(&t(-0.6), &t(3.4), s), Lateral::WrongSide);
        assert_eq!(Lateral::of(&t(0.0), &t(-3.4), s), Lateral::Straight);
        assert_eq!(Lateral::of(&t(0.4), &t(-3.4), s), Lateral::Straight);
        // Not scored: a turn the command announces, or a ground truth that stays in lane.
        assert_eq!(
            Lateral::of(&t(3.0), &t(3.4), C::Left as i32),
            Lateral::NotLateral
        );
        assert_eq!(Lateral::of(&t(3.0), &t(0.9), s), Lateral::NotLateral);
        assert_eq!(Lateral::of(&t(3.0), &t(3.4), 0), Lateral::RightSide);
    }

    #[test]
    fn braking_without_cause_is_scored_on_free_roads_only() {
        // Straight ahead at `v` m/s, changing speed by `a` m/s^2 (stopping at 0).
        let drive = |v: f64, a: f64| {
            let mut x = 0.0;
            crate::scene::trajectory_from_xy(std::array::from_fn(|k| {
                let t0 = 0.5 * k as f64;
                let v0 = (v + a * t0).max(0.0);
                let v1 = (v + a * (t0 + 0.5)).max(0.0);
                x += 0.25 * (v0 + v1);
                [x, 0.0]
            }))
        };
        let cruise = drive(15.0, 0.0);
        assert_eq!(FreeRoad::of(&cruise, &cruise), FreeRoad::Kept);
        // 12.1 m/s instead of 15 keeps more than 80 % of the distance; 11.9 does not.
        assert_eq!(FreeRoad::of(&drive(12.1, 0.0), &cruise), FreeRoad::Kept);
        assert_eq!(FreeRoad::of(&drive(11.9, 0.0), &cruise), FreeRoad::Short);
        assert_eq!(FreeRoad::of(&drive(15.0, -4.0), &cruise), FreeRoad::Short);
        // Curving at the same speed is not braking.
        let bend = crate::scene::trajectory_from_xy(std::array::from_fn(|k| {
            let th = 0.1 * (k + 1) as f64;
            [75.0 * th.sin(), 75.0 * (1.0 - th.cos())]
        }));
        assert_eq!(FreeRoad::of(&bend, &bend), FreeRoad::Kept);
        // The ground truth brakes (or hardly moves): not a free road, whatever the plan.
        assert_eq!(
            FreeRoad::of(&cruise, &drive(15.0, -2.0)),
            FreeRoad::NotFreeRoad
        );
        assert_eq!(
            FreeRoad::of(&cruise, &drive(1.5, 0.0)),
            FreeRoad::NotFreeRoad
        );
        // Speeding up keeps the speed.
        assert_eq!(
            FreeRoad::of(&drive(5.0, 2.0), &drive(5.0, 2.0)),
            FreeRoad::Kept
        );
    }
}
