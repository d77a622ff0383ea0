//! The simulated teleoperation demo: the paper's pick-and-place in three
//! scenarios (A obstacle-free, B a static obstacle across the path, C an
//! obstacle on a conveyor), the whole system running in real time: the core
//! at 1 kHz on the executor, the simulated plant, a scripted operator at
//! 90 Hz, and perception at 30 Hz. Not real-time itself (set-up, metrics,
//! plots).

use rt_core::control_core::{CoreConfig, RobotState};
use rt_core::geometry::{Box3, HalfSpace, Primitive};
use rt_core::kinematics::{forward_kinematics, sphere_centers, Kinematics};
use rt_core::math::{Mat3, Transform, Vec3};
use rt_core::model::READY_Q;
use rt_core::model::{JointVector, RobotModel, MAX_JOINTS, MAX_SPHERES};
use rt_core::obstacles::{Obstacle, ObstacleBuffer};
use rt_core::rt_setup::RtSettings;
use std::path::{Path, PathBuf};
use teleop_recording::{read_file, replay_inputs};
use teleop_robot_link::plant::PlantConfig;
use teleop_robot_link::PlantLink;
use teleop_runtime::{ObstacleScript, OperatorCommand, OperatorSource, SessionConfig, SessionReport};

/// The three scenarios.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scenario {
    /// Obstacle-free.
    A,
    /// A static box across the nominal carry path.
    B,
    /// A box on a conveyor crossing the carry path.
    C,
}

impl Scenario {
    /// `A`, `B`, `C`.
    pub fn name(self) -> &'static str {
        match self {
            Self::A => "A",
            Self::B => "B",
            Self::C => "C",
        }
    }
    /// A description for the table.
    pub fn description(self) -> &'static str {
        match self {
            Self::A => "obstacle-free",
            Self::B => "static obstacle across the path",
            Self::C => "obstacle moving on a conveyor",
        }
    }
}

/// Pick and place positions of the TCP, metres (the block is 5 cm wide).
pub const PICK: [f64; 3] = [0.50, -0.25, 0.09];
/// See [`PICK`].
pub const PLACE: [f64; 3] = [0.50, 0.25, 0.09];
/// Carry height of the TCP.
pub const CARRY_Z: f64 = 0.25;

/// One segment of the operator's script.
#[derive(Clone, Copy, Debug)]
struct Segment {
    to: [f64; 3],
    duration_s: f64,
    gripper: bool,
    deadman: bool,
}

/// The operator's pick-and-place script: approach, grasp, lift, carry (with
/// an abrupt stop and a pause with the deadman released), place, retreat.
pub struct OperatorScript {
    start: Transform,
    segments: Vec<Segment>,
}

fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

impl OperatorScript {
    /// The script from the arm's start pose.
    pub fn pick_and_place(start: Transform) -> Self {
        let p = start.pos;
        let home = [p.x, p.y, p.z];
        let above_pick = [PICK[0], PICK[1], CARRY_Z];
        let above_place = [PLACE[0], PLACE[1], CARRY_Z];
        let mid = [PICK[0], 0.5 * (PICK[1] + PLACE[1]) - 0.21, CARRY_Z];
        let seg = |to, duration_s, gripper, deadman| Segment { to, duration_s, gripper, deadman };
        let segments = vec![
            seg(home, 0.5, false, false),       // engage: deadman first seen released
            seg(home, 0.5, false, true),        // press the deadman at the arm's pose
            seg(above_pick, 2.0, false, true),  // approach
            seg(PICK, 1.5, false, true),        // descend
            seg(PICK, 0.8, true, true),         // grasp
            seg(above_pick, 1.5, true, true),   // lift
            seg(mid, 1.4, true, true),          // carry ... then an abrupt stop:
            seg(mid, 0.6, true, true),          // stopped
            seg(mid, 1.0, true, false),         // pause: deadman released (Hold)
            seg(mid, 0.5, true, true),          // re-engage at the held pose
            seg(above_place, 1.4, true, true),  // carry on
            seg(PLACE, 1.5, true, true),        // descend
            seg(PLACE, 0.8, false, true),       // release
            seg(above_place, 1.5, false, true), // retreat
            seg(home, 2.5, false, true),        // home
            seg(home, 1.0, false, true),
        ];
        Self { start, segments }
    }

    /// Total duration of the script.
    pub fn duration_s(&self) -> f64 {
        self.segments.iter().map(|s| s.duration_s).sum()
    }

    /// Target, deadman, clutch, gripper at time `t_s` (the script holds its last pose after the end).
    pub fn at(&self, t_s: f64) -> OperatorCommand {
        let mut t0 = 0.0;
        let mut from = [self.start.pos.x, self.start.pos.y, self.start.pos.z];
        for s in &self.segments {
            if t_s < t0 + s.duration_s {
                let a = min_jerk((t_s - t0) / s.duration_s);
                let p = Vec3::new(
                    from[0] + a * (s.to[0] - from[0]),
                    from[1] + a * (s.to[1] - from[1]),
                    from[2] + a * (s.to[2] - from[2]),
                );
                return cmd(Transform::new(self.start.rot, p), s.deadman, false, s.gripper);
            }
            t0 += s.duration_s;
            from = s.to;
        }
        let last = self.segments.last().map(|s| s.to).unwrap_or(from);
        cmd(Transform::new(self.start.rot, Vec3::new(last[0], last[1], last[2])), true, false, false)
    }

    /// When the operator opens the gripper (the start of the first segment
    /// without it after one with it), `None` if it never does.
    pub fn gripper_open_time_s(&self) -> Option<f64> {
        let mut t0 = 0.0;
        for (i, s) in self.segments.iter().enumerate() {
            if i > 0 && !s.gripper && self.segments[i - 1].gripper {
                return Some(t0);
            }
            t0 += s.duration_s;
        }
        None
    }

    /// When the gripper has opened at the place position (the placement
    /// instant): [`GRIPPER_OPENING_S`] after the operator opens it (the end
    /// of the script if it never does).
    pub fn release_time_s(&self) -> f64 {
        self.gripper_open_time_s().map_or(self.duration_s(), |t| t + GRIPPER_OPENING_S)
    }
}

/// How long the gripper takes to open around the block and let it go, seconds.
pub const GRIPPER_OPENING_S: f64 = 0.3;

