//! Re-seeding the core from batched IK (`rt_core::reseed`, `teleop_gpu_ik::reseed`):
//! a closed loop where the suggestion gets the arm to a far, twisted target sooner,
//! the no-suggestion run equal bit for bit to a run without the feature,
//! invalid suggestions ignored and counted.

use hil_tests::closed_loop::{fr3, ready, tip_pose};
use hil_tests::core_sim::CoreSim;
use rt_core::control_core::CoreConfig;
use rt_core::math::pose_error;
use rt_core::math::{rot_from_axis_angle, Transform, Vec3};
use rt_core::model::RobotModel;
use rt_core::reseed::{IkRequest, IkSuggestion, RequestReason, SuggestionSource, SuggestionVerdict};
use rt_core::supervisor::SupervisorState;
use teleop_gpu_ik::reseed::{ReseedSolver, ReseedWorkerConfig};
use teleop_gpu_ik::BackendChoice;

/// Engage at the arm's pose (deadman released, then held) until Tracking.
fn engage(sim: &mut CoreSim, m: &RobotModel) {
    let start = tip_pose(m, sim.core.last_command());
    for k in 0..400 {
        sim.send_operator(&start, k >= 20, false);
        if sim.step().decision.state == SupervisorState::Tracking {
            return;
        }
    }
    panic!("did not engage");
}

/// The jump: 10 cm lower, twisted 170 degrees about the tool axis. The
/// shorter rotation drives joint 7 (ready: pi/4) into its upper limit
/// (3.0159 rad) 42 degrees short; the local solver then has to wind the rest
/// of the arm round, while the batched answer goes the other way round.
fn trap_target(m: &RobotModel) -> Transform {
    let start = tip_pose(m, &ready());
    let twist = rot_from_axis_angle(&Vec3::new(0.0, 0.0, 1.0), 170f64.to_radians());
    Transform::new(start.rot * twist, start.pos + Vec3::new(0.0, 0.0, -0.1))
}

struct Run {
    /// First time (s after the jump) with the tip within 1 cm and 0.02 rad; `None`: never.
    reached_s: Option<f64>,
    final_pos_err_m: f64,
    final_rot_err_rad: f64,
    requests: Vec<IkRequest>,
    commands: Vec<Vec<f64>>,
    accepted: u64,
}

/// Track the trap target for `cycles`; with `solver`, answer each request
/// after `latency` cycles, as the worker thread would.
fn run(mut cfg: CoreConfig, mut solver: Option<&mut ReseedSolver>, latency: u64, cycles: u64) -> Run {
    let m = fr3();
    // No perception in this scene (the supervisor would wait for it).
    cfg.supervisor.perception_required = false;
    let mut sim = CoreSim::new(&m, cfg, &ready());
    engage(&mut sim, &m);
    let target = trap_target(&m);
    let t0 = sim.cycle;
    let mut pending: Option<(u64, IkRequest)> = None;
    let mut requests = Vec::new();
    let mut reached_s = None;
    for _ in 0..cycles {
        if sim.cycle.is_multiple_of(11) {
            sim.send_operator(&target, true, false);
        }
        if let (Some(s), Some((due, req))) = (solver.as_deref_mut(), pending) {
            if sim.cycle >= due {
                sim.suggestion = s.solve(&req, sim.now_ns()).expect("solves");
                pending = None;
            }
        }
        let out = sim.step();
        assert_eq!(out.decision.state, SupervisorState::Tracking, "stays tracking");
        if let Some(r) = out.ik_request {
            requests.push(r);
            pending = Some((sim.cycle + latency, r));
        }
        let (pe, re) = pose_error(&tip_pose(&m, &out.q_cmd), &target);
        if reached_s.is_none() && pe < 0.01 && re < 0.02 {
            reached_s = Some((sim.cycle - t0) as f64 * 1e-3);
        }
    }
    let (pe, re) = pose_error(&tip_pose(&m, sim.core.last_command()), &target);
    Run {
        reached_s,
        final_pos_err_m: pe,
        final_rot_err_rad: re,
        requests,
        commands: sim.commands,
        accepted: sim.core.reseed_stats().accepted(),
    }
}

