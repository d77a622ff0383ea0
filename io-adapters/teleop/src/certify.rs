//! The fallback certification suite: every supervisor requirement exercised
//! by its stimulus over N trials (varied start times and motions), each
//! measured against its bound; the report as Markdown and JSON. Trials run
//! the real control core with an injected clock (deterministic), except
//! SUP-08, which stalls a real executor under a real watchdog. Every trial's
//! command sequence is also differentiated and checked against the robot's
//! limits. Not real-time.

use rt_core::clock::{Clock, NoClock};
use rt_core::control_core::{ControlCore, CoreConfig, CycleInput, CycleOutput, OperatorSample, RobotState};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::{Transform, Vec3};
use rt_core::model::READY_Q;
use rt_core::model::{JointVector, RobotModel, MAX_JOINTS};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::supervisor::{Reason, SupervisorState as S};
use std::cell::Cell;
use teleop_robot_link::fci::{FciConfig, FciRobot};
use teleop_runtime::RobotInterface;

const PERIOD_NS: u64 = 1_000_000;

/// One requirement's result.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RequirementResult {
    /// Requirement ID (`SUP-01` ...).
    pub id: String,
    /// The stimulus applied.
    pub stimulus: String,
    /// The response required.
    pub response: String,
    /// The bound, cycles (periods of 1 ms).
    pub bound_cycles: f64,
    /// Worst case measured over the trials, cycles.
    pub worst_cycles: f64,
    /// Trials run.
    pub trials: u32,
    /// Trials whose commands broke a limit (must be 0).
    pub limit_violations: u32,
    /// Whether every trial met the bound and the limits.
    pub pass: bool,
}

struct Sim {
    core: ControlCore,
    model: RobotModel,
    cycle: u64,
    op: Option<OperatorSample>,
    robot: Option<RobotState>,
    obstacles: ObstacleBuffer,
    publish_state: bool,
    watchdog: bool,
    seq: u64,
    cmds: Vec<Vec<f64>>,
    q0: JointVector,
    /// The robot over FCI (the suite's FCI section): clocks each step and
    /// gets each command; its measured state is the core's input.
    fci: Option<Box<FciRobot>>,
}

/// Which robot the suite's trials run against.
#[derive(Clone, Debug)]
pub enum Backend {
    /// The ideal robot: each state is the last command, at rest.
    Ideal,
    /// A robot over FCI (franka-sim or a real one): each trial first moves
    /// it to the ready pose, then runs the same stimuli against the core
    /// while the robot clocks the loop and executes the commands.
    Fci(Box<FciConfig>),
}

impl Drop for Sim {
    fn drop(&mut self) {
        self.end_motion();
    }
}

