//! Scenario worlds and the ego's kinematic ground truth.
//!
//! Each scenario is first built in its own *scenario frame* (roads along axes, the ego's original
//! lane on `y = 0`), because that is where road geometry is easy to write down. The ego follows a
//! dense arc-length [`Path`]; "now" is the arc length `s_now` on it. Everything is then moved into
//! the EGO frame by the rigid transform that puts the ego's pose at `s_now` on the origin heading
//! +x, so an ego that is already half-way through a curve, a turn or a lane change simply sees the
//! road rotated and shifted, as it would in a real log.
//!
//! Ground truth comes from a longitudinal Intelligent Driver Model (IDM, Treiber et al. 2000) run
//! along the path at 20 Hz with
//! - a free-road term toward a target speed that is capped by a lateral-acceleration limit on the
//!   path's curvature (looked ahead with a braking-distance envelope), so curves and turns are
//!   entered slowly enough;
//! - the IDM interaction term for a moving lead vehicle (follow);
//! - for stopping targets (a stopped obstacle, a crossing's stop point) the kinematic braking
//!   law `a = -v^2 / (2 d)` once that deceleration exceeds a per-scene trigger (1-2.5 m/s^2):
//!   it stops exactly at the target with a constant, readable deceleration, where the IDM would
//!   brake hard first and then creep (its `v T` term makes it over-cautious near stopped cars);
//! - acceleration clipped to [-4, 4] m/s^2 ([-6, 4] in the stop scenarios) and jerk-limited.
//!
//! Lateral motion is exact path following (no slip), so the ego's heading is the path heading and
//! its yaw rate is `v * kappa`.

use std::f64::consts::{FRAC_PI_2, PI};
use std::rc::Rc;

use super::ScenarioKind;
use super::geom::{OBox, P2, Path, Rigid, dist, wrap_angle};
use super::rng::Rng;
use crate::proto::{AgentKind, DrivingCommand, MapClass};

/// The ego footprint of the collision metric (one definition, [`crate::scene`]); its centre
/// sits `EGO_BOX_AHEAD` ahead of the waypoint (nuScenes' rear-axle centre).
pub use crate::scene::{
    EGO_CENTRE_AHEAD_M as EGO_BOX_AHEAD, EGO_LENGTH_M as EGO_LENGTH, EGO_WIDTH_M as EGO_WIDTH,
};
/// Front bumper distance ahead of the ego reference point.
const EGO_FRONT: f64 = EGO_BOX_AHEAD + EGO_LENGTH / 2.0;

/// Number of future steps and their spacing (nuScenes keyframes at 2 Hz).
pub const STEPS: usize = 6;
pub const DT_WAYPOINT: f64 = 0.5;

/// Half-length of the roads drawn in the scenario frame: long enough that after the shift to
/// "now" they still cover the +-60 m map window.
const X: f64 = 140.0;
/// Lateral acceleration the speed planner designs for; the hard bound checked is 4 m/s^2.
const A_LAT_DESIGN: f64 = 3.0;
pub const A_LAT_MAX: f64 = 4.0;
pub const A_LON_MAX: f64 = 4.0;
/// Deceleration bound outside / inside the stop scenarios.
pub const A_BRAKE: f64 = -4.0;
pub const A_BRAKE_STOP: f64 = -6.0;
const JERK: f64 = 8.0;
/// Ego speed range of v2 scenes (m/s), and the cap in the stop scenarios (so the stopping
/// target stays inside the +-50 m picture).
pub const V_MAX: f64 = 25.0;
pub const V_MAX_STOP: f64 = 16.0;
const SIM_DT: f64 = 0.05;
/// Extra clearance in the GT-vs-agent check: a rotated ego box grown by this much, and an
/// axis-aligned ego box (what the occupancy-grid metric uses) grown by [`MARGIN_AXIS`], so that
/// the evaluation's 0.5 m rasterisation rarely, if ever, finds a GT collision (which it would
/// silently exclude from the collision rate).
const MARGIN_ROT: f64 = 0.3;
const MARGIN_AXIS: f64 = 0.5;

/// How an agent moves over the 3 s horizon.
#[derive(Debug, Clone)]
pub enum Motion {
    /// Along a lane path: travelled distance `v t + a t^2 / 2` (never reversing), in the path's
    /// direction (`dir = 1`) or against it (`dir = -1`), `lat` metres left of the path.
    Path {
        path: Rc<Path>,
        s0: f64,
        dir: f64,
        v: f64,
        a: f64,
        lat: f64,
    },
    /// Straight line at constant velocity (pedestrians crossing the road).
    Linear { p0: P2, vel: P2, yaw: f64 },
}

/// Travelled distance after `t` seconds from speed `v` under constant `a`, stopping at v = 0.
fn travelled(v: f64, a: f64, t: f64) -> f64 {
    if a < 0.0 {
        let t_stop = v / -a;
        let tt = t.min(t_stop);
        v * tt + 0.5 * a * tt * tt
    } else {
        v * t + 0.5 * a * t * t
    }
}

/// One road user.
#[derive(Debug, Clone)]
pub struct Agent {
    pub kind: AgentKind,
    pub length: f64,
    pub width: f64,
    pub motion: Motion,
    /// Scenario-defining (lead vehicle, stopped obstacle, crossing pedestrian): if the GT hits
    /// it the attempt is rejected instead of the agent being dropped.
    pub critical: bool,
}

impl Agent {
    /// The agent's box at `t` seconds, scenario frame.
    pub fn box_at(&self, t: f64) -> OBox {
        let (c, yaw) = match &self.motion {
            Motion::Path {
                path,
                s0,
                dir,
                v,
                a,
                lat,
            } => {
                let s = s0 + dir * travelled(*v, *a, t);
                let p = path.point_at(s);
                let h = path.heading_at(s);
                let c = [p[0] - lat * h.sin(), p[1] + lat * h.cos()];
                (c, if *dir < 0.0 { h + PI } else { h })
            }
            Motion::Linear { p0, vel, yaw } => ([p0[0] + vel[0] * t, p0[1] + vel[1] * t], *yaw),
        };
        OBox {
            c,
            yaw,
            length: self.length,
            width: self.width,
        }
    }

    /// The agent's velocity at `t` seconds, scenario frame: what a detection head estimates from
    /// the frames up to `t`, so the BEV's motion plane carries no later acceleration. The lateral
    /// offset's speed change on a curved path (`1 - lat * kappa`, under 1 % for lanes) is left out.
    pub fn velocity_at(&self, t: f64) -> P2 {
        match &self.motion {
            Motion::Path {
                path,
                s0,
                dir,
                v,
                a,
                ..
            } => {
                let speed = (v + a * t).max(0.0);
                let h = path.heading_at(s0 + dir * travelled(*v, *a, t));
                [dir * speed * h.cos(), dir * speed * h.sin()]
            }
            Motion::Linear { vel, .. } => *vel,
        }
    }
}

/// A lead obstacle on the ego path, for the IDM: its arc length and motion along the path.
#[derive(Debug, Clone, Copy)]
struct Lead {
    s0: f64,
    v: f64,
    a: f64,
    length: f64,
}

/// Longitudinal plan parameters (IDM).
#[derive(Debug, Clone, Copy)]
struct SpeedPlan {
    v0: f64,
    v_des: f64,
    /// IDM maximum acceleration and comfortable deceleration.
    a_idm: f64,
    b_idm: f64,
    time_gap: f64,
    jam_gap: f64,
    /// Hard lower clip on the acceleration.
    a_min: f64,
    /// Ego-path arc length the front bumper must stop before (e.g. a crossing's near edge).
    stop_at: Option<f64>,
    /// Deceleration at which the stop law takes over (m/s^2).
    stop_trigger: f64,
    lead: Option<Lead>,
}