/// The shortest time the simulated operator keeps the deadman released when
/// it re-engages after a hold it did not ask for, seconds (SUP-07 wants the
/// release seen; 150 ms is about 13 messages at 90 Hz).
pub const RECOVERY_RELEASE_S: f64 = 0.15;
/// The peak speed of its hand when it reaches for the arm's pose, m/s (a
/// calm hand; the operator link calls 3 m/s a jump).
pub const RECOVERY_REACH_SPEED_M_PER_S: f64 = 0.5;
/// How long it waits, deadman held at the arm, for Tracking before it tries
/// the release and press again, seconds.
pub const RECOVERY_RETRY_S: f64 = 1.0;
/// The shortest time its hand takes to go from the arm's pose back onto the
/// script once the arm tracks again, seconds (minimum jerk, also at most
/// [`RECOVERY_REACH_SPEED_M_PER_S`]).
pub const RECOVERY_BLEND_S: f64 = 0.5;

/// Where the simulated operator is in a recovery.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Recovery {
    /// Playing the script.
    Off,
    /// Deadman released: the hand reaches from `from` to the arm (`anchor`)
    /// from wall time `since_s` for `reach_s` (at least [`RECOVERY_RELEASE_S`]).
    Release { since_s: f64, reach_s: f64, from: Transform },
    /// Deadman held at `anchor`, waiting for Tracking since the wall time.
    Wait { since_s: f64 },
    /// Tracking again: the hand goes from `anchor` back onto the script,
    /// from wall time `since_s` for `blend_s`.
    Blend { since_s: f64, blend_s: f64 },
}

/// The demo's simulated operator: the pick-and-place script played on the
/// operator's own clock, and what a person does when the arm holds without
/// being asked to (an input dropout, SUP-02; stale perception, SUP-04b).
///
/// A person sees the arm stop, puts the hand where the arm is, releases and
/// presses the deadman again (SUP-07 re-engages only from a seen release and
/// a pose within 2 cm / 0.1 rad of the arm), and once the arm follows again
/// moves back onto the task where it stopped. So here: on a Hold seen while
/// its deadman is held and the arm had been tracking since the press, the
/// script's clock stops; the deadman is released while the hand reaches the
/// measured tip (minimum jerk, at most [`RECOVERY_REACH_SPEED_M_PER_S`], at least
/// [`RECOVERY_RELEASE_S`]) and is pressed again there (again every
/// [`RECOVERY_RETRY_S`] while the arm does not track); once it tracks, the
/// hand returns onto the script in [`RECOVERY_BLEND_S`] (longer if far, at
/// most [`RECOVERY_REACH_SPEED_M_PER_S`]) and the clock runs
/// on. Holds the operator asked for (its own deadman release), SafePosture
/// and Fault get no recovery. Not real-time.
pub struct ScriptedOperator {
    script: OperatorScript,
    clock_s: f64,
    last_wall_s: Option<f64>,
    engaged: bool,
    recovery: Recovery,
    anchor: Transform,
    hand: Transform,
    recoveries: u32,
}

const TRACKING: u8 = rt_core::supervisor::SupervisorState::Tracking as u8;
const HOLD: u8 = rt_core::supervisor::SupervisorState::Hold as u8;

/// How long a minimum-jerk move of `dist_m` takes at a peak speed of
/// [`RECOVERY_REACH_SPEED_M_PER_S`] (it peaks at 1.875 times the mean speed),
/// and at least `min_s`, seconds.
fn calm_move_s(dist_m: f64, min_s: f64) -> f64 {
    (1.875 * dist_m / RECOVERY_REACH_SPEED_M_PER_S).max(min_s)
}

/// The pose a fraction `a` of the way from `from` to `to` (straight line,
/// rotation about the fixed axis of `from^T to`).
fn interpolate(from: &Transform, to: &Transform, a: f64) -> Transform {
    let pos = from.pos + a * (to.pos - from.pos);
    let w = rt_core::math::so3_log(&(from.rot.transpose() * to.rot));
    let angle = w.norm();
    let rot =
        if angle < 1e-12 { from.rot } else { from.rot * rt_core::math::rot_from_axis_angle(&(w / angle), a * angle) };
    Transform::new(rot, pos)
}

impl ScriptedOperator {
    /// The operator playing `script` from its start.
    pub fn new(script: OperatorScript) -> Self {
        let anchor = script.start;
        Self {
            script,
            clock_s: 0.0,
            last_wall_s: None,
            engaged: false,
            recovery: Recovery::Off,
            anchor,
            hand: anchor,
            recoveries: 0,
        }
    }

    /// Where the operator is in its script, seconds (stops during a recovery).
    pub fn script_time_s(&self) -> f64 {
        self.clock_s
    }

    /// Recoveries started (holds it did not ask for).
    pub fn recoveries(&self) -> u32 {
        self.recoveries
    }

    /// Whether the script has been played to its end.
    pub fn finished(&self) -> bool {
        self.clock_s >= self.script.duration_s()
    }

    /// Target, deadman, clutch, gripper at wall time `wall_s` (seconds,
    /// non-decreasing), given what the operator sees of the arm: the
    /// supervisor state and the measured tip pose (`None`: nothing yet).
    pub fn next(&mut self, wall_s: f64, seen: Option<(u8, Transform)>) -> OperatorCommand {
        let out = self.decide(wall_s, seen);
        self.hand = out.world_t_target;
        out
    }

    /// Release the deadman and reach for the arm (`anchor`) from the hand's pose.
    fn reach(&mut self, wall_s: f64) {
        let reach_s = calm_move_s((self.anchor.pos - self.hand.pos).norm(), RECOVERY_RELEASE_S);
        self.recovery = Recovery::Release { since_s: wall_s, reach_s, from: self.hand };
    }

