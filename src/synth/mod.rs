//! Deterministic synthetic driving scenes with real-shaped data.
//!
//! nuScenes cannot be redistributed or downloaded everywhere, so the service, its tests and the
//! first model trainings run on generated scenes that have exactly the shapes a vehicle sends:
//! a BEV feature tensor, GLOBAL-frame HD-map polylines, the ego pose and status, the command,
//! plus six ground-truth waypoints and the other agents' future boxes for scoring (L2 and
//! collision rate). [`generate`] builds one [`SceneRecord`](crate::proto::SceneRecord) from
//! `(scenario, seed, config)` and is a pure function of them; [`dataset`] stores many records on
//! disk (format described there).
//!
//! What a scene contains (ego at the origin heading +x at t = 0, right-hand traffic):
//! - a road layout for its [`ScenarioKind`]: straight roads, constant-curvature curves
//!   (R 30-200 m, clothoid transitions), 4-way intersections with rounded corners, stop lines and
//!   zebra crossings; 1-3 lanes each way, 3.0-3.8 m wide;
//! - vectorized map elements (lane / road dividers, road boundaries, ped crossings as polygon
//!   exteriors, lane centerlines incl. the turn connectors of the ego's approach, stop lines),
//!   resampled every [`MAP_SPACING_M`], clipped to +-[`MAP_HALF_M`] around the ego, all in the
//!   GLOBAL frame of a random pose (a few km from the origin, random yaw);
//! - ground truth from a kinematic model (IDM speed control along the lane path, see
//!   `scenario.rs`): |accel| <= 4 m/s^2 (braking to -6 in the stop scenarios), lateral
//!   acceleration <= 4 m/s^2; the ego status (speed, acceleration, yaw rate) is the model's
//!   state at t = 0, so the future is predictable from status + map + command;
//! - the command from the GT's final lateral offset (> 2 m left, < -2 m right, else straight),
//!   the rule of the nuScenes planning codebases;
//! - vehicles (~4.6 x 1.9 m, some trucks) and pedestrians (~0.65 m) with constant-speed lane or
//!   straight-line motion; any non-essential agent the GT would touch at any step (the rotated
//!   ego box grown by 0.3 m, or the metric's axis-aligned box grown by 0.5 m) or that would drive
//!   through another agent is dropped, so the GT is collision-free by construction;
//! - a BEV tensor whose channels are a fixed linear mixture of semantic rasters (`raster.rs`).

pub mod dataset;
mod geom;
mod raster;
/// The generator's PRNG lives in [`crate::rng`] (re-exported here for dataset tools).
pub use crate::rng;
mod scenario;
#[cfg(test)]
mod tests;

pub use dataset::{
    Dataset, FORMAT, MANIFEST_FILE, Manifest, ManifestEntry, generate_split, read_manifest,
    read_record, split_seed, write_dataset,
};

use std::str::FromStr;

use crate::proto;
use crate::rng::{Rng, derive, mix64};
use crate::scene::geometry::{ego_to_global, quat_from_yaw};
use crate::scene::{DType, Extent, GridFrame, Pose};
use crate::{Error, Result};

/// Version of the scene generator (written into v2 manifests).
pub const GENERATOR_VERSION: u32 = 4;

