//! Property tests ("fuzzing" on stable Rust) over the untrusted-input path: a `PlanRequest` off
//! the wire -> [`bevvlm::api::scene_from_request`] with the default `Limits` -> (when valid)
//! [`bevvlm::scene::render::render_bev_hd`] with the default render settings -> the lane-follow
//! baseline.
//!
//! Properties, for every input:
//! - no panic;
//! - a rejection is `INVALID_ARGUMENT` (nothing else is the client's fault);
//! - a valid scene holds exactly `rows * cols * channels` finite values and renders to a
//!   448 x 448 image;
//! - bounded allocation: the most memory live at once while handling one input (counted by a
//!   global allocator) is at most a fixed budget plus a small multiple of the input's own size,
//!   whatever the shape fields claim.
//!
//! Suites: structured requests (random shapes including huge dimensions, byte lengths, dtypes,
//! layouts and enums including unknown values, NaN / Inf / extremes, random map elements and
//! quaternions); huge map point counts within one message; huge shapes over small data; raw
//! bytes (random and mutated valid encodings) decoded with prost, then validated.
//!
//! Runs:
//! ```sh
//! cargo test --test fuzz                                   # CI: 256 cases per suite
//! PROPTEST_CASES=1000000 cargo test --release --test fuzz -- --nocapture   # long local run
//! PROPTEST_RNG_SEED=42 cargo test --test fuzz              # fixed seed (default: random)
//! ```
//! Each suite prints its case count, time, acceptance counts, the largest allocation peak per
//! input and the process's peak RSS (VmHWM) so far.

use std::alloc::{GlobalAlloc, Layout as AllocLayout, System};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

use bevvlm::api::{Limits, scene_from_request};
use bevvlm::planner::baseline::LaneFollow;
use bevvlm::planner::{PlanInput, Planner};
use bevvlm::proto::{
    self, BevTensor, EgoStatus, Extent, MapElement, PlanRequest, Point2, Pose, Quaternion, Vec3,
};
use bevvlm::scene::render::{RenderConfig, render_bev_hd};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestCaseError, TestRunner};
use prost::Message;

// ---- allocation accounting -------------------------------------------------------------------

/// The system allocator, counting live bytes and their peak.
struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn grew(by: usize) {
    let now = LIVE.fetch_add(by, Ordering::Relaxed) + by;
    PEAK.fetch_max(now, Ordering::Relaxed);
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: AllocLayout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            grew(l.size());
        }
        p
    }
    unsafe fn alloc_zeroed(&self, l: AllocLayout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(l) };
        if !p.is_null() {
            grew(l.size());
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: AllocLayout) {
        unsafe { System.dealloc(p, l) };
        LIVE.fetch_sub(l.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: AllocLayout, new_size: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, l, new_size) };
        if !q.is_null() {
            if new_size >= l.size() {
                grew(new_size - l.size());
            } else {
                LIVE.fetch_sub(l.size() - new_size, Ordering::Relaxed);
            }
        }
        q
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Suites run one at a time so the global counters measure one input's handling.
static SERIAL: Mutex<()> = Mutex::new(());

/// Fixed part of the allocation budget per input: the 448 x 448 RGBA pixmap and RGB image, PCA
/// scratch, paths, error strings.
const FIXED_BUDGET: usize = 16 << 20;
/// Allowed bytes per input byte: an f16 tensor decodes to 2x as f32, its PCA projection and
/// percentile scratch add about 4x more.
const PER_INPUT_BYTE: usize = 32;

/// Runs `f` and returns the peak of extra live bytes while it ran.
fn peak_during<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let out = f();
    (out, PEAK.load(Ordering::Relaxed).saturating_sub(base))
}

fn vm_hwm_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

// ---- the property ----------------------------------------------------------------------------

#[derive(Default)]
struct Stats {
    cases: AtomicU64,
    decoded: AtomicU64,
    accepted: AtomicU64,
    rendered: AtomicU64,
    max_extra: AtomicUsize,
    /// Accepted scenes whose EGO-frame map points are not all finite (a GLOBAL point minus an
    /// extreme ego translation can overflow); reported, not failed: render skips them.
    nonfinite_map: AtomicU64,
    /// Baseline plans with a non-finite waypoint or an error.
    nonfinite_plan: AtomicU64,
    /// Rejections by field (indices stripped), for the summary line.
    reasons: Mutex<std::collections::BTreeMap<String, u64>>,
}