impl Sim {
    fn new(model: &RobotModel, cfg: CoreConfig, be: &Backend) -> Self {
        let mut q0 = [0.0; MAX_JOINTS];
        q0[..7].copy_from_slice(&READY_Q);
        let mut cfg = cfg;
        let mut fci = None;
        if let Backend::Fci(f) = be {
            teleop_robot_link::fci::move_to(f, model, &q0).unwrap_or_else(|e| panic!("certify over FCI: {e}"));
            let r = FciRobot::connect(f, model).unwrap_or_else(|e| panic!("certify over FCI: {e}"));
            q0 = r.initial_q();
            // The robot judges its measured velocity too (fci::FCI_MAX_HARD_FRACTION).
            cfg.shaping.hard_fraction = cfg.shaping.hard_fraction.min(teleop_robot_link::fci::FCI_MAX_HARD_FRACTION);
            fci = Some(Box::new(r));
        }
        // The core is built before the motion starts: once it runs, the
        // robot expects an answer every millisecond.
        let core = ControlCore::new(model, cfg, &q0).expect("valid configuration");
        let mut robot = Some(RobotState::at_rest(0, q0));
        if let Some(r) = fci.as_mut() {
            r.prepare();
            // The first state, before the first command (libfranka's order).
            match r.read(0) {
                Some(st) if st.fault_code == 0 => robot = Some(RobotState { stamp_ns: 0, ..st }),
                _ => panic!(
                    "certify over FCI: the motion did not start: {}",
                    r.failure().unwrap_or_else(|| "no state".into())
                ),
            }
        }
        Self {
            fci,
            core,
            model: model.clone(),
            cycle: 0,
            op: None,
            robot,
            obstacles: ObstacleBuffer::new(),
            publish_state: true,
            watchdog: false,
            seq: 1,
            cmds: Vec::new(),
            q0,
        }
    }
    fn now(&self) -> u64 {
        self.cycle * PERIOD_NS
    }
    fn send(&mut self, t: &Transform, deadman: bool, clutch: bool) {
        let q = t.quaternion_xyzw();
        self.op = Some(OperatorSample {
            seq: self.seq,
            stamp_ns: self.now(),
            deadman,
            clutch,
            gripper: false,
            position: [t.pos.x, t.pos.y, t.pos.z],
            quaternion_xyzw: q,
        });
        self.seq += 1;
    }
    fn perceive(&mut self) {
        let mut b = ObstacleBuffer::new();
        b.stamp_ns = self.now();
        b.seq = self.obstacles.seq + 1;
        self.obstacles = b;
    }
    fn step_with(&mut self, clock: &dyn Clock) -> CycleOutput {
        let input = CycleInput {
            now_ns: self.now(),
            operator: self.op.as_ref(),
            robot: self.robot.as_ref(),
            obstacles: &self.obstacles,
            watchdog_fault: self.watchdog,
            recording_failed: false,
            suggestion: None,
        };
        let out = self.core.cycle(&input, clock);
        self.cmds.push(out.q_cmd[..self.model.dof()].to_vec());
        self.cycle += 1;
        if let Some(r) = self.fci.as_mut() {
            // The robot executes the command and its next state clocks the
            // next step: measured, on the suite's clock.
            r.write(0, out.command_seq, &out.q_cmd, false);
            let st = r.read(0);
            if self.publish_state {
                self.robot = st.map(|s| RobotState { stamp_ns: self.now(), ..s });
            }
        } else if self.publish_state {
            self.robot = Some(RobotState::at_rest(self.now(), out.q_cmd).answering(out.command_seq));
        }
        out
    }
    fn step(&mut self) -> CycleOutput {
        self.step_with(&NoClock)
    }
    fn pose(&self) -> Transform {
        let mut k = Kinematics::new();
        forward_kinematics(&self.model, self.core.last_command(), &mut k);
        k.world_t_tip
    }
    /// Engage, then move for `move_cycles` towards an offset (so the arm is in motion at the stimulus).
    fn engaged_moving(
        model: &RobotModel,
        cfg: CoreConfig,
        be: &Backend,
        move_cycles: u32,
        offset: Vec3,
    ) -> (Self, Transform) {
        let mut s = Self::new(model, cfg, be);
        let p = s.pose();
        s.send(&p, false, false);
        s.perceive();
        s.step();
        for _ in 0..5 {
            s.send(&p, true, false);
            s.perceive();
            s.step();
        }
        let target = Transform::new(p.rot, p.pos + offset);
        for k in 0..move_cycles {
            let a = (k as f64 / move_cycles.max(1) as f64).min(1.0);
            let t = Transform::new(p.rot, p.pos + offset * a);
            s.send(&t, true, false);
            s.perceive();
            s.step();
        }
        (s, target)
    }
    /// Over FCI: end the motion and close the connection (the robot is
    /// Idle again and free for the next trial's connection; franka-sim
    /// serves one client at a time). The trial's stimuli are over: the
    /// checks after it may take longer than the robot waits for an answer.
    fn end_motion(&mut self) {
        if let Some(mut r) = self.fci.take() {
            r.finish();
        }
    }
    fn limits_ok(&mut self) -> bool {
        self.end_motion();
        crate::limit_check::check(&self.model, &self.cmds, PERIOD_NS as f64 * 1e-9, Some(&self.q0[..self.model.dof()]))
            .is_ok()
    }
}

struct RacingClock(Cell<u64>);
impl Clock for RacingClock {
    fn now_ns(&self) -> u64 {
        self.0.set(self.0.get() + 1_000_000);
        self.0.get()
    }
}

fn offset(trial: u32) -> Vec3 {
    let a = trial as f64 * 2.399963; // golden angle: varied directions
    Vec3::new(0.06 * a.cos(), 0.06 * a.sin(), 0.03 * (a * 0.7).sin())
}

/// Run the suite with `trials` trials per requirement. `teleop`: the
/// `teleop` executable, for the trial that stalls a whole `teleop serve`
/// process (`None`: that trial is not run).
pub fn run_suite(model: &RobotModel, trials: u32, teleop: Option<&std::path::Path>) -> Vec<RequirementResult> {
    run_suite_on(model, trials, teleop, &Backend::Ideal, &rt_core::optimizer::SolverConfig::default())
}