/// The scene distribution of this generator, as written into `manifest.json` (`generator`).
pub fn generator_description() -> serde_json::Value {
    serde_json::json!({
        "version": GENERATOR_VERSION,
        "scenarios": ScenarioKind::ALL.iter().map(|k| k.as_str()).collect::<Vec<_>>(),
        "scenario_mix": "round robin over the eight kinds (generate_split)",
        "ego_status_at_t0": "cruise state only: speed, the free-road acceleration toward the \
            ego's own desired speed (never the braking for a lead, an obstacle, a crossing or a \
            curve, which starts after t = 0, jerk-limited 8 m/s^3), yaw rate 0 (the ego is on a \
            straight segment at t = 0 in every scenario)",
        "command": "route command: left / right at a junction turn, straight everywhere else \
            (through a junction, along curves, lane changes, stops); it never encodes the final \
            lateral offset of a curve or a lane change",
        "ego_speed_mps": {"straight": [0.0, 25.0], "curve": "3 .. min(sqrt(3 R) + 1, 25)",
            "follow": [4.0, 25.0], "stop_obstacle": [0.0, 16.0], "stop_pedestrian": [0.0, 16.0],
            "lane_change": [4.0, 15.0], "junction_through": [3.0, 15.0],
            "turns": "1 .. min(sqrt(3 R) + 4, 12)"},
        "curve": {"radius_m": [30.0, 300.0], "angle_deg": [30.0, 90.0], "direction": "left / right 50 %",
            "start_ahead_m": [2.0, 30.0]},
        "follow": {"lead_speed": "0.3 .. 1.0 x ego speed", "lead_accel_mps2": [-1.0, 0.4],
            "gap_m": "gap_min .. max(gap_min, 42), gap_min = jam + 0.5 v + dv^2 / 6"},
        "lane_change": {"direction": "left / right 50 %", "reason": "stopped vehicle (30 %: two) in \
            the ego lane, rear 0.8 x manoeuvre length + 1-5 m ahead; a car beside the ego in the \
            other neighbouring lane when there is one", "length_m": "max(16, 2.8-3.4 x speed)",
            "start_ahead_m": [0.0, 6.0]},
        "junction": {"crossing_lanes_each_way": [1, 3], "approach_lanes": [1, 3],
            "turn": "from the inner (left) / outer (right) lane, radius from the corner geometry",
            "through": "40 % of straight scenes"},
        "stops": "stopped vehicle or zebra crossing with a walking pedestrian, 2-43 m ahead",
        "pose": "translation uniform +-3000 m, yaw uniform",
        "traffic_side": "right-hand 50 %, left-hand 50 % (the right-hand scene of the mirror \
            movement, mirrored left-right; turn_left / turn_right keep their movement)",
        "bev_planes": ["drivable", "divider", "boundary", "vehicle", "pedestrian",
            "crossing_and_stop_line", "agent_motion"],
        "agent_motion": "inside each agent's box clamp(vx / 5 m/s, -3, 3), vx its EGO-frame \
            forward velocity at t = 0, the instantaneous one (0 standing); v3: the same of the \
            displacement over the next 0.5 s (a forward difference, up to 0.5 s of the agent's \
            future acceleration), and oncoming agents were drawn 0, i.e. as standing (the plane was \
            max-combined over its 0 background); v2: 0.1 + 0.45 (1 + clamp(vx / 15, -1, 1))",
        "bev": "each channel a fixed random linear mixture of the planes + N(0, noise_std^2)",
    })
}

/// Half-side (m) of the square around the ego that map elements are clipped to.
pub const MAP_HALF_M: f64 = 60.0;
/// Spacing (m) map polylines are resampled at.
pub const MAP_SPACING_M: f64 = 1.0;

/// The kinds of synthetic scene. The string names are what `SceneRecord.scenario` holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ScenarioKind {
    /// Straight road at 0-15 m/s, mild speed changes; 40 % drive straight through a 4-way
    /// intersection with cross traffic waiting at its stop lines.
    Straight,
    /// Road that bends left or right (R 30-200 m, 30-90 degrees), entered at a speed that keeps
    /// the lateral acceleration below the limit; the ego may already be in the bend.
    Curve,
    /// Left turn at a 4-way intersection from the innermost lane into the crossing road's
    /// innermost lane, oncoming traffic waiting (protected left).
    TurnLeft,
    /// Right turn from the outermost lane into the crossing road's outermost lane.
    TurnRight,
    /// Lane change to an adjacent lane (quintic lateral profile over 3-5 s), sometimes past a
    /// slower car; the ego may already be part-way across.
    LaneChange,
    /// Following a slower (possibly braking) lead vehicle in the ego lane, IDM time gap 1-2 s.
    Follow,
    /// A stopped vehicle in the ego lane ahead; the ego brakes to stop 2-4 m behind it.
    StopObstacle,
    /// A zebra crossing ahead with a pedestrian walking across; the ego stops before it.
    StopPedestrian,
}