impl Stats {
    fn rejected(&self, e: &bevvlm::Error) {
        let field = match e {
            bevvlm::Error::InvalidArgument { field, .. } => {
                let mut out = String::new();
                let mut skip = false;
                for ch in field.chars() {
                    match ch {
                        '[' => {
                            skip = true;
                            out.push_str("[]");
                        }
                        ']' => skip = false,
                        c if !skip => out.push(c),
                        _ => {}
                    }
                }
                out
            }
            other => format!("{:?}", bevvlm::server::grpc_code(other)),
        };
        let mut m = self.reasons.lock().unwrap_or_else(|p| p.into_inner());
        *m.entry(field).or_default() += 1;
    }

    fn top_reasons(&self, n: usize) -> String {
        let m = self.reasons.lock().unwrap_or_else(|p| p.into_inner());
        let mut v: Vec<_> = m.iter().collect();
        v.sort_by(|a, b| b.1.cmp(a.1));
        v.iter()
            .take(n)
            .map(|(k, c)| format!("{k} {c}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// The untrusted-input path for one request; `input_bytes` is its encoded size.
fn check_request(req: &PlanRequest, stats: &Stats) -> Result<(), TestCaseError> {
    let input_bytes = req.encoded_len();
    let limits = Limits::default();
    let render = RenderConfig::default();
    let (res, extra) = peak_during(|| -> Result<(), TestCaseError> {
        let scene = match scene_from_request(req, &limits) {
            Ok(s) => s,
            Err(e) => {
                prop_assert_eq!(
                    bevvlm::server::grpc_code(&e),
                    tonic::Code::InvalidArgument,
                    "{}",
                    e
                );
                stats.rejected(&e);
                return Ok(());
            }
        };
        stats.accepted.fetch_add(1, Ordering::Relaxed);
        let g = scene.bev.grid();
        prop_assert_eq!(g.data.len(), g.rows * g.cols * g.channels);
        prop_assert!(g.data.iter().all(|v| v.is_finite()));
        prop_assert!(scene.map.len() <= limits.max_map_elements);
        let rendered = render_bev_hd(&scene, None, &render);
        let rendered = match rendered {
            Ok(r) => r,
            Err(e) => {
                return Err(TestCaseError::fail(format!(
                    "valid scene not rendered: {e}"
                )));
            }
        };
        prop_assert_eq!(
            (rendered.image.width(), rendered.image.height()),
            (448, 448)
        );
        prop_assert!(rendered.explained_variance.iter().all(|v| v.is_finite()));
        stats.rendered.fetch_add(1, Ordering::Relaxed);
        if scene.map.iter().any(|e| {
            e.points
                .iter()
                .any(|p| !(p[0].is_finite() && p[1].is_finite()))
        }) {
            stats.nonfinite_map.fetch_add(1, Ordering::Relaxed);
        }
        // The baseline planner must not panic on whatever passed validation.
        let plan = LaneFollow.plan(&PlanInput {
            scene: &scene,
            image: &rendered.image,
        });
        if !plan.is_ok_and(|p| {
            p.trajectory
                .iter()
                .all(|w| w.x.is_finite() && w.y.is_finite())
        }) {
            stats.nonfinite_plan.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    });
    stats.max_extra.fetch_max(extra, Ordering::Relaxed);
    let budget = FIXED_BUDGET + PER_INPUT_BYTE * input_bytes;
    prop_assert!(
        extra <= budget,
        "{} bytes live at peak for a {}-byte request (budget {})",
        extra,
        input_bytes,
        budget
    );
    res
}

fn run_suite<S: Strategy>(
    name: &str,
    strategy: S,
    cases_divisor: u32,
    body: impl Fn(S::Value, &Stats) -> Result<(), TestCaseError>,
) {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut cfg = Config::default(); // PROPTEST_CASES (default 256), PROPTEST_RNG_SEED, ...
    cfg.cases = (cfg.cases / cases_divisor).max(16);
    cfg.failure_persistence = None;
    cfg.max_shrink_time = 120_000; // ms
    let cases = cfg.cases;
    let mut runner = TestRunner::new(cfg);
    let stats = Stats::default();
    let t = Instant::now();
    let res = runner.run(&strategy, |v| {
        stats.cases.fetch_add(1, Ordering::Relaxed);
        body(v, &stats)
    });
    let secs = t.elapsed().as_secs_f64();
    let c = |a: &AtomicU64| a.load(Ordering::Relaxed);
    println!(
        "fuzz {name}: {} cases (configured {cases}) in {secs:.1} s ({:.0}/s); decoded {}, \
         accepted {}, rendered {} (non-finite EGO map points {}, non-finite or failed baseline plans \
         {}); max extra live bytes per input {}; VmHWM {} KiB; top \
         rejections: {}",
        c(&stats.cases),
        c(&stats.cases) as f64 / secs.max(1e-9),
        c(&stats.decoded),
        c(&stats.accepted),
        c(&stats.rendered),
        c(&stats.nonfinite_map),
        c(&stats.nonfinite_plan),
        stats.max_extra.load(Ordering::Relaxed),
        vm_hwm_kib().map_or("?".into(), |v| v.to_string()),
        stats.top_reasons(8),
    );
    if let Err(e) = res {
        panic!("fuzz {name}: {e}");
    }
}

// ---- strategies ------------------------------------------------------------------------------

/// Mostly ordinary metres, sometimes anything (NaN, +-Inf, subnormals, extremes).
fn wild_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        12 => -120.0..120.0f64,
        1 => any::<f64>(),
        1 => prop::sample::select(vec![
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
            f64::MIN,
            f64::MIN_POSITIVE,
            -0.0,
            1e300,
            -1e300,
            1e-300,
            5e-324,
        ]),
    ]
}

fn tame_f64() -> impl Strategy<Value = f64> {
    -150.0..150.0f64
}

/// A proto enum value: mostly in range (including UNSPECIFIED = 0), sometimes unknown.
fn wild_enum(max_valid: i32) -> BoxedStrategy<i32> {
    prop_oneof![
        10 => 0..=max_valid,
        1 => any::<i32>(),
        1 => prop::sample::select(vec![-1, max_valid + 1, i32::MIN, i32::MAX]),
    ]
    .boxed()
}

/// Valid non-zero enum values more often than not.
fn good_enum(max_valid: i32) -> BoxedStrategy<i32> {
    prop_oneof![40 => 1..=max_valid, 1 => wild_enum(max_valid)].boxed()
}

fn dim() -> impl Strategy<Value = u32> {
    prop_oneof![
        40 => 1..=12u32,
        1 => Just(0u32),
        1 => any::<u32>(),
        1 => prop::sample::select(vec![1023u32, 1024, 1025, 40_000, 65_536, 1 << 31, u32::MAX]),
    ]
}

fn shape() -> impl Strategy<Value = Vec<u32>> {
    prop_oneof![
        20 => prop::collection::vec(dim(), 3),
        1 => prop::collection::vec(dim(), 0..=6),
    ]
}

fn elem_size(dtype: i32) -> usize {
    match dtype {
        1 => 4,
        2 | 3 => 2,
        _ => 4,
    }
}

/// Little-endian bytes of `vals` as `dtype` (unknown dtypes: f32).
fn encode_values(vals: &[f32], dtype: i32) -> Vec<u8> {
    let mut out = Vec::with_capacity(vals.len() * elem_size(dtype));
    for &v in vals {
        match dtype {
            2 => out.extend_from_slice(&half::f16::from_f32(v).to_le_bytes()),
            3 => out.extend_from_slice(&half::bf16::from_f32(v).to_le_bytes()),
            _ => out.extend_from_slice(&v.to_le_bytes()),
        }
    }
    out
}

/// How the tensor bytes relate to what the shape asks for.
#[derive(Debug, Clone)]
enum DataPlan {
    /// Exactly the right length, finite values, optionally one special value injected.
    Exact {
        scale: f32,
        special: Option<(usize, f32)>,
    },
    /// Exactly the right length, random bit patterns (NaN / Inf likely for 16-bit types).
    ExactRandom,
    /// The right length changed by `delta` bytes.
    Off(i64),
    /// Unrelated random bytes.
    Random(Vec<u8>),
}

fn data_plan() -> impl Strategy<Value = DataPlan> {
    prop_oneof![
        20 => (
            prop::sample::select(vec![1.0f32, 1e-3, 1e3, 1e30, 6e4]),
            prop::option::weighted(
                0.15,
                (
                    any::<usize>(),
                    prop::sample::select(vec![
                        f32::NAN,
                        f32::INFINITY,
                        f32::NEG_INFINITY,
                        f32::MAX,
                        7e4, // overflows f16
                        -0.0,
                        f32::MIN_POSITIVE,
                    ]),
                ),
            ),
        )
            .prop_map(|(scale, special)| DataPlan::Exact { scale, special }),
        2 => Just(DataPlan::ExactRandom),
        2 => prop_oneof![-9i64..=9, Just(i64::MIN / 2), Just(1 << 20)].prop_map(DataPlan::Off),
        2 => prop::collection::vec(any::<u8>(), 0..=2048).prop_map(DataPlan::Random),
    ]
}

/// Cheap deterministic fill (the values themselves do not need shrinking).
fn fill(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0 * scale
        })
        .collect()
}

/// Largest tensor body generated with a matching length (keeps cases fast).
const MAX_EXACT_BYTES: usize = 64 * 1024;

fn tensor_data(shape: &[u32], dtype: i32, plan: &DataPlan, seed: u64) -> Vec<u8> {
    let n = shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d as usize));
    let size = elem_size(dtype);
    let exact = n.and_then(|n| n.checked_mul(size));
    match (plan, n, exact) {
        (DataPlan::Random(b), _, _) => b.clone(),
        (_, Some(n), Some(bytes)) if bytes <= MAX_EXACT_BYTES => match plan {
            DataPlan::Exact { scale, special } => {
                let mut v = fill(n, seed, *scale);
                if let (Some((i, x)), true) = (special, n > 0) {
                    v[i % n] = *x;
                }
                encode_values(&v, dtype)
            }
            DataPlan::ExactRandom => {
                let mut s = seed | 1;
                (0..bytes)
                    .map(|_| {
                        s = s
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                        (s >> 56) as u8
                    })
                    .collect()
            }
            DataPlan::Off(d) => {
                let len = (bytes as i64)
                    .saturating_add(*d)
                    .clamp(0, MAX_EXACT_BYTES as i64 * 2);
                vec![0x3c; len as usize]
            }
            DataPlan::Random(_) => unreachable!(),
        },
        // The shape asks for more than we generate: a short body (must be rejected, cheaply).
        (_, _, _) => vec![0u8; (seed % 4096) as usize],
    }
}