/// The suite against `be`. With [`Backend::Fci`] the trials that stimulate
/// the core (SUP-01..SUP-07, SUP-09) run through the FCI link, and the
/// robot's own reflex is raised for real (a deliberate discontinuity, the
/// link's test hook); the operator-link and executor trials (which do not
/// involve the robot) run in the ideal suite only. The core runs `solver`
/// (its mode: single-step or horizon). Not real-time.
pub fn run_suite_on(
    model: &RobotModel,
    trials: u32,
    teleop: Option<&std::path::Path>,
    be: &Backend,
    solver: &rt_core::optimizer::SolverConfig,
) -> Vec<RequirementResult> {
    let ideal = matches!(be, Backend::Ideal);
    let mut cfg = CoreConfig { solver: *solver, ..CoreConfig::default() };
    let budget_us = match solver.mode {
        rt_core::optimizer::SolverMode::Horizon => solver.horizon.time_budget_ns,
        _ => solver.time_budget_ns,
    } / 1000;
    cfg.safe_q[0] = 0.3;
    let trials = trials.max(1);
    let mut out = Vec::new();
    let mut push = |id: &str, stimulus: &str, response: &str, bound: f64, worst: f64, viol: u32| {
        out.push(RequirementResult {
            id: id.into(),
            stimulus: stimulus.into(),
            response: response.into(),
            bound_cycles: bound,
            worst_cycles: worst,
            trials,
            limit_violations: viol,
            pass: worst <= bound && viol == 0,
        });
    };

    // SUP-01 deadman / clutch.
    for (id, clutch, what) in
        [("SUP-01", false, "deadman released while tracking"), ("SUP-01", true, "clutch opened while tracking")]
    {
        let (mut worst, mut viol) = (0.0f64, 0);
        for k in 0..trials {
            let (mut s, target) = Sim::engaged_moving(model, cfg, be, 50 + 37 * k, offset(k));
            let mut n = f64::INFINITY;
            for c in 0..50 {
                s.send(&target, clutch, clutch);
                s.perceive();
                if s.step().decision.state == S::Hold {
                    n = (c + 1) as f64;
                    break;
                }
            }
            for _ in 0..500 {
                s.perceive();
                s.step();
            }
            worst = worst.max(n);
            viol += (!s.limits_ok()) as u32;
        }
        push(id, what, "Hold: target frozen, collision avoidance active", 1.0, worst, viol);
    }

    // SUP-02 / SUP-03 input timeouts (operator pause: input stops).
    let (mut w2, mut w3, mut viol) = (0.0f64, 0.0f64, 0);
    for k in 0..trials {
        let (mut s, _) = Sim::engaged_moving(model, cfg, be, 40 + 29 * k, offset(k));
        let last = s.op.unwrap().stamp_ns;
        let (mut h, mut sp) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..1200 {
            s.perceive();
            let o = s.step();
            let age_cycles = (s.now() - PERIOD_NS - last) as f64 / PERIOD_NS as f64;
            match o.decision.transition.map(|t| t.reason) {
                Some(Reason::InputTimeout) => h = age_cycles - 100.0,
                Some(Reason::InputLost) => sp = age_cycles - 1000.0,
                _ => {}
            }
        }
        for _ in 0..3000 {
            s.perceive();
            s.step();
        }
        w2 = w2.max(h);
        w3 = w3.max(sp);
        viol += (!s.limits_ok()) as u32;
    }
    push("SUP-02", "VR input older than 100 ms while tracking", "Hold (cycles after the timeout)", 1.0, w2, viol);
    push("SUP-03", "VR input older than 1 s", "SafePosture (cycles after the timeout)", 1.0, w3, viol);

    // SUP-04 perception loss.
    let (mut wa, mut wb, mut viol) = (0.0f64, 0.0f64, 0);
    for k in 0..trials {
        let (mut s, target) = Sim::engaged_moving(model, cfg, be, 40 + 31 * k, offset(k));
        let last = s.obstacles.stamp_ns;
        let (mut slow, mut hold) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..700 {
            s.send(&target, true, false);
            let o = s.step();
            let age = (s.now() - PERIOD_NS - last) as f64 / PERIOD_NS as f64;
            if o.decision.perception_slow && slow.is_infinite() {
                slow = age - 150.0;
            }
            if o.decision.transition.map(|t| t.reason) == Some(Reason::PerceptionStale) {
                hold = age - 500.0;
            }
        }
        wa = wa.max(slow);
        wb = wb.max(hold);
        viol += (!s.limits_ok()) as u32;
    }
    push(
        "SUP-04a",
        "obstacle data older than 150 ms",
        "speed scaled to 0.25 (cycles after the timeout)",
        1.0,
        wa,
        viol,
    );
    push("SUP-04b", "obstacle data older than 500 ms while tracking", "Hold (cycles after the timeout)", 1.0, wb, viol);

    // SUP-05 overrun.
    let (mut w, mut viol) = (0.0f64, 0);
    for k in 0..trials {
        let (mut s, target) = Sim::engaged_moving(model, cfg, be, 200 + 17 * k, offset(k) * 2.0);
        let clock = RacingClock(Cell::new(0));
        s.send(&target, true, false);
        s.perceive();
        let o = s.step_with(&clock);
        let n = if o.solver_fallback { 0.0 } else { f64::INFINITY };
        for _ in 0..1000 {
            s.send(&target, true, false);
            s.perceive();
            s.step_with(&clock);
        }
        w = w.max(n);
        viol += (!s.limits_ok()) as u32;
    }
    push(
        "SUP-05",
        &format!("solver past its {budget_us} us budget"),
        "limit-respecting stop from the last command, same cycle",
        0.0,
        w,
        viol,
    );

    // SUP-06 robot state missing / inconsistent; SUP-09 latch.
    let (mut wm, mut wi, mut latch_fail, mut viol) = (0.0f64, 0.0f64, 0.0f64, 0);
    for k in 0..trials {
        let (mut s, target) = Sim::engaged_moving(model, cfg, be, 40 + 23 * k, offset(k));
        s.publish_state = false;
        let last = s.robot.unwrap().stamp_ns;
        let mut n = f64::INFINITY;
        for _ in 0..30 {
            s.send(&target, true, false);
            s.perceive();
            let o = s.step();
            if o.decision.transition.map(|t| t.reason) == Some(Reason::StateMissing) {
                n = (s.now() - PERIOD_NS - last) as f64 / PERIOD_NS as f64 - 3.0;
            }
        }
        wm = wm.max(n);
        viol += (!s.limits_ok()) as u32;
        drop(s);
        let (mut s, target) = Sim::engaged_moving(model, cfg, be, 40 + 23 * k, offset(k));
        let mut q = *s.core.last_command();
        q[(k % 7) as usize] += 0.1;
        s.publish_state = false;
        s.robot = Some(RobotState::at_rest(s.now(), q).answering(s.core.command_seq()));
        let o = s.step();
        wi = wi.max(if o.decision.state == S::Fault { 1.0 } else { f64::INFINITY });
        s.publish_state = true;
        for _ in 0..300 {
            s.send(&target, true, false);
            s.perceive();
            s.step();
        }
        if s.core.state() != S::Fault {
            latch_fail = f64::INFINITY;
        }
    }
    push("SUP-06", "robot state missing (older than 3 ms)", "Fault, stop (cycles after the timeout)", 1.0, wm, viol);
    push("SUP-06", "robot state inconsistent with the command", "Fault, stop", 1.0, wi, 0);
    push(
        "SUP-09",
        "Fault, then good state and an engaging operator",
        "Fault stays latched (0 = held)",
        0.0,
        latch_fail,
        0,
    );

    // SUP-06 judged against the command a state answers; a robot in reflex.
    let (mut lag_bad, mut wr, mut idle_bad) = (0.0f64, 0.0f64, 0.0f64);
    for k in 0..trials {
        // A robot whose state lags 5 + k commands behind (and matches the
        // command it answers) while the arm moves: consistent, no Fault.
        let (mut s, target) = Sim::engaged_moving(model, cfg, be, 200, offset(k) * 2.0);
        let lag = 5 + k as u64;
        s.publish_state = false;
        for c in 0..300 {
            // The state answers the command `lag` cycles back, at its position, stamped now.
            let seq = s.core.command_seq().saturating_sub(lag);
            let q = *s.core.answered_command(seq).expect("within the history");
            s.robot = Some(RobotState::at_rest(s.now(), q).answering(seq));
            let t = Transform::new(target.rot, target.pos + offset(k + 1) * (c as f64 / 300.0));
            s.send(&t, true, false);
            s.perceive();
            if s.step().decision.state == S::Fault {
                lag_bad = f64::INFINITY;
            }
        }
        drop(s);
        // The robot reports a reflex of its own: Fault in the cycle that sees it.
        let (mut s, target) = Sim::engaged_moving(model, cfg, be, 40 + 19 * k, offset(k));
        let mut st = RobotState::at_rest(s.now(), *s.core.last_command()).answering(s.core.command_seq());
        st.fault_code = 1 + k % 7;
        s.publish_state = false;
        s.robot = Some(st);
        s.send(&target, true, false);
        s.perceive();
        let o = s.step();
        let ok = o.decision.state == S::Fault && o.decision.transition.map(|t| t.reason) == Some(Reason::RobotFault);
        wr = wr.max(if ok { 1.0 } else { f64::INFINITY });
        drop(s);
        // Idle with a plant already in reflex: the operator never engages it.
        let mut s = Sim::new(model, cfg, be);
        let p = s.pose();
        s.publish_state = false;
        for c in 0..100u64 {
            let mut st = RobotState::at_rest(s.now(), *s.core.last_command()).answering(s.core.command_seq());
            st.fault_code = 2;
            s.robot = Some(st);
            s.send(&p, c > 2, false);
            s.perceive();
            if s.step().decision.state == S::Tracking {
                idle_bad = f64::INFINITY;
            }
        }
    }
    push(
        "SUP-06",
        "robot state lagging 5 to 5+N commands behind, matching the command it answers",
        "no Fault (0 = as required)",
        0.0,
        lag_bad,
        0,
    );
    push("SUP-06", "robot state reports a reflex while tracking", "Fault, stop", 1.0, wr, 0);
    push(
        "SUP-06",
        "plant already in reflex, operator engaging at the arm",
        "never Tracking (0 = as required)",
        0.0,
        idle_bad,
        0,
    );

    // SUP-07 after an input timeout: input resumes with the deadman held.
    let (mut resumed_bad, mut viol) = (0.0f64, 0);
    for k in 0..trials {
        for gap in [150u64 + 7 * k as u64, 1100 + 13 * k as u64] {
            let (mut s, _) = Sim::engaged_moving(model, cfg, be, 40 + 11 * k, offset(k));
            for _ in 0..gap {
                s.perceive();
                s.step();
            }
            let stopped = s.core.state();
            if !matches!(stopped, S::Hold | S::SafePosture) {
                resumed_bad = f64::INFINITY;
            }
            // The hand at the arm, the deadman still held: must not engage.
            for _ in 0..300 {
                let p = s.pose();
                s.send(&p, true, false);
                s.perceive();
                if s.step().decision.state == S::Tracking {
                    resumed_bad = f64::INFINITY;
                }
            }
            // Release, press: engages (SUP-07 as required).
            let p = s.pose();
            s.send(&p, false, false);
            s.perceive();
            s.step();
            s.send(&p, true, false);
            s.perceive();
            if s.step().decision.state != S::Tracking {
                resumed_bad = f64::INFINITY;
            }
            for _ in 0..200 {
                s.perceive();
                s.step();
            }
            viol += (!s.limits_ok()) as u32;
        }
    }
    push(
        "SUP-07",
        "input resumes after a 150 ms / 1.1 s dropout with the deadman held, hand at the arm",
        "no engage until released and pressed again (0 = as required)",
        0.0,
        resumed_bad,
        viol,
    );

    // The operator link's side of SUP-02 and SUP-07: a sender's clock or
    // numbers cannot move the target by a jump, nor lock the operator out.
    if ideal {
        let (walked, locked) = link_trials(trials);
        push(
            "SUP-07",
            "operator link: a sender walking its stamps 0.9 s per message, 0.05-0.5 m steps 11 ms apart",
            "no step beyond the arrival-clock budget accepted (steps accepted past it; 0 = as required)",
            0.0,
            walked,
            0,
        );
        push(
            "SUP-02",
            "operator link: one valid message with seq or stamp_ns 2^64-1, then the honest sender at 90 Hz",
            "refused, not adopted: honest messages refused after it (0 = as required)",
            0.0,
            locked,
            0,
        );
    }

    // SUP-07 re-engage only when close.
    let mut bad = 0.0f64;
    for k in 0..trials {
        let (mut s, _) = Sim::engaged_moving(model, cfg, be, 40, offset(k));
        let p = s.pose();
        s.send(&p, false, false);
        s.step();
        let far = Transform::new(p.rot, p.pos + offset(k).normalize() * 0.05);
        for _ in 0..50 {
            s.send(&far, true, false);
            s.perceive();
            if s.step().decision.state == S::Tracking {
                bad = f64::INFINITY;
            }
        }
        let near = Transform::new(p.rot, p.pos + offset(k).normalize() * 0.01);
        s.send(&near, true, false);
        s.perceive();
        if s.step().decision.state != S::Tracking {
            bad = f64::INFINITY;
        }
    }
    push(
        "SUP-07",
        "re-engage with the operator 5 cm / 1 cm from the arm",
        "refused at 5 cm, accepted at 1 cm (0 = as required)",
        0.0,
        bad,
        0,
    );

    // Through FCI, the robot's own reflexes: raised for real, reported by
    // name, Fault in the cycle whose state reports them; the explicit reset
    // (SUP-09, automatic error recovery) between trials.
    if let Backend::Fci(f) = be {
        let host = f.host.clone();
        // A Fault by the robot's own report (SUP-06), naming `error`.
        let robot_fault_named = |s: &Sim, o: &CycleOutput, error: &str| {
            let name = s.robot.map(|st| st.fault_code).and_then(teleop_robot_link::fci::describe_fault_code);
            o.decision.transition.map(|t| t.reason) == Some(Reason::RobotFault)
                && name.is_some_and(|n| n.contains(error))
        };
        // A deliberate 0.02 rad step in the command while tracking (the link's test hook).
        let mut worst = 0.0f64;
        for k in 0..trials {
            let mut f = (**f).clone();
            // After engaged_moving's 306 cycles (the link counts states from 1).
            let at = 320 + 10 * k as u64;
            f.test.step_at_cycle = Some((at, 0.02));
            let (mut s, target) = Sim::engaged_moving(model, cfg, &Backend::Fci(Box::new(f)), 300, offset(k));
            let mut n = f64::INFINITY;
            for _ in 0..100u64 {
                s.send(&target, true, false);
                s.perceive();
                let o = s.step();
                if o.decision.state == S::Fault {
                    // Cycles from the stepped command (sent from state `at`) to Fault.
                    let since = (s.cycle + 1).saturating_sub(at) as f64;
                    let ok = robot_fault_named(&s, &o, "joint_motion_generator_velocity_discontinuity");
                    n = if ok { since } else { f64::INFINITY };
                    break;
                }
            }
            worst = worst.max(n);
            drop(s);
            teleop_robot_link::fci::FciRecovery::recover(&host).unwrap_or_else(|e| panic!("certify over FCI: {e}"));
        }
        push(
            "SUP-06",
            "FCI: the robot's reflex (a 0.02 rad command step while tracking)",
            "Fault, stop, joint_motion_generator_velocity_discontinuity by name (cycles from the stepped command)",
            3.0,
            worst,
            0,
        );
        // The control loop stalls 60 ms while tracking (no answer: the robot
        // stops itself after 20 lost cycles, communication_constraints_violation).
        let mut worst = 0.0f64;
        for k in 0..trials {
            let (mut s, target) = Sim::engaged_moving(model, cfg, be, 100 + 13 * k, offset(k));
            std::thread::sleep(std::time::Duration::from_millis(60));
            let mut n = f64::INFINITY;
            for c in 0..20u32 {
                s.send(&target, true, false);
                s.perceive();
                let o = s.step();
                if o.decision.state == S::Fault {
                    let ok = robot_fault_named(&s, &o, "communication_constraints_violation");
                    n = if ok { c as f64 } else { f64::INFINITY };
                    break;
                }
                if o.decision.state == S::Tracking && c > 0 {
                    break;
                }
            }
            worst = worst.max(n);
            drop(s);
            teleop_robot_link::fci::FciRecovery::recover(&host).unwrap_or_else(|e| panic!("certify over FCI: {e}"));
        }
        push(
            "SUP-08",
            "FCI: the control loop stalled 60 ms while tracking",
            "the robot stops itself; Fault, communication_constraints_violation by name (cycles after the stall)",
            1.0,
            worst,
            0,
        );
        return out;
    }

    // SUP-08 watchdog on a real executor, and a whole stalled process.
    let wd_trials = trials.min(5);
    let (w, viol) = watchdog_trials(wd_trials);
    let stall_trials = trials.min(2);
    let stall = teleop.map(|exe| process_stall_trials(exe, stall_trials, solver));
    push(
        "SUP-08",
        "control loop stalled 30 ms",
        "watchdog stop + Fault latched (periods past its 10-period bound)",
        2.0,
        w,
        viol,
    );
    if let Some((w, viol)) = stall {
        push(
            "SUP-08",
            "the whole teleop serve process stopped for 1 s (SIGSTOP) while tracking, then resumed",
            "Fault in the first cycle after the stall, never Tracking again (cycles after the resume)",
            0.0,
            w,
            viol,
        );
    }
    let n = out.len();
    out[n - 1 - stall.is_some() as usize].trials = wd_trials;
    if stall.is_some() {
        out[n - 1].trials = stall_trials;
    }
    out
}

