//! The real robot: a Franka FR3 (FCI v10) or Panda (FCI v5) over the Franka
//! Control Interface, through `franka-rs` (a pure-Rust FCI client).
//!
//! The robot clocks the loop: each cycle starts when its state packet
//! arrives ([`FciRobot::read`], `read_once`) and answers it before the next
//! ([`FciRobot::write`], `write_once`), with the core's shaped command in
//! joint position mode (joint velocity as an option). `franka-rs` applies
//! neither rate limiting nor filtering on this path: the shaper's samples go
//! out as they are. Measured against franka-sim, its `read_once` and
//! `write_once` allocate nothing per cycle; they take uncontended locks of
//! their own (the robot's state and peer address) that no other thread of
//! this program holds while the loop runs.
//!
//! Faults are the robot's: any flag of `current_errors` or
//! `last_motion_errors`, or a control exception, becomes the state's
//! `fault_code` ([`FCI_ERROR_CODE_BASE`] + the flag's index in libfranka's
//! order, or one of the link codes), so the core goes to Fault in the same
//! cycle (SUP-06), and [`error_names`] names them for the log, the MCAP and
//! `--json`. The link never recovers the robot by itself
//! ([`FciRecovery::recover`] is the explicit reset of SUP-09).

use franka::{
    ActiveMotionGenerator, FrankaError, Gripper, JointPositions, JointVelocities, MoveControllerMode, RealtimeConfig,
    Robot, RobotMode, RobotOptions, ERROR_NAMES,
};
use rt_core::control_core::{RobotState, COMMAND_SEQ_UNKNOWN};
use rt_core::executor::{monotonic_ns, sleep_until_ns, TimingHistogram};
use rt_core::model::{JointVector, RobotModel, MAX_JOINTS};
use std::ptr::NonNull;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use teleop_runtime::ports::{ClockedLinkReport, RobotStop};
use teleop_runtime::{RobotInterface, RobotReport};

/// `fault_code` of a robot error flag: this plus the flag's index in
/// libfranka's order ([`error_names`]).
pub const FCI_ERROR_CODE_BASE: u32 = 1000;
/// `fault_code`: the robot stopped answering (the link's receive timed out,
/// the connection closed).
pub const FCI_CODE_LINK_LOST: u32 = 2000;
/// `fault_code`: the robot aborted the motion without naming an error flag.
pub const FCI_CODE_CONTROL: u32 = 2001;
/// `fault_code`: the motion could not be started.
pub const FCI_CODE_START: u32 = 2002;

/// The joint-limit mismatch tolerated between the description and the
/// robot, rad: the description may be at most this much *wider* (float
/// rounding), and at most [`LIMIT_INSIDE_MAX_RAD`] narrower.
pub const LIMIT_WIDER_TOLERANCE_RAD: f64 = 1e-6;
/// How much narrower than the robot's a description's joint limit may be,
/// rad (the FR3 description's limits are a hair inside the robot's; a
/// Panda description on an FR3 is not).
pub const LIMIT_INSIDE_MAX_RAD: f64 = 0.05;

/// How the arm is commanded.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FciControl {
    /// Joint positions (`q_c`), the shaper's samples (the default).
    #[default]
    JointPosition,
    /// Joint velocities (`dq_c`), the samples' backward difference.
    JointVelocity,
}

/// The robot's collision thresholds (libfranka's `setCollisionBehavior`,
/// the same values for the lower and upper, acceleration and nominal sets).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CollisionThresholds {
    /// Joint torque thresholds, Nm.
    pub torque_nm: [f64; 7],
    /// Cartesian force/torque thresholds, N and Nm.
    pub force_n: [f64; 6],
}

/// A load on the flange (libfranka's `setLoad`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Load {
    /// Mass, kg.
    pub mass_kg: f64,
    /// Centre of mass in the flange frame, m.
    pub flange_x_com_m: [f64; 3],
    /// Inertia about the centre of mass, kg m^2 (column-major 3x3).
    pub inertia_kg_m2: [f64; 9],
}

/// What a test may inject (test-only: `TELEOP_TEST_FCI_STEP=CYCLE:RAD`
/// adds `RAD` to joint 1's command at cycle `CYCLE`, a deliberate
/// discontinuity that the robot must answer with its reflex;
/// `TELEOP_TEST_FCI_STALL=CYCLE:MS` stalls the loop `MS` after it answers
/// cycle `CYCLE`, so the robot misses and extrapolates cycles).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TestHooks {
    /// `(cycle, rad)`.
    pub step_at_cycle: Option<(u64, f64)>,
    /// `(cycle, ms)`: the link sleeps `ms` after answering its state
    /// number `cycle`.
    pub stall_after_cycle: Option<(u64, u64)>,
    /// `(cycle, ms)`: [`move_to`] sleeps `ms` after answering its state
    /// number `cycle`, so the robot misses and extrapolates cycles while the
    /// arm moves (set by tests, not from the environment).
    pub move_stall_after_cycle: Option<(u32, u64)>,
}

impl TestHooks {
    /// Read `TELEOP_TEST_FCI_STEP` and `TELEOP_TEST_FCI_STALL` (unset:
    /// none). Errors name the variable.
    pub fn from_env() -> Result<Self, String> {
        let mut h = Self::default();
        if let Ok(v) = std::env::var("TELEOP_TEST_FCI_STEP") {
            let bad = || format!("TELEOP_TEST_FCI_STEP='{v}': expected CYCLE:RAD (a cycle number and a step in rad)");
            let (c, r) = v.split_once(':').ok_or_else(bad)?;
            let c: u64 = c.trim().parse().map_err(|_| bad())?;
            let r: f64 = r.trim().parse().map_err(|_| bad())?;
            if !r.is_finite() || r.abs() > 0.5 {
                return Err(bad());
            }
            h.step_at_cycle = Some((c, r));
        }
        if let Ok(v) = std::env::var("TELEOP_TEST_FCI_STALL") {
            let bad = || format!("TELEOP_TEST_FCI_STALL='{v}': expected CYCLE:MS (a cycle number and 1-100 ms)");
            let (c, m) = v.split_once(':').ok_or_else(bad)?;
            let c: u64 = c.trim().parse().map_err(|_| bad())?;
            let m: u64 = m.trim().parse().map_err(|_| bad())?;
            if !(1..=100).contains(&m) {
                return Err(bad());
            }
            h.stall_after_cycle = Some((c, m));
        }
        Ok(h)
    }
}

