//! Conversion between the wire types ([`crate::proto`]) and the domain types ([`crate::scene`]).
//!
//! This is the one place where untrusted requests are validated: every `INVALID_ARGUMENT` the
//! service answers is produced here or by [`crate::scene::tensor::decode`], with the proto path of
//! the offending field (e.g. `map_elements[3].points[1].x`). The way back, domain results to
//! response messages, is [`response`].

pub mod response;

use crate::batcher::Priority;
use crate::error::{Error, Result};
use crate::proto;
use crate::scene::geometry::{ego_to_global, global_to_ego, quat_norm};
use crate::scene::tensor::{self, Checked, RawTensor, TensorLimits};
use crate::scene::{
    AxisDir, Bev, Command, DType, EgoStatus, Extent, GridFrame, Layout, MapClass, MapElement, Pose,
    Scene, Trajectory,
};

/// Bounds on every untrusted size in a request.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Largest accepted encoded request (bytes). The default fits a 200 x 200 x 512 f32 tensor
    /// (81.9 MB) plus a generous map.
    pub max_message_bytes: usize,
    pub tensor: TensorLimits,
    pub max_map_elements: usize,
    pub max_points_per_element: usize,
    pub max_total_points: usize,
}

/// Longest accepted `request_id`, bytes.
pub const MAX_REQUEST_ID_BYTES: usize = 256;

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message_bytes: 100 * 1024 * 1024,
            tensor: TensorLimits::default(),
            max_map_elements: 2_000,
            max_points_per_element: 2_000,
            max_total_points: 200_000,
        }
    }
}

impl Limits {
    /// The limits as reported by `GetModelInfo`.
    pub fn to_proto(&self) -> proto::Limits {
        proto::Limits {
            max_message_bytes: self.max_message_bytes as u64,
            max_grid_dim: self.tensor.max_dim as u32,
            max_channels: self.tensor.max_channels as u32,
            max_map_elements: self.max_map_elements as u32,
            max_points_per_element: self.max_points_per_element as u32,
            max_total_points: self.max_total_points as u32,
            max_tensor_values: self.tensor.max_values as u64,
            max_request_id_bytes: MAX_REQUEST_ID_BYTES as u32,
            max_speed_mps: MAX_SPEED_MPS,
            max_accel_mps2: MAX_ACCEL_MPS2,
            max_yaw_rate: MAX_YAW_RATE,
            max_coordinate_m: MAX_COORD_M,
            max_quaternion_norm_error: QUAT_NORM_TOL,
        }
    }
}

/// Tolerance on `|q| - 1` for the ego rotation.
const QUAT_NORM_TOL: f64 = 1e-3;

fn finite(v: f64, field: impl FnOnce() -> String) -> Result<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Error::invalid(field(), format!("must be finite, got {v}")))
    }
}

/// Decodes a proto enum, rejecting unknown and UNSPECIFIED values.
fn required_enum<E>(raw: i32, field: &str) -> Result<E>
where
    E: TryFrom<i32> + Default + PartialEq,
{
    match E::try_from(raw) {
        Ok(v) if v != E::default() => Ok(v),
        Ok(_) => Err(Error::invalid(
            field,
            "must be set (UNSPECIFIED is not accepted)",
        )),
        Err(_) => Err(Error::invalid(field, format!("unknown enum value {raw}"))),
    }
}

fn dtype(raw: i32) -> Result<DType> {
    Ok(match required_enum::<proto::DType>(raw, "bev.dtype")? {
        proto::DType::DtypeF32 => DType::F32,
        proto::DType::DtypeF16 => DType::F16,
        proto::DType::DtypeBf16 => DType::BF16,
        proto::DType::DtypeUnspecified => unreachable!("rejected by required_enum"),
    })
}

fn layout(raw: i32) -> Result<Layout> {
    Ok(match required_enum::<proto::Layout>(raw, "bev.layout")? {
        proto::Layout::Hwc => Layout::Hwc,
        proto::Layout::Chw => Layout::Chw,
        proto::Layout::Unspecified => unreachable!("rejected by required_enum"),
    })
}

