//! A running controller: the real-time core on the fixed-rate executor, fed
//! by wait-free slots (operator target, obstacles) that non-real-time threads
//! fill, talking to the robot through a [`RobotInterface`], with a watchdog,
//! and a telemetry thread draining the core's queue into the
//! [`TelemetrySink`]s (the recording, the live view).
//!
//! Threads (each started by one function below):
//!
//! | thread | function | touches |
//! |---|---|---|
//! | control (SCHED_FIFO where allowed) | [`RtCycle::cycle`] via `Executor::spawn` | reads the operator, obstacle and suggestion slots; the robot's read/write; writes the state and request slots and pushes one record into the telemetry queue |
//! | watchdog | [`spawn_watchdog`] | the control thread's heartbeat counter; latches the watchdog flag |
//! | operator | [`spawn_operator`] | writes the operator slot (a script), or hands its writer to a live link |
//! | perception | [`spawn_perception`] | reads the state slot, writes the obstacle slot and the recorder's obstacle channel |
//! | telemetry | [`spawn_telemetry`] | pops the telemetry queue; the sinks; the session's statistics |
//! | reseed (optional) | [`spawn_reseed`] | reads the request slot, writes the suggestion slot |
//!
//! Set-up and tear-down are not real-time; the cycle itself reads the slots,
//! runs [`rt_core::control_core::ControlCore::cycle`], sends the command and
//! pushes one telemetry record, allocating nothing.

use crate::error::SessionError;
use crate::ports::{
    ObstacleScript, ObstacleSource, OperatorScript, OperatorSource, ReseedWorker, ReseedWorkerReport, RobotInterface,
    RobotReport, RobotStop, TelemetrySink,
};
use crate::timing::MonotonicClock;
use rt_core::control_core::{ControlCore, CoreConfig, CycleInput, OperatorSample, RobotState};
use rt_core::executor::{monotonic_ns, CycleInfo, Executor, ExecutorConfig, ExecutorStats, LoopClock};
use rt_core::model::{JointVector, RobotModel};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::reseed::{IkRequest, IkSuggestion, SuggestionSource};
use rt_core::rt_setup::RtSettings;
use rt_core::slot::{Slot, SlotReader, SlotWriter};
use rt_core::spsc::{Spsc, SpscProducer};
use rt_core::supervisor::SupervisorState;
use rt_core::telemetry::{CycleRecord, RecordingClock, TELEMETRY_QUEUE_LEN};
use rt_core::watchdog::{Watchdog, WatchdogConfig, WatchdogHandle};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// A session's settings and the adapters it runs with. Not real-time.
pub struct SessionConfig {
    /// The model (with collision spheres).
    pub model: RobotModel,
    /// The core's configuration.
    pub core: CoreConfig,
    /// Duration, seconds (infinite: until `stop`).
    pub duration_s: f64,
    /// The robot (its read and write run inside the cycle).
    pub robot: Box<dyn RobotInterface>,
    /// Real-time settings of the control thread.
    pub rt: RtSettings,
    /// Period, ns.
    pub period_ns: u64,
    /// SUP-08: the longest time without a cycle, in periods. More than this
    /// since the last cycle and the watchdog thread stops the robot through
    /// its own handle on the link and latches Fault; a loop that resumes
    /// after a longer gap (the whole process was stalled) latches Fault
    /// itself in its first cycle back.
    pub watchdog_stall_periods: u32,
    /// Operator script rate, Hz (a live link publishes at its own rate).
    pub operator_hz: f64,
    /// Perception rate, Hz.
    pub perception_hz: f64,
    /// Set to end the session cleanly: the operator is withdrawn (Hold), the
    /// arm comes to rest within the limits, then the loop ends.
    pub stop: Option<Arc<AtomicBool>>,
    /// The telemetry consumers, fed in this order (e.g. the live view, then the recording).
    pub telemetry: Vec<Box<dyn TelemetrySink>>,
    /// The re-seeding worker (batched IK off the deadline path); `None`: off.
    pub reseed: Option<Box<dyn ReseedWorker>>,
    /// Keep every command in [`SessionReport::commands`] (for tests and
    /// short runs that check them afterwards). Off by default: a service
    /// that runs for days keeps only bounded statistics.
    pub keep_commands: bool,
}