/// How to reach and set up the robot. Plain data.
#[derive(Clone, Debug, PartialEq)]
pub struct FciConfig {
    /// The robot's (or the simulator's) address, optionally `host:port`.
    pub host: String,
    /// Joint position or joint velocity.
    pub control: FciControl,
    /// Collision thresholds (none: the robot's own).
    pub collision: Option<CollisionThresholds>,
    /// The load (none: the robot's own).
    pub load: Option<Load>,
    /// `NE_T_EE`, column-major (none: the robot's own).
    pub ne_t_ee: Option<[f64; 16]>,
    /// Drive the Franka Hand (port 1338) from the core's gripper output.
    pub gripper: bool,
    /// Test-only injections.
    pub test: TestHooks,
}

impl FciConfig {
    /// The robot at `host`, joint position control, the robot's own
    /// collision behaviour and load, the gripper on.
    pub fn new(host: &str) -> Self {
        Self {
            host: host.to_string(),
            control: FciControl::JointPosition,
            collision: None,
            load: None,
            ne_t_ee: None,
            gripper: true,
            test: TestHooks::default(),
        }
    }
}

/// The names of the error flags set in `mask` (bit `i`: libfranka's flag
/// `i`), in libfranka's order. Not real-time.
pub fn error_names(mask: u64) -> Vec<&'static str> {
    ERROR_NAMES.iter().enumerate().filter(|(i, _)| mask & (1u64 << i) != 0).map(|(_, n)| *n).collect()
}

/// What a `fault_code` from this link means, for the log. Not real-time.
pub fn describe_fault_code(code: u32) -> Option<String> {
    match code {
        FCI_CODE_LINK_LOST => Some("the robot stopped answering (FCI connection lost)".into()),
        FCI_CODE_CONTROL => Some("the robot aborted the motion (control exception)".into()),
        FCI_CODE_START => Some("the robot refused to start the motion".into()),
        c if (FCI_ERROR_CODE_BASE..FCI_ERROR_CODE_BASE + ERROR_NAMES.len() as u32).contains(&c) => {
            Some(format!("robot error {}", ERROR_NAMES[(c - FCI_ERROR_CODE_BASE) as usize]))
        }
        _ => None,
    }
}

/// The name of a robot mode code ([`ClockedLinkReport::robot_mode`],
/// libfranka's `RobotMode` names). Not real-time.
pub fn robot_mode_name(code: u8) -> &'static str {
    ["Other", "Idle", "Move", "Guiding", "Reflex", "UserStopped", "AutomaticErrorRecovery"]
        .get(code as usize)
        .copied()
        .unwrap_or("Unknown")
}

fn mask_of(e: &franka::Errors) -> u64 {
    e.0.iter().enumerate().fold(0u64, |m, (i, &set)| if set { m | (1u64 << i) } else { m })
}

fn mode_code(m: RobotMode) -> u8 {
    match m {
        RobotMode::Other => 0,
        RobotMode::Idle => 1,
        RobotMode::Move => 2,
        RobotMode::Guiding => 3,
        RobotMode::Reflex => 4,
        RobotMode::UserStopped => 5,
        _ => 6,
    }
}

/// The robot's joint limits `(q_min, q_max, qd_max)` per joint of `model`,
/// by joint name from the URDF the robot sends (FCI v10), else by index
/// from the Panda's published table (FCI v5). Not real-time.
fn robot_limits(robot: &Robot, model: &RobotModel) -> Result<Vec<(f64, f64, f64)>, String> {
    if robot.fci_version() == franka::FciVersion::V5 {
        let (lo, hi) = franka::robot::target_control::joint_position_limits(franka::FciVersion::V5);
        let qd = franka::rate_limiting::fer::MAX_JOINT_VELOCITY;
        return Ok((0..model.dof().min(7)).map(|i| (lo[i], hi[i], qd[i])).collect());
    }
    let xml = robot.robot_model().map_err(|e| format!("cannot read the robot's model (its URDF): {e}"))?;
    let urdf =
        urdf_rs::read_from_string(&xml).map_err(|e| format!("the robot's model (its URDF) does not parse: {e}"))?;
    model
        .joints()
        .iter()
        .map(|j| {
            // By name: the same, or the robot's unprefixed `jointK` for the
            // description's `fr3_jointK` (the URDF an FR3 sends names its
            // joints `joint1`..`joint7`).
            let bare = j.name.as_str().rfind("joint").map(|i| &j.name.as_str()[i..]).unwrap_or(j.name.as_str());
            let u = urdf
                .joints
                .iter()
                .find(|u| u.name == j.name.as_str())
                .or_else(|| urdf.joints.iter().find(|u| u.name == bare))
                .ok_or_else(|| {
                    format!(
                        "the robot's model has no joint '{}' (its joints: {}): the description is not this robot's",
                        j.name,
                        urdf.joints.iter().map(|u| u.name.as_str()).collect::<Vec<_>>().join(", ")
                    )
                })?;
            Ok((u.limit.lower, u.limit.upper, u.limit.velocity))
        })
        .collect()
}

/// Check the description's joint limits against the robot's: each within
/// the robot's (to [`LIMIT_WIDER_TOLERANCE_RAD`]) and not more than
/// [`LIMIT_INSIDE_MAX_RAD`] inside it. The error names the joint and both
/// ranges. Not real-time.
pub fn check_limits(model: &RobotModel, robot: &[(f64, f64, f64)]) -> Result<(), String> {
    if robot.len() != model.dof() {
        return Err(format!("the robot has {} joints, the description {}", robot.len(), model.dof()));
    }
    for (j, &(lo, hi, qd)) in model.joints().iter().zip(robot) {
        let l = &j.limits;
        let wider = l.q_min < lo - LIMIT_WIDER_TOLERANCE_RAD || l.q_max > hi + LIMIT_WIDER_TOLERANCE_RAD;
        let far = (l.q_min - lo).abs() > LIMIT_INSIDE_MAX_RAD || (hi - l.q_max).abs() > LIMIT_INSIDE_MAX_RAD;
        if wider || far {
            return Err(format!(
                "joint '{}': the description's limits [{:.4}, {:.4}] rad do not match the robot's [{:.4}, {:.4}] rad ({}): \
                 refusing to drive the robot with a wrong model",
                j.name,
                l.q_min,
                l.q_max,
                lo,
                hi,
                if wider { "wider than the robot's" } else { "far inside the robot's: another robot's description?" }
            ));
        }
        if l.qd_max > qd + 1e-6 {
            return Err(format!(
                "joint '{}': the description's velocity limit {:.3} rad/s is above the robot's {:.3} rad/s",
                j.name, l.qd_max, qd
            ));
        }
    }
    Ok(())
}

