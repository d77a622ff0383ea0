//! The service under faults (issue 17): a stalled process comes back in
//! Fault (SUP-08), the watchdog stops a hung loop's robot through its own
//! handle, a plant already in reflex is never engaged (SUP-06), a failed
//! recording holds the arm (SUP-10) and a sink that cannot start is a
//! start-up error, refused real-time settings are reported, and `serve
//! --check` runs every validation the service runs.

use rt_core::control_core::{CoreConfig, RobotState};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::model::{JointVector, MAX_JOINTS, READY_Q};
use rt_core::supervisor::Reason;
use rt_core::telemetry::CycleRecord;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use teleop_robot_link::plant::PlantConfig;
use teleop_robot_link::udp_link::{CommandPacket, StatePacket};
use teleop_robot_link::{PlantLink, SimRobot};
use teleop_runtime::ports::RobotStop;
use teleop_runtime::{
    run_session, OperatorCommand, OperatorSource, RobotInterface, RobotReport, SessionConfig, SessionError,
    TelemetrySink,
};

const MS: u64 = 1_000_000;

fn write(name: &str, text: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-faults-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}
const SIGINT: i32 = 2;
const SIGCONT: i32 = 18;
const SIGSTOP: i32 = 19;

fn q_ready() -> JointVector {
    let mut q = [0.0; MAX_JOINTS];
    q[..7].copy_from_slice(&READY_Q);
    q
}

/// An operator that releases, then holds the deadman at the arm's start pose.
fn engaging_operator() -> Box<dyn FnMut(f64) -> Option<OperatorCommand> + Send> {
    let model = teleop::demo::demo_model().unwrap();
    let mut kin = Kinematics::new();
    forward_kinematics(&model, &q_ready(), &mut kin);
    let start = kin.world_t_tip;
    Box::new(move |t| Some(OperatorCommand { world_t_target: start, deadman: t > 0.1, clutch: false, gripper: false }))
}

fn core_cfg() -> CoreConfig {
    let mut core = CoreConfig::default();
    core.supervisor.perception_required = false;
    // This shared VM stalls threads for tens of ms (CI once saw 173 ms); the
    // robot's 3 ms state timeout would fault on that. These tests are about
    // other faults.
    core.supervisor.state_timeout_ns = 1_000_000_000;
    core
}

#[test]
fn sup08_a_whole_process_stall_comes_back_in_fault_not_tracking() {
    let rec = std::env::temp_dir().join(format!("teleop-faults-stall-{}.mcap", std::process::id()));
    // The watchdog bound is 400 periods here, not the PREEMPT_RT default of
    // 10: this shared VM stalls whole processes by itself for tens of ms
    // (173 ms seen in CI), which must not be mistaken for the 1.5 s stop.
    let p = write(
        "stall.toml",
        &format!(
            "version = 1\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n[operator]\nsource = \"scripted\"\n\
             [recording]\npath = \"{}\"\n[realtime]\nwatchdog_stall_periods = 400\n[core.supervisor]\nstate_timeout_ns = 1000000000\n",
            rec.display()
        ),
    );
    let child = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["serve", "--config", p.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id() as i32;
    // Tracking by 2.5 s (the scripted operator engages at once and moves from 1 s).
    std::thread::sleep(Duration::from_millis(2500));
    // SAFETY: signals to our own child process.
    unsafe { libc_kill(pid, SIGSTOP) };
    std::thread::sleep(Duration::from_millis(1500));
    unsafe { libc_kill(pid, SIGCONT) };
    std::thread::sleep(Duration::from_millis(500));
    unsafe { libc_kill(pid, SIGINT) };
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(5), "the session must end in Fault: {err}");
    let summary: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).unwrap();
    assert_eq!(summary["watchdog_tripped"], true, "{summary}");
    assert!(summary["max_cycle_gap_us"].as_f64().unwrap() > 1.0e6, "{summary}");
    let bytes = std::fs::read(&rec).unwrap();
    let inp = teleop_recording::replay_inputs(&bytes).unwrap();
    let c = &inp.cycles;
    let gap_at = (1..c.len()).max_by_key(|&i| c[i].now_ns - c[i - 1].now_ns).unwrap();
    assert!(c[gap_at].now_ns - c[gap_at - 1].now_ns > 1_000_000_000, "the stall is in the recording");
    assert_eq!(c[gap_at - 1].state, 1, "tracking before the stall");
    // The first cycle after the stall is already Fault (SUP-08), and stays so.
    assert_eq!(c[gap_at].state, 4, "cycle after the stall: state {}", c[gap_at].state);
    let t = c[gap_at].transition.expect("a transition in the first cycle back");
    assert_eq!(t.2, Reason::Watchdog as u8);
    assert!(c[gap_at..].iter().all(|r| r.state == 4), "left Fault after the stall");
    assert_eq!(teleop_recording::replay(&bytes).unwrap().first_divergence, None);
}

