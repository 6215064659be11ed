//! Tests of the generator as a whole: determinism, kinematic plausibility, collision freedom,
//! tensor encoding in both layouts, map frames, and the dataset round trip.

use prost::Message;

use super::geom::OBox;
use super::*;
use crate::proto::{AgentKind, DrivingCommand, MapClass, SceneRecord};
use crate::scene::geometry::global_to_ego;

/// Same scene content as the default config, with a coarse grid so many scenes are cheap.
fn small() -> SynthConfig {
    SynthConfig {
        grid: 40,
        cell_m: 2.5,
        ..SynthConfig::default()
    }
}

const SEEDS: u64 = 40;

fn all_small() -> Vec<SceneRecord> {
    let cfg = small();
    let mut out = Vec::new();
    for kind in ScenarioKind::ALL {
        for seed in 0..SEEDS {
            out.push(generate(kind, seed * 7919 + 1, &cfg));
        }
    }
    out
}

fn pose_of(rec: &SceneRecord) -> Pose {
    let p = rec.request.as_ref().unwrap().ego_pose.unwrap();
    let (t, q) = (p.translation.unwrap(), p.rotation.unwrap());
    Pose {
        translation: [t.x, t.y, t.z],
        rotation: [q.w, q.x, q.y, q.z],
    }
}

fn gt_xy(rec: &SceneRecord) -> Vec<[f64; 2]> {
    rec.ground_truth.iter().map(|w| [w.x, w.y]).collect()
}

#[test]
fn same_seed_same_bytes_other_seed_other_scene() {
    let cfg = SynthConfig::default();
    for kind in [ScenarioKind::TurnLeft, ScenarioKind::StopPedestrian] {
        let a = generate(kind, 42, &cfg).encode_to_vec();
        let b = generate(kind, 42, &cfg).encode_to_vec();
        assert!(a == b, "{kind}: two runs differ");
        let c = generate(kind, 43, &cfg).encode_to_vec();
        assert!(a != c, "{kind}: seeds 42 and 43 give the same scene");
    }
}

#[test]
fn every_kind_generates_a_complete_record() {
    let cfg = small();
    for kind in ScenarioKind::ALL {
        for seed in 0..5 {
            let rec = generate(kind, seed, &cfg);
            assert_eq!(rec.scene_id, format!("synth-{}-{seed}", kind.as_str()));
            assert_eq!(rec.scenario, kind.as_str());
            assert_eq!(rec.seed, seed);
            assert!(rec.ground_truth_valid);
            assert_eq!(rec.ground_truth.len(), 6);
            for (k, w) in rec.ground_truth.iter().enumerate() {
                assert!((w.t - 0.5 * (k + 1) as f64).abs() < 1e-12);
                assert!(w.x.is_finite() && w.y.is_finite());
            }
            let req = rec.request.as_ref().unwrap();
            assert_eq!(req.request_id, rec.scene_id);
            assert!(req.timestamp_us > 1_500_000_000_000_000);
            assert!(req.bev.is_some() && req.ego_status.is_some());
            assert_ne!(req.command, DrivingCommand::Unspecified as i32);
            let q = req.ego_pose.unwrap().rotation.unwrap();
            let norm = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
            assert!((norm - 1.0).abs() < 1e-9);
            assert!(!req.map_elements.is_empty());
            for (i, e) in req.map_elements.iter().enumerate() {
                assert_eq!(e.frame, proto::Frame::Global as i32, "{kind} element {i}");
                assert!(e.points.len() >= 2, "{kind} element {i}");
                for w in e.points.windows(2) {
                    let d = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
                    assert!(
                        d <= MAP_SPACING_M * 1.3 + 1e-9,
                        "{kind} element {i}: gap {d}"
                    );
                }
            }
            let classes: Vec<i32> = req.map_elements.iter().map(|e| e.map_class).collect();
            for c in [
                MapClass::LaneCenterline,
                MapClass::RoadBoundary,
                MapClass::RoadDivider,
            ] {
                assert!(
                    classes.contains(&(c as i32)),
                    "{kind} seed {seed}: no {c:?}"
                );
            }
            for a in &rec.agents {
                assert_eq!(a.boxes.len(), 6);
                assert_ne!(a.kind, AgentKind::Unspecified as i32);
            }
            if kind == ScenarioKind::StopPedestrian {
                assert!(classes.contains(&(MapClass::PedCrossing as i32)));
                assert!(
                    rec.agents
                        .iter()
                        .any(|a| a.kind == AgentKind::Pedestrian as i32)
                );
            }
            if matches!(kind, ScenarioKind::TurnLeft | ScenarioKind::TurnRight) {
                assert!(classes.contains(&(MapClass::StopLine as i32)));
            }
        }
    }
}