/// The gripper's side of the link: the core's request, the measured width.
struct GripperShared {
    /// 0: open, 1: closed, as the core last asked.
    wanted: AtomicU8,
    width_bits: AtomicU64,
    stop: AtomicBool,
    error: Mutex<Option<String>>,
}

/// What the watchdog (and the link's owner) can do from another thread.
struct FciShared {
    robot: NonNull<Robot>,
    stopped: AtomicBool,
}

// SAFETY: `Robot` is `Send + Sync` (franka-rs documents it); the pointer is
// only dereferenced while the owning `FciRobot` lives (it joins the owner's
// `Arc` before freeing the robot: see `Drop for FciRobot`).
unsafe impl Send for FciShared {}
unsafe impl Sync for FciShared {}

struct FciStop(Arc<FciShared>);

impl RobotStop for FciStop {
    /// Stops the robot's motion (`stop`) over the command connection, from
    /// the watchdog's thread. Bounded by the connection; a second call does nothing.
    fn stop(&self) {
        if !self.0.stopped.swap(true, Ordering::SeqCst) {
            // SAFETY: see `FciShared`.
            let _ = unsafe { self.0.robot.as_ref() }.stop();
        }
    }
}

/// The explicit reset of SUP-09 on an FCI robot: `automatic_error_recovery`,
/// the only place this link clears the robot's errors. Not real-time.
pub struct FciRecovery;

impl FciRecovery {
    /// Connect to `host` and run `automatic_error_recovery` (the robot
    /// leaves Reflex for Idle). Errors name the host. Not real-time.
    pub fn recover(host: &str) -> Result<(), String> {
        let robot = Robot::with_options(host, RobotOptions::new(RealtimeConfig::Ignore))
            .map_err(|e| format!("FCI {host}: {e}"))?;
        robot.automatic_error_recovery().map_err(|e| format!("FCI {host}: error recovery failed: {e}"))
    }
}

/// The largest shaping `hard_fraction` used with an FCI robot: the robot
/// also judges its *measured* joint velocity (`joint_velocity_violation`,
/// 0.1 rad/s over the limit), and under joint impedance the measured
/// velocity strays from the command. Measured against franka-sim on this
/// VM: spikes of 0.11-0.16 rad/s over the command (joint 1 commanded at
/// 0.98 x 2.62 rad/s was measured at 2.7285 rad/s: a reflex). In horizon
/// mode, which tracks harder, 0.9 (2.357 rad/s) was not enough: joint 3
/// was measured at -2.732 rad/s (scenario A, `--horizon 8`), 0.375 over its
/// command; 0.8 (2.096 rad/s) leaves 0.52 rad/s to the reflex. Not
/// enough where the shaper brakes a joint into its limit at full speed:
/// joint 4 driven at 0.8 into its upper limit was measured at 1.390 rad/s
/// against the position-based limit's 1.177 (the command 0.1 inside it), in
/// one of two runs of the 14 drives of `fci::move_to_at`. 0.6 raised no such
/// reflex in those drives, but in scenario A through franka-sim running
/// below real time the arm then fell 20 mm behind the operator (rmse, one
/// of three runs; 2-5 mm at 0.8), so the link stays at 0.8. The shaper keeps
/// [`rt_core::shaping::ENVELOPE_MARGIN_RAD_S`] inside the position-based
/// limits for the same reason.
pub const FCI_MAX_HARD_FRACTION: f64 = 0.8;

/// The shaping `hard_fraction` of [`move_to`] (1.57 rad/s on joints 1-4):
/// a point-to-point move accelerates at the limit from rest, and against
/// franka-sim the measured velocity then overshot the command by 0.36
/// rad/s at the end of the acceleration (at 0.9: 2.72 rad/s measured, a
/// `joint_velocity_violation`); at 0.6 it does not.
pub const MOVE_TO_HARD_FRACTION: f64 = 0.6;

/// What [`move_to`] did: the states it answered, the cycles the robot's
/// clock advanced beyond them (missed and extrapolated by the robot, or
/// states it did not send), and how often its shaper continued from the
/// robot's reported reference instead of its own last sample.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MoveReport {
    /// States read and answered.
    pub cycles: u32,
    /// Robot-clock milliseconds beyond one per state.
    pub lost_cycles: u64,
    /// States whose `q_d` was not the last command sent: the robot
    /// extrapolated its reference, and the shaper was rebased on it.
    pub rebases: u32,
    /// States read late after a gap and left unanswered.
    pub resyncs: u32,
}

/// Move the robot to `q_target` before a session (the demo's scenarios
/// start at the ready pose): its own connection and motion, joint position
/// commands from the core's shaper (so inside every limit, the FR3's
/// position-based velocity limits among them), on a thread of its own at
/// SCHED_FIFO where allowed, until the arm is at rest at the target, or
/// as near it as the limits allow (30 s at most).
///
/// A cycle this thread answers late (a busy machine) the robot
/// extrapolates at constant acceleration and reports in `q_d`/`dq_d`/
/// `ddq_d`. Whenever the reported `q_d` is not the last command sent, the
/// shaper continues from the robot's reference ([`CommandShaper::rebase`]):
/// resuming from its own last sample is a step back by the whole gap, which
/// the robot refuses (`joint_motion_generator_velocity_discontinuity`).
/// Errors name the robot and what failed. Not real-time (a set-up step; its
/// loop allocates nothing).
///
/// [`CommandShaper::rebase`]: rt_core::shaping::CommandShaper::rebase
pub fn move_to(cfg: &FciConfig, model: &RobotModel, q_target: &JointVector) -> Result<MoveReport, String> {
    move_to_at(cfg, model, q_target, MOVE_TO_HARD_FRACTION)
}

