//! The ports a session is written against: what the runtime needs from the
//! robot, the operator, perception, the telemetry consumers and the
//! re-seeding worker. Adapter crates implement them (`teleop-robot-link`,
//! `teleop-operator`, `teleop-perception` through the demo,
//! `teleop-recording`, `teleop-gpu-ik`); the runtime depends on none of them.
//!
//! Only [`RobotInterface::read`] and [`RobotInterface::write`] run on the
//! real-time path (inside the cycle); every other method here runs on a
//! non-real-time thread or at set-up and tear-down.

use rt_core::control_core::{OperatorSample, RobotState};
use rt_core::math::Transform;
use rt_core::model::JointVector;
use rt_core::obstacles::ObstacleBuffer;
use rt_core::reseed::{IkRequest, IkSuggestion};
use rt_core::slot::{SlotReader, SlotWriter};
use rt_core::telemetry::CycleRecord;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// Counters of a packet link to the robot.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Packets sent.
    pub sent: u64,
    /// Valid packets received.
    pub received: u64,
    /// Malformed packets dropped.
    pub malformed: u64,
    /// Valid but stale (out-of-order) packets dropped.
    pub stale: u64,
    /// Valid packets from a sender other than the link's peer, dropped
    /// (a plant follows only the controller it first heard from).
    pub foreign: u64,
}

/// What a robot that clocks the loop (FCI) reported by the end of a session.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ClockedLinkReport {
    /// The robot's server (FCI) version.
    pub server_version: u16,
    /// Lowest `control_command_success_rate` the robot reported while a
    /// motion ran (after its first 100 cycles, over which the robot's
    /// 100-cycle window is still filling); 1.0 when none was reported.
    pub command_success_rate_min: f64,
    /// Cycles lost: states the robot sent that the loop never saw (the
    /// robot's time stamps advanced by more than one period).
    pub lost_cycles: u64,
    /// State received -> command sent, ns (the loop's own latency).
    pub cycle_ns: rt_core::executor::HistogramSummary,
    /// The smallest state -> command time, ns (0: none).
    pub cycle_min_ns: u64,
    /// The robot's error flags seen during the session (bit `i`: flag `i`
    /// in libfranka's order; `current_errors` and `last_motion_errors`).
    pub robot_errors: u64,
    /// The robot's mode in its last state (libfranka's `RobotMode` order).
    pub robot_mode: u8,
    /// States received.
    pub states: u64,
    /// States whose applied reference was neither of the last two commands
    /// (the robot extrapolated missed cycles), handed to the core as
    /// [`rt_core::control_core::RobotState::reference`].
    pub references: u64,
    /// States read after a gap in the robot's clock and left unanswered
    /// (the next state answered instead, at its arrival).
    pub resyncs: u64,
}

/// What the robot reported by the end of a session.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RobotReport {
    /// Commands the robot reported receiving.
    pub received: u64,
    /// Command periods the robot reported missing.
    pub missed: u64,
    /// The robot's reflex code at the end (0: none).
    pub reflex: u8,
    /// The packet link's own counters (`None`: no packet link, e.g. in-process).
    pub link: Option<LinkStats>,
    /// A robot that clocks the loop (FCI): its figures.
    pub clocked: Option<ClockedLinkReport>,
}

/// The robot as the cycle sees it: one read and one write per cycle.
///
/// The executor clocks the loop and the robot is polled ([`read`](Self::read)
/// returns the newest state, or none yet), except for a robot that clocks
/// the loop itself ([`clocks_the_loop`](Self::clocks_the_loop), FCI: its
/// state packet starts each cycle), whose `read` is its blocking receive in
/// place of the executor's sleep.
pub trait RobotInterface: Send {
    /// The configuration the session starts from (the robot's measured
    /// position where it reports one). Not real-time (set-up).
    fn initial_q(&self) -> JointVector;
    /// The newest robot state at cycle time `now_ns`, or `None` when none has
    /// arrived yet. **Real-time**: non-blocking, no allocation (a robot that
    /// clocks the loop blocks here until its next state, and stamps it).
    fn read(&mut self, now_ns: u64) -> Option<RobotState>;
    /// Send this cycle's joint command (the core's `command_seq`, which the
    /// robot's states report back as [`RobotState::command_seq`]) and
    /// gripper request. **Real-time**: non-blocking, no allocation.
    fn write(&mut self, now_ns: u64, command_seq: u64, q_cmd: &JointVector, gripper_closed: bool);
    /// What the robot reported. Not real-time (tear-down).
    fn report(&self) -> RobotReport;
    /// A handle of its own on the link that stops the robot from another
    /// thread (SUP-08: the watchdog's). Not real-time (set-up).
    fn stop_handle(&self) -> Box<dyn RobotStop>;
    /// Whether the robot's state packets clock the loop (FCI): then
    /// [`read`](Self::read) waits for the next state (bounded by the link's
    /// own timeout) and the executor does not sleep. Not real-time (set-up).
    fn clocks_the_loop(&self) -> bool {
        false
    }
    /// On the control thread, before the first cycle and before the
    /// watchdog starts: what must happen there (FCI: start the robot's
    /// motion, a TCP exchange). Not real-time.
    fn prepare(&mut self) {}
    /// The loop is over: end the robot's motion (FCI: the last command is
    /// sent as finished). Called once, on the control thread, after the last
    /// cycle. Not real-time.
    fn finish(&mut self) {}
    /// The robot's own fields of the newest state (FCI), for the recording.
    /// Real-time: wait-free, no allocation.
    fn detail(&self) -> Option<rt_core::telemetry::RobotDetail> {
        None
    }
    /// The robot is gone for good (FCI: the connection was lost): the
    /// session winds down as on a stop request. Real-time: wait-free.
    fn gone(&self) -> bool {
        false
    }
    /// The link's own account of why it failed, if it did (a lost
    /// connection, the robot's reflex by name). Not real-time (tear-down).
    fn failure(&self) -> Option<String> {
        None
    }
}