/// Speed and acceleration bounds from the six points (and from the current status).
#[test]
fn ground_truth_is_kinematically_consistent() {
    for rec in all_small() {
        let st = rec.request.as_ref().unwrap().ego_status.unwrap();
        let stop = rec.scenario.starts_with("stop_") || rec.scenario == "follow";
        let brake = if stop { -6.0 } else { -4.0 };
        let tol = 0.3;
        let id = &rec.scene_id;
        assert!((0.0..=25.0 + 1e-9).contains(&st.velocity_x), "{id}: v0");
        assert_eq!(st.velocity_y, 0.0);
        // v2: the status is the cruise state (free-road term, >= -3 m/s^2), yaw rate ~0.
        assert!(
            (-3.0 - 1e-9..=4.0 + 1e-9).contains(&st.acceleration_x),
            "{id}: a0 {}",
            st.acceleration_x
        );
        assert!(st.yaw_rate.abs() < 0.01, "{id}: yaw rate {}", st.yaw_rate);
        assert!(st.acceleration_y.abs() <= 4.0, "{id}: lateral a0");
        if st.velocity_x > 0.1 {
            assert!((st.acceleration_y - st.yaw_rate * st.velocity_x).abs() < 1e-9);
        }

        let mut pts = vec![[0.0, 0.0]];
        pts.extend(gt_xy(&rec));
        let v: Vec<f64> = pts
            .windows(2)
            .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) / 0.5)
            .collect();
        // Average speed over [0, 0.5] is v0 + (weighted mean acceleration) * 0.25.
        let a_first = (v[0] - st.velocity_x) / 0.25;
        assert!(
            (brake - tol..=4.0 + tol).contains(&a_first),
            "{id}: a from status {a_first}, v {v:?}"
        );
        for k in 0..5 {
            assert!(v[k] <= 26.0, "{id}: speed {v:?}");
            let a = (v[k + 1] - v[k]) / 0.5;
            assert!(
                (brake - tol..=4.0 + tol).contains(&a),
                "{id}: a {a} v {v:?}"
            );
        }
        // Lateral acceleration from the heading change of consecutive chords.
        let head: Vec<f64> = pts
            .windows(2)
            .map(|w| (w[1][1] - w[0][1]).atan2(w[1][0] - w[0][0]))
            .collect();
        for k in 0..5 {
            if v[k] * 0.5 < 0.5 || v[k + 1] * 0.5 < 0.5 {
                continue; // heading of a tiny step is meaningless
            }
            let dh = geom::wrap_angle(head[k + 1] - head[k]);
            let a_lat = 0.5 * (v[k] + v[k + 1]) * dh.abs() / 0.5;
            assert!(
                a_lat <= 4.0 + tol,
                "{id}: lateral {a_lat} at {k}, pts {pts:?}"
            );
        }
        // The first chord leaves along the current heading (half the first step's turn).
        if v[0] * 0.5 > 0.5 {
            let a_lat0 = v[0] * head[0].abs() / 0.25;
            assert!(a_lat0 <= 4.0 + tol, "{id}: initial heading {}", head[0]);
        }
    }
}