/// The trap run without and with a CPU worker answering 30 ms after each
/// request, in the solver mode of `cfg`: the suggestion gets the arm there
/// sooner (or at all), and it changed the commands.
fn reseeding_gets_there_sooner(name: &str, cfg: CoreConfig) {
    let m = fr3();
    let mut solver = ReseedSolver::new(&m, ReseedWorkerConfig::new(BackendChoice::Cpu)).expect("cpu solver");
    let without = run(cfg, None, 0, 6000);
    let with = run(cfg, Some(&mut solver), 30, 6000);
    eprintln!(
        "{name} without re-seeding: reached {:?} s, final error {:.4} m / {:.4} rad, {} requests (unanswered)",
        without.reached_s,
        without.final_pos_err_m,
        without.final_rot_err_rad,
        without.requests.len()
    );
    eprintln!(
        "{name} with re-seeding (cpu, answered 30 ms later): reached {:?} s, final error {:.5} m / {:.5} rad, \
         {} requests, {} accepted",
        with.reached_s,
        with.final_pos_err_m,
        with.final_rot_err_rad,
        with.requests.len(),
        with.accepted
    );
    assert_eq!(without.requests[0].reason, RequestReason::TargetJump);
    assert_eq!(without.accepted, 0);
    assert!(with.accepted >= 1);
    let t_with = with.reached_s.expect("re-seeded run reaches the target");
    // Without the suggestion it takes longer (or never gets there).
    if let Some(t_without) = without.reached_s {
        assert!(t_with + 0.2 < t_without, "{name}: re-seeding {t_with} s is not sooner than {t_without} s");
    }
    assert!(with.final_pos_err_m < 0.01 && with.final_rot_err_rad < 0.02);
    // The suggestion changed the commands (it was not only counted).
    assert_ne!(with.commands, without.commands);
}

#[test]
fn a_suggestion_gets_the_arm_to_a_far_twisted_target_sooner() {
    reseeding_gets_there_sooner("single-step", CoreConfig::default());
}

#[test]
fn a_suggestion_steers_the_horizon_optimizer_too() {
    // The same trap in horizon mode: the suggestion is blended into every
    // knot of the plan and guides its posture term.
    let mut cfg = CoreConfig::default();
    cfg.solver.mode = rt_core::optimizer::SolverMode::Horizon;
    reseeding_gets_there_sooner("horizon H=8", cfg);
}

#[test]
fn no_suggestion_ever_gives_the_commands_of_a_core_without_reseeding() {
    let mut off = CoreConfig::default();
    off.reseed.enabled = false;
    let a = run(CoreConfig::default(), None, 0, 1500);
    let b = run(off, None, 0, 1500);
    assert!(!a.requests.is_empty(), "requests were made");
    assert!(b.requests.is_empty(), "no requests when off");
    assert_eq!(a.commands.len(), b.commands.len());
    for (k, (x, y)) in a.commands.iter().zip(&b.commands).enumerate() {
        for j in 0..x.len() {
            assert_eq!(x[j].to_bits(), y[j].to_bits(), "cycle {k} joint {j}");
        }
    }
}