fn extent() -> impl Strategy<Value = Option<Extent>> {
    prop_oneof![
        12 => Just(None),
        3 => Just(Some(Extent::default())), // all zero = default
        12 => (tame_f64(), tame_f64(), tame_f64(), tame_f64()).prop_map(|(a, b, c, d)| Some(Extent {
            x_min: a.min(b),
            x_max: a.max(b),
            y_min: c.min(d),
            y_max: c.max(d),
        })),
        // (weight out of 28: sometimes NaN / Inf / min >= max)
        1 => (wild_f64(), wild_f64(), wild_f64(), wild_f64()).prop_map(|(a, b, c, d)| Some(Extent {
            x_min: a,
            x_max: b,
            y_min: c,
            y_max: d,
        })),
    ]
}

fn bev() -> impl Strategy<Value = Option<BevTensor>> {
    let t = (
        shape(),
        good_enum(3),
        good_enum(2),
        extent(),
        // row/col directions: the two valid perpendicular pairs most of the time
        prop_oneof![
            12 => prop::sample::select(vec![(2, 4), (4, 1), (1, 3), (3, 2)]),
            1 => (wild_enum(4), wild_enum(4)),
        ],
        data_plan(),
        any::<u64>(),
    )
        .prop_map(|(shape, dtype, layout, extent, (row, col), plan, seed)| {
            let data = tensor_data(&shape, dtype, &plan, seed);
            BevTensor {
                data: data.into(),
                shape,
                dtype,
                layout,
                extent,
                row_direction: row,
                col_direction: col,
            }
        });
    prop_oneof![20 => t.prop_map(Some), 1 => Just(None)]
}

