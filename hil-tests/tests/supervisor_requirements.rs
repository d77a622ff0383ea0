//! Every supervisor requirement (SUP-01 .. SUP-09) exercised through the full
//! control core, each measured against its bound in cycles; every command
//! sequence also passes the independent limit checker.

use hil_tests::closed_loop::{clearance, fr3, ready, tip_pose};
use hil_tests::core_sim::{CoreSim, PERIOD_NS};
use hil_tests::limit_check::check;
use rt_core::clock::Clock;
use rt_core::control_core::{CoreConfig, RobotState};
use rt_core::geometry::{Primitive, Sphere};
use rt_core::math::{Transform, Vec3};
use rt_core::model::RobotModel;
use rt_core::obstacles::{Obstacle, ObstacleBuffer};
use rt_core::optimizer::{SolverConfig, SolverMode};
use rt_core::supervisor::{Reason, SupervisorState as S};
use std::cell::Cell;

/// Both solver modes: every requirement holds in each.
const MODES: [SolverMode; 2] = [SolverMode::SingleStep, SolverMode::Horizon];

/// The default core in `mode`.
fn cfg_in(mode: SolverMode) -> CoreConfig {
    let mut c = CoreConfig::default();
    c.solver.mode = mode;
    c
}

fn cfg_no_perception(mode: SolverMode) -> CoreConfig {
    let mut c = cfg_in(mode);
    c.supervisor.perception_required = false;
    c
}

/// A sim engaged in Tracking at the ready pose.
fn engaged(m: &RobotModel, cfg: CoreConfig) -> (CoreSim, Transform) {
    let q0 = ready();
    let mut sim = CoreSim::new(m, cfg, &q0);
    let pose = tip_pose(m, &q0);
    // Deadman must be seen released first, then pressed; perception publishes (nothing in view).
    sim.send_operator(&pose, false, false);
    sim.send_obstacles(ObstacleBuffer::new());
    sim.step();
    for _ in 0..5 {
        sim.send_operator(&pose, true, false);
        sim.send_obstacles(ObstacleBuffer::new());
        sim.step();
    }
    assert_eq!(sim.core.state(), S::Tracking);
    (sim, pose)
}

fn limits_ok(m: &RobotModel, sim: &CoreSim) {
    let q0 = ready();
    check(m, &sim.commands, 0.001, Some(&q0[..7])).unwrap_or_else(|v| panic!("limit violated: {v:?}"));
}

/// Cycles from the first cycle that can see the stimulus to the state.
fn cycles_until(sim: &mut CoreSim, state: S, max: u32, mut each: impl FnMut(&mut CoreSim)) -> u32 {
    for k in 0..max {
        each(sim);
        let out = sim.step();
        if out.decision.state == state {
            return k + 1;
        }
    }
    panic!("never reached {state:?} within {max} cycles (now {:?})", sim.core.state());
}

#[test]
fn sup01_deadman_release_and_clutch_open_hold_within_one_cycle() {
    for mode in MODES {
        eprintln!("{mode:?}");
        let m = fr3();
        let (mut sim, pose) = engaged(&m, cfg_no_perception(mode));
        let n = cycles_until(&mut sim, S::Hold, 10, |s| s.send_operator(&pose, false, false));
        assert_eq!(n, 1, "SUP-01 deadman: {n} cycles");
        let (mut sim, pose) = engaged(&m, cfg_no_perception(mode));
        let n = cycles_until(&mut sim, S::Hold, 10, |s| s.send_operator(&pose, true, true));
        assert_eq!(n, 1, "SUP-01 clutch: {n} cycles");
        // The target is frozen: moving the controller while held does not move the arm.
        let before = tip_pose(&m, sim.core.last_command());
        let mut moved = pose;
        moved.pos.x += 0.1;
        for _ in 0..300 {
            sim.send_operator(&moved, true, true);
            sim.step();
        }
        let after = tip_pose(&m, sim.core.last_command());
        assert!((after.pos - before.pos).norm() < 1e-4, "held arm moved {}", (after.pos - before.pos).norm());
        limits_ok(&m, &sim);
    }
}