#[test]
fn invalid_suggestions_are_ignored_and_counted() {
    let m = fr3();
    let mut cfg = CoreConfig::default();
    cfg.supervisor.perception_required = false;
    let mut sim = CoreSim::new(&m, cfg, &ready());
    engage(&mut sim, &m);
    let target = trap_target(&m);
    sim.send_operator(&target, true, false);
    let req = loop {
        if let Some(r) = sim.step().ik_request {
            break r;
        }
        assert!(sim.cycle < 2000, "no request");
    };
    let mut solver = ReseedSolver::new(&m, ReseedWorkerConfig::new(BackendChoice::Cpu)).expect("cpu solver");
    let good = solver.solve(&req, sim.now_ns()).expect("solves").expect("an answer");
    assert_eq!(good.source, SuggestionSource::Cpu);
    let offer = |sim: &mut CoreSim, s: IkSuggestion| {
        sim.suggestion = Some(s);
        sim.step().suggestion_verdict
    };
    let mut wrong = good;
    wrong.request_id += 7;
    assert_eq!(offer(&mut sim, wrong), Some(SuggestionVerdict::WrongId));
    let mut nan = good;
    nan.q[2] = f64::NAN;
    nan.stamp_ns += 1;
    assert_eq!(offer(&mut sim, nan), Some(SuggestionVerdict::NonFinite));
    // Rejections other than a wrong id answer the request; ask again for the rest.
    let stats = *sim.core.reseed_stats();
    assert_eq!((stats.rejected_wrong_id, stats.rejected_non_finite, stats.accepted()), (1, 1, 0));
    assert!(sim.core.reseed_stats().requests >= 1);
    // A fresh core for each remaining kind, each with its own request.
    type Spoil = fn(&mut IkSuggestion, &RobotModel);
    let cases: [(&str, Spoil, SuggestionVerdict); 3] = [
        ("out of limits", |s, m| s.q[6] = m.joints()[6].limits.q_max + 0.1, SuggestionVerdict::OutOfLimits),
        ("stale", |s, _| s.stamp_ns = 0, SuggestionVerdict::Stale),
        ("poor fit", |s, _| s.position_error_m = 0.05, SuggestionVerdict::PoorFit),
    ];
    for (name, spoil, want) in cases {
        let mut cfg = CoreConfig::default();
        cfg.supervisor.perception_required = false;
        let mut sim = CoreSim::new(&m, cfg, &ready());
        engage(&mut sim, &m);
        sim.send_operator(&target, true, false);
        let req = loop {
            if let Some(r) = sim.step().ik_request {
                break r;
            }
        };
        let mut s = solver.solve(&req, sim.now_ns()).expect("solves").expect("an answer");
        spoil(&mut s, &m);
        sim.suggestion = Some(s);
        let out = sim.step();
        assert_eq!(out.suggestion_verdict, Some(want), "{name}");
        assert_eq!(sim.core.reseed_stats().rejected(), 1, "{name}: counted");
        assert_eq!(sim.core.reseed_stats().accepted(), 0, "{name}");
        // Offered again: a duplicate, not counted twice.
        sim.suggestion = Some(s);
        assert_eq!(sim.step().suggestion_verdict, Some(SuggestionVerdict::Duplicate), "{name}");
        assert_eq!(sim.core.reseed_stats().rejected(), 1, "{name}: counted once");
    }
    // Stale by age: an answer later than the suggestion timeout after its request.
    let mut cfg = CoreConfig::default();
    cfg.supervisor.perception_required = false;
    let mut sim = CoreSim::new(&m, cfg, &ready());
    engage(&mut sim, &m);
    sim.send_operator(&target, true, false);
    let req = loop {
        if let Some(r) = sim.step().ik_request {
            break r;
        }
    };
    let s = solver.solve(&req, sim.now_ns()).expect("solves").expect("an answer");
    for _ in 0..(cfg.reseed.suggestion_timeout_ns / hil_tests::core_sim::PERIOD_NS + 1) {
        sim.step();
    }
    let mut late = s;
    late.stamp_ns = sim.now_ns();
    sim.suggestion = Some(late);
    assert_eq!(sim.step().suggestion_verdict, Some(SuggestionVerdict::Stale));
}

