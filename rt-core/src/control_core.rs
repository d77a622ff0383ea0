//! The control core: one `read -> update -> write` cycle. It validates every
//! input, asks the supervisor what to do, runs the controller (solver ->
//! shaper) and returns the command and the cycle's telemetry.
//!
//! The core is pure: it owns no threads, clocks or slots, so a run is a
//! function of its timed inputs (the determinism contract). The executor
//! reads the slots, calls [`ControlCore::cycle`] and writes the outputs.
//!
//! Wait-free, bounded, no allocation.

use crate::clock::Clock;
use crate::controller::{Controller, ControllerError, UpdateMode};
use crate::kinematics::{forward_kinematics, Kinematics};
use crate::math::Transform;
use crate::model::READY_Q;
use crate::model::{JointVector, RobotModel, MAX_JOINTS};
use crate::obstacles::{FrameId, ObstacleBuffer};
use crate::optimizer::{SolveReport, SolveStatus, SolverConfig};
use crate::reseed::{IkRequest, IkSuggestion, ReseedConfig, ReseedInput, ReseedStats, Reseeder, SuggestionVerdict};
use crate::safe_path::{SafePath, SafePathConfig, SafePathStatus};
use crate::shaping::ShapingConfig;
use crate::supervisor::{Decision, Facts, OperatorInput, Supervisor, SupervisorConfig, SupervisorState, Transition};
use crate::target::validate_pose;

/// Least posture weight used while moving to the safe posture: the posture
/// term is pinned to the safe path's waypoint at the larger of this and
/// `safe_path.posture_weight` (`crate::safe_path`).
pub const SAFE_POSTURE_WEIGHT: f64 = 10.0;

/// A raw operator sample as the VR adapter publishes it (validated here).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OperatorSample {
    /// Sender's sequence number.
    pub seq: u64,
    /// Receive time, nanoseconds (monotonic).
    pub stamp_ns: u64,
    /// Deadman button held.
    pub deadman: bool,
    /// Clutch open (true: the operator is re-gripping).
    pub clutch: bool,
    /// Gripper toggle state.
    pub gripper: bool,
    /// Target tip position, world frame, metres.
    pub position: [f64; 3],
    /// Target tip orientation `[x, y, z, w]`, world frame.
    pub quaternion_xyzw: [f64; 4],
}

impl OperatorSample {
    /// The empty sample: nothing received, deadman released, identity
    /// orientation (the initial value of the operator slot).
    pub const EMPTY: OperatorSample = OperatorSample {
        seq: 0,
        stamp_ns: 0,
        deadman: false,
        clutch: false,
        gripper: false,
        position: [0.0; 3],
        quaternion_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
}

/// Measured robot state as the robot adapter publishes it.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobotState {
    /// Measurement time, nanoseconds (monotonic).
    pub stamp_ns: u64,
    /// Joint positions (rad).
    pub q: JointVector,
    /// Joint velocities (rad/s).
    pub qd: JointVector,
    /// Gripper opening, metres.
    pub gripper_width_m: f64,
    /// The sequence number of the core's command this state answers (the
    /// newest command the robot had applied: [`CycleOutput::command_seq`]);
    /// 0: none yet (the robot is at its start position). SUP-06 judges the
    /// measured position against that command, not against the newest one,
    /// so a robot whose state lags by a few packets is not inconsistent.
    pub command_seq: u64,
    /// The robot's own reflex or error code (0: none). Anything else is a
    /// Fault at once (SUP-06): the controller never drives a robot that has
    /// stopped itself.
    pub fault_code: u32,
    /// The reference the robot applied, given only when it is not the
    /// core's newest command: the robot missed cycles and extrapolated them
    /// (FCI: "keep acceleration constant and integrate", reported in `q_d`,
    /// `dq_d`, `ddq_d`). The next command must continue from it, not from the
    /// core's last sample (a step back by the whole gap, which the robot
    /// refuses as a discontinuity). `None`: the robot applied the newest
    /// command, or the link cannot tell.
    #[cfg_attr(feature = "serde", serde(default))]
    pub reference: Option<CommandReference>,
}

/// A robot's applied joint reference and its backward-difference
/// derivatives ([`RobotState::reference`]).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CommandReference {
    /// The applied waypoint (rad).
    pub q_rad: JointVector,
    /// Its velocity (rad/s).
    pub qd_rad_s: JointVector,
    /// Its acceleration (rad/s^2).
    pub qdd_rad_s2: JointVector,
}

