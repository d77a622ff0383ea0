//! Issue 17 item 14, the scenario: after a fast base-yaw sweep (0.7 m radius,
//! 2 rad/s) the operator input times out, and SafePosture, starting from the
//! wound-up pose, must bring the arm to `safe_q` (it used to drive joints 1, 3
//! and 6 into their limits and stall 0.33 m from the safe pose). Through the
//! full control core (supervisor, solver, shaper, `rt_core::safe_path`), with
//! the independent limit checker on every command; once more with a static
//! sphere beside the straight joint-space path, which must not be hit.

use hil_tests::closed_loop::{clearance, fr3, ready, tip_pose};
use hil_tests::core_sim::{CoreSim, PERIOD_NS};
use hil_tests::limit_check::check;
use rt_core::control_core::CoreConfig;
use rt_core::geometry::{Primitive, Sphere};
use rt_core::math::{Transform, Vec3};
use rt_core::model::{JointVector, RobotModel};
use rt_core::obstacles::{Obstacle, ObstacleBuffer};
use rt_core::supervisor::SupervisorState as S;

/// Sweep radius about the base axis, metres (the issue's).
const RADIUS_M: f64 = 0.7;
/// Sweep rate about the base axis, rad/s (the issue's).
const YAW_RATE: f64 = 2.0;
/// The sweep: 1.5 turns, so joint 1 (limit +-2.74 rad) winds up.
const SWEEP_RAD: f64 = 3.0 * std::f64::consts::PI;
/// The target moves out from the ready tip to the sweep radius in this long, s.
const REACH_OUT_S: f64 = 1.0;
/// Arrived: every joint within this of `safe_q` (the brief's 1e-3 rad).
const ARRIVED_RAD: f64 = 1e-3;
/// Bound on the time from the SafePosture transition to arrival, seconds.
/// Measured: 8.42 s without and 8.42 s with the obstacle (the core is
/// deterministic: every build gives the same cycles). The path's
/// minimum-jerk profile sets it (joints 1 and 5 move about 2.6 rad at
/// SafePosture's half speed); 10 s leaves a fifth more.
const ARRIVAL_BOUND_S: f64 = 10.0;

fn rot_z(a: f64) -> Transform {
    Transform::from_xyz_rpy([0.0, 0.0, 0.0], [0.0, 0.0, a])
}

/// The operator's target at time `t` after engaging: out from the ready tip
/// to the sweep radius (horizontal, at the start height), then around the
/// base at `YAW_RATE` (position and orientation rotate about the base z).
fn target(start: &Transform, t: f64) -> Transform {
    let horizontal = Vec3::new(start.pos.x, start.pos.y, 0.0);
    let dir = horizontal / horizontal.norm();
    let out = Vec3::new(dir.x * RADIUS_M, dir.y * RADIUS_M, start.pos.z);
    let s = (t / REACH_OUT_S).clamp(0.0, 1.0);
    let s = s * s * (3.0 - 2.0 * s);
    let mut reached = *start;
    reached.pos = start.pos + (out - start.pos) * s;
    let yaw = ((t - REACH_OUT_S).max(0.0) * YAW_RATE).min(SWEEP_RAD);
    rot_z(yaw).mul(&reached)
}

struct Run {
    /// States after engaging, consecutive duplicates removed.
    states: Vec<S>,
    /// Command at the SafePosture transition.
    q_start: JointVector,
    /// Cycles from the SafePosture transition to arrival.
    arrival_cycles: Option<u64>,
    /// Smallest solver-reported clearance in SafePosture, metres.
    min_reported_clearance: f64,
    /// Smallest brute-force clearance of the commands in SafePosture, metres.
    min_clearance: f64,
    /// Largest joint distance from safe_q at the end, rad.
    final_error: f64,
}

fn run(m: &RobotModel, obstacles: &ObstacleBuffer) -> Run {
    let mut cfg = CoreConfig::default();
    cfg.supervisor.perception_required = false;
    let safe_q = cfg.safe_q;
    let q0 = ready();
    let mut sim = CoreSim::new(m, cfg, &q0);
    let start = tip_pose(m, &q0);
    // Deadman released first, then pressed: engaged at the ready pose.
    sim.send_operator(&start, false, false);
    sim.send_obstacles(ObstacleBuffer::new());
    sim.step();
    for _ in 0..5 {
        sim.send_operator(&start, true, false);
        sim.send_obstacles(ObstacleBuffer::new());
        sim.step();
    }
    assert_eq!(sim.core.state(), S::Tracking);
    let mut states = vec![S::Tracking];
    let note = |states: &mut Vec<S>, s: S| {
        if states.last() != Some(&s) {
            states.push(s);
        }
    };
    // The sweep, with the operator's input live.
    let sweep_s = REACH_OUT_S + SWEEP_RAD / YAW_RATE;
    let t0 = sim.now_ns();
    while ((sim.now_ns() - t0) as f64) * 1e-9 < sweep_s {
        let t = (sim.now_ns() - t0) as f64 * 1e-9;
        sim.send_operator(&target(&start, t), true, false);
        sim.send_obstacles(ObstacleBuffer::new());
        let out = sim.step();
        note(&mut states, out.decision.state);
    }
    let wound = *sim.core.last_command();
    eprintln!("after the sweep: q = {:?}", &wound[..7]);
    // The operator's input stops: SUP-02 (Hold) then SUP-03 (SafePosture).
    // The obstacle (if any) appears now and stays put, so both runs start
    // SafePosture from the same wound-up pose.
    let mut q_start = None;
    let mut entered = 0;
    let mut arrival_cycles = None;
    let (mut min_reported_clearance, mut min_clearance) = (f64::INFINITY, f64::INFINITY);
    for k in 0..12_000u64 {
        sim.send_obstacles(*obstacles);
        let out = sim.step();
        note(&mut states, out.decision.state);
        if out.decision.state != S::SafePosture {
            continue;
        }
        if q_start.is_none() {
            q_start = Some(*sim.core.last_command());
            entered = k;
        }
        if let Some(r) = out.report {
            min_reported_clearance = min_reported_clearance.min(r.min_clearance_m);
        }
        min_clearance = min_clearance.min(clearance(m, &out.q_cmd, obstacles));
        let err = (0..7).map(|j| (out.q_cmd[j] - safe_q[j]).abs()).fold(0.0, f64::max);
        if arrival_cycles.is_none() && err <= ARRIVED_RAD {
            arrival_cycles = Some(k - entered);
        }
        // Run on 0.5 s past arrival: it stays there.
        if arrival_cycles.is_some_and(|a| k - entered > a + 500) {
            break;
        }
    }
    let last = sim.core.last_command();
    let final_error = (0..7).map(|j| (last[j] - safe_q[j]).abs()).fold(0.0, f64::max);
    // Every command, from engaging on, passes the independent limit checker.
    check(m, &sim.commands, PERIOD_NS as f64 * 1e-9, Some(&q0[..7]))
        .unwrap_or_else(|v| panic!("limit violated: {v:?}"));
    // And stays inside the joint position limits.
    for (i, q) in sim.commands.iter().enumerate() {
        for (j, joint) in m.joints().iter().enumerate() {
            let l = &joint.limits;
            assert!(q[j] > l.q_min && q[j] < l.q_max, "cycle {i}: joint {} at {} outside its limits", j + 1, q[j]);
        }
    }
    Run {
        states,
        q_start: q_start.expect("SafePosture entered"),
        arrival_cycles,
        min_reported_clearance,
        min_clearance,
        final_error,
    }
}