impl ScenarioKind {
    pub const ALL: [ScenarioKind; 8] = [
        ScenarioKind::Straight,
        ScenarioKind::Curve,
        ScenarioKind::TurnLeft,
        ScenarioKind::TurnRight,
        ScenarioKind::LaneChange,
        ScenarioKind::Follow,
        ScenarioKind::StopObstacle,
        ScenarioKind::StopPedestrian,
    ];

    /// The snake_case name stored in `SceneRecord.scenario`.
    pub fn as_str(self) -> &'static str {
        match self {
            ScenarioKind::Straight => "straight",
            ScenarioKind::Curve => "curve",
            ScenarioKind::TurnLeft => "turn_left",
            ScenarioKind::TurnRight => "turn_right",
            ScenarioKind::LaneChange => "lane_change",
            ScenarioKind::Follow => "follow",
            ScenarioKind::StopObstacle => "stop_obstacle",
            ScenarioKind::StopPedestrian => "stop_pedestrian",
        }
    }

    /// Stream tag derived from the name (FNV-1a), not from the position in [`Self::ALL`], so
    /// adding or reordering kinds never changes existing scenes.
    fn tag(self) -> u64 {
        self.as_str().bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| {
            (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3)
        })
    }
}

impl std::fmt::Display for ScenarioKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ScenarioKind {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        ScenarioKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| {
                let names: Vec<_> = ScenarioKind::ALL.iter().map(|k| k.as_str()).collect();
                Error::config(
                    "scenario",
                    format!(
                        "unknown scenario {s:?}; expected one of {}",
                        names.join(", ")
                    ),
                )
            })
    }
}

/// Grid orientation and memory layout of the generated tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SynthLayout {
    /// BEVFusion's native `(C, X, Y)`: CHW, rows toward the ego's right, columns forward
    /// ([`GridFrame::bevfusion`]).
    #[default]
    Bevfusion,
    /// Top-down image order: HWC, row 0 in front, column 0 on the left
    /// ([`GridFrame::forward_up`]).
    ForwardUp,
}

impl SynthLayout {
    pub fn as_str(self) -> &'static str {
        match self {
            SynthLayout::Bevfusion => "bevfusion",
            SynthLayout::ForwardUp => "forward_up",
        }
    }
}

impl FromStr for SynthLayout {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "bevfusion" => Ok(SynthLayout::Bevfusion),
            "forward_up" => Ok(SynthLayout::ForwardUp),
            _ => Err(Error::config(
                "layout",
                format!("unknown layout {s:?}; expected bevfusion or forward_up"),
            )),
        }
    }
}

/// Name of a dtype as written in manifests.
pub fn dtype_name(d: DType) -> &'static str {
    match d {
        DType::F32 => "f32",
        DType::F16 => "f16",
        DType::BF16 => "bf16",
    }
}

/// Parses [`dtype_name`]'s output.
pub fn parse_dtype(s: &str) -> Result<DType> {
    match s {
        "f32" => Ok(DType::F32),
        "f16" => Ok(DType::F16),
        "bf16" => Ok(DType::BF16),
        _ => Err(Error::config(
            "dtype",
            format!("unknown dtype {s:?}; expected f32, f16 or bf16"),
        )),
    }
}

/// Tensor settings. Scene content (roads, agents, GT, pose) does not depend on them, so the
/// same `(kind, seed)` gives the same scene at any resolution or layout.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Feature channels, 64..=512 (BEVFusion: 256 fused, 512 decoder).
    pub channels: usize,
    /// Cells per side (square grid).
    pub grid: usize,
    /// Cell size, metres; the grid covers +-`grid * cell_m / 2`.
    pub cell_m: f64,
    pub layout: SynthLayout,
    /// Element type; F16 by default to halve the disk size (F32 and BF16 also work).
    pub dtype: DType,
    /// Standard deviation of the i.i.d. Gaussian noise added to every feature value.
    pub noise_std: f32,
}