fn axis(raw: i32, field: &str) -> Result<AxisDir> {
    Ok(match required_enum::<proto::AxisDirection>(raw, field)? {
        proto::AxisDirection::Forward => AxisDir::Forward,
        proto::AxisDirection::Backward => AxisDir::Backward,
        proto::AxisDirection::Left => AxisDir::Left,
        proto::AxisDirection::Right => AxisDir::Right,
        proto::AxisDirection::Unspecified => unreachable!("rejected by required_enum"),
    })
}

/// Proto value of an axis direction (for clients and synthetic data).
pub fn axis_to_proto(a: AxisDir) -> proto::AxisDirection {
    match a {
        AxisDir::Forward => proto::AxisDirection::Forward,
        AxisDir::Backward => proto::AxisDirection::Backward,
        AxisDir::Left => proto::AxisDirection::Left,
        AxisDir::Right => proto::AxisDirection::Right,
    }
}

/// An extent; all-zero (or absent) means the default +-50 m.
pub fn extent_from_proto(e: Option<&proto::Extent>, field: &str) -> Result<Extent> {
    let Some(e) = e else {
        return Ok(Extent::default());
    };
    if e.x_min == 0.0 && e.x_max == 0.0 && e.y_min == 0.0 && e.y_max == 0.0 {
        return Ok(Extent::default());
    }
    let ext = Extent {
        x_min: finite(e.x_min, || format!("{field}.x_min"))?,
        x_max: finite(e.x_max, || format!("{field}.x_max"))?,
        y_min: finite(e.y_min, || format!("{field}.y_min"))?,
        y_max: finite(e.y_max, || format!("{field}.y_max"))?,
    };
    if ext.x_min >= ext.x_max {
        return Err(Error::invalid(field, "x_min must be < x_max"));
    }
    if ext.y_min >= ext.y_max {
        return Err(Error::invalid(field, "y_min must be < y_max"));
    }
    Ok(ext)
}

pub fn extent_to_proto(e: &Extent) -> proto::Extent {
    proto::Extent {
        x_min: e.x_min,
        x_max: e.x_max,
        y_min: e.y_min,
        y_max: e.y_max,
    }
}

fn map_class(raw: i32, field: &str) -> Result<MapClass> {
    Ok(match required_enum::<proto::MapClass>(raw, field)? {
        proto::MapClass::LaneDivider => MapClass::LaneDivider,
        proto::MapClass::RoadDivider => MapClass::RoadDivider,
        proto::MapClass::RoadBoundary => MapClass::RoadBoundary,
        proto::MapClass::PedCrossing => MapClass::PedCrossing,
        proto::MapClass::LaneCenterline => MapClass::LaneCenterline,
        proto::MapClass::StopLine => MapClass::StopLine,
        proto::MapClass::Unspecified => unreachable!("rejected by required_enum"),
    })
}

/// Proto value of a map class.
pub fn map_class_to_proto(c: MapClass) -> proto::MapClass {
    match c {
        MapClass::LaneDivider => proto::MapClass::LaneDivider,
        MapClass::RoadDivider => proto::MapClass::RoadDivider,
        MapClass::RoadBoundary => proto::MapClass::RoadBoundary,
        MapClass::PedCrossing => proto::MapClass::PedCrossing,
        MapClass::LaneCenterline => proto::MapClass::LaneCenterline,
        MapClass::StopLine => proto::MapClass::StopLine,
    }
}

