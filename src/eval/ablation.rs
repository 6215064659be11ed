//! Input ablations (the paper's "BEV only / HD map only / BEV + HD map" table): the same scene
//! with parts of its input removed or replaced, and mirrored, to show what a planner reads.
//!
//! - **BEV only**: map elements removed (the image shows the PCA colours only);
//! - **HD map only**: the BEV tensor zeroed (the image shows the drawn map only);
//! - **prompt only**: both (what is left is the ego status and the command);
//! - **another scene's BEV**: the tensor of the previous scene of the set, same map and prompt;
//! - **mirrored**: left and right swapped in tensor, map, ego status and command; the plan,
//!   mirrored back, should be the plan of the original scene (mean / max change reported).

use crate::scene::{AxisDir, BevGrid, Command, Scene, Trajectory};

/// One way of changing a scene's input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ablation {
    /// Everything, unchanged.
    Full,
    /// Map elements removed.
    BevOnly,
    /// BEV tensor zeroed.
    MapOnly,
    /// Both removed.
    PromptOnly,
    /// The BEV tensor of another scene.
    OtherBev,
}

impl Ablation {
    pub const ALL: [Ablation; 5] = [
        Ablation::Full,
        Ablation::BevOnly,
        Ablation::MapOnly,
        Ablation::PromptOnly,
        Ablation::OtherBev,
    ];

    /// Row label, as in the paper's ablation table.
    pub fn label(self) -> &'static str {
        match self {
            Ablation::Full => "BEV + HD map (full input)",
            Ablation::BevOnly => "BEV only (map removed)",
            Ablation::MapOnly => "HD map only (BEV zeroed)",
            Ablation::PromptOnly => "prompt only (BEV zeroed, map removed)",
            Ablation::OtherBev => "another scene's BEV",
        }
    }

    /// Short name for JSON.
    pub fn name(self) -> &'static str {
        match self {
            Ablation::Full => "full",
            Ablation::BevOnly => "bev_only",
            Ablation::MapOnly => "map_only",
            Ablation::PromptOnly => "prompt_only",
            Ablation::OtherBev => "other_bev",
        }
    }

    /// The ablated scene; `None` for [`Ablation::OtherBev`] without a usable other tensor (none
    /// yet, or another shape).
    pub fn apply(self, scene: &Scene, other_bev: Option<&BevGrid>) -> Option<Scene> {
        let mut s = scene.clone();
        match self {
            Ablation::Full => {}
            Ablation::BevOnly => s.map.clear(),
            Ablation::MapOnly => s.bev.grid_mut().data.fill(0.0),
            Ablation::PromptOnly => {
                s.map.clear();
                s.bev.grid_mut().data.fill(0.0);
            }
            Ablation::OtherBev => {
                let o = other_bev?;
                if (o.rows, o.cols, o.channels) != (s.bev.rows(), s.bev.cols(), s.bev.channels()) {
                    return None;
                }
                s.bev = o.clone().into();
            }
        }
        Some(s)
    }
}

/// The scene mirrored left-right (EGO y -> -y): tensor cells along the lateral axis reversed
/// with the extent mirrored, map points, lateral velocity and acceleration, yaw rate and the
/// turn command flipped.
pub fn mirror(scene: &Scene) -> Scene {
    let mut s = scene.clone();
    mirror_grid(s.bev.grid_mut());
    for e in &mut s.map {
        for p in &mut e.points {
            p[1] = -p[1];
        }
    }
    if let Some(st) = &mut s.status {
        st.velocity[1] = -st.velocity[1];
        st.acceleration[1] = -st.acceleration[1];
        st.yaw_rate = -st.yaw_rate;
    }
    s.command = s.command.map(|c| match c {
        Command::Left => Command::Right,
        Command::Right => Command::Left,
        Command::Straight => Command::Straight,
    });
    s
}

fn mirror_grid(g: &mut BevGrid) {
    let ext = &mut g.frame.extent;
    (ext.y_min, ext.y_max) = (-ext.y_max, -ext.y_min);
    let c = g.channels;
    let lateral_is_cols = matches!(g.frame.col_dir, AxisDir::Left | AxisDir::Right);
    if lateral_is_cols {
        for row in g.data.chunks_exact_mut(g.cols * c) {
            for j in 0..g.cols / 2 {
                let k = g.cols - 1 - j;
                for ch in 0..c {
                    row.swap(j * c + ch, k * c + ch);
                }
            }
        }
    } else {
        let stride = g.cols * c;
        for i in 0..g.rows / 2 {
            let k = g.rows - 1 - i;
            let (top, bottom) = g.data.split_at_mut(k * stride);
            top[i * stride..(i + 1) * stride].swap_with_slice(&mut bottom[..stride]);
        }
    }
}

/// A trajectory mirrored left-right.
pub fn mirror_trajectory(t: &Trajectory) -> Trajectory {
    t.map(|mut w| {
        w.y = -w.y;
        w
    })
}