impl Default for SynthConfig {
    /// 64 channels on BEVFusion's segmentation grid (200 x 200 at 0.5 m = +-50 m), F16.
    fn default() -> Self {
        SynthConfig {
            channels: 64,
            grid: 200,
            cell_m: 0.5,
            layout: SynthLayout::Bevfusion,
            dtype: DType::F16,
            noise_std: 0.1,
        }
    }
}

impl SynthConfig {
    /// Rejects settings the generator does not support (errors name the field).
    pub fn validate(&self) -> Result<()> {
        if !(64..=512).contains(&self.channels) {
            return Err(Error::config(
                "channels",
                format!("{} is outside 64..=512", self.channels),
            ));
        }
        if !(8..=1024).contains(&self.grid) {
            return Err(Error::config(
                "grid",
                format!("{} is outside 8..=1024", self.grid),
            ));
        }
        let half = self.half_extent_m();
        if !(self.cell_m.is_finite() && self.cell_m > 0.0 && (10.0..=200.0).contains(&half)) {
            return Err(Error::config(
                "cell_m",
                format!(
                    "{} m gives a +-{half} m grid; need a positive cell and +-10..200 m",
                    self.cell_m
                ),
            ));
        }
        if !(self.noise_std.is_finite() && self.noise_std >= 0.0) {
            return Err(Error::config(
                "noise_std",
                format!("{} must be finite and >= 0", self.noise_std),
            ));
        }
        Ok(())
    }

    /// Half the side of the covered square, metres.
    pub fn half_extent_m(&self) -> f64 {
        0.5 * self.grid as f64 * self.cell_m
    }

    /// The EGO-frame grid mapping the tensor uses.
    pub fn grid_frame(&self) -> GridFrame {
        let e = Extent::square(self.half_extent_m());
        match self.layout {
            SynthLayout::Bevfusion => GridFrame::bevfusion(e),
            SynthLayout::ForwardUp => GridFrame::forward_up(e),
        }
    }
}

/// The scene id [`generate`] assigns: `synth-<scenario>-<seed>`.
pub fn scene_id(kind: ScenarioKind, seed: u64) -> String {
    format!("synth-{}-{seed}", kind.as_str())
}

/// Independent sub-streams of one scene.
const TAG_GEOMETRY: u64 = 1;
const TAG_POSE: u64 = 2;
const TAG_NOISE: u64 = 3;
const TAG_TRAFFIC_SIDE: u64 = 4;

/// Whether scene `(kind, seed)` is a left-hand-traffic scene (v2: half of them, like nuScenes'
/// Boston / Singapore mix). Drawn from its own stream, so the rest of the scene is unaffected.
pub fn left_hand_traffic(kind: ScenarioKind, seed: u64) -> bool {
    Rng::new(derive(derive(seed, kind.tag()), TAG_TRAFFIC_SIDE)).chance(0.5)
}