impl SpeedPlan {
    fn cruise(v0: f64, v_des: f64, rng: &mut Rng) -> Self {
        SpeedPlan {
            v0,
            v_des,
            a_idm: rng.range(1.0, 2.0),
            b_idm: rng.range(1.5, 2.5),
            time_gap: rng.range(1.2, 1.8),
            jam_gap: rng.range(2.0, 3.0),
            a_min: A_BRAKE,
            stop_at: None,
            stop_trigger: 1.5,
            lead: None,
        }
    }
}

/// A scenario in its own frame, before simulation.
struct World {
    lines: Vec<(MapClass, Vec<P2>)>,
    crossings: Vec<Vec<P2>>,
    drivable: Vec<Vec<P2>>,
    agents: Vec<Agent>,
    ego: Rc<Path>,
    s_now: f64,
    plan: SpeedPlan,
    /// The lateral outcome the scenario is meant to show (turns): attempts whose GT does not end
    /// with this offset class ([`command_of`]) are re-drawn so that every `turn_left` turns.
    expect: Option<DrivingCommand>,
    /// The route command the record carries (v2): the route's choice at a junction (left /
    /// right / straight through), `Straight` ("follow the road") everywhere else, so that it
    /// never encodes a curve's or a lane change's lateral offset.
    command: DrivingCommand,
}

impl World {
    fn new(ego: Path, s_now: f64, plan: SpeedPlan) -> Self {
        World {
            lines: Vec::new(),
            crossings: Vec::new(),
            drivable: Vec::new(),
            agents: Vec::new(),
            ego: Rc::new(ego),
            s_now,
            plan,
            expect: None,
            command: DrivingCommand::Straight,
        }
    }

    fn line(&mut self, class: MapClass, pts: Vec<P2>) {
        if pts.len() >= 2 {
            self.lines.push((class, pts));
        }
    }
}

/// An agent's boxes at t = 0, 0.5, ..., 3.0 s and its velocity at t = 0, in the EGO frame.
#[derive(Debug, Clone)]
pub struct BuiltAgent {
    pub kind: AgentKind,
    pub boxes: [OBox; STEPS + 1],
    /// Velocity at t = 0 (m/s), the instantaneous one, not a difference over the future boxes.
    pub velocity: P2,
}

/// A finished scene in the EGO frame (map unclipped and not yet resampled).
#[derive(Debug, Clone)]
pub struct Built {
    pub lines: Vec<(MapClass, Vec<P2>)>,
    pub crossings: Vec<Vec<P2>>,
    pub drivable: Vec<Vec<P2>>,
    pub gt: [P2; STEPS],
    pub v0: f64,
    pub a0: f64,
    pub kappa0: f64,
    pub command: DrivingCommand,
    pub agents: Vec<BuiltAgent>,
    /// Number of retries the scene needed (diagnostics).
    pub attempts: u32,
}

impl Built {
    /// Mirrors the scene left-right (EGO y -> -y): the same scene in left-hand traffic.
    /// Polyline order (driving direction) is kept; headings and curvature change sign.
    pub fn mirror(&mut self) {
        let flip = |p: &mut P2| p[1] = -p[1];
        for (_, pts) in &mut self.lines {
            pts.iter_mut().for_each(flip);
        }
        for poly in self.crossings.iter_mut().chain(self.drivable.iter_mut()) {
            poly.iter_mut().for_each(flip);
        }
        self.gt.iter_mut().for_each(flip);
        for a in &mut self.agents {
            for b in &mut a.boxes {
                b.c[1] = -b.c[1];
                b.yaw = wrap_angle(-b.yaw);
            }
            a.velocity[1] = -a.velocity[1];
        }
        self.kappa0 = -self.kappa0;
        self.command = match self.command {
            DrivingCommand::Left => DrivingCommand::Right,
            DrivingCommand::Right => DrivingCommand::Left,
            c => c,
        };
    }
}

/// Command from the GT's final lateral offset (nuScenes codebases: > 2 m left, < -2 m right).
pub fn command_of(final_y: f64) -> DrivingCommand {
    if final_y > 2.0 {
        DrivingCommand::Left
    } else if final_y < -2.0 {
        DrivingCommand::Right
    } else {
        DrivingCommand::Straight
    }
}

/// The ego footprints checked against an agent at a waypoint: rotated with the GT heading, and
/// axis-aligned (the metric's variant), both centred `EGO_BOX_AHEAD` ahead of the point.
pub fn ego_boxes(p: P2, heading: f64) -> [OBox; 2] {
    let rot = OBox {
        c: [
            p[0] + EGO_BOX_AHEAD * heading.cos(),
            p[1] + EGO_BOX_AHEAD * heading.sin(),
        ],
        yaw: heading,
        length: EGO_LENGTH,
        width: EGO_WIDTH,
    };
    let axis = OBox {
        c: [p[0] + EGO_BOX_AHEAD, p[1]],
        yaw: 0.0,
        length: EGO_LENGTH,
        width: EGO_WIDTH,
    };
    [rot, axis]
}

/// Whether the ego at waypoint `p` (heading `h`) hits box `b`, with the safety margins.
fn ego_hits(p: P2, h: f64, b: &OBox) -> bool {
    let [rot, axis] = ego_boxes(p, h);
    rot.inflate(MARGIN_ROT).overlaps(b) || axis.inflate(MARGIN_AXIS).overlaps(b)
}

/// Builds one scene; retries with fresh draws until the kinematic bounds, the intended command
/// and the critical-agent clearance all hold. `rng_for(attempt)` gives each attempt its own
/// stream so a retry never depends on how far the previous one got.
pub fn build(kind: ScenarioKind, rng_for: impl Fn(u32) -> Rng) -> Built {
    const MAX_ATTEMPTS: u32 = 64;
    for attempt in 0..MAX_ATTEMPTS {
        let mut rng = rng_for(attempt);
        let world = build_world(kind, &mut rng);
        // The last attempt runs in lenient mode and always yields a scene (colliding critical
        // agents dropped, command not enforced); accelerations are clipped by construction.
        if let Some(mut b) = finish(world, attempt == MAX_ATTEMPTS - 1) {
            b.attempts = attempt + 1;
            return b;
        }
    }
    unreachable!("the lenient attempt always builds a scene")
}

fn build_world(kind: ScenarioKind, rng: &mut Rng) -> World {
    match kind {
        ScenarioKind::Straight => {
            if rng.chance(0.4) {
                junction(rng, Movement::Through)
            } else {
                single_road(rng, kind)
            }
        }
        ScenarioKind::TurnLeft => junction(rng, Movement::Left),
        ScenarioKind::TurnRight => junction(rng, Movement::Right),
        ScenarioKind::Curve
        | ScenarioKind::LaneChange
        | ScenarioKind::Follow
        | ScenarioKind::StopObstacle
        | ScenarioKind::StopPedestrian => single_road(rng, kind),
    }
}