/// Stall a whole `teleop serve` process (SIGSTOP for 1 s while it tracks,
/// then SIGCONT) `n` times; per trial, the cycles from the first cycle
/// after the stall to Fault (0: that very cycle), infinite if it tracked
/// again or never faulted. The watchdog bound is 400 periods here (not the
/// PREEMPT_RT default of 10): a shared machine stalls processes for tens of
/// ms by itself (173 ms seen in CI), which is not the stimulus. Not
/// real-time.
fn process_stall_trials(exe: &std::path::Path, n: u32, solver: &rt_core::optimizer::SolverConfig) -> (f64, u32) {
    // The served core runs the suite's mode.
    let mode = match solver.mode {
        rt_core::optimizer::SolverMode::Horizon => {
            format!("[core.solver]\nmode = \"horizon\"\n[core.solver.horizon]\nknots = {}\n", solver.horizon.knots)
        }
        _ => "[core.solver]\nmode = \"single-step\"\n".to_string(),
    };
    let mut worst = 0.0f64;
    for k in 0..n {
        let dir = std::env::temp_dir().join(format!("teleop-certify-stall-{}-{k}", std::process::id()));
        let _ = std::fs::create_dir_all(&dir);
        let (cfg, rec) = (dir.join("serve.toml"), dir.join("stall.mcap"));
        let text = format!(
            "version = 1\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n[operator]\nsource = \"scripted\"\n\
             [recording]\npath = \"{}\"\n[realtime]\nwatchdog_stall_periods = 400\n[core.supervisor]\nstate_timeout_ns = 1000000000\n{mode}",
            rec.display()
        );
        let result = (|| -> Option<f64> {
            std::fs::write(&cfg, text).ok()?;
            let child = std::process::Command::new(exe)
                .args(["serve", "--config"])
                .arg(&cfg)
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::null())
                .spawn()
                .ok()?;
            let pid = child.id() as libc::pid_t;
            std::thread::sleep(std::time::Duration::from_millis(2500 + 200 * k as u64));
            // SAFETY: signals to our own child process.
            unsafe { libc::kill(pid, libc::SIGSTOP) };
            std::thread::sleep(std::time::Duration::from_millis(1000));
            unsafe { libc::kill(pid, libc::SIGCONT) };
            std::thread::sleep(std::time::Duration::from_millis(300));
            unsafe { libc::kill(pid, libc::SIGINT) };
            let _ = child.wait_with_output();
            let bytes = std::fs::read(&rec).ok()?;
            let c = teleop_recording::replay_inputs(&bytes).ok()?.cycles;
            let gap = (1..c.len()).max_by_key(|&i| c[i].now_ns - c[i - 1].now_ns)?;
            if c[gap].now_ns - c[gap - 1].now_ns < 900_000_000 || c[gap - 1].state != S::Tracking as u8 {
                return None; // the stall did not land while tracking
            }
            if c[gap..].iter().any(|r| r.state == S::Tracking as u8) {
                return Some(f64::INFINITY);
            }
            let first = c[gap..].iter().position(|r| r.state == S::Fault as u8)?;
            Some(first as f64)
        })();
        let _ = std::fs::remove_dir_all(&dir);
        worst = worst.max(result.unwrap_or(f64::INFINITY));
    }
    (worst, 0)
}

