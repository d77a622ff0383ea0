//! The optimizer issue's scenarios, each checked with the independent limit
//! checker on every emitted sample.

use hil_tests::closed_loop::{clearance, fr3, ready, run, tip_pose, Scenario};
use hil_tests::limit_check::check;
use rt_core::geometry::{Box3, Primitive, Sphere};
use rt_core::math::{Mat3, Transform, Vec3};
use rt_core::obstacles::{Obstacle, ObstacleBuffer};
use rt_core::optimizer::{SolverConfig, SolverMode};
use rt_core::shaping::ShapingConfig;

fn assert_limits(model: &rt_core::model::RobotModel, tr: &hil_tests::closed_loop::Trace, q0: &[f64]) {
    let peak =
        check(model, &tr.q_cmd, 0.001, Some(&q0[..model.dof()])).unwrap_or_else(|v| panic!("limit violated: {v:?}"));
    eprintln!("limit use: {peak:?}");
}

/// Both solver modes with the same weights: single-step (the default) and horizon.
fn modes() -> [(&'static str, SolverConfig); 2] {
    [
        ("single-step", SolverConfig::default()),
        ("horizon", SolverConfig { mode: SolverMode::Horizon, ..Default::default() }),
    ]
}

fn no_obstacles(_: f64) -> ObstacleBuffer {
    ObstacleBuffer::new()
}

#[test]
fn tracks_a_moving_target_without_obstacles() {
    let m = fr3();
    let q0 = ready();
    let start = tip_pose(&m, &q0);
    // A circle of 5 cm radius at 0.1 m/s, after a 0.5 s smooth start.
    let target = move |t: f64| {
        let w = 0.1 / 0.05;
        let s = if t < 0.5 { 0.0 } else { t - 0.5 };
        let ramp = (s / 0.5).min(1.0);
        let a = w * s;
        let off = Vec3::new(0.05 * (a.cos() - 1.0), 0.05 * a.sin(), 0.02 * ramp * a.sin());
        Transform::new(start.rot, start.pos + off)
    };
    let sc = Scenario { q0, duration_s: 6.0, target: &target, obstacles: &no_obstacles };
    for (name, cfg) in modes() {
        let tr = run(&m, cfg, ShapingConfig::default(), &sc);
        assert_limits(&m, &tr, &q0);
        let (pe, re) = (tr.max_pos_err(2.0, 6.0), tr.max_rot_err(2.0, 6.0));
        eprintln!("{name}: steady-state tracking error: {:.3} mm, {:.5} rad", pe * 1e3, re);
        // The horizon extrapolates the target along a straight line over its
        // future knots, which a circle leaves: a looser bound there.
        let bound = if cfg.mode == SolverMode::Horizon { 1.0e-3 } else { 0.5e-3 };
        assert!(pe < bound, "{name}: position error {pe}");
        assert!(re < 0.005, "{name}: rotation error {re}");
    }
}

/// Down to a place pose 9 cm above the table (the demo's), the table a
/// half-space: the hand's spheres end within the collision influence
/// distance but clear of the margin, so nothing is in the way and the pose
/// must be tracked as exactly as in free space.
#[test]
fn tracks_a_place_pose_near_the_table_exactly() {
    let m = fr3();
    let q0 = ready();
    let start = tip_pose(&m, &q0);
    let place = Vec3::new(0.50, 0.25, 0.09);
    let target = move |t: f64| {
        let s = (t / 2.5).clamp(0.0, 1.0);
        let a = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s);
        Transform::new(start.rot, start.pos + (place - start.pos) * a)
    };
    let table = Primitive::HalfSpace(rt_core::geometry::HalfSpace { normal: Vec3::z(), offset: 0.0 });
    let obstacles = move |_t: f64| buffer(&[(0, table, Vec3::zeros())]);
    let sc = Scenario { q0, duration_s: 5.0, target: &target, obstacles: &obstacles };
    for (name, cfg) in modes() {
        let tr = run(&m, cfg, ShapingConfig::default(), &sc);
        assert_limits(&m, &tr, &q0);
        let pe = tr.max_pos_err(4.0, 5.0);
        let min_c = tr.min_clearance();
        eprintln!("{name}: at the place pose: error {:.4} mm, min clearance {:.1} mm", pe * 1e3, min_c * 1e3);
        assert!(min_c < cfg.collision_influence_m, "{name}: the table is not within the influence ({min_c})");
        assert!(min_c >= cfg.collision_margin_m - 0.001, "{name}: clearance {min_c}");
        assert!(pe < 0.5e-3, "{name}: error {pe} at a pose clear of the table");
    }
}