fn quaternion() -> impl Strategy<Value = Option<Quaternion>> {
    let unit_yaw = (-7.0..7.0f64).prop_map(|yaw| Quaternion {
        w: (yaw / 2.0).cos(),
        x: 0.0,
        y: 0.0,
        z: (yaw / 2.0).sin(),
    });
    let unit_any = (tame_f64(), tame_f64(), tame_f64(), tame_f64()).prop_map(|(w, x, y, z)| {
        let n = (w * w + x * x + y * y + z * z).sqrt();
        if n == 0.0 {
            Quaternion {
                w: 1.0,
                ..Default::default()
            }
        } else {
            Quaternion {
                w: w / n,
                x: x / n,
                y: y / n,
                z: z / n,
            }
        }
    });
    let near_unit = (-0.3..0.3f64, -2e-3..2e-3f64).prop_map(|(yaw, e)| Quaternion {
        w: (yaw / 2.0).cos() * (1.0 + e),
        x: 0.0,
        y: 0.0,
        z: (yaw / 2.0).sin() * (1.0 + e),
    });
    let wild = (wild_f64(), wild_f64(), wild_f64(), wild_f64())
        .prop_map(|(w, x, y, z)| Quaternion { w, x, y, z });
    prop_oneof![
        12 => unit_yaw.prop_map(Some),
        5 => unit_any.prop_map(Some),
        2 => near_unit.prop_map(Some),
        1 => wild.prop_map(Some),
        1 => Just(Some(Quaternion::default())), // zero
        1 => Just(None),
    ]
}