/// The most cycles a robot extrapolates before it stops the motion (FCI:
/// 20 consecutive lost cycles): a [`RobotState::reference`] farther than
/// this many cycles at the velocity limit from the core's last command is
/// not an extrapolation of it, and the state is inconsistent (SUP-06).
pub const REFERENCE_GAP_MAX_CYCLES: f64 = 20.0;

impl RobotState {
    /// A state at rest at `q`, answering no command yet, without a fault.
    pub const fn at_rest(stamp_ns: u64, q: JointVector) -> Self {
        Self {
            stamp_ns,
            q,
            qd: [0.0; MAX_JOINTS],
            gripper_width_m: 0.0,
            command_seq: 0,
            fault_code: 0,
            reference: None,
        }
    }

    /// The same state, answering the command numbered `command_seq`.
    pub const fn answering(mut self, command_seq: u64) -> Self {
        self.command_seq = command_seq;
        self
    }
}

/// [`RobotState::command_seq`] of a link that cannot say which command a
/// state answers (and of recordings of format 1 and 2): SUP-06 then judges
/// the state against the newest command, as before command numbers.
pub const COMMAND_SEQ_UNKNOWN: u64 = u64::MAX;

/// Commands the core remembers for SUP-06 (a power of two; 16 KiB): a
/// state that answers a command older than this many cycles (256 ms at
/// 1 kHz; a robot that stopped applying commands) is inconsistent, as is
/// one that claims to answer a command never sent.
pub const COMMAND_HISTORY: usize = 256;

/// Everything the core is configured with.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, deny_unknown_fields))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CoreConfig {
    /// The optimizer.
    pub solver: SolverConfig,
    /// Command shaping.
    pub shaping: ShapingConfig,
    /// The supervisor.
    pub supervisor: SupervisorConfig,
    /// The safe posture (SUP-03), chain order.
    pub safe_q: JointVector,
    /// SUP-05: stop for the cycle when the solver exceeds its time budget.
    pub stop_on_overrun: bool,
    /// Re-seeding from batched IK (requests and suggestions, `crate::reseed`).
    pub reseed: ReseedConfig,
    /// The joint-space path to `safe_q` (SUP-03, `crate::safe_path`).
    pub safe_path: SafePathConfig,
}

impl Default for CoreConfig {
    fn default() -> Self {
        let mut safe_q = [0.0; MAX_JOINTS];
        safe_q[..7].copy_from_slice(&READY_Q);
        Self {
            solver: SolverConfig::default(),
            shaping: ShapingConfig::default(),
            supervisor: SupervisorConfig::default(),
            safe_q,
            stop_on_overrun: true,
            reseed: ReseedConfig::default(),
            safe_path: SafePathConfig::default(),
        }
    }
}

/// Why a core could not be built.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CoreError {
    /// Controller configuration.
    Controller(ControllerError),
    /// Supervisor configuration (names the field).
    Supervisor(&'static str),
    /// The safe posture is outside the joint limits or not finite.
    SafePosture,
    /// The measured start position is not finite or outside the limits.
    StartState,
    /// Re-seeding configuration (names the key).
    Reseed(&'static str),
    /// Safe-posture path configuration (names the key).
    SafePath(&'static str),
}

impl core::fmt::Display for CoreError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Controller(e) => write!(f, "{e}"),
            Self::Supervisor(e) => write!(f, "{e}"),
            Self::Reseed(e) => write!(f, "{e}"),
            Self::SafePath(e) => write!(f, "{e}"),
            Self::SafePosture => write!(f, "safe_q: outside the joint limits or not finite"),
            Self::StartState => write!(f, "the measured start position is not finite or outside the joint limits"),
        }
    }
}

/// One cycle's inputs (the newest value of each slot).
#[derive(Clone, Copy, Debug)]
pub struct CycleInput<'a> {
    /// Now, nanoseconds (monotonic, or injected for replay).
    pub now_ns: u64,
    /// Newest operator sample, if any was ever received.
    pub operator: Option<&'a OperatorSample>,
    /// Newest robot state, if any.
    pub robot: Option<&'a RobotState>,
    /// Newest obstacle buffer (`seq == 0`: never published).
    pub obstacles: &'a ObstacleBuffer,
    /// The watchdog has latched a fault.
    pub watchdog_fault: bool,
    /// A required telemetry sink (the recording) has failed (SUP-10).
    pub recording_failed: bool,
    /// Newest batched-IK suggestion (fresh values only; `None`: nothing new).
    /// A suggestion the core may blend in; it never waits for one.
    pub suggestion: Option<&'a IkSuggestion>,
}