    fn decide(&mut self, wall_s: f64, seen: Option<(u8, Transform)>) -> OperatorCommand {
        let dt = self.last_wall_s.map_or(0.0, |w| (wall_s - w).max(0.0));
        self.last_wall_s = Some(wall_s);
        let (state, tip) = match seen {
            Some((s, t)) => (Some(s), Some(t)),
            None => (None, None),
        };
        match self.recovery {
            Recovery::Off => {
                self.clock_s += dt;
                let OperatorCommand { world_t_target: pose, deadman, clutch, gripper } = self.script.at(self.clock_s);
                if !deadman {
                    self.engaged = false;
                } else if state == Some(TRACKING) {
                    self.engaged = true;
                } else if let (true, Some(HOLD), Some(t)) = (self.engaged, state, tip) {
                    // A hold the operator did not ask for.
                    self.recoveries += 1;
                    self.engaged = false;
                    self.anchor = t;
                    self.reach(wall_s);
                    return cmd(self.hand, false, false, gripper);
                }
                cmd(pose, deadman, clutch, gripper)
            }
            Recovery::Release { since_s, reach_s, from } => {
                if let Some(t) = tip {
                    // The arm may still be settling: the hand goes where it is now.
                    self.anchor = t;
                }
                let u = (wall_s - since_s) / reach_s;
                if u >= 1.0 {
                    self.recovery = Recovery::Wait { since_s: wall_s };
                }
                cmd(interpolate(&from, &self.anchor, min_jerk(u)), false, false, self.script.at(self.clock_s).gripper)
            }
            Recovery::Wait { since_s } => {
                if state == Some(TRACKING) {
                    self.engaged = true;
                    let dist = (self.script.at(self.clock_s).world_t_target.pos - self.anchor.pos).norm();
                    let blend_s = calm_move_s(dist, RECOVERY_BLEND_S);
                    self.recovery = Recovery::Blend { since_s: wall_s, blend_s };
                } else if wall_s - since_s >= RECOVERY_RETRY_S {
                    if let Some(t) = tip {
                        self.anchor = t;
                    }
                    self.reach(wall_s);
                    return cmd(self.hand, false, false, self.script.at(self.clock_s).gripper);
                }
                cmd(self.anchor, true, false, self.script.at(self.clock_s).gripper)
            }
            Recovery::Blend { since_s, blend_s } => {
                let OperatorCommand { world_t_target: goal, deadman, clutch, gripper } = self.script.at(self.clock_s);
                let u = (wall_s - since_s) / blend_s;
                if u >= 1.0 {
                    self.recovery = Recovery::Off;
                    return cmd(goal, deadman, clutch, gripper);
                }
                if state.is_some_and(|s| s != TRACKING) {
                    // Held again during the blend: start over from the arm.
                    self.recovery = Recovery::Off;
                    self.engaged = true;
                    return self.decide(wall_s, seen);
                }
                cmd(interpolate(&self.anchor, &goal, min_jerk(u)), true, clutch, gripper)
            }
        }
    }
}

/// An operator command from its four parts.
fn cmd(world_t_target: Transform, deadman: bool, clutch: bool, gripper: bool) -> OperatorCommand {
    OperatorCommand { world_t_target, deadman, clutch, gripper }
}

/// The true obstacles of a scenario at time `t_s` (the table always).
pub fn scene_truth(sc: Scenario, t_s: f64) -> ObstacleBuffer {
    let mut b = ObstacleBuffer::new();
    let table = Primitive::HalfSpace(HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0), offset: 0.0 });
    b.push(Obstacle { id: 0, primitive: table, velocity: Vec3::zeros() }).expect("fits");
    match sc {
        Scenario::A => {}
        Scenario::B => {
            let wall = Box3 {
                center: Vec3::new(0.50, 0.0, 0.09),
                half_extents: Vec3::new(0.10, 0.03, 0.09),
                rot: Mat3::identity(),
            };
            b.push(Obstacle { id: 1, primitive: Primitive::Box(wall), velocity: Vec3::zeros() }).expect("fits");
        }
        Scenario::C => {
            // A 10 cm box on a belt along x at y = 0 (from x = 0.3 m, clear of
            // the robot's base), 0.2 m/s, a new one every 4 s.
            let v = 0.2;
            let phase = (t_s - 6.0).rem_euclid(4.0);
            let x = 0.30 + v * phase;
            let bx = Box3 {
                center: Vec3::new(x, 0.0, 0.15),
                half_extents: Vec3::new(0.05, 0.05, 0.05),
                rot: Mat3::identity(),
            };
            b.push(Obstacle { id: 1, primitive: Primitive::Box(bx), velocity: Vec3::new(v, 0.0, 0.0) }).expect("fits");
        }
    }
    b
}

/// Results of one scenario (the JSON contract of `teleop demo --json`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct ScenarioResult {
    /// `A`, `B` or `C`.
    pub name: String,
    /// What it is.
    pub description: String,
    /// Per-cycle compute latency, microseconds.
    pub latency_us: teleop_runtime::timing::Percentiles,
    /// RMS tip error against the operator target while tracking unobstructed, metres.
    pub tracking_rmse_m: f64,
    /// Smallest true clearance between robot spheres and obstacles, metres.
    pub min_clearance_m: f64,
    /// Cycles with a negative true clearance.
    pub collisions: u64,
    /// Periods the executor skipped.
    pub deadline_misses: u64,
    /// Supervisor transitions (cycle, from, to, reason).
    pub transitions: Vec<String>,
    /// Cycles run.
    pub cycles: u64,
    /// TCP distance from the place position at the release, metres.
    pub placement_error_m: f64,
    /// Whether the block was placed (TCP within 1 cm at the release).
    pub placement_reached: bool,
    /// Whether the plant raised a reflex (a limit violation it saw).
    pub plant_reflex: u8,
    /// Telemetry records dropped.
    pub telemetry_dropped: u64,
    /// Wake-up jitter, microseconds.
    pub jitter_us: teleop_runtime::timing::Percentiles,
    /// The MCAP file.
    pub recording: String,
    /// The plots.
    pub plots: Vec<String>,
    /// The operator link's counters, when the operator went through it
    /// (`teleop demo --operator-link zmq|websocket`).
    pub operator_link: Option<teleop_operator::link::LinkCounters>,
    /// Holds the simulated operator did not ask for and recovered from
    /// (released and pressed the deadman at the arm, [`ScriptedOperator`]).
    pub operator_recoveries: u32,
    /// Obstacles over Zenoh (`--perception-link zenoh`): what the subscriber
    /// did with the perception process's messages; `None` otherwise.
    pub zenoh_obstacles: Option<teleop_zenoh::obstacles::ObstacleLinkCounters>,
    /// Re-seeding (`teleop demo --reseed`): requests, suggestions, accepted
    /// blends by source, ignored; `None` when off.
    pub reseed: Option<teleop_runtime::ReseedCounts>,
    /// The re-seeding worker's report (backend, adapter, solves); `None` when off.
    pub reseed_worker: Option<teleop_gpu_ik::reseed::ReseedWorkerReport>,
    /// The robot's error flags by libfranka's names (FCI; empty otherwise).
    pub robot_errors: Vec<&'static str>,
    /// The robot link's account of its failure, if it failed.
    pub robot_failure: Option<String>,
    /// The FCI figures ([`fci_json`]; `null` for the in-process plant).
    pub fci: serde_json::Value,
}