fn buffer(obs: &[(u32, Primitive, Vec3)]) -> ObstacleBuffer {
    let mut b = ObstacleBuffer::new();
    for (id, p, v) in obs {
        b.push(Obstacle { id: *id, primitive: *p, velocity: *v }).unwrap();
    }
    b
}

/// Two targets 0.5 m apart along y, a box standing across the straight path.
#[test]
fn detours_around_a_static_box_and_reaches_the_goal() {
    for (name, cfg) in modes() {
        detour_around_a_static_box(name, cfg);
    }
}

fn detour_around_a_static_box(name: &str, cfg: SolverConfig) {
    let m = fr3();
    let q0 = ready();
    let start = tip_pose(&m, &q0);
    let a = Transform::new(start.rot, Vec3::new(0.45, -0.25, 0.30));
    let b = Transform::new(start.rot, Vec3::new(0.45, 0.25, 0.30));
    let boxed = Primitive::Box(Box3 {
        center: Vec3::new(0.45, 0.0, 0.20),
        half_extents: Vec3::new(0.06, 0.03, 0.10),
        rot: Mat3::identity(),
    });
    let obstacles = move |_t: f64| buffer(&[(1, boxed, Vec3::zeros())]);
    // First settle at A, then switch to B at t = 2 s.
    let target = move |t: f64| if t < 2.0 { a } else { b };
    let sc = Scenario { q0, duration_s: 8.0, target: &target, obstacles: &obstacles };
    let tr = run(&m, cfg, ShapingConfig::default(), &sc);
    assert_limits(&m, &tr, &q0);
    let min_c = tr.min_clearance();
    let peak_z = tr.tip.iter().map(|p| p.z).fold(f64::MIN, f64::max);
    let final_err = *tr.pos_err.last().unwrap();
    eprintln!(
        "{name}: min clearance {:.4} m, peak tip z {:.3} m, final error {:.2} mm",
        min_c,
        peak_z,
        final_err * 1e3
    );
    assert!(min_c >= cfg.collision_margin_m - 0.001, "{name}: clearance {min_c}");
    assert!(peak_z > 0.33, "{name}: the tip went over the box (peak z {peak_z})");
    assert!(final_err < 1e-3, "{name}: reached the goal: {final_err}");
    // Straight through would have collided: the box stands where the arm would pass.
    let mut straight = q0;
    let (q_mid, _) = {
        let mut s = rt_core::optimizer::Solver::new(&m, cfg, &q0).unwrap();
        let mid = Transform::new(start.rot, Vec3::new(0.45, 0.0, 0.30));
        s.solve_ik(&m, &mid, &q0, &ObstacleBuffer::new(), 200, 1e-5, 1e-4)
    };
    straight[..7].copy_from_slice(&q_mid[..7]);
    assert!(clearance(&m, &straight, &obstacles(0.0)) < 0.0, "the box blocks the straight path");
}

/// What the sweeping-sphere run showed.
struct SweepFigures {
    /// First time the tip left the held pose by more than 2 mm, seconds.
    detour_start_s: f64,
    min_clearance_m: f64,
    largest_detour_m: f64,
    final_error_m: f64,
    /// Largest joint acceleration of the emitted samples, rad/s^2.
    peak_acceleration_rad_s2: f64,
}