/// Stops the robot without the control thread: the watchdog holds one
/// (SUP-08), with its own handle on the socket or plant, so a hung or
/// stalled control loop cannot keep the robot moving.
pub trait RobotStop: Send {
    /// Ask the robot to stop (brake and latch: it follows no further
    /// command). Bounded and non-blocking; may be called more than once.
    fn stop(&self);
}

/// One operator sample from a script: the target pose and the three buttons.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OperatorCommand {
    /// The target end-effector pose, robot base frame.
    pub world_t_target: Transform,
    /// The deadman button is held.
    pub deadman: bool,
    /// The clutch button is held.
    pub clutch: bool,
    /// The gripper is asked to close.
    pub gripper: bool,
}

/// What the operator does at time `t_s` (seconds since start); `None`: no
/// message this time. Not real-time (runs on the operator thread).
pub type OperatorScript = Box<dyn FnMut(f64) -> Option<OperatorCommand> + Send>;

/// The obstacles perception reports at time `t_s`, given the newest measured
/// robot state (for the self-filter); `None`: no update. Not real-time (runs
/// on the perception thread).
pub type ObstacleScript = Box<dyn FnMut(f64, &RobotState) -> Option<ObstacleBuffer> + Send>;

/// Where the operator's samples come from.
pub enum OperatorSource {
    /// A script polled at the session's operator rate on the runtime's
    /// operator thread.
    Script(OperatorScript),
    /// An adapter that publishes on its own threads (a live link): it gets
    /// the operator slot's writer once, at start.
    Attached(Arc<dyn AttachOperator>),
}

/// An operator adapter with its own threads (ZMQ, WebSocket): it takes the
/// operator slot's writer at start and publishes into it. Not real-time.
pub trait AttachOperator: Send + Sync {
    /// Take the operator slot's writer (called once, before the loop starts).
    fn attach(&self, writer: SlotWriter<'static, OperatorSample>);
}

/// Where the obstacle buffers come from.
pub enum ObstacleSource {
    /// A script polled at the session's perception rate on the runtime's
    /// perception thread, with the newest robot state.
    Script(ObstacleScript),
    /// An adapter that receives buffers on its own threads (perception in
    /// another process, over Zenoh): it gets the obstacle slot's writer and
    /// the telemetry channel once, at start.
    Attached(Arc<dyn AttachObstacles>),
}

/// An obstacle adapter with its own threads. Not real-time.
pub trait AttachObstacles: Send + Sync {
    /// Take the obstacle slot's writer and the telemetry channel (called
    /// once, before the loop starts). Every buffer goes to `to_telemetry`
    /// first, then into the slot, so each buffer a cycle can see is
    /// recorded; each carries a `seq` above the last one written and a
    /// `stamp_ns` on the core's clock no later than its arrival.
    fn attach(
        &self,
        writer: SlotWriter<'static, ObstacleBuffer>,
        to_telemetry: crossbeam_channel::Sender<ObstacleBuffer>,
    );
}

/// A consumer of the core's telemetry, fed on the runtime's telemetry
/// thread in cycle order. Not real-time: it may block and allocate, and the
/// core never waits for it (the queue counts what it drops).
pub trait TelemetrySink: Send {
    /// Called once, before the control loop starts (on the thread that
    /// starts the session, so a sink that cannot start, e.g. an unwritable
    /// recording path, is a start-up error), with the configuration the
    /// session starts from.
    fn start(&mut self, q_start: &JointVector) -> Result<(), String>;
    /// Whether the session may not run without it (SUP-10): a required sink
    /// that fails during the run holds the arm for the rest of the session.
    /// The recording is required; a live view is not.
    fn required(&self) -> bool {
        true
    }
    /// Each obstacle buffer published to the core, before any cycle that can see it.
    fn obstacles(&mut self, buffer: &ObstacleBuffer) -> Result<(), String>;
    /// Each cycle's record, in order.
    fn cycle(&mut self, record: &CycleRecord) -> Result<(), String>;
    /// The session is over: flush. Returns the messages this sink wrote.
    fn finish(self: Box<Self>) -> Result<u64, String>;
}

/// What the re-seeding worker did during a session.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct ReseedWorkerReport {
    /// The backend it ran on (`gpu`, `cpu`), or `None` when it could not start.
    pub backend: Option<String>,
    /// The adapter description.
    pub adapter: String,
    /// Requests it solved.
    pub solved: u64,
    /// Suggestions it published.
    pub published: u64,
    /// Requests whose answer failed the f64 check (not finite or outside the limits) and were not published.
    pub discarded: u64,
    /// Batch failures (device errors).
    pub errors: u64,
    /// Wall time per solve, microseconds (mean), for information.
    pub mean_solve_us: f64,
    /// Why it could not start or the first error, if any.
    pub error: Option<String>,
}

/// The re-seeding worker: answers the core's IK requests with suggestions,
/// on its own thread. Not real-time: the core only publishes requests and
/// reads suggestions (wait-free) and never waits for it.
pub trait ReseedWorker: Send {
    /// Run until `stop` is set. `now_ns` is the core's clock (suggestions are stamped with it).
    fn run(
        self: Box<Self>,
        requests: SlotReader<'static, IkRequest>,
        suggestions: SlotWriter<'static, IkSuggestion>,
        stop: Arc<AtomicBool>,
        now_ns: fn() -> u64,
    ) -> ReseedWorkerReport;
}