#[test]
fn sup01_hold_keeps_collision_avoidance_active_and_returns_after_the_obstacle() {
    for mode in MODES {
        eprintln!("{mode:?}");
        let m = fr3();
        let (mut sim, pose) = engaged(&m, cfg_no_perception(mode));
        sim.send_operator(&pose, false, false);
        sim.step();
        assert_eq!(sim.core.state(), S::Hold);
        let held = tip_pose(&m, sim.core.last_command());
        let v = Vec3::new(0.0, 0.3, 0.0);
        let mut min_c = f64::INFINITY;
        for k in 0..6000 {
            let t = k as f64 * 1e-3;
            let c = Vec3::new(held.pos.x, -0.6, held.pos.z + 0.05) + v * t;
            let mut b = ObstacleBuffer::new();
            b.push(Obstacle { id: 1, primitive: Primitive::Sphere(Sphere { center: c, radius: 0.06 }), velocity: v })
                .unwrap();
            sim.send_obstacles(b);
            sim.send_operator(&pose, false, false);
            let out = sim.step();
            min_c = min_c.min(clearance(&m, &out.q_cmd, &sim.obstacles));
        }
        let back = tip_pose(&m, sim.core.last_command());
        eprintln!("hold: min clearance {min_c:.4} m, back within {:.3} mm", (back.pos - held.pos).norm() * 1e3);
        assert!(min_c >= 0.03 - 0.001, "clearance {min_c}");
        assert!((back.pos - held.pos).norm() < 1e-3, "returned to the held pose");
        assert_eq!(sim.core.state(), S::Hold);
        limits_ok(&m, &sim);
    }
}

#[test]
fn sup02_sup03_input_timeouts_hold_then_safe_posture() {
    for mode in MODES {
        eprintln!("{mode:?}");
        let m = fr3();
        let mut cfg = cfg_no_perception(mode);
        // A safe posture away from the start, to see the motion.
        cfg.safe_q[0] = 0.4;
        let (mut sim, _pose) = engaged(&m, cfg);
        let last = sim.now_ns() - PERIOD_NS; // stamp of the last sample
        let mut hold_at = None;
        let mut safe_at = None;
        for _ in 0..1500 {
            let out = sim.step();
            let age = sim.now_ns() - PERIOD_NS - last;
            if let Some(t) = out.decision.transition {
                match t.reason {
                    Reason::InputTimeout => hold_at = Some(age),
                    Reason::InputLost => safe_at = Some(age),
                    _ => {}
                }
            }
        }
        let (h, s) = (hold_at.expect("SUP-02 fired"), safe_at.expect("SUP-03 fired"));
        eprintln!("SUP-02 at input age {} ms, SUP-03 at {} ms", h / 1_000_000, s / 1_000_000);
        assert!(h > 100_000_000 && h <= 100_000_000 + PERIOD_NS, "SUP-02 within one cycle of 100 ms: {h}");
        assert!(s > 1_000_000_000 && s <= 1_000_000_000 + PERIOD_NS, "SUP-03 within one cycle of 1 s: {s}");
        // It moves to the safe posture.
        for _ in 0..8000 {
            sim.step();
        }
        let q = sim.core.last_command();
        assert!((q[0] - 0.4).abs() < 0.01, "reached the safe posture (q1 = {})", q[0]);
        assert_eq!(sim.core.state(), S::SafePosture);
        limits_ok(&m, &sim);
    }
}

#[test]
fn sup04_stale_perception_slows_then_holds() {
    for mode in MODES {
        eprintln!("{mode:?}");
        let m = fr3();
        let (mut sim, pose) = engaged(&m, cfg_in(mode));
        let last = sim.obstacles.stamp_ns;
        let (mut slow_at, mut hold_at) = (None, None);
        for _ in 0..700 {
            sim.send_operator(&pose, true, false);
            let out = sim.step();
            let age = sim.now_ns() - PERIOD_NS - last;
            if out.decision.perception_slow && slow_at.is_none() {
                assert_eq!(out.decision.speed_scale, 0.25);
                slow_at = Some(age);
            }
            if out.decision.transition.map(|t| t.reason) == Some(Reason::PerceptionStale) {
                hold_at = Some(age);
            }
        }
        let (s, h) = (slow_at.expect("SUP-04a fired"), hold_at.expect("SUP-04b fired"));
        assert!(s > 150_000_000 && s <= 150_000_000 + PERIOD_NS, "SUP-04a: {s}");
        assert!(h > 500_000_000 && h <= 500_000_000 + PERIOD_NS, "SUP-04b: {h}");
        assert_eq!(sim.core.state(), S::Hold);
        limits_ok(&m, &sim);
    }
}