impl SessionConfig {
    /// A session of `model` with `core` on `robot`: runs until stopped, no
    /// real-time settings, 1 ms period, a 10-period watchdog, a 90 Hz
    /// operator script, 30 Hz perception, no telemetry sinks, no re-seeding.
    /// Not real-time.
    pub fn new(model: &RobotModel, core: CoreConfig, robot: Box<dyn RobotInterface>) -> Self {
        Self {
            model: model.clone(),
            core,
            duration_s: f64::INFINITY,
            robot,
            rt: RtSettings::none(),
            period_ns: 1_000_000,
            watchdog_stall_periods: 10,
            operator_hz: 90.0,
            perception_hz: 30.0,
            stop: None,
            telemetry: Vec::new(),
            reseed: None,
            keep_commands: false,
        }
    }
}

/// Transitions kept in [`SessionReport::transitions`]; later ones are only
/// counted ([`SessionReport::transitions_total`]), so a session that runs
/// for days with an operator who engages and releases all day stays bounded.
pub const MAX_TRANSITIONS_KEPT: usize = 10_000;

/// The one control period: the core's shaper and solver are discretised
/// with it, so each must equal the executor's `period_ns`. Errors name both.
/// Not real-time.
pub fn check_period(period_ns: u64, core: &CoreConfig) -> Result<(), String> {
    let period_s = period_ns as f64 * 1e-9;
    for (key, v) in [("core.shaping.dt_s", core.shaping.dt_s), ("core.solver.cycle_s", core.solver.cycle_s)] {
        if (v - period_s).abs() > 1e-12 {
            return Err(format!(
                "{key} = {v} s disagrees with the control period {period_s} s ({period_ns} ns): the period is given once"
            ));
        }
    }
    Ok(())
}

/// A supervisor transition as the session saw it, in wire codes
/// (`SupervisorState as u8`, `Reason as u8`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TransitionAt {
    /// The cycle it happened in.
    pub cycle: u64,
    /// From (`SupervisorState as u8`).
    pub from: u8,
    /// To (`SupervisorState as u8`).
    pub to: u8,
    /// Why (`Reason as u8`).
    pub reason: u8,
}

impl TransitionAt {
    /// `"{t}s From->To (SUP-xx)"` with the cycle time at `period_ns` per cycle.
    pub fn describe(&self, period_ns: u64) -> String {
        let name = |c: u8| SupervisorState::from_code(c).map_or("?", SupervisorState::name);
        format!(
            "{:.3}s {}->{} ({})",
            self.cycle as f64 * period_ns as f64 * 1e-9,
            name(self.from),
            name(self.to),
            rt_core::supervisor::Reason::requirement_of(self.reason)
        )
    }
}

/// What a session did.
#[derive(Clone, Debug, Default)]
pub struct SessionReport {
    /// Executor statistics (cycles, missed periods, jitter, compute).
    pub executor: Option<ExecutorStats>,
    /// Telemetry records dropped because the queue was full.
    pub telemetry_dropped: u64,
    /// Records the telemetry thread consumed.
    pub records_written: u64,
    /// Messages the sinks wrote (the MCAP file's messages).
    pub mcap_messages: u64,
    /// Cycles per supervisor state (Idle, Tracking, Hold, SafePosture, Fault).
    pub cycles_per_state: [u64; 5],
    /// The supervisor's transitions, the first [`MAX_TRANSITIONS_KEPT`].
    pub transitions: Vec<TransitionAt>,
    /// Every transition, counted.
    pub transitions_total: u64,
    /// Smallest solver clearance seen (m).
    pub min_clearance_m: f64,
    /// What the robot reported (its link's counters, commands received and missed, reflex).
    pub robot: RobotReport,
    /// Whether the watchdog tripped.
    pub watchdog_tripped: bool,
    /// Commands sent, for limit checks (first `dof` values each); only with
    /// [`SessionConfig::keep_commands`].
    pub commands: Vec<Vec<f64>>,
    /// The cycle time of each command, nanoseconds (monotonic); only with
    /// [`SessionConfig::keep_commands`].
    pub command_stamps_ns: Vec<u64>,
    /// The real-time settings the control thread asked for and obtained.
    pub rt: Option<rt_core::rt_setup::RtReport>,
    /// The longest gap between two cycles, nanoseconds.
    pub max_cycle_gap_ns: u64,
    /// The robot link's own account of its failure (a lost connection, a
    /// reflex by name), if it failed.
    pub robot_failure: Option<String>,
    /// The first error of a telemetry sink, if any.
    pub recorder_error: Option<String>,
    /// Re-seeding, as the core saw it: requests, suggestions, accepted and ignored (from the records).
    pub reseed: ReseedCounts,
    /// The re-seeding worker's own report (`None`: not started).
    pub reseed_worker: Option<ReseedWorkerReport>,
}