/// Simulates the ego, moves everything into the EGO frame and filters agents. `None` asks for
/// a retry (never in lenient mode).
fn finish(w: World, lenient: bool) -> Option<Built> {
    let sim = simulate(&w.ego, w.s_now, &w.plan);
    if !lenient && !sim.ok {
        return None;
    }
    let p_now = w.ego.point_at(w.s_now);
    let h_now = w.ego.heading_at(w.s_now);
    let to_ego = Rigid::to_local(p_now, h_now);
    let gt: [P2; STEPS] = std::array::from_fn(|k| to_ego.apply(w.ego.point_at(sim.s[k + 1])));
    let gt_heading: [f64; STEPS] =
        std::array::from_fn(|k| wrap_angle(w.ego.heading_at(sim.s[k + 1]) - h_now));
    if !lenient && w.expect.is_some_and(|c| c != command_of(gt[STEPS - 1][1])) {
        return None;
    }
    let command = w.command;

    // Agents: critical ones first, so that ordinary traffic yields to them in the overlap pass.
    let mut order: Vec<usize> = (0..w.agents.len()).collect();
    order.sort_by_key(|&i| !w.agents[i].critical);
    let mut kept: Vec<BuiltAgent> = Vec::new();
    for i in order {
        let a = &w.agents[i];
        let boxes: [OBox; STEPS + 1] = std::array::from_fn(|k| {
            let b = a.box_at(k as f64 * DT_WAYPOINT);
            OBox {
                c: to_ego.apply(b.c),
                yaw: wrap_angle(b.yaw - h_now),
                ..b
            }
        });
        let hits_ego = (0..=STEPS).any(|k| {
            let (p, h) = if k == 0 {
                ([0.0, 0.0], 0.0)
            } else {
                (gt[k - 1], gt_heading[k - 1])
            };
            ego_hits(p, h, &boxes[k])
        });
        if hits_ego {
            if a.critical && !lenient {
                return None;
            }
            continue;
        }
        // Agents are independent kinematic tracks; drop one that would drive through another.
        let hits_other = kept
            .iter()
            .any(|o| (0..=STEPS).any(|k| o.boxes[k].inflate(0.2).overlaps(&boxes[k].inflate(0.2))));
        if hits_other {
            if a.critical && !lenient {
                return None;
            }
            continue;
        }
        kept.push(BuiltAgent {
            kind: a.kind,
            boxes,
            velocity: to_ego.rotate(a.velocity_at(0.0)),
        });
    }

    let tr = |pts: &Vec<P2>| to_ego.apply_all(pts);
    Some(Built {
        lines: w.lines.iter().map(|(c, p)| (*c, tr(p))).collect(),
        crossings: w.crossings.iter().map(tr).collect(),
        drivable: w.drivable.iter().map(tr).collect(),
        gt,
        v0: w.plan.v0,
        a0: sim.a0,
        kappa0: w.ego.curvature_at(w.s_now, 0.5),
        command,
        agents: kept,
        attempts: 0,
    })
}

/// Result of the longitudinal simulation.
struct Sim {
    /// Ego arc length at t = 0, 0.5, ..., 3.0 s.
    s: [f64; STEPS + 1],
    a0: f64,
    /// All bounds held (accelerations, lateral acceleration, no overlap with the lead).
    ok: bool,
}

fn simulate(path: &Path, s_now: f64, plan: &SpeedPlan) -> Sim {
    // Curvature-limited speed envelope, tabulated every 0.5 m ahead.
    const TAB_DS: f64 = 0.5;
    let n_tab = 200;
    let v_lat: Vec<f64> = (0..n_tab)
        .map(|i| {
            let k = path.curvature_at(s_now + i as f64 * TAB_DS, 0.75).abs();
            (A_LAT_DESIGN / k.max(1e-6)).sqrt()
        })
        .collect();
    let b_env = 2.0;
    let target = |s: f64| -> f64 {
        let i0 = (((s - s_now) / TAB_DS).floor().max(0.0) as usize).min(n_tab - 1);
        let mut vt = plan.v_des;
        for (j, &vl) in v_lat.iter().enumerate().skip(i0) {
            let d = (j as f64 * TAB_DS - (s - s_now)).max(0.0);
            vt = vt.min((vl * vl + 2.0 * b_env * d).sqrt());
        }
        vt
    };
    let idm_term = |v: f64, gap: f64, dv: f64| -> f64 {
        if gap <= 0.1 {
            return f64::NEG_INFINITY;
        }
        let s_star = plan.jam_gap
            + (v * plan.time_gap + v * dv / (2.0 * (plan.a_idm * plan.b_idm).sqrt())).max(0.0);
        plan.a_idm * (s_star / gap).powi(2)
    };
    // The free-road term toward the speed `vt`: IDM's approach below it, a bounded
    // deceleration above it.
    let free_road = |v: f64, vt: f64| -> f64 {
        if v <= vt {
            if vt < 1e-3 {
                0.0
            } else {
                plan.a_idm * (1.0 - (v / vt).powi(4))
            }
        } else {
            (-1.2 * (v - vt)).max(-3.0)
        }
    };
    let accel = |s: f64, v: f64, t: f64| -> f64 {
        let free = free_road(v, target(s));
        // Kinematic stop law toward a stopping target `d` metres ahead of the front bumper.
        let stop_law = |d: f64| -> f64 {
            let d = d - plan.jam_gap;
            if d <= 0.05 {
                return if v > 0.0 { plan.a_min } else { 0.0 };
            }
            let b = v * v / (2.0 * d);
            if b >= plan.stop_trigger {
                -b
            } else {
                f64::INFINITY
            }
        };
        let mut a = free;
        if let Some(stop) = plan.stop_at {
            a = a.min(stop_law(stop - s - EGO_FRONT));
        }
        if let Some(l) = plan.lead.filter(|l| l.v == 0.0 && l.a == 0.0) {
            a = a.min(stop_law(l.s0 - 0.5 * l.length - s - EGO_FRONT));
        }
        if let Some(l) = plan.lead.filter(|l| l.v > 0.0 || l.a != 0.0) {
            let s_l = l.s0 + travelled(l.v, l.a, t);
            let v_l = if l.a < 0.0 {
                (l.v + l.a * t).max(0.0)
            } else {
                l.v + l.a * t
            };
            a = a.min(free - idm_term(v, s_l - 0.5 * l.length - s - EGO_FRONT, v - v_l));
        }
        a.clamp(plan.a_min, A_LON_MAX)
    };

    // The ego status at t = 0 carries no future (v2): the ego is cruising, its acceleration
    // is the free-road term toward its own desired speed only. Leads, stopping targets and the
    // curvature envelope act from the first step on (jerk-limited), i.e. after t = 0.
    let cruise = |v: f64| -> f64 { free_road(v, plan.v_des).clamp(plan.a_min, A_LON_MAX) };
    let mut s = s_now;
    let mut v = plan.v0;
    let a0 = if v < 1e-6 {
        cruise(v).max(0.0)
    } else {
        cruise(v)
    };
    let mut a_prev = a0;
    let mut out = [s_now; STEPS + 1];
    let mut ok = true;
    let per_wp = (DT_WAYPOINT / SIM_DT).round() as usize;
    for step in 0..STEPS * per_wp {
        let t = step as f64 * SIM_DT;
        let a = if step == 0 {
            a0
        } else {
            accel(s, v, t).clamp(a_prev - JERK * SIM_DT, a_prev + JERK * SIM_DT)
        };
        let mut v_new = v + a * SIM_DT;
        let ds = if v_new < 0.0 {
            // Stops within the step: travel v^2 / (2 |a|).
            let d = v * v / (2.0 * -a);
            v_new = 0.0;
            d
        } else {
            0.5 * (v + v_new) * SIM_DT
        };
        if v > 1e-6 && !(plan.a_min - 1e-9..=A_LON_MAX + 1e-9).contains(&a) {
            ok = false;
        }
        s += ds;
        v = v_new;
        a_prev = if v <= 0.0 && a < 0.0 { 0.0 } else { a };
        if v * v * path.curvature_at(s, 0.75).abs() > A_LAT_MAX - 0.3 {
            ok = false;
        }
        if let Some(l) = plan.lead {
            let s_l = l.s0 + travelled(l.v, l.a, t + SIM_DT);
            if s_l - 0.5 * l.length - s - EGO_FRONT < 0.5 {
                ok = false;
            }
        }
        if let Some(stop) = plan.stop_at
            && s + EGO_FRONT > stop + 0.05
        {
            ok = false;
        }
        if (step + 1) % per_wp == 0 {
            out[(step + 1) / per_wp] = s;
        }
    }
    if s > path.s_max() - 5.0 {
        ok = false;
    }
    Sim { s: out, a0, ok }
}