/// A clock that advances 1 ms per reading: every solve overruns its budget.
struct RacingClock(Cell<u64>);
impl Clock for RacingClock {
    fn now_ns(&self) -> u64 {
        self.0.set(self.0.get() + 1_000_000);
        self.0.get()
    }
}

#[test]
fn sup05_overrun_stops_within_limits_in_the_same_cycle() {
    for mode in MODES {
        eprintln!("{mode:?}");
        let m = fr3();
        let (mut sim, pose) = engaged(&m, cfg_no_perception(mode));
        // Get the arm moving.
        let mut far = pose;
        far.pos.y += 0.2;
        for _ in 0..300 {
            sim.send_operator(&far, true, false);
            sim.step();
        }
        let clock = RacingClock(Cell::new(0));
        let q_before = sim.commands[sim.commands.len() - 1].clone();
        let q_before2 = sim.commands[sim.commands.len() - 2].clone();
        let v_before: f64 = (0..7).map(|i| (q_before[i] - q_before2[i]).abs()).fold(0.0, f64::max) / 1e-3;
        assert!(v_before > 0.05, "moving before the overrun ({v_before} rad/s)");
        sim.send_operator(&far, true, false);
        let out = sim.step_with_clock(&clock);
        assert!(out.solver_fallback, "SUP-05 in the same cycle: {:?}", out.report);
        for _ in 0..1500 {
            sim.send_operator(&far, true, false);
            let out = sim.step_with_clock(&clock);
            assert!(out.solver_fallback);
        }
        let n = sim.commands.len();
        let v_after: f64 =
            (0..7).map(|i| (sim.commands[n - 1][i] - sim.commands[n - 2][i]).abs()).fold(0.0, f64::max) / 1e-3;
        assert!(v_after < 1e-9, "came to rest ({v_after} rad/s)");
        limits_ok(&m, &sim);
    }
}

#[test]
fn sup05_non_finite_solver_input_stops_in_the_same_cycle() {
    for mode in MODES {
        eprintln!("{mode:?}");
        use rt_core::clock::NoClock;
        use rt_core::controller::{Controller, UpdateMode};
        use rt_core::optimizer::SolveStatus;
        let m = fr3();
        let cfg = cfg_in(mode);
        let q0 = ready();
        let mut c = Controller::new(&m, cfg.solver, cfg.shaping, &q0).unwrap();
        let mut bad = tip_pose(&m, &q0);
        bad.pos.x = f64::NAN;
        c.update(&m, &bad, &ObstacleBuffer::new(), 1.0, UpdateMode::Track, &NoClock);
        let out = c.update(&m, &bad, &ObstacleBuffer::new(), 1.0, UpdateMode::Track, &NoClock);
        assert_eq!(out.report.unwrap().status, SolveStatus::NonFinite);
        assert!(out.q_cmd.iter().all(|v| v.is_finite()));
        assert_eq!(&out.q_cmd[..7], &q0[..7], "a stop at rest stays put");
    }
}

#[test]
fn sup06_missing_or_inconsistent_state_faults_within_one_cycle_and_sup09_latches() {
    for mode in MODES {
        eprintln!("{mode:?}");
        let m = fr3();
        // Missing: the plant stops publishing.
        let (mut sim, pose) = engaged(&m, cfg_no_perception(mode));
        sim.plant_publishes = false;
        let last = sim.robot.unwrap().stamp_ns;
        let mut fault_age = None;
        for _ in 0..20 {
            sim.send_operator(&pose, true, false);
            let out = sim.step();
            if out.decision.transition.map(|t| t.reason) == Some(Reason::StateMissing) {
                fault_age = Some(sim.now_ns() - PERIOD_NS - last);
            }
        }
        let a = fault_age.expect("SUP-06 missing fired");
        assert!(a > 3_000_000 && a <= 3_000_000 + PERIOD_NS, "SUP-06 within one cycle of 3 ms: {a}");
        assert_eq!(sim.core.state(), S::Fault);
        // Inconsistent: a measured position far from the command.
        let (mut sim, pose) = engaged(&m, cfg_no_perception(mode));
        let mut q = *sim.core.last_command();
        q[3] += 0.2;
        sim.plant_publishes = false;
        sim.robot = Some(RobotState::at_rest(sim.now_ns(), q));
        let out = sim.step();
        assert_eq!(out.decision.state, S::Fault, "SUP-06 inconsistent in the same cycle");
        assert!(out.decision.stop);
        // SUP-09: latched even when the state is good again and the operator engages.
        sim.plant_publishes = true;
        for _ in 0..200 {
            sim.send_operator(&pose, true, false);
            sim.step();
        }
        assert_eq!(sim.core.state(), S::Fault);
        limits_ok(&m, &sim);
        let q = *sim.core.last_command();
        assert_eq!(sim.core.reset_fault(&q).map(|t| t.to), Some(S::Idle));
        // A NaN measured state is inconsistent too.
        let (mut sim, _) = engaged(&m, cfg_no_perception(mode));
        let mut q = *sim.core.last_command();
        q[0] = f64::NAN;
        sim.plant_publishes = false;
        sim.robot = Some(RobotState::at_rest(sim.now_ns(), q));
        assert_eq!(sim.step().decision.state, S::Fault);
    }
}