fn pose() -> impl Strategy<Value = Option<Pose>> {
    let translation = prop_oneof![
        4 => (-5e5..5e5f64, -5e5..5e5f64, -50.0..50.0f64),
        1 => (wild_f64(), wild_f64(), wild_f64()),
    ]
    .prop_map(|(x, y, z)| Vec3 { x, y, z });
    prop_oneof![
        1 => Just(None),
        8 => (prop::option::weighted(0.95, translation), quaternion())
            .prop_map(|(translation, rotation)| Some(Pose { translation, rotation })),
    ]
}

fn points(max: usize) -> impl Strategy<Value = Vec<Point2>> {
    prop_oneof![
        24 => prop::collection::vec((tame_f64(), tame_f64()), 2..=max),
        1 => prop::collection::vec((tame_f64(), tame_f64()), 0..=1),
        1 => prop::collection::vec((wild_f64(), wild_f64()), 0..=max),
        // global-frame sized coordinates (with a far-away ego translation)
        2 => prop::collection::vec((-5e5..5e5f64, -5e5..5e5f64), 2..=max),
    ]
    .prop_map(|v| v.into_iter().map(|(x, y)| Point2 { x, y }).collect())
}

fn map_elements() -> impl Strategy<Value = Vec<MapElement>> {
    let el = (good_enum(6), points(16), good_enum(2)).prop_map(|(map_class, points, frame)| {
        MapElement {
            map_class,
            points,
            frame,
        }
    });
    prop::collection::vec(el, 0..=6)
}

fn ego_status() -> impl Strategy<Value = Option<EgoStatus>> {
    let f = || prop_oneof![40 => -30.0..30.0f64, 1 => wild_f64()];
    prop::option::weighted(0.7, (f(), f(), f(), f(), f())).prop_map(|o| {
        o.map(|(vx, vy, ax, ay, yr)| EgoStatus {
            velocity_x: vx,
            velocity_y: vy,
            acceleration_x: ax,
            acceleration_y: ay,
            yaw_rate: yr,
        })
    })
}