/// Builds one scene. Deterministic: the same `(kind, seed, cfg)` always gives the same record,
/// byte for byte (on the same platform family, see [`rng`]).
///
/// # Panics
/// If `cfg` fails [`SynthConfig::validate`] (a caller bug: validate user input first).
pub fn generate(kind: ScenarioKind, seed: u64, cfg: &SynthConfig) -> proto::SceneRecord {
    if let Err(e) = cfg.validate() {
        panic!("invalid SynthConfig: {e}");
    }
    let base = derive(seed, kind.tag());
    // Left-hand traffic: the right-hand scene of the mirror movement (a left turn is the mirror
    // of a right turn: the short turn from the kerb-side lane), mirrored left-right.
    let lht = left_hand_traffic(kind, seed);
    let build_kind = match (lht, kind) {
        (true, ScenarioKind::TurnLeft) => ScenarioKind::TurnRight,
        (true, ScenarioKind::TurnRight) => ScenarioKind::TurnLeft,
        _ => kind,
    };
    let mut built = scenario::build(build_kind, |attempt| {
        Rng::new(derive(derive(base, TAG_GEOMETRY), attempt as u64))
    });
    if lht {
        built.mirror();
    }

    // Global pose: a few km from the map origin, any heading.
    let mut prng = Rng::new(derive(base, TAG_POSE));
    let yaw = prng.range(-std::f64::consts::PI, std::f64::consts::PI);
    let pose = Pose {
        translation: [
            prng.range(-3000.0, 3000.0),
            prng.range(-3000.0, 3000.0),
            0.0,
        ],
        rotation: quat_from_yaw(yaw),
    };

    let map_elements = map_elements(&built, &pose);
    let planes = raster::rasterize(&built, cfg.grid, cfg.cell_m);
    let bev = raster::encode(&planes, cfg, derive(base, TAG_NOISE));

    let id = scene_id(kind, seed);
    let [tx, ty, tz] = pose.translation;
    let [qw, qx, qy, qz] = pose.rotation;
    let request = proto::PlanRequest {
        request_id: id.clone(),
        bev: Some(bev),
        map_elements,
        ego_pose: Some(proto::Pose {
            translation: Some(proto::Vec3 {
                x: tx,
                y: ty,
                z: tz,
            }),
            rotation: Some(proto::Quaternion {
                w: qw,
                x: qx,
                y: qy,
                z: qz,
            }),
        }),
        ego_status: Some(proto::EgoStatus {
            velocity_x: built.v0,
            velocity_y: 0.0,
            acceleration_x: built.a0,
            acceleration_y: built.v0 * built.v0 * built.kappa0,
            yaw_rate: built.v0 * built.kappa0,
        }),
        command: built.command as i32,
        timestamp_us: timestamp_us(seed),
        ..Default::default()
    };
    proto::SceneRecord {
        scene_id: id,
        scenario: kind.as_str().to_string(),
        request: Some(request),
        ground_truth: built
            .gt
            .iter()
            .enumerate()
            .map(|(k, p)| proto::Waypoint {
                x: p[0],
                y: p[1],
                t: scenario::DT_WAYPOINT * (k + 1) as f64,
            })
            .collect(),
        ground_truth_valid: true,
        agents: built
            .agents
            .iter()
            .map(|a| proto::AgentTrack {
                kind: a.kind as i32,
                boxes: a.boxes[1..]
                    .iter()
                    .map(|b| proto::AgentBox {
                        x: b.c[0],
                        y: b.c[1],
                        yaw: b.yaw,
                        length: b.length,
                        width: b.width,
                    })
                    .collect(),
            })
            .collect(),
        seed,
    }
}

/// A deterministic, plausible sensor timestamp: mid-2018 (the nuScenes era) plus up to a year.
fn timestamp_us(seed: u64) -> u64 {
    const BASE_US: u64 = 1_530_000_000_000_000;
    const YEAR_US: u64 = 365 * 86_400 * 1_000_000;
    BASE_US + mix64(seed ^ 0x7153_7A4D) % YEAR_US
}

/// Resamples, clips (in the EGO frame) and moves the map into the GLOBAL frame.
fn map_elements(b: &scenario::Built, pose: &Pose) -> Vec<proto::MapElement> {
    let mut out = Vec::new();
    let mut push = |class: proto::MapClass, pts: &[geom::P2]| {
        out.push(proto::MapElement {
            map_class: class as i32,
            points: pts
                .iter()
                .map(|&p| {
                    let g = ego_to_global(pose, p);
                    proto::Point2 { x: g[0], y: g[1] }
                })
                .collect(),
            frame: proto::Frame::Global as i32,
        });
    };
    for (class, pts) in &b.lines {
        for run in geom::clip_polyline(pts, MAP_HALF_M) {
            push(*class, &geom::resample(&run, MAP_SPACING_M));
        }
    }
    for poly in &b.crossings {
        // Crossings are small: keep whole polygons that lie inside the window.
        if poly
            .iter()
            .all(|p| p[0].abs() <= MAP_HALF_M && p[1].abs() <= MAP_HALF_M)
        {
            push(
                proto::MapClass::PedCrossing,
                &geom::subdivide_closed(poly, MAP_SPACING_M),
            );
        }
    }
    out
}