/// [`move_to`] with the shaper's `hard_fraction` given, in (0,
/// [`FCI_MAX_HARD_FRACTION`]] (outside it: an error naming it): the
/// fastest the link commands is `FCI_MAX_HARD_FRACTION`, and a joint
/// driven at it into a limit (a target beyond it) shows that the shaper
/// brakes inside the robot's position-based velocity limits. Not real-time.
pub fn move_to_at(
    cfg: &FciConfig,
    model: &RobotModel,
    q_target: &JointVector,
    hard_fraction: f64,
) -> Result<MoveReport, String> {
    use rt_core::shaping::{CommandShaper, ShapeMode, ShapingConfig};
    if !(hard_fraction > 0.0 && hard_fraction <= FCI_MAX_HARD_FRACTION) {
        return Err(format!("move_to: hard_fraction {hard_fraction} is outside (0, {FCI_MAX_HARD_FRACTION}]"));
    }
    let host = cfg.host.clone();
    let stall = cfg.test.move_stall_after_cycle;
    let model = model.clone();
    let q_target = *q_target;
    let h = std::thread::Builder::new()
        .name("fci-move-to".into())
        .spawn(move || -> Result<MoveReport, String> {
            let _ = rt_core::rt_setup::apply(&rt_core::rt_setup::RtSettings::realtime(
                80,
                rt_core::rt_setup::RtPolicy::Warn,
            ));
            let robot = Robot::with_options(&host, RobotOptions::new(RealtimeConfig::Ignore))
                .map_err(|e| format!("FCI {host}: cannot connect: {e}"))?;
            let s = robot.read_once().map_err(|e| format!("FCI {host}: cannot read the robot's state: {e}"))?;
            if s.robot_mode != RobotMode::Idle {
                return Err(format!(
                    "FCI {host}: the robot is in {:?}, not Idle: cannot move it to the start",
                    s.robot_mode
                ));
            }
            let mut q0 = [0.0; MAX_JOINTS];
            q0[..7].copy_from_slice(&s.q);
            let mut report = MoveReport::default();
            if (0..7).all(|j| (q0[j] - q_target[j]).abs() < 1e-3) {
                return Ok(report);
            }
            let shaping = ShapingConfig { hard_fraction, ..ShapingConfig::default() };
            let mut shaper = CommandShaper::new(&model, shaping)
                .ok_or_else(|| "the model has no acceleration and jerk limits".to_string())?;
            shaper.reset(&q0);
            let mut active = robot
                .start_joint_position_control(MoveControllerMode::JointImpedance)
                .map_err(|e| format!("FCI {host}: cannot start the move to the start: {e}"))?;
            let mut q7 = [0.0; 7];
            // The last two commands sent (the robot may lag one behind).
            let mut sent: [Option<[f64; 7]>; 2] = [None, None];
            let mut last_ms: Option<u64> = None;
            let (mut q_d, mut dq_d, mut ddq_d) = ([0.0; MAX_JOINTS], [0.0; MAX_JOINTS], [0.0; MAX_JOINTS]);
            for k in 0..30_000u32 {
                let (mut st, _) = active.read_once().map_err(|e| format!("FCI {host}: moving to the start: {e}"))?;
                // Read late after a gap: answer the next state instead (see FciRobot::read).
                if last_ms.is_some_and(|p| st.time.as_millis() > p + 1) {
                    st = active.read_once().map_err(|e| format!("FCI {host}: moving to the start: {e}"))?.0;
                    report.resyncs += 1;
                }
                report.cycles += 1;
                let ms = st.time.as_millis();
                if let Some(p) = last_ms {
                    report.lost_cycles += ms.saturating_sub(p).saturating_sub(1);
                }
                last_ms = Some(ms);
                // The robot applied neither of the last two commands: it
                // extrapolated (float32 on the wire: 1e-6 rad is ~8 of its
                // steps at 2 rad).
                let differs = |c: &Option<[f64; 7]>| c.is_none_or(|c| (0..7).any(|j| (c[j] - st.q_d[j]).abs() > 1e-6));
                if sent[0].is_some() && differs(&sent[0]) && differs(&sent[1]) {
                    q_d[..7].copy_from_slice(&st.q_d);
                    dq_d[..7].copy_from_slice(&st.dq_d);
                    ddq_d[..7].copy_from_slice(&st.ddq_d);
                    if shaper.rebase(&q_d, &dq_d, &ddq_d) {
                        report.rebases += 1;
                    }
                }
                let q = shaper.step(&q_target, &[0.0; MAX_JOINTS], ShapeMode::Track);
                q7.copy_from_slice(&q[..7]);
                // At rest after moving: at the target, or as near a joint
                // limit as the shaper goes when the target is beyond it.
                let done = k > 10 && shaper.at_rest(1e-9);
                let mut m = JointPositions::new(q7);
                m.motion_finished = done;
                active.write_once(&m, None).map_err(|e| format!("FCI {host}: moving to the start: {e}"))?;
                sent = [Some(q7), sent[0]];
                if done {
                    return Ok(report);
                }
                if let Some((c, ms)) = stall {
                    if report.cycles == c {
                        std::thread::sleep(Duration::from_millis(ms));
                    }
                }
            }
            Err(format!("FCI {host}: the move to the start did not finish within 30 s"))
        })
        .map_err(|e| format!("the move-to thread: {e}"))?;
    h.join().map_err(|_| "the move-to thread panicked".to_string())?
}

/// The robot's mode, error flags (by name) and joint positions, as a JSON
/// text (`teleop fci state`). Not real-time.
pub fn read_state(host: &str) -> Result<String, String> {
    let robot = Robot::with_options(host, RobotOptions::new(RealtimeConfig::Ignore))
        .map_err(|e| format!("FCI {host}: cannot connect: {e}"))?;
    let s = robot.read_once().map_err(|e| format!("FCI {host}: cannot read the robot's state: {e}"))?;
    let names = |m: u64| error_names(m).iter().map(|n| format!("\"{n}\"")).collect::<Vec<_>>().join(",");
    Ok(format!(
        "{{\"fci_host\":\"{host}\",\"server_version\":{},\"robot_mode\":\"{:?}\",\"current_errors\":[{}],\"last_motion_errors\":[{}],\"q_rad\":{:?}}}",
        robot.server_version(),
        s.robot_mode,
        names(mask_of(&s.current_errors)),
        names(mask_of(&s.last_motion_errors)),
        s.q
    ))
}