/// What the core did this cycle.
#[derive(Clone, Copy, Debug)]
pub struct CycleOutput {
    /// The joint command to send.
    pub q_cmd: JointVector,
    /// Its sequence number (from 1, one per cycle): the robot link sends it
    /// with the command and the robot's state reports it back
    /// ([`RobotState::command_seq`]).
    pub command_seq: u64,
    /// The supervisor's decision.
    pub decision: Decision,
    /// The solver's report, when it ran.
    pub report: Option<SolveReport>,
    /// SUP-05 fired this cycle (overrun or non-finite: limit-respecting stop).
    pub solver_fallback: bool,
    /// The operator sample was invalid and ignored.
    pub operator_rejected: bool,
    /// The obstacle buffer was not in the world frame and ignored.
    pub obstacles_rejected: bool,
    /// The target the controller used this cycle.
    pub target: Transform,
    /// The batched-IK request emitted this cycle (the runtime publishes it).
    pub ik_request: Option<IkRequest>,
    /// The suggestion this cycle saw (echoed for the recording).
    pub suggestion: Option<IkSuggestion>,
    /// What the core did with it.
    pub suggestion_verdict: Option<SuggestionVerdict>,
    /// In SafePosture: what the joint-space path to `safe_q` did this cycle
    /// (`Blocked` / `NoProgress`: it holds, and this says why); `None` in
    /// every other state.
    pub safe_path: Option<SafePathStatus>,
}

/// The control core.
#[derive(Clone)]
pub struct ControlCore {
    model: RobotModel,
    cfg: CoreConfig,
    controller: Controller,
    supervisor: Supervisor,
    kin: Kinematics,
    last_cmd: JointVector,
    hold_target: Transform,
    safe_target: Transform,
    empty: ObstacleBuffer,
    last_valid_operator: Option<OperatorInput>,
    last_operator_seq: u64,
    reseed: Reseeder,
    /// Commands sent so far (the newest command's sequence number).
    command_seq: u64,
    /// The last [`COMMAND_HISTORY`] commands, by `seq % COMMAND_HISTORY`;
    /// `start_q` answers sequence number 0.
    sent: [JointVector; COMMAND_HISTORY],
    start_q: JointVector,
    safe_path: SafePath,
    /// States whose [`RobotState::reference`] the command continued from.
    references_followed: u64,
}

fn within_limits(model: &RobotModel, q: &JointVector) -> bool {
    model.joints().iter().enumerate().all(|(i, j)| q[i].is_finite() && q[i] >= j.limits.q_min && q[i] <= j.limits.q_max)
}

/// A robot's extrapolated reference is believable: finite, inside the
/// position, velocity and acceleration limits, and within
/// [`REFERENCE_GAP_MAX_CYCLES`] at the velocity limit of `last_cmd`.
fn reference_plausible(model: &RobotModel, r: &CommandReference, last_cmd: &JointVector, dt_s: f64) -> bool {
    within_limits(model, &r.q_rad)
        && model.joints().iter().enumerate().all(|(i, j)| {
            let l = &j.limits;
            let (v, a) = (r.qd_rad_s[i], r.qdd_rad_s2[i]);
            v.is_finite()
                && a.is_finite()
                && v.abs() <= l.qd_max
                && a.abs() <= l.qdd_max
                && (r.q_rad[i] - last_cmd[i]).abs() <= l.qd_max * dt_s * REFERENCE_GAP_MAX_CYCLES
        })
}