fn pose(p: &proto::Pose) -> Result<Pose> {
    let t = p.translation.unwrap_or_default();
    let translation = [
        finite(t.x, || "ego_pose.translation.x".into())?,
        finite(t.y, || "ego_pose.translation.y".into())?,
        finite(t.z, || "ego_pose.translation.z".into())?,
    ];
    let Some(q) = p.rotation else {
        return Err(Error::invalid("ego_pose.rotation", "must be set"));
    };
    let q = [
        finite(q.w, || "ego_pose.rotation.w".into())?,
        finite(q.x, || "ego_pose.rotation.x".into())?,
        finite(q.y, || "ego_pose.rotation.y".into())?,
        finite(q.z, || "ego_pose.rotation.z".into())?,
    ];
    let n = quat_norm(q);
    if n == 0.0 {
        return Err(Error::invalid("ego_pose.rotation", "zero quaternion"));
    }
    if (n - 1.0).abs() > QUAT_NORM_TOL {
        return Err(Error::invalid(
            "ego_pose.rotation",
            format!("must be a unit quaternion (w, x, y, z), norm is {n:.6}"),
        ));
    }
    Ok(Pose {
        translation,
        rotation: q.map(|c| c / n),
    })
}

/// Bounds on a plausible ego state; larger values are sensor or client bugs, and would make the
/// baselines extrapolate to non-finite waypoints.
const MAX_SPEED_MPS: f64 = 100.0;
const MAX_ACCEL_MPS2: f64 = 50.0;
const MAX_YAW_RATE: f64 = 10.0;
/// Map points farther than this from the ego (m) are rejected.
const MAX_COORD_M: f64 = 1.0e6;

fn bounded(v: f64, max: f64, field: &str) -> Result<f64> {
    let v = finite(v, || field.to_string())?;
    if v.abs() > max {
        return Err(Error::invalid(field, format!("|{v}| exceeds {max}")));
    }
    Ok(v)
}

fn status(s: &proto::EgoStatus) -> Result<EgoStatus> {
    bounded(s.velocity_x, MAX_SPEED_MPS, "ego_status.velocity_x")?;
    bounded(s.velocity_y, MAX_SPEED_MPS, "ego_status.velocity_y")?;
    bounded(
        s.acceleration_x,
        MAX_ACCEL_MPS2,
        "ego_status.acceleration_x",
    )?;
    bounded(
        s.acceleration_y,
        MAX_ACCEL_MPS2,
        "ego_status.acceleration_y",
    )?;
    bounded(s.yaw_rate, MAX_YAW_RATE, "ego_status.yaw_rate")?;
    Ok(EgoStatus {
        velocity: [
            finite(s.velocity_x, || "ego_status.velocity_x".into())?,
            finite(s.velocity_y, || "ego_status.velocity_y".into())?,
        ],
        acceleration: [
            finite(s.acceleration_x, || "ego_status.acceleration_x".into())?,
            finite(s.acceleration_y, || "ego_status.acceleration_y".into())?,
        ],
        yaw_rate: finite(s.yaw_rate, || "ego_status.yaw_rate".into())?,
    })
}

fn command(raw: i32) -> Result<Option<Command>> {
    match proto::DrivingCommand::try_from(raw) {
        Ok(proto::DrivingCommand::Unspecified) => Ok(None),
        Ok(proto::DrivingCommand::Straight) => Ok(Some(Command::Straight)),
        Ok(proto::DrivingCommand::Left) => Ok(Some(Command::Left)),
        Ok(proto::DrivingCommand::Right) => Ok(Some(Command::Right)),
        Err(_) => Err(Error::invalid(
            "command",
            format!("unknown enum value {raw}"),
        )),
    }
}

/// Proto value of a driving command.
pub fn command_to_proto(c: Option<Command>) -> proto::DrivingCommand {
    match c {
        None => proto::DrivingCommand::Unspecified,
        Some(Command::Straight) => proto::DrivingCommand::Straight,
        Some(Command::Left) => proto::DrivingCommand::Left,
        Some(Command::Right) => proto::DrivingCommand::Right,
    }
}

/// Validates the grid description and decodes the tensor.
pub fn bev_from_proto(
    bev: &proto::BevTensor,
    limits: &TensorLimits,
) -> Result<crate::scene::BevGrid> {
    tensor::decode_checked(&bev_check(bev, limits)?)
}