#[test]
fn a_recording_with_suggestions_replays_bit_for_bit_without_a_gpu() {
    use rt_core::telemetry::CycleRecord;
    use teleop_recording::{replay, Recorder};
    let m = teleop::demo::demo_model().expect("model");
    let mut cfg = CoreConfig::default();
    cfg.supervisor.perception_required = false;
    let q0 = ready();
    let mut sim = CoreSim::new(&m, cfg, &q0);
    let dir = std::env::temp_dir().join(format!("teleop-reseed-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("reseed.mcap");
    let mut rec = Recorder::create(&path, &m, "fr3", &q0, &cfg).expect("recorder");
    let mut solver = ReseedSolver::new(&m, ReseedWorkerConfig::new(BackendChoice::Cpu)).expect("cpu solver");
    let start = tip_pose(&m, &q0);
    let target = trap_target(&m);
    let mut pending: Option<(u64, IkRequest)> = None;
    let mut records = Vec::new();
    for k in 0..3000u64 {
        let t = if k < 300 { start } else { target };
        if k.is_multiple_of(11) {
            sim.send_operator(&t, k >= 20, false);
        }
        if let Some((due, req)) = pending {
            if sim.cycle >= due {
                sim.suggestion = solver.solve(&req, sim.now_ns()).expect("solves");
                pending = None;
            }
        }
        let (now, op, robot, obs_seq) = (sim.now_ns(), sim.operator, sim.robot, sim.obstacles.seq);
        let out = sim.step();
        if let Some(r) = out.ik_request {
            pending = Some((sim.cycle + 25, r));
        }
        let r = CycleRecord::new(k, now, op.as_ref(), robot.as_ref(), obs_seq, false, &out);
        rec.cycle(&r).expect("record");
        records.push(r);
    }
    rec.finish().expect("finish");
    let accepted = records.iter().filter(|r| r.suggestion_verdict == Some(SuggestionVerdict::Accepted)).count();
    let requests = records.iter().filter(|r| r.ik_request.is_some()).count();
    eprintln!("recorded: {requests} requests, {accepted} accepted suggestions");
    assert!(accepted >= 1, "suggestions arrived and were blended in");
    let bytes = std::fs::read(&path).unwrap();
    let result = replay(&bytes).expect("replays");
    assert_eq!(result.cycles, 3000);
    assert_eq!(result.first_divergence, None, "replay reproduces every command bit for bit");
    // The suggestions matter: the same inputs without them give other commands.
    let mut stripped = CoreSim::new(&m, cfg, &q0);
    stripped.record = false;
    let mut differs = false;
    for r in &records {
        stripped.operator = r.operator;
        stripped.robot = r.robot;
        let out = stripped.step();
        differs |= (0..m.dof()).any(|j| out.q_cmd[j].to_bits() != r.q_cmd[j].to_bits());
    }
    assert!(differs, "without the recorded suggestions the commands differ");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn entering_the_safe_posture_requests_once() {
    let m = fr3();
    let mut cfg = CoreConfig::default();
    cfg.supervisor.perception_required = false;
    let mut sim = CoreSim::new(&m, cfg, &ready());
    engage(&mut sim, &m);
    // The operator goes silent: Hold after 100 ms, SafePosture after 1 s.
    let mut requests = Vec::new();
    let mut entered = None;
    for _ in 0..2500 {
        let out = sim.step();
        if entered.is_none() && out.decision.state == SupervisorState::SafePosture {
            entered = Some(sim.cycle - 1);
        }
        if let Some(r) = out.ik_request {
            requests.push((sim.cycle - 1, r));
        }
    }
    let entered = entered.expect("reached SafePosture");
    assert_eq!(requests.len(), 1, "one request: {requests:?}");
    let (at, r) = requests[0];
    assert_eq!(r.reason, RequestReason::SafePosture);
    assert_eq!(at, entered, "requested on entry");
    // The request's target is the safe posture's tip pose.
    let (pe, re) = pose_error(&r.target(), &tip_pose(&m, &cfg.safe_q));
    assert!(pe < 1e-9 && re < 1e-6, "{pe} {re}");
    // Unanswered, given up after the request timeout (not repeated: the state still has no new reason).
    assert_eq!(sim.core.reseed_stats().timeouts, 1);
}
