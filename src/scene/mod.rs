//! The scene pipeline: a validated frame (BEV tensor, HD map, ego pose) and its conversion into
//! the BEV-HD map image the planner sees (paper, section 3.1).
//!
//! Stages, one module each:
//! - [`tensor`]: raw little-endian bytes -> validated `f32` grid.
//! - [`pca`]: `C` channels -> RGB with a frozen (dataset-fitted) or per-frame basis.
//! - [`geometry`]: poses, GLOBAL <-> EGO, EGO <-> image pixels.
//! - [`render`]: ego-centric resampling, map overlay, trajectories, PNG.
//!
//! Everything here is plain data and pure functions: no model, no server.

pub mod debug_view;
pub mod geometry;
pub mod pca;
pub mod render;
mod stroke;
pub mod tensor;

/// Element type of the raw tensor bytes (little-endian).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    F32,
    F16,
    BF16,
}

impl DType {
    /// Bytes per value.
    pub fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 | DType::BF16 => 2,
        }
    }
}

/// Order of the three tensor dimensions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `[rows, cols, channels]`
    Hwc,
    /// `[channels, rows, cols]` (BEVFusion's `(C, X, Y)`)
    Chw,
}

/// A direction in the EGO frame (x forward, y left).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AxisDir {
    Forward,
    Backward,
    Left,
    Right,
}

impl AxisDir {
    /// True for the EGO x axis (forward/backward).
    pub fn is_x(self) -> bool {
        matches!(self, AxisDir::Forward | AxisDir::Backward)
    }
}

/// Axis-aligned rectangle in the EGO frame, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extent {
    pub x_min: f64,
    pub x_max: f64,
    pub y_min: f64,
    pub y_max: f64,
}

impl Extent {
    /// A square of half-side `r` metres centred on the ego.
    pub fn square(r: f64) -> Self {
        Extent {
            x_min: -r,
            x_max: r,
            y_min: -r,
            y_max: r,
        }
    }
}

impl Default for Extent {
    /// +-50 m, the paper's range.
    fn default() -> Self {
        Extent::square(50.0)
    }
}

/// How grid indices map to the EGO frame: where increasing row / column index points, and the
/// area the grid covers. Cell centres sit at `(i + 0.5) * cell` from the edge index 0 starts at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridFrame {
    pub extent: Extent,
    pub row_dir: AxisDir,
    pub col_dir: AxisDir,
}

impl GridFrame {
    /// Forward-up top-down grid: row 0 is the front, column 0 the left side.
    pub fn forward_up(extent: Extent) -> Self {
        GridFrame {
            extent,
            row_dir: AxisDir::Backward,
            col_dir: AxisDir::Right,
        }
    }

    /// BEVFusion's native `(C, X, Y)` LiDAR-frame layout: rows go to the car's right, columns
    /// forward.
    pub fn bevfusion(extent: Extent) -> Self {
        GridFrame {
            extent,
            row_dir: AxisDir::Right,
            col_dir: AxisDir::Forward,
        }
    }
}

/// A decoded, validated BEV feature grid: `rows x cols x channels` values, channels contiguous
/// (HWC), in the grid's own orientation (`frame` says how it maps to the EGO frame).
#[derive(Debug, Clone, PartialEq)]
pub struct BevGrid {
    pub rows: usize,
    pub cols: usize,
    pub channels: usize,
    /// `rows * cols * channels` finite values, HWC.
    pub data: Vec<f32>,
    pub frame: GridFrame,
}

/// A scene's BEV tensor: decoded, or kept as the request's bytes.
///
/// A [`crate::engine::Preparer`] with a frozen PCA basis projects the tensor straight from the
/// request bytes and never decodes it ([`pca::project_raw`]); its scenes hold
/// [`Bev::Raw`]. Everything else (`api::scene_from_request`, the generators, tests) holds a
/// decoded [`Bev::Grid`]. Both render to the same image.
#[derive(Debug, Clone, PartialEq)]
pub enum Bev {
    Grid(BevGrid),
    Raw(tensor::RawBev),
}

impl From<BevGrid> for Bev {
    fn from(g: BevGrid) -> Self {
        Bev::Grid(g)
    }
}

impl Bev {
    pub fn rows(&self) -> usize {
        match self {
            Bev::Grid(g) => g.rows,
            Bev::Raw(r) => r.rows(),
        }
    }

