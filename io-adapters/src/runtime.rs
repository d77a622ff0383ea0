//! A running controller: the real-time core on the fixed-rate executor, fed
//! by wait-free slots (operator target, obstacles) that non-real-time threads
//! fill, talking to the robot (the simulated plant in-process or over UDP),
//! with a watchdog, and a recorder thread draining the telemetry queue into
//! an MCAP file.
//!
//! Set-up and tear-down are not real-time; the cycle itself reads the slots,
//! runs [`rt_core::control_core::ControlCore::cycle`], sends the command and
//! pushes one telemetry record, allocating nothing.

use crate::plant::{PlantConfig, SimPlant};
use crate::recorder::Recorder;
use crate::udp_link::{to_robot_state, LinkStats, UdpRobotLink};
use rt_core::control_core::{ControlCore, CoreConfig, CycleInput, OperatorSample, RobotState};
use rt_core::executor::{monotonic_ns, CycleInfo, Executor, ExecutorConfig, ExecutorStats};
use rt_core::math::Transform;
use rt_core::model::{JointVector, RobotModel};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::reseed::{IkRequest, IkSuggestion, SuggestionSource};
use rt_core::rt_setup::RtSettings;
use rt_core::slot::Slot;
use rt_core::spsc::Spsc;
use rt_core::telemetry::{CycleRecord, RecordingClock, TELEMETRY_QUEUE_LEN};
use rt_core::watchdog::{Watchdog, WatchdogConfig};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Where the robot is.
#[derive(Clone, Debug)]
pub enum PlantLink {
    /// The simulated plant, stepped inside the control cycle.
    InProcess(PlantConfig),
    /// A plant (simulated or real bridge) over UDP.
    Udp(SocketAddr),
}

/// What the operator does at time `t_s` (seconds since start): target,
/// deadman, clutch, gripper; `None`: no message this time.
pub type OperatorScript = Box<dyn FnMut(f64) -> Option<(Transform, bool, bool, bool)> + Send>;
/// The obstacles perception reports at time `t_s`, given the newest measured
/// robot state (for the self-filter); `None`: no update.
pub type ObstacleScript = Box<dyn FnMut(f64, &RobotState) -> Option<ObstacleBuffer> + Send>;

/// A session's settings.
pub struct SessionConfig {
    /// Robot name for the recording (`fr3`, `panda`).
    pub robot: String,
    /// The model (with collision spheres).
    pub model: RobotModel,
    /// The core's configuration.
    pub core: CoreConfig,
    /// Start configuration (the plant's initial state).
    pub q0: JointVector,
    /// Duration, seconds.
    pub duration_s: f64,
    /// The robot.
    pub plant: PlantLink,
    /// MCAP output.
    pub record: Option<PathBuf>,
    /// Real-time settings of the control thread.
    pub rt: RtSettings,
    /// Period, ns.
    pub period_ns: u64,
    /// Watchdog: checks without a heartbeat before it trips.
    pub watchdog_stall_periods: u32,
    /// Operator message rate, Hz.
    pub operator_hz: f64,
    /// Perception rate, Hz.
    pub perception_hz: f64,
    /// Set to end the session cleanly: the operator is withdrawn (Hold), the
    /// arm comes to rest within the limits, then the loop ends.
    pub stop: Option<Arc<AtomicBool>>,
    /// A live operator link (ZMQ / WebSocket): it gets the operator slot's
    /// writer and the operator script is not used.
    pub operator_link: Option<Arc<crate::operator::link::OperatorLink>>,
    /// The live view the recorder keeps current (the operator page, the clutch latch).
    pub live: Option<Arc<crate::operator::live::LiveView>>,
    /// Start the re-seeding worker (batched IK off the deadline path,
    /// `crate::reseed`) on this backend; `None`: off.
    pub reseed: Option<crate::reseed::ReseedWorkerConfig>,
}