/// The in-process plant whose `read` hangs once (a control loop stuck in
/// its robot I/O): the watchdog must stop the robot through its own handle
/// while the loop is still stuck.
struct HangingRobot {
    inner: SimRobot,
    hang_at_cycle: u64,
    hang: Duration,
    cycles: u64,
    hung_since_ns: Arc<AtomicU64>,
    stopped_at_ns: Arc<AtomicU64>,
}

struct RecordingStop {
    inner: Box<dyn RobotStop>,
    at: Arc<AtomicU64>,
}

impl RobotStop for RecordingStop {
    fn stop(&self) {
        self.at.store(rt_core::executor::monotonic_ns(), Ordering::SeqCst);
        self.inner.stop();
    }
}

impl RobotInterface for HangingRobot {
    fn initial_q(&self) -> JointVector {
        self.inner.initial_q()
    }
    fn read(&mut self, now_ns: u64) -> Option<RobotState> {
        self.cycles += 1;
        if self.cycles == self.hang_at_cycle {
            self.hung_since_ns.store(rt_core::executor::monotonic_ns(), Ordering::SeqCst);
            std::thread::sleep(self.hang);
        }
        self.inner.read(now_ns)
    }
    fn write(&mut self, now_ns: u64, seq: u64, q: &JointVector, g: bool) {
        self.inner.write(now_ns, seq, q, g)
    }
    fn report(&self) -> RobotReport {
        self.inner.report()
    }
    fn stop_handle(&self) -> Box<dyn RobotStop> {
        Box::new(RecordingStop { inner: self.inner.stop_handle(), at: self.stopped_at_ns.clone() })
    }
}

#[test]
fn sup08_the_watchdog_stops_a_hung_loops_robot_through_its_own_handle() {
    let model = teleop::demo::demo_model().unwrap();
    let (hung, stopped) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let robot = HangingRobot {
        inner: SimRobot::new(&model, PlantConfig::default(), &q_ready()),
        hang_at_cycle: 800,
        hang: Duration::from_millis(600),
        cycles: 0,
        hung_since_ns: hung.clone(),
        stopped_at_ns: stopped.clone(),
    };
    // 100 periods: well above this VM's usual thread stalls (tens of ms), well below the 600 ms hang.
    let cfg = SessionConfig {
        duration_s: 1.8,
        watchdog_stall_periods: 100,
        ..SessionConfig::new(&model, core_cfg(), Box::new(robot))
    };
    let rep = run_session(cfg, OperatorSource::Script(engaging_operator()), Box::new(|_, _| None)).unwrap();
    let (h, s) = (hung.load(Ordering::SeqCst), stopped.load(Ordering::SeqCst));
    assert!(h > 0 && s > 0, "hung at {h}, stopped at {s}");
    let after_ms = (s - h) as f64 / 1e6;
    // Fires at the first check more than 100 ms after the last beat; the
    // hang lasts 600 ms, so the stop came from the watchdog thread while
    // the loop was stuck.
    assert!((99.0..550.0).contains(&after_ms), "stopped {after_ms:.1} ms into the hang");
    assert!(rep.watchdog_tripped);
    // The plant obeyed: it reports the watchdog's stop as its reflex.
    assert_eq!(rep.robot.reflex, teleop_robot_link::plant::Reflex::Stopped.code());
    assert!(rep.fault_cycles() > 0);
    assert!(rep.transitions.iter().any(|t| t.to == 4 && t.reason == Reason::Watchdog as u8), "{:?}", rep.transitions);
}