/// The GT's footprint never overlaps an agent box: both the metric's axis-aligned box and a
/// box rotated with the GT heading, 4.084 x 1.85 m centred 0.5 m ahead of each waypoint.
#[test]
fn ground_truth_never_collides() {
    for rec in all_small() {
        let gt = gt_xy(&rec);
        let mut prev = [0.0, 0.0];
        for (k, p) in gt.iter().enumerate() {
            let heading = if (p[0] - prev[0]).hypot(p[1] - prev[1]) > 0.2 {
                (p[1] - prev[1]).atan2(p[0] - prev[0])
            } else {
                0.0
            };
            prev = *p;
            let boxes = [
                OBox {
                    c: [p[0] + 0.5, p[1]],
                    yaw: 0.0,
                    length: 4.084,
                    width: 1.85,
                },
                OBox {
                    c: [p[0] + 0.5 * heading.cos(), p[1] + 0.5 * heading.sin()],
                    yaw: heading,
                    length: 4.084,
                    width: 1.85,
                },
            ];
            for (i, a) in rec.agents.iter().enumerate() {
                let b = &a.boxes[k];
                let ob = OBox {
                    c: [b.x, b.y],
                    yaw: b.yaw,
                    length: b.length,
                    width: b.width,
                };
                for e in &boxes {
                    assert!(
                        !e.overlaps(&ob),
                        "{}: step {k} hits agent {i} {b:?}",
                        rec.scene_id
                    );
                }
            }
        }
    }
}

/// The evaluation's occupancy-grid variant (planning.md): agent boxes rasterised on a 200 x 200,
/// 0.5 m grid over [-50, 50) m, the axis-aligned ego footprint's cells shifted to each waypoint.
/// The GT must not hit an occupied cell, or the metric would silently skip that step.
#[test]
fn ground_truth_is_clear_on_the_metric_grid() {
    let cell = 0.5;
    let idx = |v: f64| ((v + 50.0) / cell).floor() as i64;
    let centre = |i: i64| -50.0 + (i as f64 + 0.5) * cell;
    // Footprint cells relative to the cell of the waypoint, computed once at the origin.
    let mut foot = Vec::new();
    for i in idx(-3.0)..=idx(3.0) {
        for j in idx(-1.5)..=idx(1.5) {
            let (x, y) = (centre(i), centre(j));
            if (x - 0.5).abs() <= 4.084 / 2.0 && y.abs() <= 1.85 / 2.0 {
                foot.push((i - idx(0.0), j - idx(0.0)));
            }
        }
    }
    for rec in all_small() {
        for (k, w) in rec.ground_truth.iter().enumerate() {
            let (wi, wj) = (idx(w.x), idx(w.y));
            for a in &rec.agents {
                let b = &a.boxes[k];
                let (s, c) = b.yaw.sin_cos();
                for &(di, dj) in &foot {
                    let (x, y) = (centre(wi + di), centre(wj + dj));
                    let (dx, dy) = (x - b.x, y - b.y);
                    let along = dx * c + dy * s;
                    let across = -dx * s + dy * c;
                    assert!(
                        along.abs() > b.length / 2.0 || across.abs() > b.width / 2.0,
                        "{}: step {k} hits {b:?} on the grid",
                        rec.scene_id
                    );
                }
            }
        }
    }
}

/// v2: the command is the route's (left / right only for junction turns, which really turn),
/// so it does not give away the lateral offset of curves and lane changes, which go both ways.
#[test]
fn command_is_the_route_not_the_final_offset() {
    let mut seen = std::collections::HashSet::new();
    let (mut left_straight, mut right_straight) = (0, 0);
    for rec in all_small() {
        let y = rec.ground_truth[5].y;
        let cmd = rec.request.as_ref().unwrap().command;
        seen.insert(cmd);
        match rec.scenario.as_str() {
            "turn_left" => {
                assert_eq!(cmd, DrivingCommand::Left as i32, "{}", rec.scene_id);
                assert!(y > 2.0, "{}: y {y}", rec.scene_id);
            }
            "turn_right" => {
                assert_eq!(cmd, DrivingCommand::Right as i32, "{}", rec.scene_id);
                assert!(y < -2.0, "{}: y {y}", rec.scene_id);
            }
            _ => {
                assert_eq!(cmd, DrivingCommand::Straight as i32, "{}", rec.scene_id);
                left_straight += (y > 2.0) as usize;
                right_straight += (y < -2.0) as usize;
            }
        }
    }
    assert_eq!(seen.len(), 3, "all three commands occur");
    // Both directions occur under the same command, in similar numbers.
    assert!(
        left_straight >= 10 && right_straight >= 10,
        "{left_straight} {right_straight}"
    );
    let ratio = left_straight as f64 / right_straight as f64;
    assert!(
        (0.5..2.0).contains(&ratio),
        "{left_straight} {right_straight}"
    );
}