/// What a session did.
#[derive(Clone, Debug, Default)]
pub struct SessionReport {
    /// Executor statistics (cycles, missed periods, jitter, compute).
    pub executor: Option<ExecutorStats>,
    /// Telemetry records dropped because the queue was full.
    pub telemetry_dropped: u64,
    /// Records the recorder wrote.
    pub records_written: u64,
    /// MCAP messages written.
    pub mcap_messages: u64,
    /// Cycles per supervisor state (Idle, Tracking, Hold, SafePosture, Fault).
    pub cycles_per_state: [u64; 5],
    /// Transitions (cycle, from, to, reason) as codes.
    pub transitions: Vec<(u64, u8, u8, u8)>,
    /// Smallest solver clearance seen (m).
    pub min_clearance_m: f64,
    /// UDP link counters (UDP plant only).
    pub link: Option<LinkStats>,
    /// Plant counters from its state packets: received, missed.
    pub plant_received: u64,
    /// Commands the plant reported missing.
    pub plant_missed: u64,
    /// Plant reflex code at the end (0: none).
    pub plant_reflex: u8,
    /// Whether the watchdog tripped.
    pub watchdog_tripped: bool,
    /// Commands sent, for limit checks (first `dof` values each).
    pub commands: Vec<Vec<f64>>,
    /// The cycle time of each command, nanoseconds (monotonic).
    pub command_stamps_ns: Vec<u64>,
    /// Errors from the recorder, if any.
    pub recorder_error: Option<String>,
    /// Re-seeding, as the core saw it: requests, suggestions, accepted and ignored (from the records).
    pub reseed: ReseedCounts,
    /// The re-seeding worker's own report (`None`: not started).
    pub reseed_worker: Option<crate::reseed::ReseedWorkerReport>,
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

enum Robot {
    Sim { plant: Box<SimPlant>, last_cmd: Option<JointVector> },
    Udp { link: UdpRobotLink, last: Option<RobotState> },
}

struct RtCycle {
    core: ControlCore,
    operator: rt_core::slot::SlotReader<'static, OperatorSample>,
    obstacles: rt_core::slot::SlotReader<'static, ObstacleBuffer>,
    telemetry: rt_core::spsc::SpscProducer<'static, CycleRecord, TELEMETRY_QUEUE_LEN>,
    state_out: rt_core::slot::SlotWriter<'static, RobotState>,
    robot: Robot,
    watchdog_fault: Arc<AtomicBool>,
    end_ns: u64,
    dof: usize,
    last_plant: (u64, u64, u8),
    stop: Option<Arc<AtomicBool>>,
    stopping_since: Option<u64>,
    still_cycles: u32,
    prev_cmd: JointVector,
    over: Arc<AtomicBool>,
    /// Re-seeding: where requests go, where suggestions come from (`None`: off).
    reseed: Option<(rt_core::slot::SlotWriter<'static, IkRequest>, rt_core::slot::SlotReader<'static, IkSuggestion>)>,
}

struct Mono;
impl rt_core::solver::Clock for Mono {
    fn now_ns(&self) -> u64 {
        monotonic_ns()
    }
}

impl rt_core::executor::Cycle for RtCycle {
    fn cycle(&mut self, info: &CycleInfo) -> bool {
        let now = info.woke_ns;
        // Read.
        let state = match &mut self.robot {
            Robot::Sim { plant, last_cmd } => {
                let mut s = plant.step(last_cmd.as_ref());
                s.stamp_ns = now;
                Some(s)
            }
            Robot::Udp { link, last } => {
                if let Some(p) = link.poll() {
                    *last = Some(to_robot_state(&p, now));
                    self.last_plant = (p.received_total, p.missed_total, p.reflex);
                }
                *last
            }
        };
        let (op, _) = self.operator.latest();
        let mut op = if op.seq == 0 { None } else { Some(op.value) };
        if self.stopping_since.is_none() && self.stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed)) {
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
        // A fresh suggestion, if the worker offered one (wait-free; never waited for).
        let suggestion = self.reseed.as_mut().and_then(|(_, r)| r.read_fresh().map(|s| s.value));
        // Update.
        let clock = RecordingClock::new(&Mono);
        let input = CycleInput {
            now_ns: now,
            operator: op.as_ref(),
            robot: state.as_ref(),
            obstacles,
            watchdog_fault: wd,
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
        match &mut self.robot {
            Robot::Sim { last_cmd, plant } => {
                *last_cmd = Some(out.q_cmd);
                plant.set_gripper(op.map(|o| o.gripper).unwrap_or(false));
            }
            Robot::Udp { link, .. } => {
                link.send(now, self.dof, &out.q_cmd, op.map(|o| o.gripper).unwrap_or(false));
            }
        }
        let mut rec = CycleRecord::new(info.index, now, op.as_ref(), state.as_ref(), obstacles.seq, wd, &out);
        let (reads, n) = clock.take();
        rec.clock_reads = reads;
        rec.n_clock_reads = n;
        rec.jitter_ns = info.woke_ns.saturating_sub(info.scheduled_ns);
        rec.compute_ns = monotonic_ns().saturating_sub(info.woke_ns);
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
        }
        go_on
    }
}