fn request_id() -> impl Strategy<Value = String> {
    prop_oneof![
        12 => Just(String::new()),
        12 => "[ -~]{0,40}",
        1 => Just("x".repeat(256)),
        1 => Just("x".repeat(257)),
        1 => Just("é".repeat(129)), // 258 bytes in 129 chars
    ]
}

fn plan_request() -> impl Strategy<Value = PlanRequest> {
    (
        request_id(),
        bev(),
        map_elements(),
        pose(),
        ego_status(),
        prop_oneof![20 => 0..=3i32, 1 => wild_enum(3)],
        any::<u64>(),
        prop::bool::weighted(0.2),
        any::<i32>(),
    )
        .prop_map(
            |(request_id, bev, map_elements, ego_pose, ego_status, command, ts, rg, prio)| {
                PlanRequest {
                    request_id,
                    bev,
                    map_elements,
                    ego_pose,
                    ego_status,
                    command,
                    timestamp_us: ts,
                    return_global: rg,
                    priority: prio,
                }
            },
        )
}

/// A small valid request (4 x 5 x 3 HWC f32, two EGO and one GLOBAL element, a pose).
fn small_valid_request() -> PlanRequest {
    let shape = vec![4u32, 5, 3];
    let vals = fill(60, 7, 1.0);
    let line = |frame: i32, y: f64| MapElement {
        map_class: proto::MapClass::LaneDivider as i32,
        frame,
        points: (0..5)
            .map(|i| Point2 {
                x: -20.0 + 10.0 * i as f64,
                y,
            })
            .collect(),
    };
    PlanRequest {
        request_id: "fuzz-seed".into(),
        bev: Some(BevTensor {
            data: encode_values(&vals, 1).into(),
            shape,
            dtype: proto::DType::DtypeF32 as i32,
            layout: proto::Layout::Hwc as i32,
            extent: None,
            row_direction: proto::AxisDirection::Backward as i32,
            col_direction: proto::AxisDirection::Right as i32,
        }),
        map_elements: vec![
            line(proto::Frame::Ego as i32, 1.75),
            line(proto::Frame::Ego as i32, -1.75),
            line(proto::Frame::Global as i32, 100.0),
        ],
        ego_pose: Some(Pose {
            translation: Some(Vec3 {
                x: 10.0,
                y: 90.0,
                z: 0.0,
            }),
            rotation: Some(Quaternion {
                w: 1.0,
                ..Default::default()
            }),
        }),
        ego_status: Some(EgoStatus {
            velocity_x: 8.0,
            ..Default::default()
        }),
        command: proto::DrivingCommand::Straight as i32,
        timestamp_us: 1,
        return_global: true,
        priority: 0,
    }
}

#[derive(Debug, Clone)]
enum Mutation {
    Flip(usize, u8),
    Truncate(usize),
    Insert(usize, Vec<u8>),
    Duplicate(usize, usize),
}

fn apply(mut b: Vec<u8>, muts: &[Mutation]) -> Vec<u8> {
    for m in muts {
        let n = b.len().max(1);
        match m {
            Mutation::Flip(i, x) => {
                if !b.is_empty() {
                    b[i % n] ^= x | 1;
                }
            }
            Mutation::Truncate(i) => b.truncate(i % n),
            Mutation::Insert(i, bytes) => {
                let at = (i % n).min(b.len());
                b.splice(at..at, bytes.iter().copied());
            }
            Mutation::Duplicate(i, len) => {
                let at = (i % n).min(b.len());
                let end = (at + len % 64).min(b.len());
                let piece = b[at..end].to_vec();
                b.splice(at..at, piece);
            }
        }
    }
    b
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        4 => (any::<usize>(), any::<u8>()).prop_map(|(i, x)| Mutation::Flip(i, x)),
        1 => any::<usize>().prop_map(Mutation::Truncate),
        2 => (
            any::<usize>(),
            prop_oneof![
                prop::collection::vec(any::<u8>(), 1..=12),
                // a varint length / count claiming a huge field
                Just(vec![0x12, 0xff, 0xff, 0xff, 0xff, 0x0f]),
                Just(vec![0x0a, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01]),
                Just(vec![0x1a, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80]),
            ]
        )
            .prop_map(|(i, v)| Mutation::Insert(i, v)),
        1 => (any::<usize>(), any::<usize>()).prop_map(|(i, l)| Mutation::Duplicate(i, l)),
    ]
}