/// Whether a session may drive a robot found in `mode` with error flags
/// `errors` at start-up: never one in Reflex or with any flag set (the
/// link does not recover it: SUP-09's explicit reset does), nor one that is
/// not Idle or Move (guiding, user-stopped, recovering). Errors name the
/// mode, the flags and what to do. Not real-time.
fn check_startable(host: &str, mode: RobotMode, errors: u64) -> Result<(), String> {
    if mode == RobotMode::Reflex || errors != 0 {
        return Err(format!(
            "FCI {host}: the robot is in {mode:?} with errors [{}]: clear them (`teleop fci recover --fci-host {host}`, \
             or in Desk) before driving it",
            error_names(errors).join(", ")
        ));
    }
    if !matches!(mode, RobotMode::Idle | RobotMode::Move) {
        return Err(format!("FCI {host}: the robot is in {mode:?}, not Idle: it cannot be driven now"));
    }
    Ok(())
}

/// The real robot as the runtime's [`RobotInterface`]; see the module docs.
pub struct FciRobot {
    /// The running motion (dropped before the robot: field order).
    active: Option<ActiveMotionGenerator<'static, JointPositions>>,
    active_v: Option<ActiveMotionGenerator<'static, JointVelocities>>,
    shared: Arc<FciShared>,
    gripper: Option<(Arc<GripperShared>, std::thread::JoinHandle<()>)>,
    cfg: FciConfig,
    q_start: JointVector,
    /// The newest state as the core sees it.
    last: Option<RobotState>,
    last_arrival_ns: u64,
    /// The robot's time of the newest state, ms.
    last_robot_ms: Option<u64>,
    /// The two newest commands `(seq, q)`, to tell which one a state's `q_d` answers.
    sent: [(u64, JointVector); 2],
    prev_q_cmd: JointVector,
    /// The link failed: no more motion commands; the loop runs on a timer.
    dead: bool,
    fault_code: u32,
    failure: Option<String>,
    cycles: u64,
    motion_cycles: u64,
    detail: Option<rt_core::telemetry::RobotDetail>,
    report: ClockedLinkReport,
    cycle_hist: Box<TimingHistogram>,
}

// SAFETY: the active motion handles are `!Send` because they hold the
// robot's control lock (a `MutexGuard`). They are created on the control
// thread in the first `read` and dropped on it in `finish` (or on the
// link's failure), and the session calls `finish` there after the last
// cycle; an `FciRobot` is moved to the control thread before any exists.
unsafe impl Send for FciRobot {}

impl FciRobot {
    /// Connect to the robot, check its joint limits against `model`, set
    /// its collision behaviour, end effector and load from `cfg`, start the
    /// gripper's thread, and read its first state (its position is the
    /// start). A robot in Reflex, with an error flag set, or speaking a
    /// server version this link does not is a start-up error naming it.
    /// Not real-time.
    pub fn connect(cfg: &FciConfig, model: &RobotModel) -> Result<Self, String> {
        let host = &cfg.host;
        let robot = Robot::with_options(host, RobotOptions::new(RealtimeConfig::Ignore)).map_err(|e| match e {
            FrankaError::IncompatibleVersion { server_version, library_version } => format!(
                "FCI {host}: the robot's server speaks FCI version {server_version}, this link version \
                 {library_version} (it speaks 10, the FR3's, and 5, the Panda's)"
            ),
            e => format!("FCI {host}: cannot connect: {e}"),
        })?;
        let limits = robot_limits(&robot, model).map_err(|e| format!("FCI {host}: {e}"))?;
        check_limits(model, &limits).map_err(|e| format!("FCI {host}: {e}"))?;
        if let Some(c) = cfg.collision {
            robot
                .set_collision_behavior(
                    c.torque_nm,
                    c.torque_nm,
                    c.torque_nm,
                    c.torque_nm,
                    c.force_n,
                    c.force_n,
                    c.force_n,
                    c.force_n,
                )
                .map_err(|e| format!("FCI {host}: set_collision_behavior: {e}"))?;
        }
        if let Some(t) = cfg.ne_t_ee {
            robot.set_ee(t).map_err(|e| format!("FCI {host}: set_ee: {e}"))?;
        }
        if let Some(l) = cfg.load {
            robot
                .set_load(l.mass_kg, l.flange_x_com_m, l.inertia_kg_m2)
                .map_err(|e| format!("FCI {host}: set_load: {e}"))?;
        }
        let s = robot.read_once().map_err(|e| format!("FCI {host}: cannot read the robot's state: {e}"))?;
        check_startable(host, s.robot_mode, mask_of(&s.current_errors) | mask_of(&s.last_motion_errors))?;
        let mut q_start = [0.0; MAX_JOINTS];
        q_start[..7].copy_from_slice(&s.q);
        let gripper = if cfg.gripper { Some(spawn_gripper(host)?) } else { None };
        let robot = NonNull::from(Box::leak(Box::new(robot)));
        let report = ClockedLinkReport {
            server_version: 0,
            command_success_rate_min: 1.0,
            robot_mode: mode_code(s.robot_mode),
            ..ClockedLinkReport::default()
        };
        let mut me = Self {
            active: None,
            active_v: None,
            shared: Arc::new(FciShared { robot, stopped: AtomicBool::new(false) }),
            gripper,
            cfg: cfg.clone(),
            q_start,
            last: None,
            last_arrival_ns: 0,
            last_robot_ms: None,
            sent: [(0, q_start); 2],
            prev_q_cmd: q_start,
            dead: false,
            fault_code: 0,
            failure: None,
            cycles: 0,
            motion_cycles: 0,
            detail: None,
            report,
            cycle_hist: Box::new(TimingHistogram::new()),
        };
        me.report.server_version = me.robot().server_version();
        Ok(me)
    }