/// v2: the ego status at t = 0 carries no future: in the stop scenarios the ego is not yet
/// braking (its desired speed is at least its speed), yet most GTs slow down a lot.
#[test]
fn stops_start_after_t0() {
    let (mut n, mut slowed) = (0, 0);
    for rec in all_small() {
        if !rec.scenario.starts_with("stop_") {
            continue;
        }
        let st = rec.request.as_ref().unwrap().ego_status.unwrap();
        assert!(
            st.acceleration_x >= -1e-9,
            "{}: a0 {}",
            rec.scene_id,
            st.acceleration_x
        );
        let g = &rec.ground_truth;
        let v_end = (g[5].x - g[4].x).hypot(g[5].y - g[4].y) / 0.5;
        n += 1;
        if st.velocity_x > 3.0 && v_end < 0.6 * st.velocity_x {
            slowed += 1;
        }
    }
    assert!(slowed * 2 > n, "{slowed} of {n} stop scenes slow down");
}

#[test]
fn scenes_rarely_need_retries_and_never_the_lenient_fallback() {
    let mut hist = std::collections::BTreeMap::new();
    for kind in ScenarioKind::ALL {
        let mut worst = 0;
        for seed in 0..SEEDS {
            let base = derive(seed, kind.tag());
            let b = scenario::build(kind, |a| {
                Rng::new(derive(derive(base, TAG_GEOMETRY), a as u64))
            });
            worst = worst.max(b.attempts);
            assert!(
                b.attempts < 64,
                "{kind} seed {seed} fell back to lenient mode"
            );
            // The ego stands on the drivable area and so do all its waypoints.
            // +-100 m: at 25 m/s the 3 s GT reaches 75 m ahead.
            let pl = raster::rasterize(&b, 400, 0.5);
            for p in std::iter::once([0.0, 0.0]).chain(b.gt) {
                let v = pl.at(p).unwrap()[raster::DRIVABLE];
                assert_eq!(v, 1.0, "{kind} seed {seed}: {p:?} off the road");
            }
            // Current agent boxes show up in their plane.
            for a in &b.agents {
                let plane = if a.kind == AgentKind::Vehicle {
                    raster::VEHICLE
                } else {
                    raster::PEDESTRIAN
                };
                assert!(pl.at(a.boxes[0].c).is_none_or(|v| v[plane] == 1.0));
            }
        }
        hist.insert(kind.as_str(), worst);
    }
    eprintln!("worst attempts per kind: {hist:?}");
}

#[test]
fn tensor_length_is_shape_times_dtype() {
    for (layout, dtype) in [
        (SynthLayout::Bevfusion, DType::F16),
        (SynthLayout::ForwardUp, DType::F32),
        (SynthLayout::Bevfusion, DType::BF16),
    ] {
        let cfg = SynthConfig {
            layout,
            dtype,
            channels: 96,
            ..small()
        };
        let rec = generate(ScenarioKind::Follow, 3, &cfg);
        let bev = rec.request.unwrap().bev.unwrap();
        let n: usize = bev.shape.iter().map(|&d| d as usize).product();
        assert_eq!(bev.data.len(), n * dtype.size());
        let want = match layout {
            SynthLayout::Bevfusion => vec![96, 40, 40],
            SynthLayout::ForwardUp => vec![40, 40, 96],
        };
        assert_eq!(bev.shape, want);
        let e = bev.extent.unwrap();
        assert_eq!(
            (e.x_min, e.x_max, e.y_min, e.y_max),
            (-50.0, 50.0, -50.0, 50.0)
        );
    }
}