// ---------------------------------------------------------------------------------------------
// Road geometry
// ---------------------------------------------------------------------------------------------

/// Lane arrangement of a two-way road, right-hand traffic. Forward lanes (the ego's direction)
/// lie right of the road divider, index 0 next to it; the ego drives in lane `i_e`.
#[derive(Debug, Clone, Copy)]
struct Lanes {
    w: f64,
    n_f: usize,
    n_b: usize,
    i_e: usize,
}

impl Lanes {
    fn draw(rng: &mut Rng, min_fwd: usize) -> Self {
        let n_f = rng.int(min_fwd.max(1), 3);
        Lanes {
            w: rng.range(3.0, 3.8),
            n_f,
            n_b: rng.int(1, 3),
            i_e: rng.int(0, n_f - 1),
        }
    }
    /// Offsets (left positive) from the ego lane's centre.
    fn divider(&self) -> f64 {
        (self.i_e as f64 + 0.5) * self.w
    }
    fn fwd(&self, i: usize) -> f64 {
        (self.i_e as f64 - i as f64) * self.w
    }
    fn back(&self, j: usize) -> f64 {
        self.divider() + (j as f64 + 0.5) * self.w
    }
    fn right_edge(&self) -> f64 {
        self.divider() - self.n_f as f64 * self.w
    }
    fn left_edge(&self) -> f64 {
        self.divider() + self.n_b as f64 * self.w
    }
}

fn vehicle_dims(rng: &mut Rng) -> (f64, f64) {
    if rng.chance(0.08) {
        (rng.range(7.0, 11.0), rng.range(2.3, 2.6)) // truck / bus
    } else {
        (
            rng.gauss(4.6, 0.3).clamp(3.8, 5.4),
            rng.gauss(1.9, 0.08).clamp(1.7, 2.1),
        )
    }
}

fn ped_dims(rng: &mut Rng) -> (f64, f64) {
    (
        rng.gauss(0.65, 0.08).clamp(0.45, 0.9),
        rng.gauss(0.65, 0.08).clamp(0.45, 0.9),
    )
}

fn vehicle_on(path: &Rc<Path>, s0: f64, dir: f64, v: f64, rng: &mut Rng) -> Agent {
    let (length, width) = vehicle_dims(rng);
    Agent {
        kind: AgentKind::Vehicle,
        length,
        width,
        motion: Motion::Path {
            path: path.clone(),
            s0,
            dir,
            v,
            a: 0.0,
            lat: rng.gauss(0.0, 0.15).clamp(-0.4, 0.4),
        },
        critical: false,
    }
}

/// A platoon of vehicles along `[s_lo, s_hi]` of a lane, all at speed `v` (so none catches up
/// with another), spaced by at least one car length plus 2.5 m.
fn platoon(
    agents: &mut Vec<Agent>,
    rng: &mut Rng,
    lane: &Rc<Path>,
    dir: f64,
    (s_lo, s_hi): (f64, f64),
    v: f64,
    density: f64,
) {
    let mut s = s_lo + rng.range(0.0, 12.0);
    while s < s_hi {
        if rng.chance(density) {
            let a = vehicle_on(lane, s, dir, v, rng);
            s += a.length + rng.range(2.5, 6.0) + v * rng.range(0.8, 2.0);
            agents.push(a);
        } else {
            s += rng.range(6.0, 18.0);
        }
    }
}

/// Stationary vehicles queued behind a stop position: `s_stop` is the stop line's arc length
/// on `lane`, `dir` the lane's driving direction along it.
fn queue(agents: &mut Vec<Agent>, rng: &mut Rng, lane: &Rc<Path>, dir: f64, s_stop: f64) {
    let n = rng.int(0, 3);
    let mut front = s_stop - dir * rng.range(0.5, 2.0);
    for _ in 0..n {
        let mut a = vehicle_on(lane, 0.0, dir, 0.0, rng);
        let centre = front - dir * 0.5 * a.length;
        if let Motion::Path { s0, .. } = &mut a.motion {
            *s0 = centre;
        }
        front = centre - dir * (0.5 * a.length + rng.range(1.5, 3.5));
        agents.push(a);
    }
}

/// Pedestrians walking along (or standing on) a sidewalk path.
fn sidewalk_peds(agents: &mut Vec<Agent>, rng: &mut Rng, walk: &Rc<Path>, range: (f64, f64)) {
    for _ in 0..rng.int(0, 2) {
        let (length, width) = ped_dims(rng);
        agents.push(Agent {
            kind: AgentKind::Pedestrian,
            length,
            width,
            motion: Motion::Path {
                path: walk.clone(),
                s0: rng.range(range.0, range.1),
                dir: rng.sign(),
                v: if rng.chance(0.25) {
                    0.0
                } else {
                    rng.range(0.6, 1.6)
                },
                a: 0.0,
                lat: rng.range(-0.6, 0.6),
            },
            critical: false,
        });
    }
}

fn rect(x0: f64, x1: f64, y0: f64, y1: f64) -> Vec<P2> {
    vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
}

/// Smooth 0 -> 1 step with zero first and second derivatives at both ends (quintic).
fn smootherstep(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * u * (u * (u * 6.0 - 15.0) + 10.0)
}

/// Curvature (1/m, left positive) of a curve that ramps in over `ramp`, holds `1/r` for `hold`
/// and ramps out, starting at arc length `start` (a clothoid-arc-clothoid road curve).
fn curve_kappa(s: f64, start: f64, ramp: f64, hold: f64, r: f64, sign: f64) -> f64 {
    let u = s - start;
    let k = if u <= 0.0 || u >= 2.0 * ramp + hold {
        0.0
    } else if u < ramp {
        u / ramp
    } else if u <= ramp + hold {
        1.0
    } else {
        (2.0 * ramp + hold - u) / ramp
    };
    sign * k / r
}