    fn robot(&self) -> &'static Robot {
        // SAFETY: the robot lives until `Drop for FciRobot`, after every
        // borrow of it (the motion handles, the watchdog's stop) is gone.
        unsafe { &*self.shared.robot.as_ptr() }
    }

    /// The link failed: record why (once), and run on a timer from now on.
    fn fail(&mut self, code: u32, why: String) {
        if !self.dead {
            self.dead = true;
            self.fault_code = code;
            self.failure = Some(why);
            self.active = None;
            self.active_v = None;
        }
    }

    fn fail_with(&mut self, e: FrankaError, doing: &str) {
        let host = self.cfg.host.clone();
        match e {
            FrankaError::Control(c) => {
                let mask = mask_of(&c.last_motion_errors);
                self.report.robot_errors |= mask;
                // The reflex goes into the record of the faulted state too.
                if let Some(d) = self.detail.as_mut() {
                    d.robot_errors |= mask;
                    d.robot_mode = mode_code(RobotMode::Reflex);
                }
                let code = if mask != 0 { FCI_ERROR_CODE_BASE + mask.trailing_zeros() } else { FCI_CODE_CONTROL };
                let names = error_names(mask);
                self.fail(
                    code,
                    format!("FCI {host}: the robot aborted the motion ({doing}): [{}] {}", names.join(", "), c.message),
                );
            }
            FrankaError::Network(m) => {
                self.fail(FCI_CODE_LINK_LOST, format!("FCI {host}: the robot stopped answering ({doing}): {m}"))
            }
            e => self.fail(FCI_CODE_CONTROL, format!("FCI {host}: {doing}: {e}")),
        }
    }

    fn start_motion(&mut self) {
        let robot = self.robot();
        let r = match self.cfg.control {
            FciControl::JointPosition => {
                robot.start_joint_position_control(MoveControllerMode::JointImpedance).map(|a| self.active = Some(a))
            }
            FciControl::JointVelocity => {
                robot.start_joint_velocity_control(MoveControllerMode::JointImpedance).map(|a| self.active_v = Some(a))
            }
        };
        if let Err(e) = r {
            let host = self.cfg.host.clone();
            self.fail(FCI_CODE_START, format!("FCI {host}: cannot start the motion: {e}"));
        }
    }

    /// The state, as the core sees it, with the link's fault latched.
    fn faulted(&self) -> Option<RobotState> {
        self.last.map(|mut s| {
            s.fault_code = self.fault_code;
            s
        })
    }
}