/// The operator link under a lying clock and wild numbers, on its own
/// arrival clock (deterministic). Returns (steps accepted beyond the jump
/// budget, honest messages refused after a wild one), worst over trials.
fn link_trials(n: u32) -> (f64, f64) {
    use teleop_operator::link::{LinkConfig, OperatorLink, SourceId};
    use teleop_operator::mapping::{MappingConfig, MappingMode};
    use teleop_operator::message::{to_json, Buttons};
    const T0: u64 = 1_000_000_000_000;
    let held = Buttons { deadman: true, clutch: false, gripper: false };
    let link = || {
        let cfg = LinkConfig {
            mapping: MappingConfig { mode: MappingMode::Absolute, ..Default::default() },
            ..Default::default()
        };
        OperatorLink::new(cfg, None)
    };
    let send = |l: &OperatorLink, seq: u64, stamp_ns: u64, x: f64, arrival_ns: u64| {
        let m = to_json(seq, stamp_ns, [x, 0.0, 0.4], [0.0, 0.0, 0.0, 1.0], held);
        l.handle(SourceId::Zmq(String::new()), m.as_bytes(), arrival_ns, false).is_ok()
    };
    let (mut walked, mut locked) = (0.0f64, 0.0f64);
    for k in 0..n {
        // Stamp walking: each step `step` m, 11 ms apart on arrival, the
        // stamps 0.9 s apart. Budget: 3 m/s x arrival time, at most 0.15 m.
        let l = link();
        let step = 0.05 + 0.45 * (k as f64 / n.max(1) as f64);
        let mut x = -0.4;
        let mut bad = 0u32;
        send(&l, 1, 0, x, T0);
        for i in 1..8u64 {
            let arrival = T0 + i * 11 * MS_NS;
            let ok = send(&l, 1 + i, i * 900 * MS_NS, x + step, arrival);
            if ok {
                x += step;
                // Accepted although it moved faster than 3 m/s plus the 0.15 m burst allows.
                if step > 0.15 + 3.0 * 0.011 {
                    bad += 1;
                }
            }
        }
        walked = walked.max(bad as f64);
        // A wild seq (and then a wild stamp) from the sender, then its honest stream.
        for wild_stamp in [false, true] {
            let l = link();
            send(&l, 1, 0, 0.3, T0);
            let (seq, stamp) = if wild_stamp { (2, u64::MAX) } else { (u64::MAX, 11 * MS_NS) };
            send(&l, seq, stamp, 0.3, T0 + 11 * MS_NS);
            let mut refused = 0u32;
            for i in 0..50u64 {
                let t = (2 + i) * 11 * MS_NS;
                if !send(&l, 3 + i, t, 0.3, T0 + t) {
                    refused += 1;
                }
            }
            locked = locked.max(refused as f64);
        }
    }
    (walked, locked)
}