impl ControlCore {
    /// Build a core starting at rest at `q_measured`: the first command equals it.
    /// Not real-time (validates; called once).
    pub fn new(model: &RobotModel, cfg: CoreConfig, q_measured: &JointVector) -> Result<Self, CoreError> {
        if !within_limits(model, &cfg.safe_q) {
            return Err(CoreError::SafePosture);
        }
        if !within_limits(model, q_measured) {
            return Err(CoreError::StartState);
        }
        let mut controller =
            Controller::new(model, cfg.solver, cfg.shaping, q_measured).map_err(CoreError::Controller)?;
        controller.set_stop_on_overrun(cfg.stop_on_overrun);
        let supervisor = Supervisor::new(cfg.supervisor).map_err(CoreError::Supervisor)?;
        let reseed = Reseeder::new(cfg.reseed).map_err(CoreError::Reseed)?;
        cfg.safe_path.validate().map_err(CoreError::SafePath)?;
        let mut kin = Kinematics::new();
        forward_kinematics(model, &cfg.safe_q, &mut kin);
        let safe_target = kin.world_t_tip;
        forward_kinematics(model, q_measured, &mut kin);
        let hold_target = kin.world_t_tip;
        Ok(Self {
            model: model.clone(),
            cfg,
            controller,
            supervisor,
            kin,
            last_cmd: *q_measured,
            hold_target,
            safe_target,
            empty: ObstacleBuffer::new(),
            last_valid_operator: None,
            last_operator_seq: 0,
            reseed,
            command_seq: 0,
            sent: [*q_measured; COMMAND_HISTORY],
            references_followed: 0,
            start_q: *q_measured,
            safe_path: SafePath::new(cfg.safe_path),
        })
    }

    /// How many states carried a robot reference ([`RobotState::reference`])
    /// that the command continued from. Wait-free, O(1).
    pub fn references_followed(&self) -> u64 {
        self.references_followed
    }

    /// The model.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// The configuration.
    pub fn config(&self) -> &CoreConfig {
        &self.cfg
    }

    /// The supervisor's state.
    pub fn state(&self) -> SupervisorState {
        self.supervisor.state()
    }

    /// The re-seeding counters (requests, suggestions accepted and ignored).
    pub fn reseed_stats(&self) -> &ReseedStats {
        self.reseed.stats()
    }

    /// The last command sent.
    pub fn last_command(&self) -> &JointVector {
        &self.last_cmd
    }

    /// The sequence number of the last command (0: none yet). Wait-free.
    pub fn command_seq(&self) -> u64 {
        self.command_seq
    }

    /// The command a robot state answering `seq` must be near (SUP-06):
    /// the start position for 0, the newest command for
    /// [`COMMAND_SEQ_UNKNOWN`], `None` for a command never sent or older
    /// than [`COMMAND_HISTORY`]. Wait-free, O(1).
    pub fn answered_command(&self, seq: u64) -> Option<&JointVector> {
        if seq == COMMAND_SEQ_UNKNOWN {
            return Some(&self.last_cmd);
        }
        if seq == 0 {
            // Nothing applied yet: still at the start, but only while the
            // history reaches back to it.
            return (self.command_seq < COMMAND_HISTORY as u64).then_some(&self.start_q);
        }
        if seq > self.command_seq || self.command_seq - seq >= COMMAND_HISTORY as u64 {
            return None;
        }
        Some(&self.sent[(seq % COMMAND_HISTORY as u64) as usize])
    }

    /// The controller (e.g. to blend a batched-IK suggestion into the warm start).
    pub fn controller_mut(&mut self) -> &mut Controller {
        &mut self.controller
    }

    /// Leave Fault (SUP-09) after an explicit reset, restarting at rest at the
    /// measured position. Returns the transition. Wait-free.
    pub fn reset_fault(&mut self, q_measured: &JointVector) -> Option<Transition> {
        let t = self.supervisor.reset()?;
        self.controller.reset(q_measured);
        self.reseed.reset();
        self.controller.set_posture(&self.cfg.solver.rest_q, self.cfg.solver.w_posture);
        self.controller.set_manipulability_weight(self.cfg.solver.w_manipulability);
        self.last_cmd = *q_measured;
        forward_kinematics(&self.model, q_measured, &mut self.kin);
        self.hold_target = self.kin.world_t_tip;
        Some(t)
    }

