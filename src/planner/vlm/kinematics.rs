//! Kinematic sanity check of a generated trajectory. A trajectory that a car cannot drive is
//! replaced by the baseline's, with the reason reported to the client.

use super::config::KinematicLimits;
use crate::scene::{EgoStatus, Trajectory, WAYPOINT_DT};

/// `Ok` if the trajectory respects the limits, else the first violation.
pub fn check(
    traj: &Trajectory,
    status: Option<&EgoStatus>,
    lim: &KinematicLimits,
) -> Result<(), String> {
    let mut prev = [0.0f64, 0.0];
    let mut prev_heading: Option<[f64; 2]> = None;
    let mut prev_speed = status.map(|s| s.speed());
    // Per-step acceleration of the previous step pair (waypoints only) for the jerk check.
    let mut prev_step_speed: Option<f64> = None;
    let mut prev_accel: Option<f64> = None;
    // Heading and length of the previous step, for the lateral-acceleration check.
    let mut prev_step: Option<([f64; 2], f64)> = None;
    // A reversing ego (backward velocity) may plan backwards; everything else drives forward.
    let reversing = status.is_some_and(|s| s.velocity[0] < -0.5);
    for (i, w) in traj.iter().enumerate() {
        let d = [w.x - prev[0], w.y - prev[1]];
        let len = d[0].hypot(d[1]);
        let speed = len / WAYPOINT_DT;
        if speed > lim.max_speed_mps {
            return Err(format!(
                "kinematics: speed {speed:.1} m/s at step {} exceeds {:.1}",
                i + 1,
                lim.max_speed_mps
            ));
        }
        if let Some(v0) = prev_speed {
            let a = (speed - v0) / WAYPOINT_DT;
            if a.abs() > lim.max_accel_mps2 {
                return Err(format!(
                    "kinematics: acceleration {a:.1} m/s^2 at step {} exceeds {:.1}",
                    i + 1,
                    lim.max_accel_mps2
                ));
            }
        }
        if !reversing {
            let h = prev_heading.unwrap_or([1.0, 0.0]);
            let along = h[0] * d[0] + h[1] * d[1];
            if along < -lim.max_backward_step_m {
                return Err(format!(
                    "kinematics: backward step of {:.2} m at step {} (the ego drives forward; \
                     at most {:.2} m)",
                    -along,
                    i + 1,
                    lim.max_backward_step_m
                ));
            }
        }
        if let Some(h) = prev_heading {
            let lateral = (h[0] * d[1] - h[1] * d[0]).abs();
            if lateral > lim.max_lateral_step_m {
                return Err(format!(
                    "kinematics: lateral jump {lateral:.1} m at step {} exceeds {:.1}",
                    i + 1,
                    lim.max_lateral_step_m
                ));
            }
        }
        if let Some(v_prev) = prev_step_speed {
            let a = (speed - v_prev) / WAYPOINT_DT;
            if let Some(a_prev) = prev_accel {
                let jerk = (a - a_prev) / WAYPOINT_DT;
                if jerk.abs() > lim.max_jerk_mps3 {
                    return Err(format!(
                        "kinematics: jerk {jerk:.1} m/s^3 at step {} exceeds {:.1}",
                        i + 1,
                        lim.max_jerk_mps3
                    ));
                }
            }
            prev_accel = Some(a);
        }
        prev_step_speed = Some(speed);
        if len >= 0.5 {
            let h = [d[0] / len, d[1] / len];
            if let Some((hp, len_p)) = prev_step {
                let dh = (hp[0] * h[1] - hp[1] * h[0]).atan2(hp[0] * h[0] + hp[1] * h[1]);
                let v_mean = 0.5 * (len + len_p) / WAYPOINT_DT;
                let a_lat = v_mean * dh.abs() / WAYPOINT_DT;
                if a_lat > lim.max_lateral_accel_mps2 {
                    return Err(format!(
                        "kinematics: lateral acceleration {a_lat:.1} m/s^2 at step {} exceeds \
                         {:.1}",
                        i + 1,
                        lim.max_lateral_accel_mps2
                    ));
                }
            }
            prev_step = Some((h, len));
        } else {
            prev_step = None;
        }
        if len > 0.05 {
            prev_heading = Some([d[0] / len, d[1] / len]);
        }
        prev_speed = Some(speed);
        prev = [w.x, w.y];
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::trajectory_from_xy;

    fn lim() -> KinematicLimits {
        KinematicLimits::default()
    }

    #[test]
    fn smooth_trajectory_passes() {
        let t = trajectory_from_xy(std::array::from_fn(|k| {
            [5.0 * (k + 1) as f64, 0.1 * k as f64]
        }));
        let s = EgoStatus {
            velocity: [10.0, 0.0],
            ..Default::default()
        };
        assert_eq!(check(&t, Some(&s), &lim()), Ok(()));
    }

    /// Ground truth of every synthetic scenario passes: the limits refuse only what the
    /// generator's kinematics (|a| <= 6, a_lat <= 4, jerk-limited) cannot produce.
    #[test]
    fn synthetic_ground_truth_passes() {
        let cfg = crate::synth::SynthConfig {
            grid: 40,
            cell_m: 2.5,
            ..Default::default()
        };
        for rec in crate::synth::generate_split(400, 4242, &cfg) {
            let t = trajectory_from_xy(std::array::from_fn(|k| {
                [rec.ground_truth[k].x, rec.ground_truth[k].y]
            }));
            let st = rec.request.as_ref().unwrap().ego_status.unwrap();
            let s = EgoStatus {
                velocity: [st.velocity_x, st.velocity_y],
                acceleration: [st.acceleration_x, st.acceleration_y],
                yaw_rate: st.yaw_rate,
            };
            assert_eq!(check(&t, Some(&s), &lim()), Ok(()), "{}", rec.scene_id);
        }
    }

    #[test]
    fn implausible_jerk_and_lateral_acceleration_are_refused() {
        // Full throttle, then full brake, then throttle again: a sawtooth in the speed.
        let saw = trajectory_from_xy([
            [5.0, 0.0],
            [12.0, 0.0],
            [17.0, 0.0],
            [24.0, 0.0],
            [29.0, 0.0],
            [36.0, 0.0],
        ]);
        let s = EgoStatus {
            velocity: [10.0, 0.0],
            ..Default::default()
        };
        let e = check(&saw, Some(&s), &lim()).unwrap_err();
        assert!(e.contains("jerk") && e.contains("at step 3"), "{e}");
        // A 45-degree swerve at 14 m/s within one step: 14 * 0.79 / 0.5 = 22 m/s^2 lateral.
        let swerve = trajectory_from_xy([
            [7.0, 0.0],
            [14.0, 0.0],
            [19.0, 3.5],
            [24.0, 7.0],
            [29.0, 10.5],
            [34.0, 14.0],
        ]);
        let s = EgoStatus {
            velocity: [14.0, 0.0],
            ..Default::default()
        };
        let e = check(&swerve, Some(&s), &lim()).unwrap_err();
        assert!(e.contains("lateral acceleration"), "{e}");
        // A gentle curve (R = 100 m at 10 m/s: 1 m/s^2) passes.
        let r = 100.0;
        let curve = trajectory_from_xy(std::array::from_fn(|k| {
            let a = 5.0 * (k + 1) as f64 / r;
            [r * a.sin(), r * (1.0 - a.cos())]
        }));
        let s = EgoStatus {
            velocity: [10.0, 0.0],
            ..Default::default()
        };
        assert_eq!(check(&curve, Some(&s), &lim()), Ok(()));
    }

    #[test]
    fn violations_are_named() {
        let fast = trajectory_from_xy(std::array::from_fn(|k| [20.0 * (k + 1) as f64, 0.0]));
        assert!(check(&fast, None, &lim()).unwrap_err().contains("speed"));
        let jerk = trajectory_from_xy([
            [5.0, 0.0],
            [10.0, 0.0],
            [10.5, 0.0],
            [11.0, 0.0],
            [11.5, 0.0],
            [12.0, 0.0],
        ]);
        assert!(
            check(&jerk, None, &lim())
                .unwrap_err()
                .contains("acceleration")
        );
        let jump = trajectory_from_xy([
            [4.0, 0.0],
            [8.0, 0.0],
            [12.0, 5.0],
            [16.0, 5.0],
            [20.0, 5.0],
            [24.0, 5.0],
        ]);
        let e = check(&jump, None, &lim()).unwrap_err();
        assert!(e.contains("lateral"), "{e}");
        // The standstill pattern the embedded model produced (x 0.42, 1.08, 1.01, ...).
        let back = trajectory_from_xy([
            [0.42, 0.0],
            [1.08, 0.0],
            [1.01, 0.0],
            [1.09, 0.0],
            [1.09, 0.0],
            [1.01, 0.0],
        ]);
        let slow = EgoStatus {
            velocity: [0.3, 0.0],
            ..Default::default()
        };
        let e = check(&back, Some(&slow), &lim()).unwrap_err();
        assert!(e.contains("backward step of 0.07 m at step 3"), "{e}");
        // Rounding-size wiggles of a stopped plan, and a reversing ego, pass.
        let stopped = trajectory_from_xy([
            [2.0, 0.0],
            [3.0, 0.0],
            [3.5, 0.0],
            [3.49, 0.0],
            [3.5, 0.0],
            [3.5, 0.0],
        ]);
        assert_eq!(check(&stopped, Some(&slow), &lim()), Ok(()));
        let rev = trajectory_from_xy(std::array::from_fn(|k| [-0.5 * (k + 1) as f64, 0.0]));
        let reversing = EgoStatus {
            velocity: [-1.0, 0.0],
            ..Default::default()
        };
        assert_eq!(check(&rev, Some(&reversing), &lim()), Ok(()));
        assert!(check(&rev, None, &lim()).unwrap_err().contains("backward"));
        // Launching at 10 m/s from standstill is a 20 m/s^2 acceleration.
        let s = EgoStatus::default();
        let t = trajectory_from_xy(std::array::from_fn(|k| [5.0 * (k + 1) as f64, 0.0]));
        assert!(
            check(&t, Some(&s), &lim())
                .unwrap_err()
                .contains("acceleration")
        );
    }
}