#[test]
fn sup06_a_plant_already_in_reflex_is_never_engaged() {
    // A plant over UDP that answers every command with its state and a
    // velocity reflex it is already in.
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = sock.local_addr().unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let d2 = done.clone();
    let plant = std::thread::spawn(move || {
        let mut buf = [0u8; 512];
        while !d2.load(Ordering::SeqCst) {
            if let Ok((n, from)) = sock.recv_from(&mut buf) {
                if let Some(c) = CommandPacket::decode(&buf[..n]) {
                    let st = StatePacket {
                        seq: c.seq,
                        stamp_ns: 0,
                        dof: 7,
                        reflex: 3,
                        q_rad: q_ready(),
                        qd_rad_s: [0.0; MAX_JOINTS],
                        gripper_width_m: 0.08,
                        missed_total: 0,
                        received_total: c.seq,
                    };
                    let _ = sock.send_to(&st.encode(), from);
                }
            }
        }
    });
    let model = teleop::demo::demo_model().unwrap();
    let robot = PlantLink::Udp(addr).open(&model, &q_ready()).unwrap();
    let cfg = SessionConfig {
        duration_s: 0.6,
        watchdog_stall_periods: 1000,
        ..SessionConfig::new(&model, core_cfg(), robot)
    };
    let rep = run_session(cfg, OperatorSource::Script(engaging_operator()), Box::new(|_, _| None)).unwrap();
    done.store(true, Ordering::SeqCst);
    plant.join().unwrap();
    assert_eq!(rep.cycles_per_state[1], 0, "tracked a plant in reflex: {:?}", rep.cycles_per_state);
    let first = rep.transitions.first().expect("a transition");
    assert_eq!((first.to, first.reason), (4, Reason::RobotFault as u8), "{:?}", rep.transitions);
    // At once: in the first cycle that saw the plant's state.
    assert!(first.cycle < 5, "{:?}", first);
}

/// A recording that works for `ok_cycles`, then fails.
struct FailingSink {
    ok_cycles: u64,
    start_fails: bool,
    seen: u64,
}

impl TelemetrySink for FailingSink {
    fn start(&mut self, _: &JointVector) -> Result<(), String> {
        if self.start_fails {
            return Err("cannot create /nowhere/x.mcap: No such file or directory".into());
        }
        Ok(())
    }
    fn obstacles(&mut self, _: &rt_core::obstacles::ObstacleBuffer) -> Result<(), String> {
        Ok(())
    }
    fn cycle(&mut self, _: &CycleRecord) -> Result<(), String> {
        self.seen += 1;
        if self.seen > self.ok_cycles {
            return Err("disk full".into());
        }
        Ok(())
    }
    fn finish(self: Box<Self>) -> Result<u64, String> {
        Ok(self.seen)
    }
}