/// Validates the grid description, the shape and the byte length of the tensor (every error of
/// [`bev_from_proto`] but a non-finite value), without reading or copying its values.
pub fn bev_check<'a>(bev: &'a proto::BevTensor, limits: &TensorLimits) -> Result<Checked<'a>> {
    let frame = GridFrame {
        extent: extent_from_proto(bev.extent.as_ref(), "bev.extent")?,
        row_dir: axis(bev.row_direction, "bev.row_direction")?,
        col_dir: axis(bev.col_direction, "bev.col_direction")?,
    };
    let raw = RawTensor {
        data: &bev.data,
        shape: &bev.shape,
        dtype: dtype(bev.dtype)?,
        layout: layout(bev.layout)?,
        frame,
    };
    tensor::check(&raw, limits)
}

/// Checks the client's `request_id`: it is echoed back and written to logs, so it is bounded
/// and may not hold control or invisible formatting characters (a newline in it would forge a
/// log line).
pub fn request_id(id: &str) -> Result<()> {
    if id.len() > MAX_REQUEST_ID_BYTES {
        return Err(Error::invalid(
            "request_id",
            format!(
                "{} bytes, longer than {MAX_REQUEST_ID_BYTES} bytes",
                id.len()
            ),
        ));
    }
    if let Some((i, ch)) = id
        .char_indices()
        .find(|(_, ch)| crate::logsafe::needs_escape(*ch))
    {
        return Err(Error::invalid(
            "request_id",
            format!(
                "contains the control or formatting character U+{:04X} at byte {i}; use printable characters",
                ch as u32
            ),
        ));
    }
    Ok(())
}

/// The queueing priority; unknown values are refused like every other enum (NORMAL is the
/// proto default, so an unset field is NORMAL).
pub fn priority(raw: i32) -> Result<Priority> {
    match proto::Priority::try_from(raw) {
        Ok(proto::Priority::Normal) => Ok(Priority::Normal),
        Ok(proto::Priority::High) => Ok(Priority::High),
        Ok(proto::Priority::Low) => Ok(Priority::Low),
        Err(_) => Err(Error::invalid(
            "priority",
            format!("unknown enum value {raw} (NORMAL = 0, HIGH = 1, LOW = 2)"),
        )),
    }
}

/// The request's tensor (`c` channels) must have the channels the frozen PCA basis was fitted
/// on.
pub fn check_bev_channels(c: usize, expected: usize) -> Result<()> {
    if c != expected {
        return Err(Error::invalid(
            "bev.shape",
            format!("tensor has {c} channels but the frozen PCA basis expects {expected} channels"),
        ));
    }
    Ok(())
}

/// Validates a whole request into a [`Scene`]; map elements are brought into the EGO frame and
/// the tensor is decoded.
pub fn scene_from_request(req: &proto::PlanRequest, limits: &Limits) -> Result<Scene> {
    scene_from_request_with(req, limits, |bev| {
        bev_from_proto(bev, &limits.tensor).map(Bev::Grid)
    })
}