    pub fn cols(&self) -> usize {
        match self {
            Bev::Grid(g) => g.cols,
            Bev::Raw(r) => r.cols(),
        }
    }

    pub fn channels(&self) -> usize {
        match self {
            Bev::Grid(g) => g.channels,
            Bev::Raw(r) => r.channels(),
        }
    }

    pub fn frame(&self) -> GridFrame {
        match self {
            Bev::Grid(g) => g.frame,
            Bev::Raw(r) => r.frame(),
        }
    }

    /// The decoded grid (decoding a [`Bev::Raw`] into a new one).
    pub fn grid(&self) -> std::borrow::Cow<'_, BevGrid> {
        match self {
            Bev::Grid(g) => std::borrow::Cow::Borrowed(g),
            Bev::Raw(r) => std::borrow::Cow::Owned(r.decode()),
        }
    }

    /// The decoded grid, for editing (a [`Bev::Raw`] is decoded in place first).
    pub fn grid_mut(&mut self) -> &mut BevGrid {
        if let Bev::Raw(r) = self {
            *self = Bev::Grid(r.decode());
        }
        match self {
            Bev::Grid(g) => g,
            Bev::Raw(_) => unreachable!("decoded above"),
        }
    }
}

/// Vectorized HD-map element classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MapClass {
    LaneDivider,
    RoadDivider,
    RoadBoundary,
    PedCrossing,
    LaneCenterline,
    StopLine,
}

impl MapClass {
    pub const ALL: [MapClass; 6] = [
        MapClass::LaneDivider,
        MapClass::RoadDivider,
        MapClass::RoadBoundary,
        MapClass::PedCrossing,
        MapClass::LaneCenterline,
        MapClass::StopLine,
    ];
}

/// One map polyline in the EGO frame (metres). Pedestrian crossings are polygon exteriors.
#[derive(Debug, Clone, PartialEq)]
pub struct MapElement {
    pub class: MapClass,
    pub points: Vec<[f64; 2]>,
}

/// Ego pose in the GLOBAL frame: translation (m) and unit quaternion `[w, x, y, z]` rotating
/// EGO into GLOBAL.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
}

impl Pose {
    /// Identity pose: GLOBAL == EGO.
    pub fn identity() -> Self {
        Pose {
            translation: [0.0; 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
        }
    }
}

/// Ego motion state in the EGO frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EgoStatus {
    /// m/s forward, m/s left
    pub velocity: [f64; 2],
    /// m/s^2 forward, m/s^2 left
    pub acceleration: [f64; 2],
    /// rad/s, counter-clockwise positive
    pub yaw_rate: f64,
}

impl EgoStatus {
    pub fn speed(&self) -> f64 {
        self.velocity[0].hypot(self.velocity[1])
    }
}

/// Route command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    Straight,
    Left,
    Right,
}

/// One validated frame: everything a planner may look at. Map elements are already in the EGO
/// frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub bev: Bev,
    pub map: Vec<MapElement>,
    pub pose: Option<Pose>,
    pub status: Option<EgoStatus>,
    pub command: Option<Command>,
    pub timestamp_us: u64,
}

/// A trajectory point: EGO frame metres (x forward, y left) at `t` seconds ahead.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    pub x: f64,
    pub y: f64,
    pub t: f64,
}

/// Number of waypoints a planner returns.
pub const NUM_WAYPOINTS: usize = 6;

/// The ego vehicle's footprint (the nuScenes ego, as in the ST-P3 collision metric): length
/// and width in metres, its centre this far ahead of the ego origin (the rear axle). One
/// definition for the image, the collision metric and the scene generator.
pub const EGO_LENGTH_M: f64 = 4.084;
pub const EGO_WIDTH_M: f64 = 1.85;
pub const EGO_CENTRE_AHEAD_M: f64 = 0.5;
/// Seconds between waypoints.
pub const WAYPOINT_DT: f64 = 0.5;

/// Six waypoints at t = 0.5 .. 3.0 s.
pub type Trajectory = [Waypoint; NUM_WAYPOINTS];

/// Builds a trajectory from six `(x, y)` pairs, filling in `t`.
pub fn trajectory_from_xy(xy: [[f64; 2]; NUM_WAYPOINTS]) -> Trajectory {
    std::array::from_fn(|i| Waypoint {
        x: xy[i][0],
        y: xy[i][1],
        t: WAYPOINT_DT * (i + 1) as f64,
    })
}