/// Builds the obstacle source (perception) of a scenario.
pub type PerceptionFactory = Box<dyn Fn(Scenario, &RobotModel) -> ObstacleScript>;

/// Demo settings.
pub struct DemoConfig {
    /// Output directory.
    pub out: PathBuf,
    /// Seconds per scenario (default: the script's length).
    pub duration_s: Option<f64>,
    /// Obstacles from perception (simulated cameras) when `Some`; ground truth otherwise.
    pub perception: Option<PerceptionFactory>,
    /// Print progress to stderr.
    pub progress: bool,
    /// Send the operator's script through the live operator link over a
    /// real loopback socket: `zmq` or `websocket` (`None`: straight into the slot).
    pub operator_link: Option<String>,
    /// Horizon mode with this many knots (`None`: single-step mode, the default).
    pub horizon_knots: Option<u32>,
    /// Start the re-seeding worker on this backend (`None`: off, the demo as before).
    pub reseed: Option<teleop_gpu_ik::BackendChoice>,
    /// Lose the operator's messages for a while: `(start_s, length_s)`,
    /// seconds after the operator starts (`teleop demo --operator-dropout`).
    /// The supervisor holds (SUP-02) and the simulated operator recovers
    /// ([`ScriptedOperator`]); `None`: no dropout.
    pub operator_dropout: Option<(f64, f64)>,
    /// Drive a robot over FCI (the real one, or franka-sim) instead of the
    /// in-process plant (`teleop demo --robot-link fci --fci-host HOST`);
    /// each scenario first moves it to the ready pose.
    pub fci: Option<teleop_robot_link::fci::FciConfig>,
    /// Join a Zenoh network (`teleop demo --live`, `--perception-link zenoh`):
    /// telemetry out, and perception from another process when asked.
    pub zenoh: Option<DemoZenoh>,
}

/// The demo on a Zenoh network. Not real-time.
pub struct DemoZenoh {
    /// The link's configuration (robot id, endpoints).
    pub cfg: teleop_zenoh::ZenohConfig,
    /// The open session, shared by every scenario.
    pub session: zenoh::Session,
    /// Obstacles from a perception process (`teleop perceive --publish zenoh`)
    /// instead of the in-process pipeline.
    pub perception: bool,
    /// The telemetry `state` rate, Hz.
    pub telemetry_hz: f64,
    /// The live view in Foxglove (`--live`): every scenario streams to it.
    pub foxglove: Option<teleop_foxglove::FoxgloveLive>,
}

/// The most the simulated operator's recoveries may add to a scenario,
/// seconds (the default duration is the script's, plus 0.5 s, plus this
/// allowance; the scenario ends when the operator has played its script).
pub const RECOVERY_ALLOWANCE_S: f64 = 10.0;

/// How long a scenario goes on past the end of the operator's script, seconds.
const SCRIPT_TAIL_S: f64 = 0.5;