/// Reads all channels of the cell containing ego point `p`, decoding the tensor by hand from
/// its own metadata (no crate decoder involved).
fn channels_at(bev: &proto::BevTensor, p: [f64; 2]) -> Vec<f32> {
    use proto::{AxisDirection as A, Layout as L};
    let e = bev.extent.unwrap();
    let hwc = bev.layout == L::Hwc as i32;
    let (rows, cols, c_n) = if hwc {
        (bev.shape[0], bev.shape[1], bev.shape[2])
    } else {
        (bev.shape[1], bev.shape[2], bev.shape[0])
    };
    let index = |dir: i32, n: u32| -> usize {
        let (lo, hi, v) = match dir {
            d if d == A::Forward as i32 || d == A::Backward as i32 => (e.x_min, e.x_max, p[0]),
            _ => (e.y_min, e.y_max, p[1]),
        };
        let cell = (hi - lo) / n as f64;
        let f = if dir == A::Forward as i32 || dir == A::Left as i32 {
            (v - lo) / cell
        } else {
            (hi - v) / cell
        };
        f.floor() as usize
    };
    let r = index(bev.row_direction, rows);
    let c = index(bev.col_direction, cols);
    let (rows, cols, c_n) = (rows as usize, cols as usize, c_n as usize);
    let f16 = bev.dtype == proto::DType::DtypeF16 as i32;
    let size = if f16 { 2 } else { 4 };
    (0..c_n)
        .map(|ch| {
            let i = if hwc {
                (r * cols + c) * c_n + ch
            } else {
                ch * rows * cols + r * cols + c
            };
            let b = &bev.data[i * size..(i + 1) * size];
            if f16 {
                half::f16::from_le_bytes([b[0], b[1]]).to_f32()
            } else {
                f32::from_le_bytes([b[0], b[1], b[2], b[3]])
            }
        })
        .collect()
}

#[test]
fn both_layouts_describe_the_same_scene() {
    for dtype in [DType::F32, DType::F16] {
        let a = SynthConfig {
            dtype,
            ..SynthConfig::default()
        };
        let b = SynthConfig {
            layout: SynthLayout::ForwardUp,
            ..a.clone()
        };
        let ra = generate(ScenarioKind::TurnRight, 11, &a);
        let rb = generate(ScenarioKind::TurnRight, 11, &b);
        // Everything but the tensor is identical.
        assert_eq!(ra.ground_truth, rb.ground_truth);
        assert_eq!(ra.agents, rb.agents);
        let (qa, qb) = (ra.request.unwrap(), rb.request.unwrap());
        assert_eq!(qa.map_elements, qb.map_elements);
        let (ba, bb) = (qa.bev.unwrap(), qb.bev.unwrap());
        assert_eq!(ba.row_direction, proto::AxisDirection::Right as i32);
        assert_eq!(bb.row_direction, proto::AxisDirection::Backward as i32);
        let probes = [
            [0.1, 0.1],
            [12.3, -4.4],
            [-30.2, 25.1],
            [49.9, 49.9],
            [-49.9, -49.9],
            [3.3, -17.8],
        ];
        for p in probes {
            let (va, vb) = (channels_at(&ba, p), channels_at(&bb, p));
            assert_eq!(va.len(), 64);
            assert_eq!(va, vb, "{dtype:?} at {p:?}");
        }
        // And the tensor is not constant: the ego's cell (road) differs from a far corner.
        assert_ne!(
            channels_at(&ba, [0.1, 0.1]),
            channels_at(&ba, [-49.9, -49.9])
        );
    }
}

/// Map points go back to plausible EGO positions: all within the clip window, and in straight
/// scenes a lane centerline runs through the ego along +x.
#[test]
fn map_points_return_to_the_ego_frame() {
    let cfg = small();
    for seed in 0..20 {
        let rec = generate(ScenarioKind::Straight, seed, &cfg);
        let pose = pose_of(&rec);
        let req = rec.request.as_ref().unwrap();
        let mut best = f64::INFINITY;
        for e in &req.map_elements {
            let pts: Vec<[f64; 2]> = e
                .points
                .iter()
                .map(|p| global_to_ego(&pose, [p.x, p.y]))
                .collect();
            for q in &pts {
                assert!(q[0].abs() <= MAP_HALF_M + 1e-6 && q[1].abs() <= MAP_HALF_M + 1e-6);
            }
            if e.map_class != MapClass::LaneCenterline as i32 {
                continue;
            }
            for w in pts.windows(2) {
                let (a, b) = (w[0], w[1]);
                // Segment passing x = 0 heading forward: its y there is the lateral offset.
                if a[0] <= 0.0 && b[0] > 0.0 {
                    let y = a[1] + (0.0 - a[0]) / (b[0] - a[0]) * (b[1] - a[1]);
                    best = best.min(y.abs());
                    let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
                    if y.abs() < 0.05 {
                        assert!(heading.abs() < 1e-6, "seed {seed}: heading {heading}");
                    }
                }
            }
        }
        assert!(
            best < 1e-6,
            "seed {seed}: nearest centerline {best} m from the ego"
        );
    }
}