/// A sphere sweeps across the arm at 0.3 m/s; the arm keeps clear, then
/// returns to the commanded pose.
fn sweeping_sphere(cfg: SolverConfig) -> SweepFigures {
    let m = fr3();
    let q0 = ready();
    let start = tip_pose(&m, &q0);
    let hold = Transform::new(start.rot, start.pos);
    let v = Vec3::new(0.0, 0.3, 0.0);
    let obstacles = move |t: f64| {
        let c = Vec3::new(start.pos.x, -0.6, start.pos.z + 0.05) + v * t;
        buffer(&[(7, Primitive::Sphere(Sphere { center: c, radius: 0.06 }), v)])
    };
    let target = move |_t: f64| hold;
    let sc = Scenario { q0, duration_s: 7.0, target: &target, obstacles: &obstacles };
    let tr = run(&m, cfg, ShapingConfig::default(), &sc);
    assert_limits(&m, &tr, &q0);
    let detour_start_s = tr.t.iter().zip(&tr.pos_err).find(|(_, e)| **e > 2e-3).map_or(f64::INFINITY, |(t, _)| *t);
    let dt = 0.001;
    let mut peak_acc = 0.0f64;
    for k in 2..tr.q_cmd.len() {
        for j in 0..m.dof() {
            let a = (tr.q_cmd[k][j] - 2.0 * tr.q_cmd[k - 1][j] + tr.q_cmd[k - 2][j]) / (dt * dt);
            peak_acc = peak_acc.max(a.abs());
        }
    }
    SweepFigures {
        detour_start_s,
        min_clearance_m: tr.min_clearance(),
        largest_detour_m: tr.max_pos_err(0.0, 7.0),
        final_error_m: tr.max_pos_err(6.5, 7.0),
        peak_acceleration_rad_s2: peak_acc,
    }
}

fn check_sweep(name: &str, cfg: &SolverConfig, f: &SweepFigures) {
    eprintln!(
        "{name}: detour starts at {:.3} s, min clearance {:.4} m, largest detour {:.3} m, error after it passed {:.3} mm, \
         peak joint acceleration {:.3} rad/s^2",
        f.detour_start_s,
        f.min_clearance_m,
        f.largest_detour_m,
        f.final_error_m * 1e3,
        f.peak_acceleration_rad_s2
    );
    assert!(f.largest_detour_m > 0.03, "{name}: the arm moved out of the way ({})", f.largest_detour_m);
    assert!(f.min_clearance_m >= cfg.collision_margin_m - 0.001, "{name}: clearance {}", f.min_clearance_m);
    assert!(f.final_error_m < 0.5e-3, "{name}: returned to the commanded pose: {}", f.final_error_m);
}

#[test]
fn keeps_clear_of_a_sweeping_sphere_and_returns() {
    // Single-step mode (the default) and horizon mode, the same weights.
    let single = SolverConfig::default();
    let s = sweeping_sphere(single);
    check_sweep("single-step", &single, &s);
    let horizon = SolverConfig { mode: SolverMode::Horizon, ..Default::default() };
    let h = sweeping_sphere(horizon);
    check_sweep(&format!("horizon H={}", horizon.horizon.knots), &horizon, &h);
    // The horizon sees the sphere coming: it starts the detour earlier, keeps
    // more clearance, and, its plan starting at the command's velocity with a
    // bounded first-interval acceleration that the shaper follows, evades with
    // lower joint accelerations (single-step mode's shaper saturates its
    // acceleration law, 98 % of the limit, during the evasion).
    assert!(
        h.detour_start_s < s.detour_start_s - 0.02,
        "earlier detour: {:.3} s vs {:.3} s",
        h.detour_start_s,
        s.detour_start_s
    );
    assert!(
        h.min_clearance_m > s.min_clearance_m + 0.002,
        "more clearance: {:.4} m vs {:.4} m",
        h.min_clearance_m,
        s.min_clearance_m
    );
    assert!(
        h.peak_acceleration_rad_s2 < 0.8 * s.peak_acceleration_rad_s2,
        "peak acceleration lower: {:.3} vs {:.3} rad/s^2",
        h.peak_acceleration_rad_s2,
        s.peak_acceleration_rad_s2
    );
}