impl SessionReport {
    /// Cycles spent in Fault.
    pub fn fault_cycles(&self) -> u64 {
        self.cycles_per_state[SupervisorState::Fault as usize]
    }
}

/// Re-seeding counters from the cycle records.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ReseedCounts {
    /// Requests the core emitted.
    pub requests: u64,
    /// Suggestions the core saw (duplicates not counted).
    pub suggestions: u64,
    /// Suggestions accepted (blended into the warm start), from the GPU.
    pub accepted_gpu: u64,
    /// Suggestions accepted, from the CPU fallback.
    pub accepted_cpu: u64,
    /// Suggestions ignored (wrong id, not finite, out of limits, stale, poor fit, obsolete).
    pub rejected: u64,
}

impl ReseedCounts {
    /// Count one record. O(1).
    pub fn add(&mut self, r: &CycleRecord) {
        use rt_core::reseed::SuggestionVerdict as V;
        if r.ik_request.is_some() {
            self.requests += 1;
        }
        match (r.suggestion_verdict, r.suggestion) {
            (None | Some(V::Duplicate), _) => {}
            (Some(V::Accepted), Some(s)) => {
                self.suggestions += 1;
                match s.source {
                    SuggestionSource::Gpu => self.accepted_gpu += 1,
                    SuggestionSource::Cpu => self.accepted_cpu += 1,
                }
            }
            (Some(_), _) => {
                self.suggestions += 1;
                self.rejected += 1;
            }
        }
    }
}

/// The re-seeding slots' core ends: where requests go, where suggestions come from.
type ReseedEnds = (SlotWriter<'static, IkRequest>, SlotReader<'static, IkSuggestion>);

/// The control cycle: read (robot, slots) -> update (`ControlCore::cycle`) ->
/// write (robot, slots, telemetry). **Real-time**: no allocation, no lock;
/// its only I/O is the robot's non-blocking read and write.
pub struct RtCycle {
    core: ControlCore,
    operator: SlotReader<'static, OperatorSample>,
    obstacles: SlotReader<'static, ObstacleBuffer>,
    telemetry: SpscProducer<'static, CycleRecord, TELEMETRY_QUEUE_LEN>,
    state_out: SlotWriter<'static, RobotState>,
    robot: Box<dyn RobotInterface>,
    watchdog_fault: Arc<AtomicBool>,
    end_ns: u64,
    dof: usize,
    stop: Option<Arc<AtomicBool>>,
    stopping_since: Option<u64>,
    still_cycles: u32,
    prev_cmd: JointVector,
    over: Arc<AtomicBool>,
    reseed: Option<ReseedEnds>,
    /// SUP-08 from inside: the longest gap between two cycles.
    stall_bound_ns: u64,
    last_woke_ns: u64,
    max_gap_ns: u64,
    /// SUP-10: a required sink failed (set by the telemetry thread).
    recording_failed: Arc<AtomicBool>,
    /// The robot clocks the loop (FCI).
    clocked: bool,
    period_ns: u64,
}

impl rt_core::executor::Cycle for RtCycle {
    fn prepare(&mut self) {
        self.robot.prepare();
    }