/// The operator a scenario runs: the [`ScriptedOperator`] seeing the arm
/// through `live`; it sets `stop` (when given) once it has played its
/// script and [`SCRIPT_TAIL_S`], counts its recoveries into `recoveries`,
/// and sends nothing during the dropout. Called with the seconds since the
/// operator started. Not real-time.
pub(crate) fn demo_operator(
    script: OperatorScript,
    live: std::sync::Arc<teleop_operator::live::LiveView>,
    stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    recoveries: std::sync::Arc<std::sync::atomic::AtomicU32>,
    dropout: Option<(f64, f64)>,
) -> impl FnMut(f64) -> Option<OperatorCommand> + Send {
    let end_s = script.duration_s() + SCRIPT_TAIL_S;
    let mut op = ScriptedOperator::new(script);
    move |t_s: f64| {
        let seen = live.supervisor().zip(live.world_t_tip());
        let out = op.next(t_s, seen);
        recoveries.store(op.recoveries(), std::sync::atomic::Ordering::Relaxed);
        if op.script_time_s() >= end_s {
            if let Some(s) = &stop {
                s.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        }
        match dropout {
            Some((from, len)) if t_s >= from && t_s < from + len => None,
            _ => Some(out),
        }
    }
}

/// The FR3 model the demo runs.
pub fn demo_model() -> Result<RobotModel, String> {
    use teleop_description::robot_description::{load_builtin, BuiltinRobot, CollisionSource, LoadOptions};
    let opts = LoadOptions {
        base: None,
        tip: "fr3_hand_tcp".into(),
        collision: CollisionSource::Urdf { tolerance_m: crate::commands::DEFAULT_SPHERE_TOLERANCE_M },
        dynamic_limits: None,
    };
    Ok(load_builtin(BuiltinRobot::Fr3, &opts).map_err(|e| e.to_string())?.model)
}

/// Smallest signed distance between any robot sphere at `q` and any
/// obstacle, by brute force (every sphere, every obstacle); the table
/// half-space is not checked against the base and the first link, which
/// stand on it. Not real-time. Leaves `kin` at `q`.
pub fn clearance(model: &RobotModel, kin: &mut Kinematics, q: &JointVector, obstacles: &ObstacleBuffer) -> f64 {
    forward_kinematics(model, q, kin);
    let mut c = [Vec3::zeros(); MAX_SPHERES];
    sphere_centers(model, kin, &mut c);
    let mut best = f64::INFINITY;
    for (k, s) in model.spheres().iter().enumerate() {
        if s.frame == 0 {
            continue;
        }
        for o in obstacles.as_slice() {
            if matches!(o.primitive, Primitive::HalfSpace(_)) && s.frame <= 1 {
                continue;
            }
            best = best.min(o.primitive.distance_to_sphere(&c[k], s.radius).distance);
        }
    }
    best
}

/// Run one scenario.
pub fn run_scenario(sc: Scenario, model: &RobotModel, cfg: &DemoConfig) -> Result<ScenarioResult, String> {
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    let mut kin = Kinematics::new();
    forward_kinematics(model, &q0, &mut kin);
    let start = kin.world_t_tip;
    let script = OperatorScript::pick_and_place(start);
    // The default: until the operator has played its script (its
    // recoveries may take up to RECOVERY_ALLOWANCE_S more); a given
    // duration is wall-clock.
    let stop = cfg.duration_s.is_none().then(|| std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false)));
    let duration = cfg.duration_s.unwrap_or(script.duration_s() + SCRIPT_TAIL_S + RECOVERY_ALLOWANCE_S);
    let recoveries = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
    std::fs::create_dir_all(&cfg.out).map_err(|e| format!("{}: {e}", cfg.out.display()))?;
    let file = cfg.out.join(format!("scenario_{}.mcap", sc.name().to_lowercase()));
    let mut core = CoreConfig::default();
    // This shared VM stalls threads for tens of ms now and then; a real
    // robot PC keeps the 3 ms default.
    core.supervisor.state_timeout_ns = 200_000_000;
    if let Some(h) = cfg.horizon_knots {
        core.solver.mode = rt_core::optimizer::SolverMode::Horizon;
        core.solver.horizon.knots = h;
        core.solver.validate().map_err(|e| format!("--horizon: {e}"))?;
    }
    let link = match &cfg.fci {
        Some(f) => {
            // The robot judges its measured velocity too (fci::FCI_MAX_HARD_FRACTION).
            core.shaping.hard_fraction = core.shaping.hard_fraction.min(teleop_robot_link::fci::FCI_MAX_HARD_FRACTION);
            teleop_robot_link::fci::move_to(f, model, &q0)?;
            PlantLink::Fci(Box::new(f.clone()))
        }
        None => PlantLink::InProcess(PlantConfig { block_width_m: 0.05, ..Default::default() }),
    };
    let robot = link.open(model, &q0).map_err(|e| e.to_string())?;
    let mut session = SessionConfig {
        model: model.clone(),
        core,
        duration_s: duration,
        robot,
        // SCHED_FIFO where the process may (warn otherwise), so perception
        // on the other thread cannot delay the control cycle.
        rt: RtSettings::realtime(80, rt_core::rt_setup::RtPolicy::Warn),
        period_ns: 1_000_000,
        watchdog_stall_periods: 1000,
        operator_hz: 90.0,
        perception_hz: 30.0,
        stop: stop.clone(),
        telemetry: Vec::new(),
        keep_commands: false,
        reseed: cfg.reseed.map(|b| {
            Box::new(teleop_gpu_ik::reseed::Worker::new(model, teleop_gpu_ik::reseed::ReseedWorkerConfig::new(b)))
                as Box<dyn teleop_runtime::ReseedWorker>
        }),
    };
    // The operator sees the arm through a live view: through the live link
    // (whose sender plays the script), or in-process (the runtime polls it).
    let live = std::sync::Arc::new(teleop_operator::live::LiveView::new(model.clone()));
    let op = demo_operator(
        OperatorScript::pick_and_place(start),
        live.clone(),
        stop.clone(),
        recoveries.clone(),
        cfg.operator_dropout,
    );
    let (link, operator) = match cfg.operator_link.as_deref() {
        Some(transport) => {
            let l = DemoLink::start(transport, live.clone(), Box::new(op), duration, stop.clone())?;
            let attached = OperatorSource::Attached(l.endpoints.link.clone());
            (Some(l), attached)
        }
        None => (None, OperatorSource::Script(Box::new(op))),
    };
    session.telemetry.push(Box::new(teleop_operator::live::LiveSink(live)));
    session.telemetry.push(Box::new(teleop_recording::RecordingSink::new(&file, model, "fr3", &core)));
    let obstacles: ObstacleScript = match &cfg.perception {
        Some(make) => make(sc, model),
        None => Box::new(move |t: f64, _: &RobotState| Some(scene_truth(sc, t))),
    };
    let mut zenoh_obstacles = None;
    if let Some(z) = &cfg.zenoh {
        session.telemetry.push(Box::new(teleop_zenoh::telemetry::ZenohTelemetry::new(
            z.session.clone(),
            &z.cfg,
            model.dof(),
            z.telemetry_hz,
        )?));
        if let Some(f) = &z.foxglove {
            session.telemetry.push(Box::new(f.sink(model, "fr3", teleop_foxglove::DEFAULT_DECIMATION)));
        }
        if z.perception {
            zenoh_obstacles = Some(std::sync::Arc::new(teleop_zenoh::obstacles::ObstacleSubscriber::with_session(
                z.session.clone(),
                &z.cfg,
                teleop_zenoh::obstacles::StampClock::default(),
            )));
        }
    }
    let obstacles = match &zenoh_obstacles {
        Some(sub) => teleop_runtime::ObstacleSource::Attached(sub.clone()),
        None => teleop_runtime::ObstacleSource::Script(obstacles),
    };
    let progress = cfg.progress;
    let name = sc.name();
    let ticker = std::thread::spawn(move || {
        let t0 = std::time::Instant::now();
        while progress && t0.elapsed().as_secs_f64() < duration {
            std::thread::sleep(std::time::Duration::from_secs(2));
            eprintln!("  scenario {name}: {:.0} / {:.0} s", t0.elapsed().as_secs_f64().min(duration), duration);
        }
    });
    let rep: SessionReport =
        teleop_runtime::run_session_with(session, operator, obstacles).map_err(|e| e.to_string())?;
    let _ = ticker.join();
    let operator_link = link.map(|l| l.finish());
    if let Some(e) = rep.recorder_error {
        return Err(format!("recorder: {e}"));
    }
    // Metrics from the recording.
    let bytes = read_file(&file)?;
    let inp = replay_inputs(&bytes)?;
    let t_start = inp.cycles.first().map(|c| c.now_ns).unwrap_or(0);
    let (mut se, mut n_track) = (0.0, 0u64);
    let mut min_c = f64::INFINITY;
    let mut collisions = 0;
    let mut compute = Vec::with_capacity(inp.cycles.len());
    let mut jitter = Vec::with_capacity(inp.cycles.len());
    // The placement instant: when the gripper has opened (GRIPPER_OPENING_S
    // after its release) from the cycle in which the core first saw the
    // operator's release, on the recording's own clock. (Through the live
    // link the messages are renumbered and stamped on arrival, and the first
    // ones may never arrive, so the script's clock is not recoverable from
    // them.) Without a recorded release, the script's release time from the
    // session start.
    let release_ns = inp
        .cycles
        .windows(2)
        .find(|w| w[0].operator.is_some_and(|o| o.gripper) && w[1].operator.is_some_and(|o| !o.gripper))
        .map(|w| w[1].now_ns + (GRIPPER_OPENING_S * 1e9) as u64)
        .unwrap_or(t_start + (script.release_time_s() * 1e9) as u64);
    let mut placement_error = f64::INFINITY;
    let mut series = Vec::with_capacity(inp.cycles.len() / 10 + 1);
    let influence = core.solver.collision_influence_m;
    for r in &inp.cycles {
        let t = (r.now_ns - t_start) as f64 * 1e-9;
        compute.push(r.compute_ns);
        jitter.push(r.jitter_ns);
        let truth = scene_truth(sc, t);
        let c = clearance(model, &mut kin, &r.q_cmd, &truth);
        min_c = min_c.min(c);
        if c < 0.0 {
            collisions += 1;
        }
        let tip = kin.world_t_tip.pos;
        let target = r.operator.map(|o| Vec3::new(o.position[0], o.position[1], o.position[2]));
        if r.state == 1 && c >= influence {
            if let Some(tp) = target {
                se += (tip - tp).norm_squared();
                n_track += 1;
            }
        }
        if (r.now_ns as f64 - release_ns as f64).abs() < 0.6e6 {
            placement_error = (tip - Vec3::new(PLACE[0], PLACE[1], PLACE[2])).norm();
        }
        if r.cycle % 10 == 0 {
            series.push((t, tip, target.unwrap_or(tip)));
        }
    }
    let transitions = rep.transitions.iter().map(|t| t.describe(1_000_000)).collect();
    let plots = crate::plots::write_scenario_plots(&cfg.out, sc.name(), &series, &scene_truth(sc, 0.0))?;
    let ex = rep.executor.unwrap_or_default();
    Ok(ScenarioResult {
        name: sc.name().into(),
        description: sc.description().into(),
        latency_us: teleop_runtime::timing::percentiles_us(&compute),
        tracking_rmse_m: if n_track > 0 { (se / n_track as f64).sqrt() } else { f64::NAN },
        min_clearance_m: min_c,
        collisions,
        deadline_misses: ex.missed_periods,
        transitions,
        cycles: inp.cycles.len() as u64,
        placement_error_m: placement_error,
        placement_reached: placement_error < 0.01,
        plant_reflex: rep.robot.reflex,
        telemetry_dropped: rep.telemetry_dropped,
        jitter_us: teleop_runtime::timing::percentiles_us(&jitter),
        recording: file.display().to_string(),
        plots: plots.iter().map(|p| p.display().to_string()).collect(),
        operator_link,
        operator_recoveries: recoveries.load(std::sync::atomic::Ordering::Relaxed),
        zenoh_obstacles: zenoh_obstacles.map(|s| s.intake().counters()),
        reseed: cfg.reseed.map(|_| rep.reseed),
        reseed_worker: rep.reseed_worker.clone(),
        robot_errors: robot_error_names(&rep.robot),
        robot_failure: rep.robot_failure.clone(),
        fci: fci_json(&rep.robot),
    })
}