/// The single-road scenarios: straight, curve, lane change, follow, stop for an obstacle or a
/// pedestrian crossing.
fn single_road(rng: &mut Rng, kind: ScenarioKind) -> World {
    let mut lanes = Lanes::draw(
        rng,
        if kind == ScenarioKind::LaneChange {
            2
        } else {
            1
        },
    );
    // Lane changes (v2): left or right with equal probability, the ego in a lane that has a
    // neighbour on that side; the reason (a blocked lane) is placed below.
    let lc_left = kind == ScenarioKind::LaneChange && rng.chance(0.5);
    if kind == ScenarioKind::LaneChange {
        lanes.i_e = if lc_left {
            rng.int(1, lanes.n_f - 1)
        } else {
            rng.int(0, lanes.n_f - 2)
        };
    }
    let mut v0 = rng.range(0.0, V_MAX);

    // Reference path: the centre of the ego's (original) lane, scenario frame.
    let centre = match kind {
        ScenarioKind::Curve => {
            let r = rng.range(30.0, 300.0);
            let sign = rng.sign();
            let theta = rng.range(PI / 6.0, FRAC_PI_2);
            let ramp = rng.range(10.0, 30.0).min(0.4 * theta * r);
            let hold = theta * r - ramp;
            // v2: the ego is still on the straight approach (yaw rate 0 at t = 0); the curve
            // starts 2-30 m ahead, inside the picture.
            let start = rng.range(2.0, 30.0);
            v0 = rng.range(3.0, ((A_LAT_DESIGN * r).sqrt() + 1.0).min(V_MAX));
            Path::integrate(-X, X, 0.25, [-X, 0.0], 0.0, |s| {
                curve_kappa(s, start, ramp, hold, r, sign)
            })
        }
        ScenarioKind::Follow | ScenarioKind::StopObstacle if rng.chance(0.3) => {
            // Gentle curve, so these are not all on straight roads.
            let r = rng.range(120.0, 300.0);
            let sign = rng.sign();
            let start = rng.range(0.0, 30.0);
            Path::integrate(-X, X, 0.25, [-X, 0.0], 0.0, |s| {
                curve_kappa(s, start, 20.0, 60.0, r, sign)
            })
        }
        _ => Path::integrate(-X, X, 0.5, [-X, 0.0], 0.0, |_| 0.0),
    };
    let centre = Rc::new(centre);
    let v_des = if matches!(
        kind,
        ScenarioKind::StopObstacle | ScenarioKind::StopPedestrian
    ) {
        // The ego wants to keep going; only the target makes it stop.
        v0 = rng.range(0.0, V_MAX_STOP);
        (v0 + rng.range(0.0, 2.0)).clamp(2.0, V_MAX_STOP)
    } else {
        (v0 + rng.range(-2.0, 2.0)).clamp(2.0, V_MAX)
    };
    let mut plan = SpeedPlan::cruise(v0, v_des, rng);

    // Ego path and "now".
    // Lane change (v2): forced by a stopped vehicle in the ego lane whose rear is `lc_block`
    // metres ahead; the manoeuvre has not started at t = 0 and is 80 % across at the blocker.
    let mut lc_block = 0.0;
    let (ego, s_now) = if kind == ScenarioKind::LaneChange {
        v0 = rng.range(4.0, 15.0);
        plan.v0 = v0;
        plan.v_des = (v0 + rng.range(-1.0, 1.5)).clamp(4.0, 15.0);
        let sign = if lc_left { 1.0 } else { -1.0 };
        let len = (v0 * rng.range(2.8, 3.4)).max(16.0);
        let start = rng.range(0.0, 6.0);
        lc_block = start + 0.8 * len + rng.range(1.0, 5.0);
        let pts: Vec<P2> = (0..=(2.0 * X / 0.5) as usize)
            .map(|i| {
                let x = -X + 0.5 * i as f64;
                [x, sign * lanes.w * smootherstep((x - start) / len)]
            })
            .collect();
        let p = Path::from_points(pts, -X);
        let s_now = p.project([0.0, 0.0]);
        (p, s_now)
    } else {
        ((*centre).clone(), 0.0)
    };
    plan.v0 = v0;
    if kind == ScenarioKind::Curve {
        plan.v_des = (v0 + rng.range(-1.0, 3.0)).clamp(3.0, V_MAX);
    }
    let mut w = World::new(ego, s_now, plan);

    // Road: lanes, dividers, boundaries, drivable area.
    let fwd: Vec<Rc<Path>> = (0..lanes.n_f)
        .map(|i| Rc::new(centre.offset(lanes.fwd(i))))
        .collect();
    let back: Vec<Rc<Path>> = (0..lanes.n_b)
        .map(|j| Rc::new(centre.offset(lanes.back(j))))
        .collect();
    for p in &fwd {
        w.line(MapClass::LaneCenterline, p.points().to_vec());
    }
    for p in &back {
        let mut pts = p.points().to_vec();
        pts.reverse(); // driving direction
        w.line(MapClass::LaneCenterline, pts);
    }
    for k in 1..lanes.n_f {
        let d = lanes.divider() - k as f64 * lanes.w;
        w.line(MapClass::LaneDivider, centre.offset(d).points().to_vec());
    }
    for k in 1..lanes.n_b {
        let d = lanes.divider() + k as f64 * lanes.w;
        w.line(MapClass::LaneDivider, centre.offset(d).points().to_vec());
    }
    w.line(
        MapClass::RoadDivider,
        centre.offset(lanes.divider()).points().to_vec(),
    );
    let right = centre.offset(lanes.right_edge()).points().to_vec();
    let left = centre.offset(lanes.left_edge()).points().to_vec();
    let mut poly = left.clone();
    poly.extend(right.iter().rev());
    w.drivable.push(poly);
    w.line(MapClass::RoadBoundary, right);
    w.line(MapClass::RoadBoundary, left);

    // Scenario-specific actors and constraints.
    let ego_path = w.ego.clone();
    let mut ego_lane_clear_ahead = true;
    let mut crossing_x: Option<(f64, f64)> = None;
    match kind {
        ScenarioKind::Follow => {
            v0 = rng.range(4.0, V_MAX);
            w.plan.v0 = v0;
            w.plan.v_des = (v0 + rng.range(0.0, 3.0)).min(V_MAX);
            w.plan.time_gap = rng.range(1.0, 2.0);
            w.plan.a_min = A_BRAKE_STOP;
            let (length, width) = vehicle_dims(rng);
            // v2: lead speeds from 30 % of the ego's to as fast, at gaps from just enough to
            // brake in (the ego is still cruising at t = 0) to the edge of the picture.
            let v_l = v0 * rng.range(0.3, 1.0);
            let a_l = rng.range(-1.0, 0.4);
            let p = &w.plan;
            let gap_min = (p.jam_gap + 0.5 * v0 + (v0 - v_l).powi(2) / (2.0 * 3.0)).max(5.0);
            let gap = rng.range(gap_min, gap_min.max(42.0));
            let s_l = s_now + EGO_FRONT + gap + 0.5 * length;
            w.plan.lead = Some(Lead {
                s0: s_l,
                v: v_l,
                a: a_l,
                length,
            });
            w.agents.push(Agent {
                kind: AgentKind::Vehicle,
                length,
                width,
                motion: Motion::Path {
                    path: ego_path.clone(),
                    s0: s_l,
                    dir: 1.0,
                    v: v_l,
                    a: a_l,
                    lat: 0.0,
                },
                critical: true,
            });
            ego_lane_clear_ahead = false;
        }
        ScenarioKind::StopObstacle => {
            let jam = rng.range(2.0, 4.0);
            // Deceleration needed from now; the obstacle's rear stays within ~43 m, well inside
            // the +-50 m BEV grid.
            let b_lo = (v0 * v0 / (2.0 * (34.0 - jam))).max(1.0);
            let b_req = rng.range(b_lo, 3.5_f64.max(b_lo + 0.1));
            // v2: the ego is cruising at t = 0, braking ramps in after it (jerk-limited).
            let gap = jam + v0 * v0 / (2.0 * b_req) + 0.4 * v0 + rng.range(0.0, 6.0);
            let (length, width) = vehicle_dims(rng);
            let s_o = s_now + EGO_FRONT + gap + 0.5 * length;
            w.plan.jam_gap = jam;
            w.plan.stop_trigger = rng.range(1.0, 2.5);
            w.plan.a_min = A_BRAKE_STOP;
            w.plan.lead = Some(Lead {
                s0: s_o,
                v: 0.0,
                a: 0.0,
                length,
            });
            w.agents.push(Agent {
                kind: AgentKind::Vehicle,
                length,
                width,
                motion: Motion::Path {
                    path: ego_path.clone(),
                    s0: s_o,
                    dir: 1.0,
                    v: 0.0,
                    a: 0.0,
                    lat: rng.range(-0.4, 0.4),
                },
                critical: true,
            });
            ego_lane_clear_ahead = false;
        }
        ScenarioKind::StopPedestrian => {
            let margin = rng.range(1.0, 2.5);
            let b_lo = (v0 * v0 / (2.0 * 35.0)).max(1.0);
            let b_req = rng.range(b_lo, 3.5_f64.max(b_lo + 0.1));
            let d_edge =
                EGO_FRONT + 0.5 + margin + v0 * v0 / (2.0 * b_req) + 0.4 * v0 + rng.range(0.0, 6.0);
            let d_edge = d_edge.max(EGO_FRONT + margin + 1.0);
            let cw = rng.range(3.0, 5.0);
            // Straight road: the crossing is a rectangle across all lanes at x in [d, d + cw].
            let (x0, x1) = (d_edge, d_edge + cw);
            let (y0, y1) = (lanes.right_edge(), lanes.left_edge());
            w.crossings.push(rect(x0, x1, y0, y1));
            crossing_x = Some((x0, x1));
            w.plan.stop_at = Some(x0 - margin);
            w.plan.jam_gap = 0.5;
            w.plan.stop_trigger = rng.range(1.0, 2.5);
            w.plan.a_min = A_BRAKE_STOP;
            for n in 0..rng.int(1, 2) {
                let (length, width) = ped_dims(rng);
                let speed = rng.range(0.9, 1.6);
                let dir = rng.sign();
                // The first walker is on the road or stepping onto it; others anywhere on it.
                let y = if n == 0 {
                    rng.range(y0 - 1.0, y1 + 1.0)
                } else {
                    rng.range(y0 - 2.0, y1 + 2.0)
                };
                let x = rng.range(x0 + 0.5, x1 - 0.5);
                w.agents.push(Agent {
                    kind: AgentKind::Pedestrian,
                    length,
                    width,
                    motion: Motion::Linear {
                        p0: [x, y],
                        vel: [0.0, dir * speed],
                        yaw: dir * FRAC_PI_2,
                    },
                    critical: n == 0,
                });
            }
        }
        _ => {}
    }
    if kind == ScenarioKind::LaneChange {
        // The reason for the lane change, visible only in the BEV: a stopped vehicle (sometimes
        // two) in the ego lane; when the ego lane has a neighbour on the other side too, a car
        // beside the ego occupies it, so the free side is readable from the picture.
        let mut a = vehicle_on(&fwd[lanes.i_e], 0.0, 1.0, 0.0, rng);
        let rear = lc_block;
        if let Motion::Path { s0, lat, .. } = &mut a.motion {
            *s0 = rear + 0.5 * a.length;
            *lat = rng.range(-0.3, 0.3);
        }
        a.critical = true;
        let front = rear + a.length;
        w.agents.push(a);
        if rng.chance(0.3) {
            let mut b = vehicle_on(&fwd[lanes.i_e], 0.0, 1.0, 0.0, rng);
            if let Motion::Path { s0, .. } = &mut b.motion {
                *s0 = front + rng.range(1.5, 4.0) + 0.5 * b.length;
            }
            w.agents.push(b);
        }
        // Forward lane indices grow to the right: the other neighbour of a left change is i + 1.
        let other = if lc_left {
            Some(lanes.i_e + 1).filter(|&i| i < lanes.n_f)
        } else {
            lanes.i_e.checked_sub(1)
        };
        if let Some(o) = other {
            let s_o = s_now + rng.range(-6.0, 10.0);
            let mut c = vehicle_on(&fwd[o], s_o, 1.0, v0 * rng.range(0.9, 1.1), rng);
            c.critical = true;
            w.agents.push(c);
        }
    }

    // Ordinary traffic.
    let density = rng.range(0.2, 0.8);
    let win = (s_now - 55.0, s_now + 55.0);
    for (i, lane) in fwd.iter().enumerate() {
        if i == lanes.i_e {
            // Same lane: only behind the ego (and ahead when nothing scenario-specific is).
            let v = v0 * rng.range(0.5, 1.0);
            platoon(
                &mut w.agents,
                rng,
                lane,
                1.0,
                (win.0, s_now - 9.0),
                v,
                density,
            );
            if ego_lane_clear_ahead && kind != ScenarioKind::LaneChange && rng.chance(0.3) {
                // A faster car far ahead, pulling away.
                let v = (v0 + rng.range(1.0, 4.0)).min(16.0);
                platoon(&mut w.agents, rng, lane, 1.0, (s_now + 35.0, win.1), v, 0.5);
            }
            continue;
        }
        let parked = i == lanes.n_f - 1 && rng.chance(0.3);
        let v = if parked {
            0.0
        } else {
            (v0 + rng.range(-4.0, 3.0)).clamp(0.0, 15.0)
        };
        if let Some((x0, x1)) = crossing_x.filter(|_| !parked) {
            // Everyone yields to the pedestrian: wait before the crossing (straight road, so
            // s = x), those already past it drive on.
            queue(&mut w.agents, rng, lane, 1.0, x0 - 1.0);
            platoon(&mut w.agents, rng, lane, 1.0, (x1 + 2.0, win.1), v, density);
        } else {
            platoon(&mut w.agents, rng, lane, 1.0, win, v, density);
        }
    }
    for (j, lane) in back.iter().enumerate() {
        let parked = j == lanes.n_b - 1 && rng.chance(0.2);
        let v = if parked { 0.0 } else { rng.range(3.0, 14.0) };
        if let Some((x0, x1)) = crossing_x.filter(|_| !parked) {
            queue(&mut w.agents, rng, lane, -1.0, x1 + 1.0);
            platoon(
                &mut w.agents,
                rng,
                lane,
                -1.0,
                (win.0, x0 - 2.0),
                v,
                density,
            );
        } else {
            platoon(&mut w.agents, rng, lane, -1.0, win, v, density);
        }
    }
    let walk_r = Rc::new(centre.offset(lanes.right_edge() - rng.range(1.5, 3.0)));
    let walk_l = Rc::new(centre.offset(lanes.left_edge() + rng.range(1.5, 3.0)));
    sidewalk_peds(&mut w.agents, rng, &walk_r, win);
    sidewalk_peds(&mut w.agents, rng, &walk_l, win);
    w
}