    fn cycle(&mut self, info: &CycleInfo) -> bool {
        // A robot that clocks the loop (FCI) is read first: the cycle starts
        // when its state arrives.
        let (now, clocked_state) = if self.clocked {
            let s = self.robot.read(info.woke_ns);
            (monotonic_ns(), Some(s))
        } else {
            (info.woke_ns, None)
        };
        let prev_woke_ns = self.last_woke_ns;
        // SUP-08: a loop that resumes after a gap longer than the bound (the
        // whole process was stalled, so its watchdog could not run either)
        // latches the fault itself, before anything is sent.
        if self.last_woke_ns != 0 {
            let gap = now.saturating_sub(self.last_woke_ns);
            self.max_gap_ns = self.max_gap_ns.max(gap);
            if gap > self.stall_bound_ns && !self.over.load(Ordering::Relaxed) {
                self.watchdog_fault.store(true, Ordering::SeqCst);
            }
        }
        self.last_woke_ns = now;
        // Read.
        let state = match clocked_state {
            Some(s) => s,
            None => self.robot.read(now),
        };
        let (op, _) = self.operator.latest();
        let mut op = if op.seq == 0 { None } else { Some(op.value) };
        if self.stopping_since.is_none()
            && (self.stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed)) || self.robot.gone())
        {
            self.stopping_since = Some(now);
        }
        if self.stopping_since.is_some() {
            // Shutting down: the operator is withdrawn, so the core holds and the arm comes to rest.
            if let Some(o) = op.as_mut() {
                o.deadman = false;
                o.seq |= 1 << 63;
            }
        }
        let (obs, _) = self.obstacles.latest();
        let obstacles = &obs.value;
        let wd = self.watchdog_fault.load(Ordering::Relaxed);
        let recording_failed = self.recording_failed.load(Ordering::Relaxed);
        // A fresh suggestion, if the worker offered one (wait-free; never waited for).
        let suggestion = self.reseed.as_mut().and_then(|(_, r)| r.read_fresh().map(|s| s.value));
        // Update.
        let clock = RecordingClock::new(&MonotonicClock);
        let input = CycleInput {
            now_ns: now,
            operator: op.as_ref(),
            robot: state.as_ref(),
            obstacles,
            watchdog_fault: wd,
            recording_failed,
            suggestion: suggestion.as_ref(),
        };
        let out = self.core.cycle(&input, &clock);
        // Write.
        if let (Some(req), Some((w, _))) = (out.ik_request, self.reseed.as_mut()) {
            w.publish(now, req);
        }
        if let Some(s) = &state {
            self.state_out.publish(now, *s);
        }
        self.robot.write(now, out.command_seq, &out.q_cmd, op.map(|o| o.gripper).unwrap_or(false));
        let mut rec = CycleRecord::new(info.index, now, op.as_ref(), state.as_ref(), obstacles.seq, wd, &out);
        rec.recording_failed = recording_failed;
        rec.robot_detail = self.robot.detail();
        let (reads, n) = clock.take();
        rec.clock_reads = reads;
        rec.n_clock_reads = n;
        rec.jitter_ns = if self.clocked && prev_woke_ns == 0 {
            0
        } else if self.clocked {
            // The state's lateness against one period after the previous one.
            now.saturating_sub(prev_woke_ns.saturating_add(self.period_ns))
        } else {
            info.woke_ns.saturating_sub(info.scheduled_ns)
        };
        rec.compute_ns = monotonic_ns().saturating_sub(now);
        let _ = self.telemetry.try_push(rec);
        // At rest: under 1 urad per cycle (1 mrad/s) on every joint.
        let moved = (0..self.dof).any(|j| (out.q_cmd[j] - self.prev_cmd[j]).abs() > 1e-6);
        self.prev_cmd = out.q_cmd;
        self.still_cycles = if moved { 0 } else { self.still_cycles.saturating_add(1) };
        let go_on = match self.stopping_since {
            // Done once the arm has been at rest for 100 cycles (or after 5 s).
            Some(t) => self.still_cycles < 100 && now.saturating_sub(t) < 5_000_000_000,
            None => now < self.end_ns,
        };
        if !go_on {
            // The loop ends on purpose: the watchdog must not call it a stall.
            self.over.store(true, Ordering::SeqCst);
            self.robot.finish();
        }
        go_on
    }
}

/// A slot that lives for the process (the control thread is `'static`). Not real-time.
fn leak_slot<T: Copy>(init: T) -> &'static Slot<T> {
    Box::leak(Box::new(Slot::new(init)))
}

fn spawn_named<T: Send + 'static>(
    name: &str,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<JoinHandle<T>, SessionError> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map_err(|e| SessionError::Runtime(format!("{name} thread: {e}")))
}

/// The re-seeding thread: the worker with its ends of the request and
/// suggestion slots; returns the core's ends. Not real-time.
pub fn spawn_reseed(
    worker: Box<dyn ReseedWorker>,
    q_start: JointVector,
    stop: Arc<AtomicBool>,
) -> Result<(ReseedEnds, JoinHandle<ReseedWorkerReport>), SessionError> {
    let req_slot = leak_slot(IkRequest {
        id: 0,
        reason: rt_core::reseed::RequestReason::TargetJump,
        position: [0.0; 3],
        quaternion_xyzw: [0.0, 0.0, 0.0, 1.0],
        q_from: q_start,
        stamp_ns: 0,
    });
    let sug_slot = leak_slot(IkSuggestion {
        request_id: 0,
        q: q_start,
        source: SuggestionSource::Cpu,
        position_error_m: f64::INFINITY,
        rotation_error_rad: f64::INFINITY,
        stamp_ns: 0,
    });
    let ends = (
        req_slot.writer().ok_or("request slot writer taken")?,
        sug_slot.reader().ok_or("suggestion slot reader taken")?,
    );
    let (reader, writer) = (
        req_slot.reader().ok_or("request slot reader taken")?,
        sug_slot.writer().ok_or("suggestion slot writer taken")?,
    );
    let handle = spawn_named("reseed", move || worker.run(reader, writer, stop, monotonic_ns))?;
    Ok((ends, handle))
}