/// Run a session to its end. Not real-time (spawns and joins the threads).
pub fn run_session(
    cfg: SessionConfig,
    mut operator: OperatorScript,
    mut obstacles: ObstacleScript,
) -> Result<SessionReport, String> {
    // The slots and the queue live for the process (the control thread is 'static).
    let op_slot: &'static Slot<OperatorSample> = Box::leak(Box::new(Slot::new(OperatorSample::EMPTY)));
    let obs_slot: &'static Slot<ObstacleBuffer> = Box::leak(Box::new(Slot::new(ObstacleBuffer::new())));
    let queue: &'static Spsc<CycleRecord, TELEMETRY_QUEUE_LEN> = Box::leak(Box::new(Spsc::new()));
    let state_slot: &'static Slot<RobotState> = Box::leak(Box::new(Slot::new(RobotState::at_rest(0, cfg.q0))));

    let dof = cfg.model.dof();
    let mut q_start = cfg.q0;
    let robot = match &cfg.plant {
        PlantLink::InProcess(pc) => {
            Robot::Sim { plant: Box::new(SimPlant::new(&cfg.model, *pc, &cfg.q0)), last_cmd: None }
        }
        PlantLink::Udp(addr) => {
            let mut link = UdpRobotLink::connect(*addr).map_err(|e| format!("plant {addr}: {e}"))?;
            // Ask for a state (a command is only sent once the core runs):
            // the plant answers every period after it hears from us, so wait for it.
            let t0 = monotonic_ns();
            let mut first = None;
            while first.is_none() && monotonic_ns() - t0 < 3_000_000_000 {
                link.send(monotonic_ns(), dof, &cfg.q0, false);
                std::thread::sleep(Duration::from_millis(5));
                first = link.poll();
            }
            let p = first.ok_or_else(|| format!("plant {addr}: no state within 3 s"))?;
            q_start = p.q_rad;
            Robot::Udp { link, last: None }
        }
    };
    let core = ControlCore::new(&cfg.model, cfg.core, &q_start).map_err(|e| e.to_string())?;
    // Re-seeding: a request slot (core -> worker) and a suggestion slot (worker -> core).
    let stop_reseed = Arc::new(AtomicBool::new(false));
    let mut reseed_worker = None;
    let mut reseed_ends = None;
    if let Some(rc) = cfg.reseed {
        let req_slot: &'static Slot<IkRequest> = Box::leak(Box::new(Slot::new(IkRequest {
            id: 0,
            reason: rt_core::reseed::RequestReason::TargetJump,
            position: [0.0; 3],
            quaternion_xyzw: [0.0, 0.0, 0.0, 1.0],
            q_from: q_start,
            stamp_ns: 0,
        })));
        let sug_slot: &'static Slot<IkSuggestion> = Box::leak(Box::new(Slot::new(IkSuggestion {
            request_id: 0,
            q: q_start,
            source: SuggestionSource::Cpu,
            position_error_m: f64::INFINITY,
            rotation_error_rad: f64::INFINITY,
            stamp_ns: 0,
        })));
        reseed_ends = Some((
            req_slot.writer().ok_or("request slot writer taken")?,
            sug_slot.reader().ok_or("suggestion slot reader taken")?,
        ));
        let (reader, writer) = (
            req_slot.reader().ok_or("request slot reader taken")?,
            sug_slot.writer().ok_or("suggestion slot writer taken")?,
        );
        let (model, stop) = (cfg.model.clone(), stop_reseed.clone());
        reseed_worker = Some(
            std::thread::Builder::new()
                .name("reseed".into())
                .spawn(move || crate::reseed::run_worker(model, rc, reader, writer, stop, monotonic_ns))
                .map_err(|e| e.to_string())?,
        );
    }
    let watchdog_fault = Arc::new(AtomicBool::new(false));
    let over = Arc::new(AtomicBool::new(false));
    let start = monotonic_ns();
    let end_ns = if cfg.duration_s.is_finite() { start + (cfg.duration_s * 1e9) as u64 } else { u64::MAX };
    let cycle = RtCycle {
        core,
        operator: op_slot.reader().ok_or("operator slot reader taken")?,
        obstacles: obs_slot.reader().ok_or("obstacle slot reader taken")?,
        telemetry: queue.producer().ok_or("telemetry producer taken")?,
        state_out: state_slot.writer().ok_or("state slot writer taken")?,
        robot,
        watchdog_fault: watchdog_fault.clone(),
        end_ns,
        dof,
        last_plant: (0, 0, 0),
        stop: cfg.stop.clone(),
        stopping_since: None,
        still_cycles: 0,
        prev_cmd: q_start,
        over: over.clone(),
        reseed: reseed_ends,
    };

    // Recorder thread.
    let (obs_tx, obs_rx) = crossbeam_channel::bounded::<ObstacleBuffer>(256);
    let stop_rec = Arc::new(AtomicBool::new(false));
    let rec_path = cfg.record.clone();
    let rec_model = cfg.model.clone();
    let live = cfg.live.clone();
    let (rec_robot, rec_q0, rec_core) = (cfg.robot.clone(), q_start, cfg.core);
    let stop_r = stop_rec.clone();
    let recorder = std::thread::Builder::new()
        .name("recorder".into())
        .spawn(move || -> (SessionReport, Option<String>) {
            let mut rep = SessionReport { min_clearance_m: f64::INFINITY, ..Default::default() };
            let mut consumer = queue.consumer().expect("one consumer");
            let mut rec = match &rec_path {
                Some(p) => match Recorder::create(p, &rec_model, &rec_robot, &rec_q0, &rec_core) {
                    Ok(r) => Some(r),
                    Err(e) => return (rep, Some(e)),
                },
                None => None,
            };
            let mut err = None;
            loop {
                let done = stop_r.load(Ordering::Acquire);
                while let Ok(b) = obs_rx.try_recv() {
                    if let Some(l) = &live {
                        l.update_obstacles(&b);
                    }
                    if let Some(r) = rec.as_mut() {
                        if let Err(e) = r.obstacles(&b) {
                            err.get_or_insert(e);
                        }
                    }
                }
                let mut any = false;
                while let Some(c) = consumer.pop() {
                    any = true;
                    rep.records_written += 1;
                    rep.cycles_per_state[(c.state as usize).min(4)] += 1;
                    if let Some((a, b, r)) = c.transition {
                        rep.transitions.push((c.cycle, a, b, r));
                    }
                    if c.min_clearance_m < rep.min_clearance_m {
                        rep.min_clearance_m = c.min_clearance_m;
                    }
                    rep.commands.push(c.q_cmd[..rec_model.dof()].to_vec());
                    rep.command_stamps_ns.push(c.now_ns);
                    rep.reseed.add(&c);
                    if let Some(l) = &live {
                        l.update_from_record(&c);
                    }
                    if let Some(r) = rec.as_mut() {
                        if let Err(e) = r.cycle(&c) {
                            err.get_or_insert(e);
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
            if let Some(r) = rec {
                match r.finish() {
                    Ok(n) => rep.mcap_messages = n,
                    Err(e) => {
                        err.get_or_insert(e);
                    }
                }
            }
            (rep, err)
        })
        .map_err(|e| e.to_string())?;

    // Operator and perception threads (non-real-time producers).
    let stop_prod = Arc::new(AtomicBool::new(false));
    let sp = stop_prod.clone();
    let op_period = Duration::from_secs_f64(1.0 / cfg.operator_hz.max(1.0));
    let op_link = cfg.operator_link.clone();
    if let Some(link) = &op_link {
        link.attach(op_slot.writer().ok_or("operator slot writer taken")?);
    }
    let op_thread = std::thread::spawn(move || {
        if op_link.is_some() {
            return;
        }
        let mut w = op_slot.writer().expect("one writer");
        let mut seq = 0u64;
        while !sp.load(Ordering::Relaxed) {
            let now = monotonic_ns();
            let t = (now.saturating_sub(start)) as f64 * 1e-9;
            if let Some((target, deadman, clutch, gripper)) = operator(t) {
                seq += 1;
                let q = target.quaternion_xyzw();
                let sample = OperatorSample {
                    seq,
                    stamp_ns: now,
                    deadman,
                    clutch,
                    gripper,
                    position: [target.pos.x, target.pos.y, target.pos.z],
                    quaternion_xyzw: q,
                };
                w.publish(now, sample);
            }
            std::thread::sleep(op_period);
        }
    });
    let sp = stop_prod.clone();
    let per_period = Duration::from_secs_f64(1.0 / cfg.perception_hz.max(1.0));
    let obs_thread = std::thread::spawn(move || {
        let mut w = obs_slot.writer().expect("one writer");
        let mut state = state_slot.reader().expect("one reader");
        let mut seq = 0u64;
        while !sp.load(Ordering::Relaxed) {
            let now = monotonic_ns();
            let t = (now.saturating_sub(start)) as f64 * 1e-9;
            let robot_state = state.latest().0.value;
            if let Some(mut b) = obstacles(t, &robot_state) {
                seq += 1;
                b.seq = seq;
                b.stamp_ns = now;
                // The recorder gets its copy first, so every buffer a cycle can see is recorded.
                let _ = obs_tx.send(b);
                w.write_in_place(now, |slot| *slot = b);
            }
            std::thread::sleep(per_period);
        }
    });

    // The control thread and its watchdog.
    let exec_cfg = ExecutorConfig { period_ns: cfg.period_ns, rt: cfg.rt.clone(), ..ExecutorConfig::default() };
    let handle = Executor::spawn(&exec_cfg, cycle).map_err(|e| e.to_string())?;
    let heartbeat: Arc<AtomicU64> = handle.heartbeat_counter();
    let wf = watchdog_fault.clone();
    let stop_signal = handle.stop_signal();
    let wd_cfg = WatchdogConfig {
        period_ns: cfg.period_ns,
        stall_periods: cfg.watchdog_stall_periods,
        ..WatchdogConfig::default()
    };
    let over_wd = over.clone();
    let watchdog = Watchdog::spawn(heartbeat, &wd_cfg, move || {
        // SUP-08: latch the fault (the core stops the arm on its next cycle;
        // a robot that stops hearing commands stops itself after 20 periods).
        if !over_wd.load(Ordering::SeqCst) {
            wf.store(true, Ordering::SeqCst);
        }
        let _ = &stop_signal;
    })
    .map_err(|e| e.to_string())?;
    while !handle.is_finished() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let stats = handle.stats();
    watchdog.stop();
    let cyc = handle.join().map_err(|e| e.to_string())?;
    stop_prod.store(true, Ordering::SeqCst);
    let _ = op_thread.join();
    let _ = obs_thread.join();
    stop_reseed.store(true, Ordering::SeqCst);
    let reseed_report = match reseed_worker {
        Some(h) => Some(h.join().map_err(|_| "reseed thread panicked".to_string())?),
        None => None,
    };
    stop_rec.store(true, Ordering::Release);
    let (mut rep, err) = recorder.join().map_err(|_| "recorder thread panicked".to_string())?;
    rep.executor = Some(stats);
    rep.telemetry_dropped = queue.dropped();
    rep.watchdog_tripped = watchdog_fault.load(Ordering::SeqCst);
    rep.recorder_error = err;
    rep.reseed_worker = reseed_report;
    if let Robot::Udp { link, .. } = &cyc.robot {
        rep.link = Some(link.stats());
    }
    rep.plant_received = cyc.last_plant.0;
    rep.plant_missed = cyc.last_plant.1;
    rep.plant_reflex = cyc.last_plant.2;
    if let Robot::Sim { plant, .. } = &cyc.robot {
        rep.plant_received = plant.received();
        rep.plant_missed = plant.missed_total();
        rep.plant_reflex = crate::udp_link::reflex_code(plant.reflex());
    }
    Ok(rep)
}
