//! The per-cycle telemetry record the core hands to non-real-time consumers
//! (the recorder) through the bounded SPSC queue. A plain `Copy` value:
//! building and pushing it is wait-free, O(1), no allocation.
//!
//! It carries every input the cycle used (so a recording can be replayed
//! through a fresh core bit for bit) and everything it produced.

use crate::clock::Clock;
use crate::control_core::{CycleOutput, OperatorSample, RobotState};
use crate::model::{JointVector, MAX_JOINTS};
use crate::optimizer::SolveStatus;
use crate::reseed::{IkRequest, IkSuggestion, SuggestionVerdict};
use core::cell::Cell;

/// Capacity of the telemetry queue (about 4 s at 1 kHz).
pub const TELEMETRY_QUEUE_LEN: usize = 4096;

/// One cycle, inputs and outputs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CycleRecord {
    /// Cycle index (from 0, consecutive: a gap means a lost record).
    pub cycle: u64,
    /// The time the core was given, nanoseconds.
    pub now_ns: u64,
    /// The operator sample in the slot (`None`: never received).
    pub operator: Option<OperatorSample>,
    /// The robot state in the slot.
    pub robot: Option<RobotState>,
    /// Sequence number of the obstacle buffer used (0: none yet).
    pub obstacles_seq: u64,
    /// The watchdog flag the cycle saw.
    pub watchdog_fault: bool,
    /// The failed-recording flag the cycle saw (SUP-10; set by the glue).
    pub recording_failed: bool,
    /// The command sent.
    pub q_cmd: JointVector,
    /// The target the controller used: position (m) and quaternion `[x, y, z, w]`.
    pub target: [f64; 7],
    /// Supervisor state after the cycle (`SupervisorState as u8`).
    pub state: u8,
    /// Transition taken: (from, to, reason) as `u8`s.
    pub transition: Option<(u8, u8, u8)>,
    /// Solver status (`None`: the solver did not run).
    pub solver_status: Option<SolveStatus>,
    /// Solver iterations.
    pub iterations: u32,
    /// Solver's minimum clearance among candidates (m; `inf` if none near).
    pub min_clearance_m: f64,
    /// Tip position error of the solution (m).
    pub position_error_m: f64,
    /// SUP-05 fired this cycle.
    pub solver_fallback: bool,
    /// The operator sample was rejected.
    pub operator_rejected: bool,
    /// Speed scale applied.
    pub speed_scale: f64,
    /// Wake-up jitter of this cycle, ns (filled by the executor glue).
    pub jitter_ns: u64,
    /// Compute time of this cycle, ns (filled by the executor glue).
    pub compute_ns: u64,
    /// The solver clock's readings this cycle, in order (replay feeds them back).
    pub clock_reads: [u64; MAX_CLOCK_READS],
    /// How many of `clock_reads` are used.
    pub n_clock_reads: u8,
    /// The batched-IK suggestion the cycle saw (replay feeds it back, so no GPU is needed).
    pub suggestion: Option<IkSuggestion>,
    /// What the core did with it.
    pub suggestion_verdict: Option<SuggestionVerdict>,
    /// The batched-IK request the cycle emitted.
    pub ik_request: Option<IkRequest>,
    /// In SafePosture: the safe path's status (`SafePathStatus as u8`).
    pub safe_path: Option<u8>,
    /// What the robot reported beyond the core's state (FCI), for the
    /// recording; not an input of the core (replay does not need it).
    pub robot_detail: Option<RobotDetail>,
}

/// A robot's own state fields that the core does not use (FCI's): recorded
/// on their own channel. Plain data.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobotDetail {
    /// The robot's time of the state, ms.
    pub robot_time_ms: u64,
    /// The desired position the robot's motion generator applied, rad (`q_d`).
    pub q_d_rad: JointVector,
    /// Measured joint torques, Nm (`tau_J`).
    pub tau_j_nm: JointVector,
    /// The robot's `control_command_success_rate` (0..1, last 100 cycles).
    pub command_success_rate: f64,
    /// The robot's mode (libfranka's `RobotMode` order: Other, Idle, Move,
    /// Guiding, Reflex, UserStopped, AutomaticErrorRecovery).
    pub robot_mode: u8,
    /// `current_errors | last_motion_errors` (bit `i`: libfranka's flag `i`).
    pub robot_errors: u64,
}

/// Most clock readings one cycle records.
pub const MAX_CLOCK_READS: usize = 16;