/// The service's own request validation and tensor decoder accept every generated request, and
/// the decoded grids of both layouts agree cell for cell.
#[test]
fn records_pass_the_service_validation() {
    use crate::scene::geometry::ego_to_grid;
    let limits = crate::api::Limits::default();
    let a = SynthConfig::default();
    let b = SynthConfig {
        layout: SynthLayout::ForwardUp,
        ..a.clone()
    };
    for kind in ScenarioKind::ALL {
        let sa = crate::api::scene_from_request(
            generate(kind, 5, &a).request.as_ref().unwrap(),
            &limits,
        )
        .unwrap_or_else(|e| panic!("{kind}: {e}"));
        let sb = crate::api::scene_from_request(
            generate(kind, 5, &b).request.as_ref().unwrap(),
            &limits,
        )
        .unwrap_or_else(|e| panic!("{kind}: {e}"));
        assert_eq!(
            (sa.bev.rows(), sa.bev.cols(), sa.bev.channels()),
            (200, 200, 64)
        );
        for p in [[0.2, 0.3], [20.1, -7.7], [-44.4, 31.3]] {
            let cell = |g: &crate::scene::BevGrid| {
                let rc = ego_to_grid(&g.frame, g.rows, g.cols, p);
                let (r, c) = (rc[0].round() as usize, rc[1].round() as usize);
                let i = (r * g.cols + c) * g.channels;
                g.data[i..i + g.channels].to_vec()
            };
            assert_eq!(
                cell(&sa.bev.grid()),
                cell(&sb.bev.grid()),
                "{kind} at {p:?}"
            );
        }
        // Map elements arrive in the EGO frame inside the clip window.
        assert!(
            sa.map
                .iter()
                .flat_map(|e| &e.points)
                .all(|q| q[0].abs() <= MAP_HALF_M + 1e-6 && q[1].abs() <= MAP_HALF_M + 1e-6)
        );
    }
}