// ---------------------------------------------------------------------------------------------
// Intersections
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Movement {
    Left,
    Right,
    Through,
}

/// Ramp length (in units of the turn radius) of the turn curvature profile.
const TURN_RAMP: f64 = 0.6;

/// Curvature of a 90-degree turn in units of `1/R`: ramp up over `TURN_RAMP`, hold, ramp down;
/// the hold is sized so the heading changes by exactly pi/2.
fn turn_unit_kappa(u: f64) -> f64 {
    let total = FRAC_PI_2 + TURN_RAMP;
    if u <= 0.0 || u >= total {
        0.0
    } else if u < TURN_RAMP {
        u / TURN_RAMP
    } else if u <= total - TURN_RAMP {
        1.0
    } else {
        (total - u) / TURN_RAMP
    }
}

/// Forward (= sideways, by symmetry) displacement of the unit turn.
fn turn_unit_extent() -> f64 {
    let total = FRAC_PI_2 + TURN_RAMP;
    let p = Path::integrate(0.0, total, 0.002, [0.0, 0.0], 0.0, turn_unit_kappa);
    p.point_at(total)[0]
}

/// A lane path that drives +x along `y = y0`, turns 90 degrees (left `sign = 1`, right `-1`)
/// starting at `x_ts` with radius `r`, and continues straight. Arc length equals x before the
/// turn.
fn turn_path(y0: f64, x_ts: f64, r: f64, sign: f64) -> Path {
    let total = (FRAC_PI_2 + TURN_RAMP) * r;
    Path::integrate(-X, x_ts + total + X, 0.25, [-X, y0], 0.0, |s| {
        sign * turn_unit_kappa((s - x_ts) / r) / r
    })
}