#[test]
fn unreachable_target_converges_without_oscillation() {
    let m = fr3();
    let q0 = ready();
    let start = tip_pose(&m, &q0);
    let far = Transform::new(start.rot, Vec3::new(1.6, 0.3, 0.5));
    let target = move |_t: f64| far;
    let sc = Scenario { q0, duration_s: 6.0, target: &target, obstacles: &no_obstacles };
    for (name, cfg) in modes() {
        let tr = run(&m, cfg, ShapingConfig::default(), &sc);
        assert_limits(&m, &tr, &q0);
        settles_near(name, &tr);
    }
}

fn settles_near(name: &str, tr: &hil_tests::closed_loop::Trace) {
    // Settled: over the last second the command barely moves.
    let n = tr.q_cmd.len();
    let mut spread = 0.0f64;
    for j in 0..7 {
        let (lo, hi) =
            tr.q_cmd[n - 1000..].iter().map(|q| q[j]).fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(x), b.max(x)));
        spread = spread.max(hi - lo);
    }
    let d_final = (tr.tip[n - 1] - Vec3::new(1.6, 0.3, 0.5)).norm();
    eprintln!("{name}: settled spread {spread:.2e} rad, final distance to the target {d_final:.3} m");
    assert!(spread < 1e-3, "{name}: no oscillation: spread {spread}");
    // Closest reachable: stretched out towards the target (reach ~0.85 m from the shoulder).
    assert!(d_final < 1.6 - 0.85 + 0.1, "{name}: moved as close as it can ({d_final})");
    let first = (tr.tip[0] - Vec3::new(1.6, 0.3, 0.5)).norm();
    assert!(d_final < first - 0.3, "{name}");
}

#[test]
fn joint_velocities_stay_bounded_near_a_singularity() {
    let m = fr3();
    // Nearly straight up (q4 near its upper limit, wrist aligned): a singular neighbourhood.
    let mut q0 = ready();
    q0[..7].copy_from_slice(&[0.0, 0.0, 0.0, -0.2, 0.0, 0.6, 0.785]);
    let start = tip_pose(&m, &q0);
    let target = move |t: f64| {
        let off = Vec3::new(0.02 * (3.0 * t).sin(), 0.03 * (2.0 * t).sin(), 0.01);
        Transform::new(start.rot, start.pos + off)
    };
    let sc = Scenario { q0, duration_s: 4.0, target: &target, obstacles: &no_obstacles };
    for (name, cfg) in modes() {
        let tr = run(&m, cfg, ShapingConfig::default(), &sc);
        let peak =
            check(&m, &tr.q_cmd, 0.001, Some(&q0[..7])).unwrap_or_else(|v| panic!("{name}: limit violated: {v:?}"));
        eprintln!("{name}: peak velocity use near the singularity: {:.3}", peak.velocity);
        assert!(peak.velocity <= cfg.velocity_fraction + 0.05, "{name}: velocity {:.3}", peak.velocity);
    }
}

#[test]
fn static_clearance_helper_sees_a_collision() {
    // The brute-force oracle itself: a sphere on the hand is a collision.
    let m = fr3();
    let q = ready();
    let tip = tip_pose(&m, &q);
    let b = buffer(&[(1, Primitive::Sphere(Sphere { center: tip.pos, radius: 0.02 }), Vec3::zeros())]);
    assert!(clearance(&m, &q, &b) < 0.0);
}