#[test]
fn sup10_a_recording_that_fails_holds_the_arm_and_one_that_cannot_start_is_a_start_up_error() {
    let model = teleop::demo::demo_model().unwrap();
    let open = || PlantLink::InProcess(PlantConfig::default()).open(&model, &q_ready()).unwrap();
    // Cannot start: an error before the loop runs (no cycle, no motion).
    let mut cfg = SessionConfig { duration_s: 5.0, ..SessionConfig::new(&model, core_cfg(), open()) };
    cfg.telemetry.push(Box::new(FailingSink { ok_cycles: 0, start_fails: true, seen: 0 }));
    let t0 = std::time::Instant::now();
    match run_session(cfg, OperatorSource::Script(engaging_operator()), Box::new(|_, _| None)) {
        Err(SessionError::Config(e)) => assert!(e.contains("/nowhere/x.mcap"), "{e}"),
        other => panic!("expected a start-up error, got {:?}", other.map(|r| r.cycles_per_state)),
    }
    assert!(t0.elapsed() < Duration::from_secs(2), "the session ran before failing");
    // Fails during the run, while tracking: Hold (SUP-10) and no engage after.
    let mut cfg = SessionConfig {
        duration_s: 1.5,
        watchdog_stall_periods: 1000,
        ..SessionConfig::new(&model, core_cfg(), open())
    };
    cfg.telemetry.push(Box::new(FailingSink { ok_cycles: 700, start_fails: false, seen: 0 }));
    let rep = run_session(cfg, OperatorSource::Script(engaging_operator()), Box::new(|_, _| None)).unwrap();
    assert_eq!(rep.recorder_error.as_deref(), Some("disk full"));
    let hold = rep.transitions.iter().find(|t| t.reason == Reason::RecordingFailed as u8);
    let hold = hold.unwrap_or_else(|| panic!("no SUP-10 hold: {:?}", rep.transitions));
    assert_eq!((hold.from, hold.to), (1, 2));
    // Seen by the loop within the telemetry thread's drain interval (2 ms)
    // plus scheduling; 200 cycles allows for this VM's thread stalls.
    assert!((700..900).contains(&hold.cycle), "{:?}", rep.transitions);
    assert!(
        rep.transitions.iter().all(|t| t.cycle <= hold.cycle || t.to != 1),
        "engaged again after the recording failed: {:?}",
        rep.transitions
    );
}

#[test]
fn refused_real_time_settings_are_reported_at_start_up_with_asked_and_obtained() {
    // CPU 99 does not exist on any machine this runs on: always refused.
    let p = write(
        "rt.toml",
        "version = 1\nduration_s = 0.3\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n[realtime]\ncpus = [99]\npolicy = \"warn\"\n",
    );
    let o =
        Command::new(env!("CARGO_BIN_EXE_teleop")).args(["serve", "--config", p.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(err.contains("real-time setting refused: cpus: asked [99], obtained no pinning"), "{err}");
    let summary: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).unwrap();
    let refused = summary["realtime"]["refused"].as_array().unwrap();
    assert!(refused.iter().any(|r| r.as_str().unwrap().starts_with("cpus: asked [99]")), "{summary}");
    // Under enforce the same setting is an error at start-up (exit 3).
    let p = write(
        "rt-enforce.toml",
        "version = 1\nduration_s = 0.3\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n[realtime]\ncpus = [99]\npolicy = \"enforce\"\n",
    );
    let o =
        Command::new(env!("CARGO_BIN_EXE_teleop")).args(["serve", "--config", p.to_str().unwrap()]).output().unwrap();
    assert_eq!(o.status.code(), Some(3), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn serve_check_runs_every_validation_the_service_runs() {
    let base = "version = 1\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n";
    let nowhere = std::env::temp_dir().join(format!("teleop-no-such-dir-{}", std::process::id())).join("s.mcap");
    for (extra, want) in [
        ("[realtime]\nwatchdog_stall_periods = 0\n".to_string(), "realtime.watchdog_stall_periods"),
        ("[realtime]\nfifo_priority = 500\n".to_string(), "realtime.fifo_priority"),
        ("[core]\nsafe_q = [nan, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.0]\n".to_string(), "safe_q"),
        ("[core]\nsafe_q = [0.0, -0.785, 0.0, 0.5, 0.0, 1.571, 0.785, 0.0]\n".to_string(), "safe_q"),
        (format!("[recording]\npath = \"{}\"\n", nowhere.display()), "recording.path"),
        ("[perception]\nsource = \"simulated\"\nscenario = \"z\"\n".to_string(), "perception.scenario"),
    ] {
        let p = write("check.toml", &format!("{base}{extra}"));
        let o = Command::new(env!("CARGO_BIN_EXE_teleop"))
            .args(["serve", "--check", "--config", p.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{extra}: {err}");
        assert!(err.contains(want), "{extra}: {err}");
    }
    let _ = MS;
}