// ---- suites ----------------------------------------------------------------------------------

#[test]
fn structured_requests_never_panic_and_stay_bounded() {
    run_suite("structured", plan_request(), 1, |req, stats| {
        stats.decoded.fetch_add(1, Ordering::Relaxed);
        check_request(&req, stats)
    });
}

#[test]
fn huge_shapes_over_small_data_are_rejected_cheaply() {
    let strategy = (
        prop::collection::vec(
            prop_oneof![1..=u32::MAX, Just(u32::MAX), 1000..=70_000u32],
            3,
        ),
        1..=3i32,
        1..=2i32,
        prop::collection::vec(any::<u8>(), 0..=64),
    );
    run_suite(
        "huge-shapes",
        strategy,
        1,
        |(shape, dtype, layout, data), stats| {
            let mut req = small_valid_request();
            let bev = req.bev.as_mut().unwrap();
            bev.shape = shape;
            bev.dtype = dtype;
            bev.layout = layout;
            bev.data = data.into();
            check_request(&req, stats)
        },
    );
}

#[test]
fn huge_map_point_counts_within_one_message() {
    // Element counts and points per element around and far over the limits (2,000 elements,
    // 2,000 points per element, 200,000 points in all); the points are cheap copies.
    let strategy = (
        prop::sample::select(vec![1usize, 2, 50, 100, 101, 1999, 2000, 2001]),
        prop::sample::select(vec![0usize, 1, 2, 100, 1999, 2000, 2001, 20_000, 200_001]),
        good_enum(2),
        wild_f64(),
    );
    run_suite(
        "huge-maps",
        strategy,
        32,
        |(elements, per_element, frame, coord), stats| {
            // Bound one message to about 3.2 M points (~64 MB encoded).
            let per_element = per_element.min(3_200_000 / elements);
            let mut req = small_valid_request();
            let el = MapElement {
                map_class: proto::MapClass::LaneCenterline as i32,
                frame,
                points: (0..per_element)
                    .map(|i| Point2 {
                        x: coord + i as f64 * 0.01,
                        y: 0.5,
                    })
                    .collect(),
            };
            req.map_elements = vec![el; elements];
            let total = elements * per_element;
            let over = total > 200_000 || !(2..=2000).contains(&per_element) || elements > 2000;
            let accepted = stats.accepted.load(Ordering::Relaxed);
            check_request(&req, stats)?;
            if over {
                prop_assert_eq!(
                    stats.accepted.load(Ordering::Relaxed),
                    accepted,
                    "{} elements x {} points accepted",
                    elements,
                    per_element
                );
            }
            Ok(())
        },
    );
}

#[test]
fn arbitrary_bytes_decode_then_validate() {
    let seed = small_valid_request().encode_to_vec();
    let strategy = prop_oneof![
        1 => prop::collection::vec(any::<u8>(), 0..=1024),
        3 => prop::collection::vec(mutation(), 1..=6).prop_map(move |m| apply(seed.clone(), &m)),
    ];
    run_suite("bytes", strategy, 1, |bytes, stats| {
        let (decoded, extra) = peak_during(|| PlanRequest::decode(bytes.as_slice()));
        prop_assert!(
            extra <= FIXED_BUDGET + PER_INPUT_BYTE * bytes.len(),
            "prost decode of {} bytes peaked at {} bytes",
            bytes.len(),
            extra
        );
        match decoded {
            Ok(req) => {
                stats.decoded.fetch_add(1, Ordering::Relaxed);
                check_request(&req, stats)
            }
            Err(_) => Ok(()),
        }
    });
}

/// The generators reach the interesting outcomes (a fuzz run that rejects everything proves
/// little).
#[test]
fn the_seed_request_is_valid_and_renders() {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let stats = Stats::default();
    check_request(&small_valid_request(), &stats).unwrap();
    assert_eq!(stats.rendered.load(Ordering::Relaxed), 1);
}