/// [`scene_from_request`] with the tensor turned into the scene's [`Bev`] by `bev`, which runs
/// after every other check passed (the tensor is the expensive part; cheap checks fail first).
pub fn scene_from_request_with(
    req: &proto::PlanRequest,
    limits: &Limits,
    bev: impl FnOnce(&proto::BevTensor) -> Result<Bev>,
) -> Result<Scene> {
    request_id(&req.request_id)?;
    priority(req.priority)?;
    let Some(bev_proto) = req.bev.as_ref() else {
        return Err(Error::invalid("bev", "must be set"));
    };
    let pose = req.ego_pose.as_ref().map(pose).transpose()?;
    if req.return_global && pose.is_none() {
        return Err(Error::invalid(
            "ego_pose",
            "required when return_global is set",
        ));
    }
    if req.map_elements.len() > limits.max_map_elements {
        return Err(Error::invalid(
            "map_elements",
            format!(
                "{} elements, the limit is {}",
                req.map_elements.len(),
                limits.max_map_elements
            ),
        ));
    }
    let total: usize = req.map_elements.iter().map(|e| e.points.len()).sum();
    if total > limits.max_total_points {
        return Err(Error::invalid(
            "map_elements",
            format!(
                "{total} points in all, the limit is {}",
                limits.max_total_points
            ),
        ));
    }
    let mut map = Vec::with_capacity(req.map_elements.len());
    for (i, e) in req.map_elements.iter().enumerate() {
        let class = map_class(e.map_class, &format!("map_elements[{i}].map_class"))?;
        let frame = required_enum::<proto::Frame>(e.frame, &format!("map_elements[{i}].frame"))?;
        if e.points.len() < 2 {
            return Err(Error::invalid(
                format!("map_elements[{i}].points"),
                format!("needs at least 2 points, got {}", e.points.len()),
            ));
        }
        if e.points.len() > limits.max_points_per_element {
            return Err(Error::invalid(
                format!("map_elements[{i}].points"),
                format!(
                    "{} points, the limit is {}",
                    e.points.len(),
                    limits.max_points_per_element
                ),
            ));
        }
        let global_pose = match frame {
            proto::Frame::Global => Some(pose.as_ref().ok_or_else(|| {
                Error::invalid(
                    "ego_pose",
                    format!("required: map_elements[{i}] is in the GLOBAL frame"),
                )
            })?),
            _ => None,
        };
        let mut points = Vec::with_capacity(e.points.len());
        for (j, p) in e.points.iter().enumerate() {
            let x = finite(p.x, || format!("map_elements[{i}].points[{j}].x"))?;
            let y = finite(p.y, || format!("map_elements[{i}].points[{j}].y"))?;
            let p = match global_pose {
                Some(pose) => global_to_ego(pose, [x, y]),
                None => [x, y],
            };
            // Extreme global coordinates minus an extreme ego translation can overflow.
            if !(p[0].is_finite() && p[1].is_finite())
                || p[0].abs() > MAX_COORD_M
                || p[1].abs() > MAX_COORD_M
            {
                return Err(Error::invalid(
                    format!("map_elements[{i}].points[{j}]"),
                    format!(
                        "lies {:.3e} m from the ego; at most {MAX_COORD_M:.0e} m is accepted",
                        p[0].hypot(p[1])
                    ),
                ));
            }
            points.push(p);
        }
        map.push(MapElement { class, points });
    }
    let status = req.ego_status.as_ref().map(status).transpose()?;
    let command = command(req.command)?;
    // The tensor comes last: it is the expensive part, and cheap checks should fail first.
    let bev = bev(bev_proto)?;
    Ok(Scene {
        bev,
        map,
        pose,
        status,
        command,
        timestamp_us: req.timestamp_us,
    })
}

/// EGO-frame waypoints as proto.
pub fn trajectory_to_proto(traj: &Trajectory) -> Vec<proto::Waypoint> {
    traj.iter()
        .map(|w| proto::Waypoint {
            x: w.x,
            y: w.y,
            t: w.t,
        })
        .collect()
}

/// The same waypoints in the GLOBAL frame.
pub fn trajectory_to_global(traj: &Trajectory, pose: &Pose) -> Vec<proto::Waypoint> {
    traj.iter()
        .map(|w| {
            let g = ego_to_global(pose, [w.x, w.y]);
            proto::Waypoint {
                x: g[0],
                y: g[1],
                t: w.t,
            }
        })
        .collect()
}

/// Proto waypoints -> a trajectory (for clients reading responses and datasets).
pub fn trajectory_from_proto(w: &[proto::Waypoint], field: &str) -> Result<Trajectory> {
    if w.len() != crate::scene::NUM_WAYPOINTS {
        return Err(Error::invalid(
            field,
            format!(
                "expected {} waypoints, got {}",
                crate::scene::NUM_WAYPOINTS,
                w.len()
            ),
        ));
    }
    Ok(std::array::from_fn(|i| crate::scene::Waypoint {
        x: w[i].x,
        y: w[i].y,
        t: w[i].t,
    }))
}