#[test]
fn dataset_round_trip() {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    let dir =
        std::env::temp_dir().join(format!("bevvlm-synth-test-{}-{nanos}", std::process::id()));
    let cfg = small();
    let recs: Vec<SceneRecord> = generate_split(9, 5, &cfg).collect();
    write_dataset(&dir, &recs, &cfg).unwrap();

    let m = read_manifest(&dir).unwrap();
    assert_eq!(m.format, FORMAT);
    assert_eq!(m.count, 9);
    assert_eq!(m.config, cfg);
    let kinds: std::collections::HashSet<_> = m.scenes.iter().map(|s| &s.scenario).collect();
    assert_eq!(kinds.len(), 8);
    assert_eq!(m.scenes[8].scenario, "straight");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(json["format"], "bevvlm-scenes/v2");
    assert_eq!(json["generator"]["version"], GENERATOR_VERSION);
    assert!(m.generator.is_some());
    assert_eq!(json["config"]["layout"], "bevfusion");
    assert_eq!(json["config"]["dtype"], "f16");
    assert_eq!(
        json["scenes"][0]["file"],
        format!("{}.pb", recs[0].scene_id)
    );

    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.len(), 9);
    for (i, r) in ds.iter().enumerate() {
        let r = r.unwrap();
        assert_eq!(r, recs[i]);
        // The stored seed regenerates the record.
        let kind: ScenarioKind = r.scenario.parse().unwrap();
        assert_eq!(generate(kind, r.seed, &cfg), r);
    }
    assert!(ds.load(9).is_err());

    // Errors name the file.
    let missing = dir.join("nope.pb");
    let err = read_record(&missing).unwrap_err().to_string();
    assert!(err.contains("nope.pb"), "{err}");
    std::fs::write(dir.join("manifest.json"), br#"{"format": "other"}"#).unwrap();
    let err = read_manifest(&dir).unwrap_err().to_string();
    assert!(err.contains("manifest.json"), "{err}");
    // Unsafe ids are refused.
    let mut bad = recs[0].clone();
    bad.scene_id = "../escape".into();
    assert!(write_dataset(&dir, [bad], &cfg).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn split_cycles_kinds_with_unique_ids() {
    let recs: Vec<_> = generate_split(16, 77, &small()).collect();
    let ids: std::collections::HashSet<_> = recs.iter().map(|r| r.scene_id.clone()).collect();
    assert_eq!(ids.len(), 16);
    for (i, r) in recs.iter().enumerate() {
        assert_eq!(r.scenario, ScenarioKind::ALL[i % 8].as_str());
    }
    assert_eq!(generate_split(3, 1, &small()).len(), 3);
}

#[test]
fn names_and_config_validation() {
    for k in ScenarioKind::ALL {
        assert_eq!(k.as_str().parse::<ScenarioKind>().unwrap(), k);
        assert_eq!(k.to_string(), k.as_str());
    }
    let err = "u_turn".parse::<ScenarioKind>().unwrap_err().to_string();
    assert!(err.contains("turn_left"), "{err}");
    assert!(SynthConfig::default().validate().is_ok());
    for bad in [
        SynthConfig {
            channels: 32,
            ..SynthConfig::default()
        },
        SynthConfig {
            cell_m: 0.0,
            ..SynthConfig::default()
        },
        SynthConfig {
            noise_std: f32::NAN,
            ..SynthConfig::default()
        },
    ] {
        assert!(bad.validate().is_err());
    }
    let (m64, _) = raster::mixing(64);
    assert_eq!(m64, raster::mixing(64).0, "mixing matrix is fixed");
}

/// Timing of a default-size scene (run with `--release -- --ignored`).
#[test]
#[ignore]
fn timing_default_scene() {
    let big = SynthConfig {
        channels: 512,
        dtype: DType::F32,
        layout: SynthLayout::ForwardUp,
        ..SynthConfig::default()
    };
    for cfg in [SynthConfig::default(), big] {
        for kind in ScenarioKind::ALL {
            let t = std::time::Instant::now();
            let rec = generate(kind, 1, &cfg);
            eprintln!(
                "{} ch {:?} {kind}: {:.1} ms, {} bytes",
                cfg.channels,
                cfg.dtype,
                t.elapsed().as_secs_f64() * 1e3,
                rec.encoded_len()
            );
        }
    }
}

/// What the model sees of an agent's motion: a standing car, one at +10 m/s and one oncoming at
/// 10 m/s, on the road, projected to RGB by the shipped model's frozen PCA basis (noise left
/// out), must differ by at least 30 of 255 in some channel, pairwise. The v2 motion plane
/// failed this: standing (120, 0, 0) against (128, 0, 0) at +10 m/s, so the picture could not
/// tell a stopped obstacle from a moving lead (see `raster::MOTION`).
#[test]
fn agent_motion_is_visible_through_the_shipped_pca_basis() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/models/default/pca_basis.safetensors"
    );
    let b = crate::scene::pca::PcaBasis::load(path).unwrap();
    let c = b.channels();
    let (m, bias) = raster::mixing(c);
    let rgb = |p: [f32; raster::K]| -> [f32; 3] {
        let x: Vec<f32> = (0..c)
            .map(|ch| {
                bias[ch]
                    + (0..raster::K)
                        .map(|k| m[ch * raster::K + k] * p[k])
                        .sum::<f32>()
            })
            .collect();
        std::array::from_fn(|k| {
            let v: f32 = (0..c)
                .map(|ch| b.components[k][ch] * (x[ch] - b.mean[ch]))
                .sum();
            (255.0 * (v - b.lo[k]) / (b.hi[k] - b.lo[k])).clamp(0.0, 255.0)
        })
    };
    let car = |vx: f64| {
        let mut p = [0f32; raster::K];
        p[raster::DRIVABLE] = 1.0;
        p[raster::VEHICLE] = 1.0;
        p[raster::MOTION] = raster::motion_value(vx);
        rgb(p)
    };
    let cars = [
        ("standing", car(0.0)),
        ("+10 m/s", car(10.0)),
        ("oncoming", car(-10.0)),
    ];
    for (i, (na, a)) in cars.iter().enumerate() {
        for (nb, bb) in &cars[i + 1..] {
            let d = (0..3).map(|k| (a[k] - bb[k]).abs()).fold(0f32, f32::max);
            assert!(d >= 30.0, "{na} {a:?} vs {nb} {bb:?}: {d}");
        }
    }
}