/// The statistics the telemetry thread keeps of every record: bounded
/// (counters, the first [`MAX_TRANSITIONS_KEPT`] transitions) unless
/// `keep_commands`. Not real-time.
fn count_record(rep: &mut SessionReport, c: &CycleRecord, dof: usize, keep_commands: bool) {
    rep.records_written += 1;
    rep.cycles_per_state[(c.state as usize).min(4)] += 1;
    if let Some((from, to, reason)) = c.transition {
        rep.transitions_total += 1;
        if rep.transitions.len() < MAX_TRANSITIONS_KEPT {
            rep.transitions.push(TransitionAt { cycle: c.cycle, from, to, reason });
        }
    }
    if c.min_clearance_m < rep.min_clearance_m {
        rep.min_clearance_m = c.min_clearance_m;
    }
    if keep_commands {
        rep.commands.push(c.q_cmd[..dof].to_vec());
        rep.command_stamps_ns.push(c.now_ns);
    }
    rep.reseed.add(c);
}

/// Start every sink, in order, before the control loop (so a sink that
/// cannot start is a start-up error naming it). Not real-time.
pub fn start_sinks(sinks: &mut [Box<dyn TelemetrySink>], q_start: &JointVector) -> Result<(), SessionError> {
    for s in sinks.iter_mut() {
        s.start(q_start).map_err(|e| SessionError::Config(format!("telemetry sink failed to start: {e}")))?;
    }
    Ok(())
}