/// The demo's operator through the live link: the pick-and-place script
/// becomes VR messages (absolute mapping, identity calibration) sent over a
/// real loopback ZMQ or WebSocket connection. Not real-time.
struct DemoLink {
    endpoints: teleop_operator::Endpoints,
    sender: std::thread::JoinHandle<Result<(), String>>,
}

impl DemoLink {
    fn start(
        transport: &str,
        live: std::sync::Arc<teleop_operator::live::LiveView>,
        mut operator: teleop_runtime::OperatorScript,
        duration_s: f64,
        stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    ) -> Result<Self, String> {
        use teleop_operator::link::LinkConfig;
        use teleop_operator::mapping::{MappingConfig, MappingMode};
        use teleop_operator::message::{to_json, Buttons};
        let ep = teleop_operator::EndpointConfig {
            zmq: (transport == "zmq").then(|| "tcp://127.0.0.1:*".to_string()),
            http: (transport == "websocket").then(|| "127.0.0.1:0".parse().expect("an address")),
            web_root: None,
            allow_remote: false,
            robot_name: "fr3".into(),
        };
        if ep.zmq.is_none() && ep.http.is_none() {
            return Err(format!("--operator-link: '{transport}' (expected zmq or websocket)"));
        }
        let link_cfg = LinkConfig {
            mapping: MappingConfig { mode: MappingMode::Absolute, ..Default::default() },
            ..Default::default()
        };
        let endpoints = teleop_operator::start(&ep, link_cfg, Some(live.clone()))?;
        let zmq_endpoint = endpoints.zmq.as_ref().map(|z| z.endpoint.clone());
        let ws_url = endpoints.web.as_ref().map(|w| format!("ws://{}/ws", w.local_addr));
        let lv = live.clone();
        let sender = std::thread::spawn(move || -> Result<(), String> {
            enum Tx {
                Zmq(zmq::Socket),
                Ws(Box<tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>>>),
            }
            let mut tx = match (zmq_endpoint, ws_url) {
                (Some(e), _) => {
                    let ctx = zmq::Context::new();
                    let s = ctx.socket(zmq::PUB).map_err(|e| e.to_string())?;
                    s.connect(&e).map_err(|e| e.to_string())?;
                    Tx::Zmq(s)
                }
                (_, Some(u)) => Tx::Ws(Box::new(tungstenite::connect(u).map_err(|e| e.to_string())?.0)),
                _ => return Err("no endpoint".into()),
            };
            // The script's clock starts with the session (the first recorded state).
            let w0 = std::time::Instant::now();
            while lv.world_t_tip().is_none() && w0.elapsed().as_secs_f64() < 30.0 {
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            let t0 = std::time::Instant::now();
            let (mut seq, mut gripper) = (0u64, false);
            let stopped = || stop.as_ref().is_some_and(|s| s.load(std::sync::atomic::Ordering::Relaxed));
            while t0.elapsed().as_secs_f64() < duration_s && !stopped() {
                let Some(OperatorCommand { world_t_target: target, deadman, clutch, gripper: closed }) =
                    operator(t0.elapsed().as_secs_f64())
                else {
                    // Dropped: nothing is sent this time.
                    std::thread::sleep(std::time::Duration::from_micros(11_111));
                    continue;
                };
                seq += 1;
                // The button is a press: one message with it down toggles the gripper.
                let press = closed != gripper;
                gripper = closed;
                let b = Buttons { deadman, clutch, gripper: press };
                let m = to_json(
                    seq,
                    teleop_runtime::timing::monotonic_ns(),
                    [target.pos.x, target.pos.y, target.pos.z],
                    target.quaternion_xyzw(),
                    b,
                );
                match &mut tx {
                    Tx::Zmq(s) => s.send(m.as_str(), 0).map_err(|e| e.to_string())?,
                    Tx::Ws(ws) => ws.send(tungstenite::Message::text(m)).map_err(|e| e.to_string())?,
                }
                std::thread::sleep(std::time::Duration::from_micros(11_111));
            }
            if let Tx::Ws(ws) = &mut tx {
                let _ = ws.close(None);
            }
            Ok(())
        });
        Ok(Self { endpoints, sender })
    }

    fn finish(self) -> teleop_operator::link::LinkCounters {
        if let Ok(Err(e)) = self.sender.join() {
            eprintln!("demo operator link: {e}");
        }
        self.endpoints.link.counters()
    }
}

/// The table like the paper's Table 1.
pub fn table(results: &[ScenarioResult]) -> String {
    let mut s = String::new();
    s.push_str("scenario                               | latency us: min     avg     p99   p99.9     max | track rmse mm | min clear mm | collisions | misses | placed | transitions\n");
    s.push_str("---------------------------------------|------------------------------------------------|---------------|--------------|------------|--------|--------|------------\n");
    for r in results {
        s.push_str(&format!(
            "{:<38} | {:>14.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1} | {:>13.3} | {:>12.1} | {:>10} | {:>6} | {:>6} | {}\n",
            format!("{} {}", r.name, r.description),
            r.latency_us.min,
            r.latency_us.avg,
            r.latency_us.p99,
            r.latency_us.p999,
            r.latency_us.max,
            r.tracking_rmse_m * 1e3,
            r.min_clearance_m * 1e3,
            r.collisions,
            r.deadline_misses,
            if r.placement_reached { "yes" } else { "no" },
            r.transitions.len()
        ));
    }
    s.push_str("paper (GPU, 25-30 Hz): A 14/20/63 ms, B 29/35/106 ms, C 30/38/111 ms (min/avg/max planning latency)\n");
    s
}

/// Where the demo writes by default.
pub fn default_out() -> PathBuf {
    Path::new("out").join("demo")
}

/// The robot's error flags seen in a session, by libfranka's names (FCI;
/// empty for the simulated plant). Not real-time.
pub fn robot_error_names(r: &teleop_runtime::RobotReport) -> Vec<&'static str> {
    r.clocked.map(|c| teleop_robot_link::fci::error_names(c.robot_errors)).unwrap_or_default()
}