/// The motion plane shows an agent's velocity at t = 0, not its mean over the next 0.5 s (v3
/// took `(boxes[1] - boxes[0]) / 0.5`, which carried up to 0.5 s of the agent's own future
/// acceleration into the picture), and an oncoming agent keeps its negative value (v3 drew it
/// as standing). Follow scenes have leads braking at up to 1 m/s^2: their t = 0 speed must be
/// above the forward difference, and every agent's within 0.25 |a|.
#[test]
fn agent_velocity_is_the_one_at_t0() {
    let (mut braking, mut oncoming) = (0, 0);
    for seed in 0..SEEDS {
        let kind = ScenarioKind::Follow;
        let base = derive(seed, kind.tag());
        let b = scenario::build(kind, |a| {
            Rng::new(derive(derive(base, TAG_GEOMETRY), a as u64))
        });
        for a in &b.agents {
            let fwd = [0, 1].map(|k| (a.boxes[1].c[k] - a.boxes[0].c[k]) / 0.5);
            let d = (a.velocity[0] - fwd[0]).hypot(a.velocity[1] - fwd[1]);
            // |a| <= 1 m/s^2 for leads, 0 for the others; on a curved path the chord over 0.5 s
            // also turns away from the tangent at t = 0 (about 3 % of the speed on these roads).
            let speed = a.velocity[0].hypot(a.velocity[1]);
            assert!(
                d <= 0.3 + 0.05 * speed,
                "seed {seed}: {:?} vs {fwd:?}",
                a.velocity
            );
            braking += usize::from(a.velocity[0] > fwd[0] + 0.02);
        }
        let pl = raster::rasterize(&b, 400, 0.5);
        for (i, a) in b.agents.iter().enumerate() {
            let alone = b
                .agents
                .iter()
                .enumerate()
                .all(|(j, o)| j == i || !o.boxes[0].inflate(1.0).overlaps(&a.boxes[0]));
            if let Some(v) = pl.at(a.boxes[0].c).filter(|_| alone) {
                let want = raster::motion_value(a.velocity[0]);
                assert_eq!(v[raster::MOTION], want, "seed {seed}: {:?}", a.velocity);
                oncoming += usize::from(a.velocity[0] < -1.0);
            }
        }
    }
    // v3 drew these as standing (0): the plane was max-combined over its 0 background.
    assert!(
        oncoming > 0,
        "no oncoming agent among {SEEDS} follow scenes"
    );
    assert!(braking > 0, "no braking lead among {SEEDS} follow scenes");
}

#[test]
fn path_velocity_stops_with_the_agent() {
    let path = std::rc::Rc::new(super::geom::Path::line([0.0, 0.0], [200.0, 0.0]));
    let a = scenario::Agent {
        kind: AgentKind::Vehicle,
        length: 4.5,
        width: 1.9,
        motion: scenario::Motion::Path {
            path,
            s0: 20.0,
            dir: 1.0,
            v: 10.0,
            a: -2.0,
            lat: 0.0,
        },
        critical: false,
    };
    let v0 = a.velocity_at(0.0);
    assert!((v0[0] - 10.0).abs() < 1e-12 && v0[1].abs() < 1e-12);
    assert!((a.velocity_at(1.0)[0] - 8.0).abs() < 1e-12);
    assert_eq!(a.velocity_at(6.0), [0.0, 0.0]);
    // The forward difference v3 used: 9.5 m/s.
    let fwd = (a.box_at(0.5).c[0] - a.box_at(0.0).c[0]) / 0.5;
    assert!((fwd - 9.5).abs() < 1e-9);
}