/// A clock that remembers what it returned (for recordings). Wait-free, no allocation.
pub struct RecordingClock<'a> {
    inner: &'a dyn Clock,
    reads: Cell<[u64; MAX_CLOCK_READS]>,
    n: Cell<u8>,
}

impl<'a> RecordingClock<'a> {
    /// Wrap a clock.
    pub fn new(inner: &'a dyn Clock) -> Self {
        Self { inner, reads: Cell::new([0; MAX_CLOCK_READS]), n: Cell::new(0) }
    }
    /// The readings so far and their count; resets the record.
    pub fn take(&self) -> ([u64; MAX_CLOCK_READS], u8) {
        let out = (self.reads.get(), self.n.get());
        self.n.set(0);
        out
    }
}

impl Clock for RecordingClock<'_> {
    fn now_ns(&self) -> u64 {
        let t = self.inner.now_ns();
        let n = self.n.get() as usize;
        if n < MAX_CLOCK_READS {
            let mut r = self.reads.get();
            r[n] = t;
            self.reads.set(r);
            self.n.set(n as u8 + 1);
        }
        t
    }
}

/// A clock that plays back recorded readings (then keeps returning the last). Wait-free.
pub struct ReplayClock {
    reads: [u64; MAX_CLOCK_READS],
    n: u8,
    at: Cell<u8>,
}

impl ReplayClock {
    /// Play back `reads[..n]`.
    pub fn new(reads: [u64; MAX_CLOCK_READS], n: u8) -> Self {
        Self { reads, n, at: Cell::new(0) }
    }
}

impl Clock for ReplayClock {
    fn now_ns(&self) -> u64 {
        let i = self.at.get();
        if self.n == 0 {
            return 0;
        }
        let idx = (i.min(self.n - 1)) as usize;
        self.at.set(i.saturating_add(1));
        self.reads[idx]
    }
}

impl CycleRecord {
    /// Build from a cycle's inputs and outputs. Wait-free, O(1).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cycle: u64,
        now_ns: u64,
        operator: Option<&OperatorSample>,
        robot: Option<&RobotState>,
        obstacles_seq: u64,
        watchdog_fault: bool,
        out: &CycleOutput,
    ) -> Self {
        let q = out.target.quaternion_xyzw();
        let p = out.target.pos;
        let (status, iterations, clear, pe) = match out.report {
            Some(r) => (Some(r.status), r.iterations, r.min_clearance_m, r.position_error_m),
            None => (None, 0, f64::INFINITY, f64::NAN),
        };
        Self {
            cycle,
            now_ns,
            operator: operator.copied(),
            robot: robot.copied(),
            obstacles_seq,
            watchdog_fault,
            recording_failed: false,
            q_cmd: out.q_cmd,
            target: [p.x, p.y, p.z, q[0], q[1], q[2], q[3]],
            state: out.decision.state as u8,
            transition: out.decision.transition.map(|t| (t.from as u8, t.to as u8, t.reason as u8)),
            solver_status: status,
            iterations,
            min_clearance_m: clear,
            position_error_m: pe,
            solver_fallback: out.solver_fallback,
            operator_rejected: out.operator_rejected,
            speed_scale: out.decision.speed_scale,
            jitter_ns: 0,
            compute_ns: 0,
            clock_reads: [0; MAX_CLOCK_READS],
            n_clock_reads: 0,
            suggestion: out.suggestion,
            suggestion_verdict: out.suggestion_verdict,
            ik_request: out.ik_request,
            safe_path: out.safe_path.map(|s| s as u8),
            robot_detail: None,
        }
    }

    /// An all-zero record (queue filler).
    pub const EMPTY: CycleRecord = CycleRecord {
        cycle: 0,
        now_ns: 0,
        operator: None,
        robot: None,
        obstacles_seq: 0,
        watchdog_fault: false,
        recording_failed: false,
        q_cmd: [0.0; MAX_JOINTS],
        target: [0.0; 7],
        state: 0,
        transition: None,
        solver_status: None,
        iterations: 0,
        min_clearance_m: 0.0,
        position_error_m: 0.0,
        solver_fallback: false,
        operator_rejected: false,
        speed_scale: 0.0,
        jitter_ns: 0,
        compute_ns: 0,
        clock_reads: [0; MAX_CLOCK_READS],
        n_clock_reads: 0,
        suggestion: None,
        suggestion_verdict: None,
        ik_request: None,
        safe_path: None,
        robot_detail: None,
    };
}