/// Mean distance between corresponding waypoints of two plans, and the largest one.
pub fn plan_change(a: &Trajectory, b: &Trajectory) -> (f64, f64) {
    let d: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(p, q)| (p.x - q.x).hypot(p.y - q.y))
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    (mean, d.iter().copied().fold(0.0, f64::max))
}

/// Mirror consistency of one planner over a set of scenes.
#[derive(Debug, Default, Clone)]
pub struct MirrorStats {
    /// Per scene: mean waypoint distance between the plan and the mirrored plan mirrored back.
    pub mean_change: Vec<f64>,
    /// Per scene: the largest such distance.
    pub max_change: Vec<f64>,
}

impl MirrorStats {
    pub fn add(&mut self, plan: &Trajectory, mirrored_plan: &Trajectory) {
        let (mean, max) = plan_change(plan, &mirror_trajectory(mirrored_plan));
        self.mean_change.push(mean);
        self.max_change.push(max);
    }

    /// (mean over scenes of the mean change, largest change anywhere), metres.
    pub fn summary(&self) -> (f64, f64) {
        let n = self.mean_change.len().max(1) as f64;
        (
            self.mean_change.iter().sum::<f64>() / n,
            self.max_change.iter().copied().fold(0.0, f64::max),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::baseline::{ConstantVelocity, LaneFollow};
    use crate::planner::{PlanInput, Planner};

    fn scene(kind: crate::synth::ScenarioKind, seed: u64) -> Scene {
        let cfg = crate::synth::SynthConfig {
            channels: 64,
            grid: 50,
            cell_m: 2.0,
            ..Default::default()
        };
        let rec = crate::synth::generate(kind, seed, &cfg);
        crate::api::scene_from_request(rec.request.as_ref().unwrap(), &Default::default()).unwrap()
    }

    #[test]
    fn mirroring_twice_is_the_identity_and_flips_the_lateral_axis() {
        for kind in crate::synth::ScenarioKind::ALL {
            let s = scene(kind, 5);
            let m = mirror(&s);
            assert_ne!(
                m.bev.grid().data,
                s.bev.grid().data,
                "{kind:?}: the tensor changed"
            );
            let mm = mirror(&m);
            assert_eq!(mm.bev.grid().data, s.bev.grid().data);
            assert_eq!(mm.bev.frame(), s.bev.frame());
            assert_eq!(mm.map.len(), s.map.len());
            for (a, b) in mm.map.iter().zip(&s.map) {
                assert_eq!(a.points, b.points);
            }
            assert_eq!(mm.command, s.command);
        }
        // Row-lateral layout (BEVFusion-like): rows are mirrored instead of columns.
        let mut g = BevGrid {
            rows: 3,
            cols: 2,
            channels: 1,
            data: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            frame: crate::scene::GridFrame {
                extent: crate::scene::Extent::square(10.0),
                row_dir: AxisDir::Right,
                col_dir: AxisDir::Forward,
            },
        };
        mirror_grid(&mut g);
        assert_eq!(g.data, vec![5.0, 6.0, 3.0, 4.0, 1.0, 2.0]);
    }

    #[test]
    fn baselines_are_mirror_consistent() {
        let cfg = crate::scene::render::RenderConfig::default();
        for (name, p) in [
            ("constant velocity", &ConstantVelocity as &dyn Planner),
            ("lane follow", &LaneFollow as &dyn Planner),
        ] {
            let mut stats = MirrorStats::default();
            for (i, kind) in crate::synth::ScenarioKind::ALL.into_iter().enumerate() {
                let s = scene(kind, 11 + i as u64);
                let plan = |s: &Scene| {
                    let r = crate::scene::render::render_bev_hd(s, None, &cfg).unwrap();
                    p.plan(&PlanInput {
                        scene: s,
                        image: &r.image,
                    })
                    .unwrap()
                    .trajectory
                };
                stats.add(&plan(&s), &plan(&mirror(&s)));
            }
            let (mean, max) = stats.summary();
            assert!(mean < 0.05 && max < 0.5, "{name}: mean {mean} max {max}");
        }
    }

    #[test]
    fn ablations_remove_what_they_name() {
        let s = scene(crate::synth::ScenarioKind::Straight, 1);
        let other = scene(crate::synth::ScenarioKind::TurnLeft, 2);
        assert!(Ablation::BevOnly.apply(&s, None).unwrap().map.is_empty());
        let m = Ablation::MapOnly.apply(&s, None).unwrap();
        assert!(m.bev.grid().data.iter().all(|&v| v == 0.0) && !m.map.is_empty());
        let p = Ablation::PromptOnly.apply(&s, None).unwrap();
        assert!(p.map.is_empty() && p.bev.grid().data.iter().all(|&v| v == 0.0));
        assert!(Ablation::OtherBev.apply(&s, None).is_none());
        let o = Ablation::OtherBev
            .apply(&s, Some(&*other.bev.grid()))
            .unwrap();
        assert_eq!(o.bev.grid().data, other.bev.grid().data);
        assert_eq!(o.map.len(), s.map.len());
    }
}