#[test]
fn sup07_reengage_only_when_the_operator_pose_is_close() {
    for mode in MODES {
        eprintln!("{mode:?}");
        let m = fr3();
        let (mut sim, pose) = engaged(&m, cfg_no_perception(mode));
        sim.send_operator(&pose, false, false);
        sim.step();
        assert_eq!(sim.core.state(), S::Hold);
        let mut far = pose;
        far.pos.x += 0.10;
        for _ in 0..100 {
            sim.send_operator(&far, true, false);
            sim.step();
        }
        assert_eq!(sim.core.state(), S::Hold, "a far operator pose does not re-engage");
        let mut near = pose;
        near.pos.x += 0.01;
        sim.send_operator(&near, true, false);
        sim.step();
        assert_eq!(sim.core.state(), S::Tracking, "a close pose re-engages at once");
        // An invalid sample is rejected and counted, never reaches the solver.
        let mut s = sim.operator.unwrap();
        s.seq += 100;
        s.quaternion_xyzw = [0.0, 0.0, 0.0, 2.0];
        sim.operator = Some(s);
        assert!(sim.step().operator_rejected);
        limits_ok(&m, &sim);
    }
}

#[test]
fn sup08_watchdog_fault_latches_within_one_cycle() {
    for mode in MODES {
        eprintln!("{mode:?}");
        let m = fr3();
        let (mut sim, pose) = engaged(&m, cfg_no_perception(mode));
        sim.watchdog_fault = true;
        sim.send_operator(&pose, true, false);
        let out = sim.step();
        assert_eq!(out.decision.state, S::Fault);
        assert_eq!(out.decision.transition.map(|t| t.reason), Some(Reason::Watchdog));
    }
}

#[test]
fn determinism_same_timed_inputs_give_bit_identical_commands() {
    determinism(CoreConfig::default());
}

#[test]
fn determinism_in_horizon_mode() {
    let solver = SolverConfig { mode: SolverMode::Horizon, ..Default::default() };
    determinism(CoreConfig { solver, ..Default::default() });
}

fn determinism(cfg: CoreConfig) {
    let m = fr3();
    let run = || {
        let (mut sim, pose) = engaged(&m, cfg);
        let mut out = Vec::new();
        for k in 0..3000u64 {
            let t = k as f64 * 1e-3;
            let mut target = pose;
            target.pos += Vec3::new(0.05 * (2.0 * t).sin(), 0.04 * (1.3 * t).cos() - 0.04, 0.02 * t.sin());
            let deadman = !(1000..1200).contains(&k);
            sim.send_operator(&target, deadman, false);
            if k % 33 == 0 {
                let mut b = ObstacleBuffer::new();
                let c = Vec3::new(0.5, -0.4 + 0.3 * t, 0.5);
                b.push(Obstacle {
                    id: 3,
                    primitive: Primitive::Sphere(Sphere { center: c, radius: 0.05 }),
                    velocity: Vec3::new(0.0, 0.3, 0.0),
                })
                .unwrap();
                sim.send_obstacles(b);
            }
            let o = sim.step();
            out.extend(o.q_cmd.iter().map(|v| v.to_bits()));
        }
        out
    };
    let a = run();
    let b = run();
    assert_eq!(a.len(), b.len());
    assert!(a == b, "first divergence at value {}", a.iter().zip(&b).position(|(x, y)| x != y).unwrap());
}