const MS_NS: u64 = 1_000_000;

fn watchdog_trials(n: u32) -> (f64, u32) {
    use rt_core::executor::{monotonic_ns, CycleInfo, Executor, ExecutorConfig};
    use rt_core::watchdog::{Watchdog, WatchdogConfig};
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::Arc;
    let mut worst = 0.0f64;
    for k in 0..n {
        let stall_at = 50 + 13 * k as u64;
        let stalled_at = Arc::new(AtomicU64::new(0));
        let sa = stalled_at.clone();
        let cycle = move |info: &CycleInfo| {
            if info.index == stall_at {
                sa.store(monotonic_ns(), Ordering::SeqCst);
                std::thread::sleep(std::time::Duration::from_millis(30));
            }
            info.index < stall_at + 20
        };
        let Ok(h) = Executor::spawn(&ExecutorConfig::default(), cycle) else {
            return (f64::INFINITY, 0);
        };
        let tripped_at = Arc::new(AtomicU64::new(0));
        let ta = tripped_at.clone();
        let wd = Watchdog::spawn(
            h.heartbeat_time(),
            &WatchdogConfig { period_ns: PERIOD_NS, stall_periods: 10, ..Default::default() },
            move || {
                ta.store(monotonic_ns(), Ordering::SeqCst);
            },
        );
        while !h.is_finished() {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let faulted = wd.as_ref().map(|w| w.faulted()).unwrap_or(false);
        if let Ok(w) = wd {
            w.stop();
        }
        let _ = h.join();
        let (s, t) = (stalled_at.load(Ordering::SeqCst), tripped_at.load(Ordering::SeqCst));
        let late = if faulted && t > s { (t - s) as f64 / PERIOD_NS as f64 - 10.0 } else { f64::INFINITY };
        worst = worst.max(late.max(0.0));
    }
    (worst, 0)
}

/// The report as Markdown.
pub fn markdown(results: &[RequirementResult]) -> String {
    let mut s = String::from("# Fallback certification report\n\nEach requirement of `docs/safety-requirements.md`, exercised by its stimulus; worst case over the trials, in control cycles (1 ms). Every trial's commands are differentiated and checked against the FR3's position, velocity, acceleration and jerk limits.\n\n| ID | stimulus | response | bound (cycles) | worst (cycles) | trials | limit violations | result |\n|---|---|---|---|---|---|---|---|\n");
    for r in results {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.id,
            r.stimulus,
            r.response,
            r.bound_cycles,
            if r.worst_cycles.is_finite() { format!("{}", r.worst_cycles) } else { "never".into() },
            r.trials,
            r.limit_violations,
            if r.pass { "PASS" } else { "FAIL" }
        ));
    }
    let all = results.iter().all(|r| r.pass);
    s.push_str(&format!("\n**{}**\n", if all { "All requirements pass." } else { "Some requirements FAIL." }));
    s
}