    /// One cycle. Wait-free, bounded, no allocation, no panic.
    pub fn cycle(&mut self, input: &CycleInput<'_>, clock: &dyn Clock) -> CycleOutput {
        // Read and validate.
        let mut operator_rejected = false;
        if let Some(op) = input.operator {
            if op.seq != self.last_operator_seq {
                match validate_pose(op.position, op.quaternion_xyzw) {
                    Ok(t) => {
                        self.last_valid_operator = Some(OperatorInput {
                            stamp_ns: op.stamp_ns,
                            deadman: op.deadman,
                            clutch: op.clutch,
                            world_t_target: t,
                        });
                        self.last_operator_seq = op.seq;
                    }
                    Err(_) => operator_rejected = true,
                }
            }
        }
        let (state_ok, state_stamp, robot_fault) = match input.robot {
            None => (None, 0, false),
            Some(s) => {
                // SUP-06: judged against the command this state answers.
                let tol = self.cfg.supervisor.state_tolerance_rad;
                let mut consistent = within_limits(&self.model, &s.q)
                    && s.qd.iter().all(|v| v.is_finite())
                    && self
                        .answered_command(s.command_seq)
                        .is_some_and(|c| (0..self.model.dof()).all(|i| (s.q[i] - c[i]).abs() <= tol));
                // The robot extrapolated missed cycles: the command continues
                // from its reference (its derivatives included). One that is
                // not an extrapolation of the last command is inconsistent.
                if let Some(r) = &s.reference {
                    if reference_plausible(&self.model, r, &self.last_cmd, self.cfg.shaping.dt_s)
                        && self.controller.rebase_shaper(&r.q_rad, &r.qd_rad_s, &r.qdd_rad_s2)
                    {
                        self.last_cmd = r.q_rad;
                        self.references_followed += 1;
                    } else {
                        consistent = false;
                    }
                }
                (Some(consistent), s.stamp_ns, s.fault_code != 0)
            }
        };
        let obstacles_rejected = input.obstacles.frame != FrameId::World;
        let obstacles = if obstacles_rejected { &self.empty } else { input.obstacles };
        let obstacles_stamp = if obstacles_rejected || obstacles.seq == 0 { None } else { Some(obstacles.stamp_ns) };

        // Decide.
        forward_kinematics(&self.model, &self.last_cmd, &mut self.kin);
        let arm_pose = self.kin.world_t_tip;
        let op = self.last_valid_operator;
        let facts = Facts {
            now_ns: input.now_ns,
            operator: op,
            obstacles_stamp_ns: obstacles_stamp,
            state_ok,
            state_stamp_ns: state_stamp,
            robot_fault,
            recording_failed: input.recording_failed,
            arm_pose: &arm_pose,
            watchdog_fault: input.watchdog_fault,
        };
        let decision = self.supervisor.step(&facts);
        if let Some(t) = decision.transition {
            if t.to == SupervisorState::Hold {
                // Freeze the target at the arm's pose (SUP-01/02/04b).
                self.hold_target = arm_pose;
            }
            // SafePosture follows a joint-space path from the command to `safe_q`
            // (crate::safe_path): planned here, stepped below.
            if t.to == SupervisorState::SafePosture {
                let vf = self.cfg.solver.velocity_fraction;
                self.safe_path.start(&self.model, vf, &self.last_cmd, &self.cfg.safe_q, input.now_ns);
                // The manipulability barrier would stop the joint line where it
                // passes near a singularity (the path is joint-space, not an
                // inversion of a Cartesian motion): off while on the path.
                self.controller.set_manipulability_weight(0.0);
            } else if t.from == SupervisorState::SafePosture {
                self.controller.set_posture(&self.cfg.solver.rest_q, self.cfg.solver.w_posture);
                self.controller.set_manipulability_weight(self.cfg.solver.w_manipulability);
            }
        }
        // In SafePosture: the path's waypoint is the target (its tip pose) and
        // the posture term is pinned to it, so the redundant arm follows the
        // joint line while the collision rows still push it off obstacles.
        let mut safe_path = None;
        let target = match decision.state {
            SupervisorState::Tracking => op.map(|o| o.world_t_target).unwrap_or(self.hold_target),
            SupervisorState::SafePosture => {
                let dt = self.cfg.shaping.dt_s;
                let step = self.safe_path.step(&self.last_cmd, decision.speed_scale, dt, input.now_ns);
                let w = self.cfg.solver.w_posture.max(SAFE_POSTURE_WEIGHT).max(self.cfg.safe_path.posture_weight);
                self.controller.set_posture(&step.q_wp, w);
                safe_path = Some(step.status);
                forward_kinematics(&self.model, &step.q_wp, &mut self.kin);
                self.kin.world_t_tip
            }
            _ => self.hold_target,
        };
        // The re-seeder asks for (and judges suggestions at) the safe pose
        // itself, not the moving waypoint.
        let reseed_target = if decision.state == SupervisorState::SafePosture { self.safe_target } else { target };

        // Re-seeding: judge and blend the suggestion into the warm start, maybe request.
        let reseed = self.reseed.step(
            &self.model,
            &ReseedInput {
                now_ns: input.now_ns,
                state: decision.state,
                entered_safe_posture: decision.transition.is_some_and(|t| t.to == SupervisorState::SafePosture),
                target: &reseed_target,
                tip: &arm_pose,
                q_cmd: &self.last_cmd,
                suggestion: input.suggestion,
                rest_q: &self.cfg.solver.rest_q,
                w_posture: self.cfg.solver.w_posture,
            },
            &mut self.controller,
        );

        // Update.
        let mode = if decision.stop { UpdateMode::Stop } else { UpdateMode::Track };
        let out = self.controller.update(&self.model, &target, obstacles, decision.speed_scale, mode, clock);
        let solver_fallback = matches!(out.report, Some(r) if r.status == SolveStatus::NonFinite
            || (r.status == SolveStatus::TimeBudget && self.cfg.stop_on_overrun));

        // Write.
        self.last_cmd = out.q_cmd;
        self.command_seq += 1;
        self.sent[(self.command_seq % COMMAND_HISTORY as u64) as usize] = out.q_cmd;
        CycleOutput {
            q_cmd: out.q_cmd,
            command_seq: self.command_seq,
            decision,
            report: out.report,
            solver_fallback,
            operator_rejected,
            obstacles_rejected,
            target,
            ik_request: reseed.request,
            suggestion: input.suggestion.copied(),
            suggestion_verdict: reseed.verdict,
            safe_path,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::NoClock;
    use crate::fixtures::{fr3, ready};

    const MS: u64 = 1_000_000;

    fn core() -> ControlCore {
        let mut cfg = CoreConfig::default();
        cfg.supervisor.perception_required = false;
        ControlCore::new(&fr3(), cfg, &ready()).unwrap()
    }

    /// An operator sample at the arm's current pose.
    fn at_arm(core: &ControlCore, seq: u64, stamp_ns: u64, deadman: bool) -> OperatorSample {
        let mut kin = Kinematics::new();
        forward_kinematics(core.model(), core.last_command(), &mut kin);
        let t = kin.world_t_tip;
        OperatorSample {
            seq,
            stamp_ns,
            deadman,
            clutch: false,
            gripper: false,
            position: [t.pos.x, t.pos.y, t.pos.z],
            quaternion_xyzw: t.quaternion_xyzw(),
        }
    }

    fn run(core: &mut ControlCore, now_ns: u64, op: &OperatorSample) -> CycleOutput {
        let robot = RobotState::at_rest(now_ns, *core.last_command()).answering(core.command_seq());
        let obstacles = ObstacleBuffer::new();
        let input = CycleInput {
            now_ns,
            operator: Some(op),
            robot: Some(&robot),
            obstacles: &obstacles,
            watchdog_fault: false,
            recording_failed: false,
            suggestion: None,
        };
        core.cycle(&input, &NoClock)
    }

    #[test]
    fn a_start_outside_the_limits_or_a_bad_safe_posture_is_refused() {
        let mut q = ready();
        q[3] = 0.0; // joint 4's upper limit is -0.1518
        assert_eq!(ControlCore::new(&fr3(), CoreConfig::default(), &q).err(), Some(CoreError::StartState));
        let cfg = CoreConfig { safe_q: q, ..Default::default() };
        assert_eq!(ControlCore::new(&fr3(), cfg, &ready()).err(), Some(CoreError::SafePosture));
    }

    #[test]
    fn a_nan_operator_pose_is_refused_and_the_last_valid_target_kept() {
        let mut c = core();
        let released = at_arm(&c, 1, 0, false);
        run(&mut c, 0, &released);
        let good = at_arm(&c, 2, MS, true);
        let out = run(&mut c, MS, &good);
        assert_eq!(out.decision.state, SupervisorState::Tracking);
        assert!(!out.operator_rejected);
        let target = out.target;
        for (k, bad_pos) in [[f64::NAN, 0.3, 0.4], [0.3, f64::INFINITY, 0.4]].into_iter().enumerate() {
            let bad = OperatorSample { seq: 3 + k as u64, stamp_ns: (2 + k as u64) * MS, position: bad_pos, ..good };
            let out = run(&mut c, (2 + k as u64) * MS, &bad);
            assert!(out.operator_rejected);
            assert_eq!(out.decision.state, SupervisorState::Tracking);
            assert_eq!(out.target, target, "the rejected pose never becomes the target");
            assert!(out.q_cmd.iter().all(|v| v.is_finite()));
        }
        // A non-unit quaternion is refused likewise.
        let bad = OperatorSample { seq: 9, stamp_ns: 5 * MS, quaternion_xyzw: [0.0, 0.0, 0.0, 0.0], ..good };
        assert!(run(&mut c, 5 * MS, &bad).operator_rejected);
    }

    #[test]
    fn the_first_command_is_the_measured_position_and_a_missing_state_faults() {
        let mut c = core();
        let op = at_arm(&c, 1, 0, false);
        let out = run(&mut c, 0, &op);
        assert_eq!(out.q_cmd, ready());
        let obstacles = ObstacleBuffer::new();
        let input = CycleInput {
            now_ns: MS,
            operator: Some(&op),
            robot: None,
            obstacles: &obstacles,
            watchdog_fault: false,
            recording_failed: false,
            suggestion: None,
        };
        let out = c.cycle(&input, &NoClock);
        assert_eq!(out.decision.state, SupervisorState::Fault);
        assert!(out.report.is_none(), "no solve in Fault");
        assert_eq!(c.state(), SupervisorState::Fault);
    }

    fn cycle_with(core: &mut ControlCore, now_ns: u64, op: &OperatorSample, robot: &RobotState) -> CycleOutput {
        let obstacles = ObstacleBuffer::new();
        let input = CycleInput {
            now_ns,
            operator: Some(op),
            robot: Some(robot),
            obstacles: &obstacles,
            watchdog_fault: false,
            recording_failed: false,
            suggestion: None,
        };
        core.cycle(&input, &NoClock)
    }

    /// Engage and move the target 5 cm along x over 200 cycles; returns the
    /// commands (index = command number - 1).
    fn moving(c: &mut ControlCore) -> ([JointVector; 201], u64) {
        let released = at_arm(c, 1, 0, false);
        run(c, 0, &released);
        let start = at_arm(c, 2, MS, true);
        let mut cmds = [*c.last_command(); 201];
        let mut t = MS;
        for k in 0..200u64 {
            let mut op = start;
            op.seq = 3 + k;
            op.stamp_ns = t;
            op.position[0] += 0.05 * (k as f64 / 200.0);
            let out = run(c, t, &op);
            assert_eq!(out.decision.state, SupervisorState::Tracking, "cycle {k}");
            cmds[k as usize + 1] = out.q_cmd;
            t += MS;
        }
        (cmds, t)
    }

    #[test]
    fn after_the_robot_extrapolates_missed_cycles_the_command_continues_from_its_reference() {
        let mut c = core();
        let (_, mut t) = moving(&mut c);
        let dt = c.config().shaping.dt_s;
        let sh = c.controller_mut().shaper();
        let (q, v, a) = (*sh.position(), *sh.velocity(), *sh.acceleration());
        assert!(v.iter().any(|x| x.abs() > 0.05), "moving: {v:?}");
        // The robot missed 3 cycles: v += a dt, q += v dt, acceleration frozen.
        let mut r = CommandReference { q_rad: q, qd_rad_s: v, qdd_rad_s2: a };
        for _ in 0..3 {
            for i in 0..7 {
                r.qd_rad_s[i] += a[i] * dt;
                r.q_rad[i] += r.qd_rad_s[i] * dt;
            }
        }
        let op0 = at_arm(&c, 1000, t, true);
        let mut st = RobotState::at_rest(t, r.q_rad);
        st.command_seq = COMMAND_SEQ_UNKNOWN;
        st.reference = Some(r);
        let out = cycle_with(&mut c, t, &op0, &st);
        assert_eq!(out.decision.state, SupervisorState::Tracking);
        assert_eq!(c.references_followed(), 1);
        // From the robot's reference on, every command is inside the limits
        // as the robot differences them.
        let m = fr3();
        let (mut qp, mut vp, mut ap) = (r.q_rad, r.qd_rad_s, r.qdd_rad_s2);
        let mut q_cmd = out.q_cmd;
        for k in 0..300u64 {
            for i in 0..7 {
                let l = m.joints()[i].limits;
                let v = (q_cmd[i] - qp[i]) / dt;
                let a = (v - vp[i]) / dt;
                let j = (a - ap[i]) / dt;
                assert!(
                    v.abs() < l.qd_max && a.abs() < l.qdd_max && j.abs() < l.jerk_max,
                    "cycle {k} joint {i}: {v} {a} {j}"
                );
                (qp[i], vp[i], ap[i]) = (q_cmd[i], v, a);
            }
            t += MS;
            q_cmd = run(&mut c, t, &OperatorSample { seq: 1001 + k, stamp_ns: t, ..op0 }).q_cmd;
        }
        // A reference the robot cannot have extrapolated from the last
        // command (0.5 rad away; a non-finite one) is inconsistent: Fault.
        for bad in [0.5, f64::NAN] {
            let mut c2 = core();
            let (_, t2) = moving(&mut c2);
            let mut r2 = CommandReference {
                q_rad: *c2.last_command(),
                qd_rad_s: [0.0; MAX_JOINTS],
                qdd_rad_s2: [0.0; MAX_JOINTS],
            };
            r2.q_rad[1] += if bad.is_nan() { 0.0 } else { bad };
            r2.qd_rad_s[1] = if bad.is_nan() { bad } else { 0.0 };
            let st = RobotState {
                reference: Some(r2),
                ..RobotState::at_rest(t2, *c2.last_command()).answering(c2.command_seq())
            };
            let op2 = at_arm(&c2, 2000, t2, true);
            let out = cycle_with(&mut c2, t2, &op2, &st);
            assert_eq!(
                out.decision.transition.map(|t| t.reason),
                Some(crate::supervisor::Reason::StateInconsistent),
                "reference off by {bad}"
            );
            assert_eq!(c2.references_followed(), 0);
        }
    }

    #[test]
    fn sup06_a_lagging_state_is_judged_against_the_command_it_answers() {
        let mut c = core();
        let (cmds, t) = moving(&mut c);
        let latest = c.command_seq();
        assert_eq!(latest as usize, cmds.len());
        // A state that answers a command 40 cycles old, at exactly that
        // command's position: consistent (the robot lags, it did not move
        // on its own), though it is far from the newest command.
        let old = latest - 40;
        let q_old = cmds[old as usize - 1];
        let far = (0..7).map(|i| (q_old[i] - c.last_command()[i]).abs()).fold(0.0, f64::max);
        let tol = c.config().supervisor.state_tolerance_rad;
        assert!(far > 0.0);
        let mut op = at_arm(&c, 500, t, true);
        let state = RobotState::at_rest(t, q_old).answering(old);
        let out = cycle_with(&mut c, t, &op, &state);
        assert_ne!(out.decision.state, SupervisorState::Fault, "a lagging state was called inconsistent");
        // The same position claimed as the answer to the newest command is
        // judged against that one (here: moved away by more than the tolerance).
        let mut c2 = core();
        moving(&mut c2);
        let mut q_off = *c2.last_command();
        q_off[0] += 2.0 * tol;
        let state = RobotState::at_rest(t, q_off).answering(c2.command_seq());
        op.seq = 501;
        let out = cycle_with(&mut c2, t, &op, &state);
        assert_eq!(out.decision.transition.map(|t| t.reason), Some(crate::supervisor::Reason::StateInconsistent));
        let _ = far;
    }

    #[test]
    fn sup06_a_state_answering_a_command_never_sent_or_too_old_is_inconsistent() {
        for which in ["future", "too_old"] {
            let mut c = core();
            let (_, mut t) = moving(&mut c);
            // Then still at the last target long enough to outrun the history.
            let still = at_arm(&c, 300, t, true);
            for k in 0..COMMAND_HISTORY as u64 + 50 {
                run(&mut c, t, &OperatorSample { seq: 301 + k, stamp_ns: t, ..still });
                t += MS;
            }
            let latest = c.command_seq();
            let (seq, q) = match which {
                "future" => (latest + 1, *c.last_command()),
                _ => (latest - COMMAND_HISTORY as u64, *c.last_command()),
            };
            let op = at_arm(&c, 1000, t, true);
            let out = cycle_with(&mut c, t, &op, &RobotState::at_rest(t, q).answering(seq));
            assert_eq!(
                out.decision.transition.map(|t| t.reason),
                Some(crate::supervisor::Reason::StateInconsistent),
                "{which}"
            );
        }
    }

    #[test]
    fn sup06_a_robot_state_with_a_reflex_is_a_fault_in_that_cycle() {
        let mut c = core();
        let (_, t) = moving(&mut c);
        let op = at_arm(&c, 500, t, true);
        let mut state = RobotState::at_rest(t, *c.last_command()).answering(c.command_seq());
        state.fault_code = 3;
        let out = cycle_with(&mut c, t, &op, &state);
        assert_eq!(out.decision.state, SupervisorState::Fault);
        assert_eq!(out.decision.transition.map(|t| t.reason), Some(crate::supervisor::Reason::RobotFault));
        assert!(out.decision.stop);
    }
}