/// Open or close the hand on its own thread as the core asks; its width
/// for the state. Not real-time.
fn spawn_gripper(host: &str) -> Result<(Arc<GripperShared>, std::thread::JoinHandle<()>), String> {
    let g = Gripper::new(host).map_err(|e| format!("FCI {host}: the gripper (port 1338): {e}"))?;
    let shared = Arc::new(GripperShared {
        wanted: AtomicU8::new(0),
        width_bits: AtomicU64::new(0f64.to_bits()),
        stop: AtomicBool::new(false),
        error: Mutex::new(None),
    });
    let sh = shared.clone();
    let h = std::thread::Builder::new()
        .name("fci-gripper".into())
        .spawn(move || {
            let mut applied = 0u8;
            let mut max_width = 0.08;
            if let Ok(s) = g.read_once() {
                max_width = if s.max_width > 0.0 { s.max_width } else { max_width };
                sh.width_bits.store(s.width.to_bits(), Ordering::Relaxed);
            }
            while !sh.stop.load(Ordering::Relaxed) {
                let want = sh.wanted.load(Ordering::Relaxed);
                if want != applied {
                    let r =
                        if want == 1 { g.grasp(0.0, 0.1, 20.0, 0.08, 0.08) } else { g.move_gripper(max_width, 0.1) };
                    if let Err(e) = r {
                        if let Ok(mut slot) = sh.error.lock() {
                            *slot = Some(format!("gripper: {e}"));
                        }
                    }
                    applied = want;
                }
                if let Ok(s) = g.read_once() {
                    sh.width_bits.store(s.width.to_bits(), Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        })
        .map_err(|e| format!("the gripper thread: {e}"))?;
    Ok((shared, h))
}

impl RobotInterface for FciRobot {
    fn initial_q(&self) -> JointVector {
        self.q_start
    }

    /// Waits for the robot's next state (`read_once`; franka-rs's own
    /// receive timeout bounds the wait) and stamps it on arrival. The motion
    /// was started by `prepare` (else the first call starts it). After the link
    /// failed it sleeps one period and returns the last state with the
    /// fault. Real-time: no allocation on the normal path.
    fn read(&mut self, _now_ns: u64) -> Option<RobotState> {
        const PERIOD_NS: u64 = 1_000_000;
        if !self.dead && self.active.is_none() && self.active_v.is_none() {
            self.start_motion();
        }
        if self.dead {
            sleep_until_ns(self.last_arrival_ns.max(monotonic_ns().saturating_sub(PERIOD_NS)) + PERIOD_NS);
            self.last_arrival_ns = monotonic_ns();
            return self.faulted().or(Some(RobotState {
                fault_code: self.fault_code,
                ..RobotState::at_rest(self.last_arrival_ns, self.q_start)
            }));
        }
        // A state that follows a gap in the robot's clock was read late (the
        // loop was stalled and the receive drained to the newest state), so
        // it may be near the end of its cycle: an answer that arrives after
        // the next state is judged against the reference the robot
        // extrapolated meanwhile, a step back (measured against franka-sim:
        // a 4 ms stall while tracking raised
        // joint_motion_generator_velocity_discontinuity this way even with
        // the reference followed). So such a state is left unanswered, once,
        // and the next one, answered at its arrival, is the cycle's.
        let mut resynced = false;
        let s = loop {
            let r = match (&mut self.active, &mut self.active_v) {
                (Some(a), _) => a.read_once(),
                (None, Some(a)) => a.read_once(),
                (None, None) => {
                    self.fail(FCI_CODE_CONTROL, "no motion is running".to_string());
                    return self.faulted();
                }
            };
            let (s, _) = match r {
                Ok(v) => v,
                Err(e) => {
                    self.fail_with(e, "reading the state");
                    return self.faulted();
                }
            };
            let gap = self.last_robot_ms.is_some_and(|p| s.time.as_millis() > p + 1);
            if gap && !resynced && s.robot_mode == RobotMode::Move {
                resynced = true;
                self.report.resyncs += 1;
                continue;
            }
            break s;
        };
        let t = monotonic_ns();
        self.last_arrival_ns = t;
        self.cycles += 1;
        // Lost cycles: the robot's clock advanced by more than one period.
        let ms = s.time.as_millis();
        if let Some(prev) = self.last_robot_ms {
            self.report.lost_cycles += ms.saturating_sub(prev).saturating_sub(1);
        }
        self.last_robot_ms = Some(ms);
        self.report.states += 1;
        self.report.robot_mode = mode_code(s.robot_mode);
        if s.robot_mode == RobotMode::Move {
            self.motion_cycles += 1;
            // The robot's rate is over its last 100 cycles: judged once full.
            if self.motion_cycles > 100 {
                self.report.command_success_rate_min =
                    self.report.command_success_rate_min.min(s.control_command_success_rate);
            }
        }
        let errors = mask_of(&s.current_errors) | mask_of(&s.last_motion_errors);
        self.report.robot_errors |= errors;
        let mut q = [0.0; MAX_JOINTS];
        let mut qd = [0.0; MAX_JOINTS];
        q[..7].copy_from_slice(&s.q);
        qd[..7].copy_from_slice(&s.dq);
        // Which command the robot applied: its `q_d` (float32 on franka-sim's wire).
        let answered = self
            .sent
            .iter()
            .find(|(_, c)| (0..7).all(|j| (c[j] - s.q_d[j]).abs() < 1e-5))
            .map_or(COMMAND_SEQ_UNKNOWN, |(seq, _)| *seq);
        let fault_code = if errors != 0 {
            FCI_ERROR_CODE_BASE + errors.trailing_zeros()
        } else if s.robot_mode == RobotMode::Reflex {
            FCI_CODE_CONTROL
        } else {
            0
        };
        if fault_code != 0 && self.fault_code == 0 {
            self.fault_code = fault_code;
        }
        let width = self.gripper.as_ref().map_or(0.0, |(g, _)| f64::from_bits(g.width_bits.load(Ordering::Relaxed)));
        // A `q_d` that is neither of the last two commands: the robot missed
        // cycles and extrapolated them; the core continues from it.
        let reference = if self.cycles > 1 && answered == COMMAND_SEQ_UNKNOWN {
            let mut r = rt_core::control_core::CommandReference {
                q_rad: [0.0; MAX_JOINTS],
                qd_rad_s: [0.0; MAX_JOINTS],
                qdd_rad_s2: [0.0; MAX_JOINTS],
            };
            r.q_rad[..7].copy_from_slice(&s.q_d);
            r.qd_rad_s[..7].copy_from_slice(&s.dq_d);
            r.qdd_rad_s2[..7].copy_from_slice(&s.ddq_d);
            self.report.references += 1;
            Some(r)
        } else {
            None
        };
        let st = RobotState {
            stamp_ns: t,
            q,
            qd,
            gripper_width_m: width,
            command_seq: if self.cycles == 1 { 0 } else { answered },
            fault_code: self.fault_code,
            reference,
        };
        let mut q_d = [0.0; MAX_JOINTS];
        let mut tau = [0.0; MAX_JOINTS];
        q_d[..7].copy_from_slice(&s.q_d);
        tau[..7].copy_from_slice(&s.tau_J);
        self.detail = Some(rt_core::telemetry::RobotDetail {
            robot_time_ms: ms,
            q_d_rad: q_d,
            tau_j_nm: tau,
            command_success_rate: s.control_command_success_rate,
            robot_mode: mode_code(s.robot_mode),
            robot_errors: errors,
        });
        self.last = Some(st);
        Some(st)
    }

    /// Answers the state with the core's command (`write_once`), in joint
    /// position or joint velocity, and hands the gripper request to its
    /// thread. Real-time: no allocation on the normal path.
    fn write(&mut self, _now_ns: u64, command_seq: u64, q_cmd: &JointVector, gripper_closed: bool) {
        if let Some((g, _)) = &self.gripper {
            g.wanted.store(gripper_closed as u8, Ordering::Relaxed);
        }
        if self.dead {
            return;
        }
        let mut q = [0.0; 7];
        q.copy_from_slice(&q_cmd[..7]);
        if let Some((c, step)) = self.cfg.test.step_at_cycle {
            if self.cycles >= c {
                q[0] += step;
            }
        }
        let r = match (&mut self.active, &mut self.active_v) {
            (Some(a), _) => a.write_once(&JointPositions::new(q), None),
            (None, Some(a)) => {
                let mut dq = [0.0; 7];
                for j in 0..7 {
                    dq[j] = (q[j] - self.prev_q_cmd[j]) / 1e-3;
                }
                a.write_once(&JointVelocities::new(dq), None)
            }
            (None, None) => return,
        };
        let sent_ns = monotonic_ns();
        self.prev_q_cmd[..7].copy_from_slice(&q);
        self.sent[1] = self.sent[0];
        let mut qc = [0.0; MAX_JOINTS];
        qc[..7].copy_from_slice(&q);
        self.sent[0] = (command_seq, qc);
        match r {
            Ok(()) => {
                let d = sent_ns.saturating_sub(self.last_arrival_ns);
                self.cycle_hist.record(d);
                if self.report.cycle_min_ns == 0 || d < self.report.cycle_min_ns {
                    self.report.cycle_min_ns = d.max(1);
                }
            }
            Err(e) => self.fail_with(e, "sending the command"),
        }
        if let Some((c, ms)) = self.cfg.test.stall_after_cycle {
            if self.cycles == c {
                std::thread::sleep(Duration::from_millis(ms));
            }
        }
    }

    fn report(&self) -> RobotReport {
        let mut c = self.report;
        c.cycle_ns = self.cycle_hist.summary();
        RobotReport { received: self.cycles, missed: c.lost_cycles, reflex: 0, link: None, clocked: Some(c) }
    }

    fn stop_handle(&self) -> Box<dyn RobotStop> {
        Box::new(FciStop(self.shared.clone()))
    }

    fn clocks_the_loop(&self) -> bool {
        true
    }

    /// Starts the motion on the control thread before the watchdog runs
    /// (its TCP exchange can take longer than the watchdog's bound).
    fn prepare(&mut self) {
        if !self.dead && self.active.is_none() && self.active_v.is_none() {
            self.start_motion();
        }
    }

    /// Ends the motion: the last command again, marked finished (the robot
    /// returns to Idle), then releases the motion's handle. On the control
    /// thread, after the last cycle.
    fn finish(&mut self) {
        let q = self.prev_q_cmd;
        let mut q7 = [0.0; 7];
        q7.copy_from_slice(&q[..7]);
        let r = match (&mut self.active, &mut self.active_v) {
            (Some(a), _) => {
                let mut m = JointPositions::new(q7);
                m.motion_finished = true;
                a.write_once(&m, None)
            }
            (None, Some(a)) => {
                let mut m = JointVelocities::new([0.0; 7]);
                m.motion_finished = true;
                a.write_once(&m, None)
            }
            (None, None) => Ok(()),
        };
        if let Err(e) = r {
            self.fail_with(e, "finishing the motion");
        }
        self.active = None;
        self.active_v = None;
    }

    fn detail(&self) -> Option<rt_core::telemetry::RobotDetail> {
        self.detail
    }

    /// The link failed (lost, aborted): no motion can run any more.
    fn gone(&self) -> bool {
        self.dead
    }

    fn failure(&self) -> Option<String> {
        let gripper = self.gripper.as_ref().and_then(|(g, _)| g.error.lock().ok().and_then(|e| e.clone()));
        match (&self.failure, gripper) {
            (Some(f), _) => Some(f.clone()),
            (None, Some(g)) => Some(format!("FCI {}: {g}", self.cfg.host)),
            (None, None) if self.fault_code != 0 => Some(format!(
                "FCI {}: {} (errors [{}])",
                self.cfg.host,
                describe_fault_code(self.fault_code).unwrap_or_default(),
                error_names(self.report.robot_errors).join(", ")
            )),
            _ => None,
        }
    }
}

impl Drop for FciRobot {
    fn drop(&mut self) {
        self.active = None;
        self.active_v = None;
        if let Some((g, h)) = self.gripper.take() {
            g.stop.store(true, Ordering::Relaxed);
            let _ = h.join();
        }
        // The watchdog's handle may still be held (it is joined before the
        // session ends, but a caller may keep one): the robot is freed only
        // once this is the last reference, else it is left to the process.
        if Arc::strong_count(&self.shared) == 1 {
            // SAFETY: no motion handle and no other `FciShared` holder is left.
            unsafe { drop(Box::from_raw(self.shared.robot.as_ptr())) };
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_robot_in_reflex_or_with_an_error_flag_is_never_started() {
        // franka-sim starts each connection with a fresh robot, so this
        // start-up refusal cannot be reached through it.
        let disc =
            1u64 << ERROR_NAMES.iter().position(|n| *n == "joint_motion_generator_velocity_discontinuity").unwrap();
        // The reflex with its flag, the flag alone (in Idle), Reflex with no flag named.
        for (mode, errors) in [(RobotMode::Reflex, disc), (RobotMode::Idle, disc), (RobotMode::Reflex, 0)] {
            let e = check_startable("h", mode, errors).unwrap_err();
            assert!(e.contains("teleop fci recover --fci-host h"), "{e}");
            assert!(e.contains(&format!("{mode:?}")), "{e}");
            if errors != 0 {
                assert!(e.contains("joint_motion_generator_velocity_discontinuity"), "{e}");
            }
        }
        for mode in [RobotMode::Guiding, RobotMode::UserStopped, RobotMode::AutomaticErrorRecovery, RobotMode::Other] {
            assert!(check_startable("h", mode, 0).unwrap_err().contains("not Idle"));
        }
        for mode in [RobotMode::Idle, RobotMode::Move] {
            assert_eq!(check_startable("h", mode, 0), Ok(()));
        }
    }

    use super::*;
    use rt_core::model::JointLimits;

    fn limits_of(m: &RobotModel) -> Vec<(f64, f64, f64)> {
        m.joints().iter().map(|j| (j.limits.q_min, j.limits.q_max, j.limits.qd_max)).collect()
    }

    fn fr3() -> RobotModel {
        let tip = teleop_description::robot_description::BuiltinRobot::Fr3.default_tip();
        teleop_description::robot_description::load_builtin(
            teleop_description::robot_description::BuiltinRobot::Fr3,
            &teleop_description::robot_description::LoadOptions::kinematics(&tip),
        )
        .unwrap()
        .model
    }

    #[test]
    fn a_description_wider_than_the_robot_or_another_robots_is_refused_by_name() {
        let m = fr3();
        let mut robot = limits_of(&m);
        assert!(check_limits(&m, &robot).is_ok());
        // franka-sim's FR3 URDF is a hair wider than the description: fine.
        robot[0].1 += 0.0064;
        assert!(check_limits(&m, &robot).is_ok());
        // A robot narrower than the description: refused, naming the joint.
        let mut narrow = limits_of(&m);
        narrow[3].0 += 0.01;
        let e = check_limits(&m, &narrow).unwrap_err();
        assert!(e.contains("fr3_joint4") && e.contains("wider than the robot's"), "{e}");
        // A Panda's limits (2.8973) on an FR3 description (2.7437): another robot.
        let mut panda = limits_of(&m);
        panda[0] = (-2.8973, 2.8973, 2.175);
        let e = check_limits(&m, &panda).unwrap_err();
        assert!(e.contains("fr3_joint1") && e.contains("another robot"), "{e}");
        let _ = JointLimits::UNLIMITED;
    }

    #[test]
    fn error_flags_are_named_in_libfrankas_order() {
        let i = ERROR_NAMES.iter().position(|n| *n == "joint_motion_generator_velocity_discontinuity").unwrap();
        assert_eq!(error_names(1 << i), vec!["joint_motion_generator_velocity_discontinuity"]);
        assert_eq!(
            describe_fault_code(FCI_ERROR_CODE_BASE + i as u32).unwrap(),
            "robot error joint_motion_generator_velocity_discontinuity"
        );
        assert!(describe_fault_code(7).is_none());
    }

    #[test]
    fn the_test_hook_is_parsed_and_bad_values_are_refused() {
        std::env::remove_var("TELEOP_TEST_FCI_STEP");
        assert_eq!(TestHooks::from_env().unwrap(), TestHooks::default());
        std::env::set_var("TELEOP_TEST_FCI_STEP", "3000:0.02");
        assert_eq!(TestHooks::from_env().unwrap().step_at_cycle, Some((3000, 0.02)));
        std::env::set_var("TELEOP_TEST_FCI_STEP", "x:1");
        assert!(TestHooks::from_env().unwrap_err().contains("TELEOP_TEST_FCI_STEP"));
        std::env::remove_var("TELEOP_TEST_FCI_STEP");
        std::env::set_var("TELEOP_TEST_FCI_STALL", "2500:4");
        assert_eq!(TestHooks::from_env().unwrap().stall_after_cycle, Some((2500, 4)));
        for bad in ["2500:0", "2500:1000", "2500"] {
            std::env::set_var("TELEOP_TEST_FCI_STALL", bad);
            assert!(TestHooks::from_env().unwrap_err().contains("TELEOP_TEST_FCI_STALL"), "{bad}");
        }
        std::env::remove_var("TELEOP_TEST_FCI_STALL");
    }
}