/// Whether the robot link was lost during the session (FCI: the robot
/// stopped answering). Not real-time.
pub fn robot_link_lost(rep: &SessionReport) -> bool {
    rep.robot.clocked.is_some() && rep.robot_failure.as_deref().is_some_and(|f| f.contains("stopped answering"))
}

/// The FCI figures of a session as `--json` gives them (`null` for the
/// simulated plant): `command_success_rate_min`, `cycle_us` (state received
/// -> command sent: min, p50, p99, p99.9, max), `lost_cycles`, `states`,
/// `references` (states after which the robot had extrapolated and the
/// core continued from its reference), `resyncs` (states read late after
/// a gap and left unanswered), `server_version`, `robot_mode`.
/// Not real-time.
pub fn fci_json(r: &teleop_runtime::RobotReport) -> serde_json::Value {
    match r.clocked {
        None => serde_json::Value::Null,
        Some(c) => serde_json::json!({
            "server_version": c.server_version,
            "command_success_rate_min": c.command_success_rate_min,
            "cycle_us": {
                "min": c.cycle_min_ns as f64 / 1e3,
                "p50": c.cycle_ns.p50_ns as f64 / 1e3,
                "p99": c.cycle_ns.p99_ns as f64 / 1e3,
                "p99.9": c.cycle_ns.p999_ns as f64 / 1e3,
                "max": c.cycle_ns.max_ns as f64 / 1e3,
                "count": c.cycle_ns.count,
            },
            "lost_cycles": c.lost_cycles,
            "states": c.states,
            "references": c.references,
            "resyncs": c.resyncs,
            "robot_mode": c.robot_mode,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1.0 / 90.0;

    fn operator() -> (ScriptedOperator, OperatorScript) {
        let mut q0 = [0.0; MAX_JOINTS];
        q0[..7].copy_from_slice(&READY_Q);
        let model = demo_model().unwrap();
        let mut kin = Kinematics::new();
        forward_kinematics(&model, &q0, &mut kin);
        let start = kin.world_t_tip;
        (ScriptedOperator::new(OperatorScript::pick_and_place(start)), OperatorScript::pick_and_place(start))
    }

    /// The operator, followed by the arm (Tracking at the script's pose)
    /// for 2 s of its script; and the wall time reached.
    fn tracked_for_2_s() -> (ScriptedOperator, OperatorScript, f64) {
        let (mut op, script) = operator();
        let mut t = 0.0;
        while t < 2.0 {
            op.next(t, Some((1, script.at(t).world_t_target)));
            t += DT;
        }
        (op, script, t)
    }

    fn same(a: &OperatorCommand, b: &OperatorCommand) -> bool {
        (a.world_t_target.pos - b.world_t_target.pos).norm() < 1e-12
            && (a.world_t_target.rot - b.world_t_target.rot).norm() < 1e-12
            && (a.deadman, a.clutch, a.gripper) == (b.deadman, b.clutch, b.gripper)
    }

    #[test]
    fn an_operator_that_is_followed_plays_its_script_and_its_own_pause_is_no_recovery() {
        let (mut op, script) = operator();
        let mut t = 0.0;
        while t < script.duration_s() + 0.2 {
            let expect = script.at(t);
            // The arm follows whenever the deadman is held, holds when it is not (the 1 s pause).
            let state = if expect.deadman { 1 } else { 2 };
            let got = op.next(t, Some((state, expect.world_t_target)));
            assert!(same(&got, &expect), "t {t}: {got:?} vs {expect:?}");
            t += DT;
        }
        assert_eq!(op.recoveries(), 0);
        assert!(op.finished());
    }

    #[test]
    fn an_unasked_hold_is_recovered_at_the_arm_and_the_script_goes_on_from_where_it_stopped() {
        // Tracking into the approach.
        let (mut op, script, mut t) = tracked_for_2_s();
        // The arm holds (SUP-02) a little off the script's pose.
        let hand = script.at(op.script_time_s()).world_t_target;
        let mut arm = hand;
        arm.pos += Vec3::new(0.004, -0.003, 0.002);
        let first = op.next(t, Some((2, arm)));
        let frozen = op.script_time_s();
        assert_eq!(op.recoveries(), 1);
        assert!(!first.deadman, "the deadman is released at once");
        assert!((first.world_t_target.pos - hand.pos).norm() < 1e-12, "the hand starts where it was");
        // Released while the hand reaches the arm (at least RECOVERY_RELEASE_S),
        // then pressed there, with the clock stopped.
        let t_hold = t;
        let mut pressed_at = None;
        let mut prev = first.world_t_target.pos;
        while pressed_at.is_none() {
            t += DT;
            let o = op.next(t, Some((2, arm)));
            assert!((o.world_t_target.pos - prev).norm() / DT <= RECOVERY_REACH_SPEED_M_PER_S + 1e-9, "a calm hand");
            prev = o.world_t_target.pos;
            if o.deadman {
                assert!((o.world_t_target.pos - arm.pos).norm() < 1e-12, "pressed at the arm");
                pressed_at = Some(t);
            }
            assert!(t - t_hold < RECOVERY_RELEASE_S + 2.0 * DT, "pressed again in time");
        }
        assert!(pressed_at.unwrap() - t_hold >= RECOVERY_RELEASE_S - 1e-9);
        assert!((op.script_time_s() - frozen).abs() < 1e-12, "the script waits");
        // Not tracking for RECOVERY_RETRY_S: the operator tries the release again.
        let t_press = pressed_at.unwrap();
        let mut released_again = false;
        while t < t_press + RECOVERY_RETRY_S + 2.0 * DT {
            t += DT;
            released_again |= !op.next(t, Some((2, arm))).deadman;
        }
        assert!(released_again, "a retry after RECOVERY_RETRY_S");
        assert_eq!(op.recoveries(), 1, "a retry is the same recovery");
        // Pressed again, then the arm tracks: the hand blends back onto the script.
        let mut o = op.next(t, Some((2, arm)));
        while !o.deadman {
            t += DT;
            o = op.next(t, Some((2, arm)));
        }
        let t_track = t + DT;
        let goal = script.at(frozen);
        let mut prev = arm.pos;
        let mut t2 = t_track;
        while t2 < t_track + RECOVERY_BLEND_S - DT {
            let o = op.next(t2, Some((1, arm)));
            assert!(o.deadman, "deadman held in the blend");
            let d_goal = (o.world_t_target.pos - goal.world_t_target.pos).norm();
            assert!(d_goal <= (prev - goal.world_t_target.pos).norm() + 1e-12, "moves toward the script");
            prev = o.world_t_target.pos;
            t2 += DT;
        }
        assert!((op.script_time_s() - frozen).abs() < 1e-12, "the clock waits through the blend");
        // Back on the script where it stopped, and the clock runs on.
        t2 += 2.0 * DT;
        let o = op.next(t2, Some((1, arm)));
        assert!(same(&o, &script.at(frozen)), "{o:?}");
        let o = op.next(t2 + DT, Some((1, arm)));
        assert!(same(&o, &script.at(frozen + DT)), "{o:?}");
        // It finishes as much later as the recovery took.
        let lost = t2 - t_hold;
        assert!(!op.finished());
        let mut t3 = t2 + DT;
        while !op.finished() {
            t3 += DT;
            let e = script.at(op.script_time_s() + DT);
            op.next(t3, Some((1, e.world_t_target)));
        }
        assert!((t3 - script.duration_s() - lost).abs() < 3.0 * DT, "{t3} vs {} + {lost}", script.duration_s());
    }

    #[test]
    fn the_hand_reaches_a_far_arm_calmly_so_the_link_sees_no_jump() {
        let (mut op, script, mut t) = tracked_for_2_s();
        // The arm stopped 20 cm back along the path (the operator went on
        // during a stall).
        let mut arm = script.at(op.script_time_s()).world_t_target;
        arm.pos += Vec3::new(0.0, 0.0, 0.2);
        let mut prev = op.next(t, Some((2, arm))).world_t_target;
        let t_hold = t;
        let mut peak: f64 = 0.0;
        loop {
            t += DT;
            let o = op.next(t, Some((2, arm)));
            peak = peak.max((o.world_t_target.pos - prev.pos).norm() / DT);
            prev = o.world_t_target;
            if o.deadman {
                break;
            }
            assert!(t - t_hold < 2.0, "never pressed");
        }
        // Minimum jerk over 1.875 d / v: the peak speed is v (sampled a little below).
        let expect_s = 1.875 * 0.2 / RECOVERY_REACH_SPEED_M_PER_S;
        assert!((t - t_hold - expect_s).abs() < 2.0 * DT, "{} vs {expect_s}", t - t_hold);
        assert!(peak <= RECOVERY_REACH_SPEED_M_PER_S + 1e-9 && peak > 0.9 * RECOVERY_REACH_SPEED_M_PER_S, "{peak}");
        assert!((prev.pos - arm.pos).norm() < 1e-12);
    }

    #[test]
    fn no_recovery_from_safe_posture_or_without_a_view_of_the_arm() {
        let (mut op, script, mut t) = tracked_for_2_s();
        for seen in [Some((3, script.at(t).world_t_target)), None] {
            let o = op.next(t, seen);
            assert!(same(&o, &script.at(op.script_time_s())));
            t += DT;
        }
        assert_eq!(op.recoveries(), 0);
    }
}