fn assert_arrived(r: &Run, what: &str) {
    assert_eq!(r.states, vec![S::Tracking, S::Hold, S::SafePosture], "{what}: state sequence");
    let cycles = r.arrival_cycles.unwrap_or_else(|| panic!("{what}: never within {ARRIVED_RAD} rad of safe_q"));
    let s = cycles as f64 * PERIOD_NS as f64 * 1e-9;
    eprintln!("{what}: reached safe_q {s:.3} s after entering SafePosture (final error {:.2e} rad)", r.final_error);
    assert!(s <= ARRIVAL_BOUND_S, "{what}: {s} s to safe_q (bound {ARRIVAL_BOUND_S} s)");
    assert!(r.final_error <= ARRIVED_RAD, "{what}: drifted off safe_q ({} rad)", r.final_error);
}

#[test]
fn safe_posture_from_a_wound_up_sweep_reaches_safe_q_within_the_limits() {
    let m = fr3();
    let free = run(&m, &ObstacleBuffer::new());
    // The sweep wound joint 1 up: the start of SafePosture is far from safe_q.
    let ready = ready();
    eprintln!("SafePosture starts at q = {:?}", &free.q_start[..7]);
    assert!((free.q_start[0] - ready[0]).abs() > 1.5, "joint 1 wound up: {}", free.q_start[0]);
    assert_arrived(&free, "no obstacle");

    // A static sphere beside the straight joint-space path: the tip at the
    // path's midpoint, pushed sideways (horizontally, across the path) until
    // the straight path would pass 1 cm from it, inside the 3 cm margin.
    let q_at = |s: f64| {
        let mut q = free.q_start;
        for j in 0..7 {
            q[j] += (ready[j] - free.q_start[j]) * s;
        }
        q
    };
    let mid = tip_pose(&m, &q_at(0.5)).pos;
    let along = tip_pose(&m, &q_at(0.55)).pos - tip_pose(&m, &q_at(0.45)).pos;
    let side = Vec3::new(-along.y, along.x, 0.0).normalize();
    let radius = 0.05;
    let scene = |offset: f64| {
        let mut b = ObstacleBuffer::new();
        let center = mid + side * offset;
        b.push(Obstacle { id: 1, primitive: Primitive::Sphere(Sphere { center, radius }), velocity: Vec3::zeros() })
            .unwrap();
        b
    };
    let straight =
        |b: &ObstacleBuffer| (0..=200).map(|k| clearance(&m, &q_at(k as f64 / 200.0), b)).fold(f64::INFINITY, f64::min);
    // Bisect the offset so that the straight path's clearance is 1 cm.
    let (mut lo, mut hi) = (0.0, 0.5);
    for _ in 0..40 {
        let o = 0.5 * (lo + hi);
        if straight(&scene(o)) < 0.01 {
            lo = o;
        } else {
            hi = o;
        }
    }
    let obstacles = scene(hi);
    eprintln!("obstacle at {:?}, straight-path clearance {:.4} m", mid + side * hi, straight(&obstacles));
    let blocked = run(&m, &obstacles);
    eprintln!(
        "with the obstacle: min clearance {:.4} m (solver's report {:.4} m)",
        blocked.min_clearance, blocked.min_reported_clearance
    );
    let margin = CoreConfig::default().solver.collision_margin_m;
    assert!(straight(&obstacles) < margin, "the obstacle is close enough to the straight path to matter");
    assert!(blocked.min_clearance > 0.0, "collided: clearance {}", blocked.min_clearance);
    // Measured 0.0376 m: the solver held the arm outside the 3 cm margin (1 mm
    // allowance, as in supervisor_requirements, for the spheres' covering).
    assert!(blocked.min_clearance >= margin - 0.001, "inside the margin: clearance {}", blocked.min_clearance);
    assert!(blocked.min_reported_clearance > 0.0, "solver reported {}", blocked.min_reported_clearance);
    assert_arrived(&blocked, "obstacle beside the path");
}