/// The telemetry thread: drains the core's queue and the obstacle channel
/// into the (started) sinks, in order, until `stop` and the queue is empty.
/// The first failure of a required sink sets `failed` (SUP-10: the core
/// holds) and is logged at once; the thread goes on draining the queue and
/// feeding the other sinks. Returns the statistics and the first sink
/// error. Not real-time.
#[allow(clippy::too_many_arguments)]
pub fn spawn_telemetry(
    queue: &'static Spsc<CycleRecord, TELEMETRY_QUEUE_LEN>,
    obstacles: crossbeam_channel::Receiver<ObstacleBuffer>,
    sinks: Vec<Box<dyn TelemetrySink>>,
    dof: usize,
    keep_commands: bool,
    failed: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<(SessionReport, Option<String>)>, SessionError> {
    let mut consumer = queue.consumer().ok_or("telemetry consumer taken")?;
    spawn_named("recorder", move || {
        let mut rep = SessionReport { min_clearance_m: f64::INFINITY, ..Default::default() };
        // A sink that failed is not fed again (its error is reported once).
        let mut sinks: Vec<(Box<dyn TelemetrySink>, bool)> = sinks.into_iter().map(|s| (s, true)).collect();
        let mut err: Option<String> = None;
        let fail = |ok: &mut bool, required: bool, e: String, cycle: u64, err: &mut Option<String>| {
            *ok = false;
            if required {
                failed.store(true, Ordering::SeqCst);
                eprintln!("teleop: error: the recording failed at cycle {cycle}: {e}; the arm holds (SUP-10)");
            } else {
                eprintln!("teleop: warning: a telemetry view failed at cycle {cycle}: {e}");
            }
            err.get_or_insert(e);
        };
        let mut last_cycle = 0u64;
        loop {
            let done = stop.load(Ordering::Acquire);
            while let Ok(b) = obstacles.try_recv() {
                for (s, ok) in sinks.iter_mut().filter(|(_, ok)| *ok) {
                    if let Err(e) = s.obstacles(&b) {
                        let r = s.required();
                        fail(ok, r, e, last_cycle, &mut err);
                    }
                }
            }
            let mut any = false;
            while let Some(c) = consumer.pop() {
                any = true;
                last_cycle = c.cycle;
                count_record(&mut rep, &c, dof, keep_commands);
                for (s, ok) in sinks.iter_mut().filter(|(_, ok)| *ok) {
                    if let Err(e) = s.cycle(&c) {
                        let r = s.required();
                        fail(ok, r, e, c.cycle, &mut err);
                    }
                }
            }
            if done && !any {
                break;
            }
            if !any {
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        for (s, ok) in sinks {
            if !ok {
                continue;
            }
            match s.finish() {
                Ok(n) => rep.mcap_messages += n,
                Err(e) => {
                    err.get_or_insert(e);
                }
            }
        }
        (rep, err)
    })
}

/// The operator thread: a script polled at `hz` into the operator slot; a
/// live link is handed the slot's writer instead (its own threads publish,
/// so there is no thread: `None`). Not real-time.
pub fn spawn_operator(
    source: OperatorSource,
    slot: &'static Slot<OperatorSample>,
    hz: f64,
    start_ns: u64,
    stop: Arc<AtomicBool>,
) -> Result<Option<JoinHandle<()>>, SessionError> {
    let mut writer = slot.writer().ok_or("operator slot writer taken")?;
    let mut script: OperatorScript = match source {
        OperatorSource::Attached(link) => {
            link.attach(writer);
            return Ok(None);
        }
        OperatorSource::Script(s) => s,
    };
    let period = Duration::from_secs_f64(1.0 / hz.max(1.0));
    spawn_named("operator", move || {
        let mut seq = 0u64;
        while !stop.load(Ordering::Relaxed) {
            let now = monotonic_ns();
            let t = (now.saturating_sub(start_ns)) as f64 * 1e-9;
            if let Some(c) = script(t) {
                seq += 1;
                let sample = OperatorSample {
                    seq,
                    stamp_ns: now,
                    deadman: c.deadman,
                    clutch: c.clutch,
                    gripper: c.gripper,
                    position: [c.world_t_target.pos.x, c.world_t_target.pos.y, c.world_t_target.pos.z],
                    quaternion_xyzw: c.world_t_target.quaternion_xyzw(),
                };
                writer.publish(now, sample);
            }
            std::thread::sleep(period);
        }
    })
    .map(Some)
}

/// The perception thread: the obstacle script polled at `hz` with the newest
/// robot state; each buffer goes to the telemetry channel first, then into
/// the obstacle slot, so every buffer a cycle can see is recorded. Not real-time.
pub fn spawn_perception(
    mut script: ObstacleScript,
    slot: &'static Slot<ObstacleBuffer>,
    state: &'static Slot<RobotState>,
    to_telemetry: crossbeam_channel::Sender<ObstacleBuffer>,
    hz: f64,
    start_ns: u64,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<()>, SessionError> {
    let mut writer = slot.writer().ok_or("obstacle slot writer taken")?;
    let mut state = state.reader().ok_or("state slot reader taken")?;
    let period = Duration::from_secs_f64(1.0 / hz.max(1.0));
    spawn_named("perception", move || {
        let mut seq = 0u64;
        while !stop.load(Ordering::Relaxed) {
            let now = monotonic_ns();
            let t = (now.saturating_sub(start_ns)) as f64 * 1e-9;
            let robot_state = state.latest().0.value;
            if let Some(mut b) = script(t, &robot_state) {
                seq += 1;
                b.seq = seq;
                b.stamp_ns = now;
                let _ = to_telemetry.send(b);
                writer.write_in_place(now, |slot| *slot = b);
            }
            std::thread::sleep(period);
        }
    })
}

/// The watchdog thread over the control thread's heartbeat time (SUP-08):
/// when more than `stall_periods` periods pass without a cycle it stops the
/// robot through `robot_stop` (its own handle on the link: the robot brakes
/// whatever the control thread does) and latches `fault` (the core stays in
/// Fault if it ever runs again), unless the loop ended on purpose (`over`).
/// Not real-time.
pub fn spawn_watchdog(
    heartbeat_ns: Arc<AtomicU64>,
    period_ns: u64,
    stall_periods: u32,
    robot_stop: Box<dyn RobotStop>,
    fault: Arc<AtomicBool>,
    over: Arc<AtomicBool>,
) -> Result<WatchdogHandle, SessionError> {
    let cfg = WatchdogConfig { period_ns, stall_periods, ..WatchdogConfig::default() };
    Watchdog::spawn(heartbeat_ns, &cfg, move || {
        if !over.load(Ordering::SeqCst) {
            fault.store(true, Ordering::SeqCst);
            robot_stop.stop();
        }
    })
    .map_err(|e| SessionError::Runtime(format!("watchdog: {e}")))
}

/// Run a session to its end, its obstacles from a script polled on the
/// perception thread. Not real-time (spawns and joins the threads).
pub fn run_session(
    cfg: SessionConfig,
    operator: OperatorSource,
    obstacles: ObstacleScript,
) -> Result<SessionReport, SessionError> {
    run_session_with(cfg, operator, ObstacleSource::Script(obstacles))
}

/// Run a session to its end, its obstacles from `obstacles` (a script, or
/// an attached adapter such as a Zenoh subscriber). Not real-time.
pub fn run_session_with(
    cfg: SessionConfig,
    operator: OperatorSource,
    obstacles: ObstacleSource,
) -> Result<SessionReport, SessionError> {
    check_period(cfg.period_ns, &cfg.core).map_err(SessionError::Config)?;
    if cfg.watchdog_stall_periods == 0 {
        return Err(SessionError::Config("watchdog_stall_periods must be at least 1".into()));
    }
    let dof = cfg.model.dof();
    let q_start = cfg.robot.initial_q();
    let mut sinks = cfg.telemetry;
    start_sinks(&mut sinks, &q_start)?;
    let robot_stop = cfg.robot.stop_handle();
    let op_slot = leak_slot(OperatorSample::EMPTY);
    let obs_slot = leak_slot(ObstacleBuffer::new());
    let state_slot = leak_slot(RobotState::at_rest(0, q_start));
    let queue: &'static Spsc<CycleRecord, TELEMETRY_QUEUE_LEN> = Box::leak(Box::new(Spsc::new()));
    let core = ControlCore::new(&cfg.model, cfg.core, &q_start).map_err(|e| SessionError::Config(e.to_string()))?;

    let stop_reseed = Arc::new(AtomicBool::new(false));
    let (reseed_ends, reseed_thread) = match cfg.reseed {
        Some(w) => {
            let (ends, h) = spawn_reseed(w, q_start, stop_reseed.clone())?;
            (Some(ends), Some(h))
        }
        None => (None, None),
    };
    let watchdog_fault = Arc::new(AtomicBool::new(false));
    let recording_failed = Arc::new(AtomicBool::new(false));
    let over = Arc::new(AtomicBool::new(false));
    let start = monotonic_ns();
    let end_ns = if cfg.duration_s.is_finite() { start + (cfg.duration_s * 1e9) as u64 } else { u64::MAX };
    let clocked = cfg.robot.clocks_the_loop();
    let cycle = RtCycle {
        clocked,
        period_ns: cfg.period_ns,
        core,
        operator: op_slot.reader().ok_or("operator slot reader taken")?,
        obstacles: obs_slot.reader().ok_or("obstacle slot reader taken")?,
        telemetry: queue.producer().ok_or("telemetry producer taken")?,
        state_out: state_slot.writer().ok_or("state slot writer taken")?,
        robot: cfg.robot,
        watchdog_fault: watchdog_fault.clone(),
        end_ns,
        dof,
        stop: cfg.stop.clone(),
        stopping_since: None,
        still_cycles: 0,
        prev_cmd: q_start,
        over: over.clone(),
        reseed: reseed_ends,
        stall_bound_ns: cfg.period_ns.saturating_mul(cfg.watchdog_stall_periods as u64),
        last_woke_ns: 0,
        max_gap_ns: 0,
        recording_failed: recording_failed.clone(),
    };

    let (obs_tx, obs_rx) = crossbeam_channel::bounded::<ObstacleBuffer>(256);
    let stop_telemetry = Arc::new(AtomicBool::new(false));
    let telemetry = spawn_telemetry(
        queue,
        obs_rx,
        sinks,
        dof,
        cfg.keep_commands,
        recording_failed.clone(),
        stop_telemetry.clone(),
    )?;
    let stop_producers = Arc::new(AtomicBool::new(false));
    let op_thread = spawn_operator(operator, op_slot, cfg.operator_hz, start, stop_producers.clone())?;
    let obs_thread = match obstacles {
        ObstacleSource::Script(script) => Some(spawn_perception(
            script,
            obs_slot,
            state_slot,
            obs_tx,
            cfg.perception_hz,
            start,
            stop_producers.clone(),
        )?),
        ObstacleSource::Attached(link) => {
            link.attach(obs_slot.writer().ok_or("obstacle slot writer taken")?, obs_tx);
            None
        }
    };

    // The control thread and its watchdog.
    let exec_cfg = ExecutorConfig {
        period_ns: cfg.period_ns,
        rt: cfg.rt.clone(),
        clock: if clocked { LoopClock::External } else { LoopClock::Timer },
        ..ExecutorConfig::default()
    };
    let handle = Executor::spawn(&exec_cfg, cycle)?;
    let rt_report = handle.rt_report().clone();
    report_rt(&cfg.rt, &rt_report);
    let watchdog = spawn_watchdog(
        handle.heartbeat_time(),
        cfg.period_ns,
        cfg.watchdog_stall_periods,
        robot_stop,
        watchdog_fault.clone(),
        over,
    )?;
    while !handle.is_finished() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let stats = handle.stats();
    watchdog.stop();
    let cycle = handle.join()?;
    stop_producers.store(true, Ordering::SeqCst);
    if let Some(t) = op_thread {
        let _ = t.join();
    }
    if let Some(t) = obs_thread {
        let _ = t.join();
    }
    stop_reseed.store(true, Ordering::SeqCst);
    let reseed_report = match reseed_thread {
        Some(h) => Some(h.join().map_err(|_| SessionError::Runtime("reseed thread panicked".into()))?),
        None => None,
    };
    stop_telemetry.store(true, Ordering::Release);
    let (mut rep, err) = telemetry.join().map_err(|_| SessionError::Runtime("recorder thread panicked".into()))?;
    rep.executor = Some(stats);
    rep.telemetry_dropped = queue.dropped();
    rep.watchdog_tripped = watchdog_fault.load(Ordering::SeqCst);
    rep.recorder_error = err;
    rep.reseed_worker = reseed_report;
    rep.robot = cycle.robot.report();
    rep.robot_failure = cycle.robot.failure();
    rep.rt = Some(rt_report);
    rep.max_cycle_gap_ns = cycle.max_gap_ns;
    Ok(rep)
}

/// Every real-time setting of the control thread that was refused, on
/// stderr at start-up, with what was asked and what was obtained (under
/// `policy = "warn"` the loop runs without it, with more jitter). Not
/// real-time.
pub fn report_rt(asked: &RtSettings, got: &rt_core::rt_setup::RtReport) {
    for line in rt_refusals(asked, got) {
        eprintln!("teleop: warning: real-time setting refused: {line}");
    }
}

/// The refused settings, one line each: `"<setting>: asked <x>, obtained
/// <y> (<why>)"`. Not real-time.
pub fn rt_refusals(asked: &RtSettings, got: &rt_core::rt_setup::RtReport) -> Vec<String> {
    let why = |key: &str| {
        got.warnings.iter().find(|w| w.to_lowercase().contains(key)).cloned().unwrap_or_else(|| "refused".into())
    };
    let mut out = Vec::new();
    if let Some(p) = asked.fifo_priority {
        if got.fifo_priority != Some(p) {
            out.push(format!(
                "fifo_priority: asked SCHED_FIFO {p}, obtained {} ({})",
                got.fifo_priority.map_or("SCHED_OTHER".to_string(), |g| format!("SCHED_FIFO {g}")),
                why("fifo")
            ));
        }
    }
    if let Some(c) = &asked.cpus {
        if got.cpus.as_ref() != Some(c) {
            out.push(format!(
                "cpus: asked {:?}, obtained {} ({})",
                c.as_slice(),
                got.cpus.as_ref().map_or("no pinning".to_string(), |g| format!("{:?}", g.as_slice())),
                why("affinity")
            ));
        }
    }
    if asked.lock_memory && !got.memory_locked {
        out.push(format!("lock_memory: asked mlockall, obtained unlocked memory ({})", why("mlock")));
    }
    if asked.prefault_stack_kib > 0 && got.stack_prefaulted_kib < asked.prefault_stack_kib {
        out.push(format!(
            "prefault_stack_kib: asked {}, obtained {} ({})",
            asked.prefault_stack_kib,
            got.stack_prefaulted_kib,
            why("stack")
        ));
    }
    if let Some(l) = asked.cpu_latency_us {
        if got.cpu_latency_us != Some(l) {
            out.push(format!("cpu_latency_us: asked {l}, obtained none ({})", why("latency")));
        }
    }
    // Anything else the set-up warned about.
    for w in &got.warnings {
        if !out.iter().any(|o| o.contains(w.as_str())) {
            out.push(w.clone());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_period_is_one_period() {
        let mut core = CoreConfig::default();
        assert_eq!(check_period(1_000_000, &core), Ok(()));
        let e = check_period(2_000_000, &core).unwrap_err();
        assert!(e.contains("core.shaping.dt_s") && e.contains("2000000 ns"), "{e}");
        core.shaping.dt_s = 0.002;
        let e = check_period(2_000_000, &core).unwrap_err();
        assert!(e.contains("core.solver.cycle_s"), "{e}");
        core.solver.cycle_s = 0.002;
        assert_eq!(check_period(2_000_000, &core), Ok(()));
    }

    #[test]
    fn transitions_describe_themselves() {
        let t = TransitionAt { cycle: 2083, from: 1, to: 2, reason: 3 };
        assert_eq!(t.describe(1_000_000), "2.083s Tracking->Hold (SUP-02)");
        let t = TransitionAt { cycle: 10, from: 9, to: 4, reason: 200 };
        assert_eq!(t.describe(2_000_000), "0.020s ?->Fault (unknown)");
    }
}