/// Quarter-circle fillet at an intersection corner `c`; `(sx, sy)` point into the off-road
/// quadrant. Returns points from the main-road tangent point to the crossing-road one.
fn fillet(c: P2, sx: f64, sy: f64, r: f64) -> Vec<P2> {
    let centre = [c[0] + sx * r, c[1] + sy * r];
    let a0 = (-sy).atan2(0.0);
    let a1 = 0.0f64.atan2(-sx);
    let da = wrap_angle(a1 - a0);
    (0..=12)
        .map(|i| {
            let a = a0 + da * i as f64 / 12.0;
            [centre[0] + r * a.cos(), centre[1] + r * a.sin()]
        })
        .collect()
}

/// A 4-way intersection. Scenario frame: the main road runs along x, the ego's approach lane on
/// `y = 0`; the crossing road runs along y with its near edge at `x = 0`. Corners are rounded;
/// the near-right corner follows the right-turn connector offset by half a lane, so a right
/// turn from the outer lane stays on the road.
fn junction(rng: &mut Rng, mv: Movement) -> World {
    let mut lanes = Lanes::draw(rng, 1);
    lanes.i_e = match mv {
        Movement::Left => 0,
        Movement::Right => lanes.n_f - 1,
        Movement::Through => lanes.i_e,
    };
    let w = lanes.w;
    let n_n = rng.int(1, 3); // crossing road lanes heading +y (x > xc)
    let n_s = rng.int(1, 3); // crossing road lanes heading -y (x < xc)
    let xn = 0.0;
    let xc = xn + n_s as f64 * w;
    let xf = xc + n_n as f64 * w;
    let yr = lanes.divider();
    let y_lo = lanes.right_edge();
    let y_hi = lanes.left_edge();
    let cw = rng.range(3.0, 4.5);
    let e_s = 0.5 + cw + 1.0; // stop line distance from the box edge
    let r_c = rng.range(3.0, 7.0);
    let ux = turn_unit_extent();

    // Turn connectors from the approach's inner (left) and outer (right) lanes.
    let y_left0 = yr - 0.5 * w;
    let x_exit_l = xc + 0.5 * w;
    let mut x_ts_l = rng.range(xn - e_s + 1.0, xn + 1.0);
    x_ts_l = x_ts_l.min(x_exit_l - 4.5 * ux);
    let r_l = (x_exit_l - x_ts_l) / ux;
    let left = turn_path(y_left0, x_ts_l, r_l, 1.0);
    let y_right0 = y_lo + 0.5 * w;
    let x_exit_r = xn + 0.5 * w;
    let mut x_ts_r = rng.range(xn - e_s - 1.5, xn - 1.0);
    x_ts_r = x_ts_r.min(x_exit_r - 4.5 * ux);
    let r_r = (x_exit_r - x_ts_r) / ux;
    let right = turn_path(y_right0, x_ts_r, r_r, -1.0);
    let turn_len = |r: f64| (FRAC_PI_2 + TURN_RAMP) * r;

    // Ego path, speed and "now".
    let (ego, r_turn, x_ts) = match mv {
        Movement::Left => (left.clone(), r_l, x_ts_l),
        Movement::Right => (right.clone(), r_r, x_ts_r),
        Movement::Through => (
            Path::integrate(-X, 2.0 * X, 0.5, [-X, 0.0], 0.0, |_| 0.0),
            f64::INFINITY,
            f64::INFINITY,
        ),
    };
    let (v0, s_now, v_des) = if mv == Movement::Through {
        let v0 = rng.range(3.0, 15.0);
        (
            v0,
            xn - e_s - rng.range(-2.0, 40.0),
            (v0 + rng.range(-2.0, 3.0)).clamp(3.0, 15.0),
        )
    } else {
        let v_turn = (A_LAT_DESIGN * r_turn).sqrt();
        let v0 = rng.range(1.0, (v_turn + 4.0).min(12.0));
        // Far enough to slow down to the turn speed at the planner's 2 m/s^2 envelope, close
        // enough that most of the turn happens within the 3 s horizon.
        let d_min = ((v0 * v0 - v_turn * v_turn) / (2.0 * 2.0)).max(0.0);
        // v2: always on the straight approach at t = 0 (yaw rate 0); the turn starts ahead.
        let d = d_min + 0.3 * v0 + rng.range(0.5, 1.5 + v0 * 0.8);
        (v0, x_ts - d, (v0 + rng.range(0.0, 4.0)).clamp(4.0, 12.0))
    };
    let plan = SpeedPlan::cruise(v0, v_des, rng);
    let mut wd = World::new(ego, s_now, plan);
    wd.expect = match mv {
        Movement::Left => Some(DrivingCommand::Left),
        Movement::Right => Some(DrivingCommand::Right),
        Movement::Through => None,
    };
    // The route's choice at the junction; which exit lane it means and how far it is, only
    // the map shows.
    wd.command = wd.expect.unwrap_or(DrivingCommand::Straight);

    // Lane centre lines (straight through the box) and turn connectors.
    let main_f: Vec<Rc<Path>> = (0..lanes.n_f)
        .map(|i| {
            let y = yr - (i as f64 + 0.5) * w;
            Rc::new(Path::from_points(vec![[-X, y], [X, y]], -X))
        })
        .collect();
    let main_b: Vec<Rc<Path>> = (0..lanes.n_b)
        .map(|j| {
            let y = yr + (j as f64 + 0.5) * w;
            Rc::new(Path::from_points(vec![[-X, y], [X, y]], -X))
        })
        .collect();
    let north: Vec<Rc<Path>> = (0..n_n)
        .map(|j| {
            let x = xc + (j as f64 + 0.5) * w;
            Rc::new(Path::from_points(vec![[x, -X], [x, X]], -X))
        })
        .collect();
    let south: Vec<Rc<Path>> = (0..n_s)
        .map(|j| {
            let x = xc - (j as f64 + 0.5) * w;
            Rc::new(Path::from_points(vec![[x, -X], [x, X]], -X))
        })
        .collect();
    for p in main_f.iter().chain(&north) {
        wd.line(MapClass::LaneCenterline, p.points().to_vec());
    }
    for p in main_b.iter().chain(&south) {
        let mut pts = p.points().to_vec();
        pts.reverse();
        wd.line(MapClass::LaneCenterline, pts);
    }
    wd.line(
        MapClass::LaneCenterline,
        left.slice(x_ts_l - 2.0, x_ts_l + turn_len(r_l) + 2.0),
    );
    wd.line(
        MapClass::LaneCenterline,
        right.slice(x_ts_r - 2.0, x_ts_r + turn_len(r_r) + 2.0),
    );

    // Dividers per arm, ending at the stop-line distance from the box.
    let (xa, xb) = (xn - e_s, xf + e_s); // west arm ends / east arm starts
    let (ya, yb) = (y_lo - e_s, y_hi + e_s); // south arm ends / north arm starts
    let along_x = |wd: &mut World, class, y: f64| {
        wd.line(class, vec![[-X, y], [xa, y]]);
        wd.line(class, vec![[xb, y], [X, y]]);
    };
    along_x(&mut wd, MapClass::RoadDivider, yr);
    for k in 1..lanes.n_f {
        along_x(&mut wd, MapClass::LaneDivider, yr - k as f64 * w);
    }
    for k in 1..lanes.n_b {
        along_x(&mut wd, MapClass::LaneDivider, yr + k as f64 * w);
    }
    let along_y = |wd: &mut World, class, x: f64| {
        wd.line(class, vec![[x, -X], [x, ya]]);
        wd.line(class, vec![[x, yb], [x, X]]);
    };
    along_y(&mut wd, MapClass::RoadDivider, xc);
    for k in 1..n_n {
        along_y(&mut wd, MapClass::LaneDivider, xc + k as f64 * w);
    }
    for k in 1..n_s {
        along_y(&mut wd, MapClass::LaneDivider, xc - k as f64 * w);
    }

    // Stop lines across each arm's incoming lanes, and crossings.
    wd.line(MapClass::StopLine, vec![[xa, y_lo], [xa, yr]]);
    wd.line(MapClass::StopLine, vec![[xb, yr], [xb, y_hi]]);
    wd.line(MapClass::StopLine, vec![[xc, ya], [xf, ya]]);
    wd.line(MapClass::StopLine, vec![[xn, yb], [xc, yb]]);
    if rng.chance(0.7) {
        wd.crossings.push(rect(xn - 0.5 - cw, xn - 0.5, y_lo, y_hi));
    }
    if rng.chance(0.7) {
        wd.crossings.push(rect(xf + 0.5, xf + 0.5 + cw, y_lo, y_hi));
    }
    if rng.chance(0.7) {
        wd.crossings.push(rect(xn, xf, y_lo - 0.5 - cw, y_lo - 0.5));
    }
    if rng.chance(0.7) {
        wd.crossings.push(rect(xn, xf, y_hi + 0.5, y_hi + 0.5 + cw));
    }

    // Road boundaries with rounded corners, and the drivable area.
    let curb_r: Vec<P2> = right.offset(-0.5 * w).slice(x_ts_r, x_ts_r + turn_len(r_r));
    let corners: [(P2, Vec<P2>, P2, P2); 4] = [
        // (corner, curve from main-road side to crossing side, main-road end, crossing end)
        ([xn, y_lo], curb_r, [-X, y_lo], [xn, -X]),
        (
            [xn, y_hi],
            fillet([xn, y_hi], -1.0, 1.0, r_c),
            [-X, y_hi],
            [xn, X],
        ),
        (
            [xf, y_hi],
            fillet([xf, y_hi], 1.0, 1.0, r_c),
            [X, y_hi],
            [xf, X],
        ),
        (
            [xf, y_lo],
            fillet([xf, y_lo], 1.0, -1.0, r_c),
            [X, y_lo],
            [xf, -X],
        ),
    ];
    for (c, curve, main_end, cross_end) in corners {
        let mut b = vec![main_end];
        b.extend(curve.iter().copied());
        b.push(cross_end);
        wd.line(MapClass::RoadBoundary, b);
        let mut poly = vec![c];
        poly.extend(curve);
        wd.drivable.push(poly);
    }
    wd.drivable.push(rect(-X, X, y_lo, y_hi));
    wd.drivable.push(rect(xn, xf, -X, X));

    // Traffic. Cross traffic waits at its stop lines (our light is green); oncoming traffic
    // waits too when we turn left (protected left), otherwise it drives through.
    let density = rng.range(0.2, 0.8);
    let win = (s_now - 55.0, s_now + 55.0);
    for (i, lane) in main_f.iter().enumerate() {
        if i == lanes.i_e {
            let v = v0 * rng.range(0.5, 0.9);
            platoon(
                &mut wd.agents,
                rng,
                lane,
                1.0,
                (win.0, s_now - 9.0),
                v,
                density,
            );
        } else {
            let v = rng.range(2.0, 12.0);
            platoon(&mut wd.agents, rng, lane, 1.0, win, v, density);
        }
    }
    for lane in &main_b {
        let v = rng.range(3.0, 12.0);
        if mv == Movement::Left {
            queue(&mut wd.agents, rng, lane, -1.0, xb);
            platoon(
                &mut wd.agents,
                rng,
                lane,
                -1.0,
                (win.0, xn - 2.0),
                v,
                density,
            );
        } else {
            platoon(&mut wd.agents, rng, lane, -1.0, win, v, density);
        }
    }
    // Lane paths are parameterised so that s = x (main road) and s = y (crossing road).
    for lane in &north {
        queue(&mut wd.agents, rng, lane, 1.0, ya);
        let v = rng.range(3.0, 12.0);
        platoon(&mut wd.agents, rng, lane, 1.0, (yb, yb + 50.0), v, density);
    }
    for lane in &south {
        queue(&mut wd.agents, rng, lane, -1.0, yb);
        let v = rng.range(3.0, 12.0);
        platoon(&mut wd.agents, rng, lane, -1.0, (ya - 50.0, ya), v, density);
    }
    // Pedestrians on the sidewalks of the four arms, away from the corners.
    let off = rng.range(1.5, 3.0);
    // Each walk starts at its corner, so s in [0, 50] is the part near the junction.
    let walks: [(P2, P2); 4] = [
        ([xn - r_c - 1.0, y_lo - off], [-X, y_lo - off]),
        ([xn - r_c - 1.0, y_hi + off], [-X, y_hi + off]),
        ([xf + off, y_hi + r_c + 1.0], [xf + off, X]),
        ([xn - off, y_lo - r_c - 1.0], [xn - off, -X]),
    ];
    for (a, b) in walks {
        let p = Rc::new(Path::line(a, b));
        sidewalk_peds(&mut wd.agents, rng, &p, (0.0, 50.0_f64.min(dist(a, b))));
    }
    wd
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turn_profile_turns_ninety_degrees() {
        let p = turn_path(0.0, 10.0, 8.0, 1.0);
        let end = p.s_max();
        assert!((p.heading_at(end) - FRAC_PI_2).abs() < 1e-3);
        let ux = turn_unit_extent();
        let exit = p.point_at(10.0 + (FRAC_PI_2 + TURN_RAMP) * 8.0);
        assert!((exit[0] - (10.0 + 8.0 * ux)).abs() < 0.01, "{exit:?} {ux}");
        assert!((exit[1] - 8.0 * ux).abs() < 0.01, "{exit:?}");
    }

    #[test]
    fn fillet_is_tangent_to_both_roads() {
        let f = fillet([0.0, 5.0], -1.0, 1.0, 4.0);
        assert!(dist(f[0], [-4.0, 5.0]) < 1e-9, "{:?}", f[0]);
        assert!(dist(f[12], [0.0, 9.0]) < 1e-9, "{:?}", f[12]);
        assert!(f.iter().all(|p| p[0] <= 1e-9 && p[1] >= 5.0 - 1e-9));
    }

    #[test]
    fn stop_plan_stops_before_the_point() {
        let path = Path::integrate(-10.0, 200.0, 0.5, [-10.0, 0.0], 0.0, |_| 0.0);
        let mut rng = Rng::new(1);
        let mut plan = SpeedPlan::cruise(10.0, 10.0, &mut rng);
        plan.stop_at = Some(30.0);
        plan.jam_gap = 0.5;
        plan.a_min = A_BRAKE_STOP;
        let sim = simulate(&path, 0.0, &plan);
        assert!(sim.ok);
        assert!(sim.s[6] + EGO_FRONT <= 30.0, "{:?}", sim.s);
        assert!(sim.s[6] - sim.s[5] < sim.s[1] - sim.s[0], "{:?}", sim.s);
    }
}
