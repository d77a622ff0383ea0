//! The simulated teleoperation demo: the paper's pick-and-place in three
//! scenarios (A obstacle-free, B a static obstacle across the path, C an
//! obstacle on a conveyor), the whole system running in real time: the core
//! at 1 kHz on the executor, the simulated plant, a scripted operator at
//! 90 Hz, and perception at 30 Hz. Not real-time itself (set-up, metrics,
//! plots).

use crate::plant::PlantConfig;
use crate::recorder::{read_file, replay_inputs};
use crate::runtime::{run_session, ObstacleScript, PlantLink, SessionConfig, SessionReport};
use rt_core::control_core::{CoreConfig, RobotState};
use rt_core::geometry::{Box3, HalfSpace, Primitive};
use rt_core::kinematics::{forward_kinematics, sphere_centers, Kinematics};
use rt_core::math::{Mat3, Transform, Vec3};
use rt_core::model::{JointVector, RobotModel, MAX_JOINTS, MAX_SPHERES};
use rt_core::obstacles::{Obstacle, ObstacleBuffer};
use rt_core::rt_setup::RtSettings;
use rt_core::solver::READY_Q;
use std::path::{Path, PathBuf};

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
    pub fn at(&self, t_s: f64) -> (Transform, bool, bool, bool) {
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
                return (Transform::new(self.start.rot, p), s.deadman, false, s.gripper);
            }
            t0 += s.duration_s;
            from = s.to;
        }
        let last = self.segments.last().map(|s| s.to).unwrap_or(from);
        (Transform::new(self.start.rot, Vec3::new(last[0], last[1], last[2])), true, false, false)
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
    pub latency_us: crate::timing::Percentiles,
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
    pub jitter_us: crate::timing::Percentiles,
    /// The MCAP file.
    pub recording: String,
    /// The plots.
    pub plots: Vec<String>,
    /// The operator link's counters, when the operator went through it
    /// (`teleop demo --operator-link zmq|websocket`).
    pub operator_link: Option<crate::operator::link::LinkCounters>,
    /// Re-seeding (`teleop demo --reseed`): requests, suggestions, accepted
    /// blends by source, ignored; `None` when off.
    pub reseed: Option<crate::runtime::ReseedCounts>,
    /// The re-seeding worker's report (backend, adapter, solves); `None` when off.
    pub reseed_worker: Option<crate::reseed::ReseedWorkerReport>,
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
    pub reseed: Option<crate::gpu_ik::BackendChoice>,
}

/// The FR3 model the demo runs.
pub fn demo_model() -> Result<RobotModel, String> {
    use crate::robot_description::{load_builtin, BuiltinRobot, CollisionSource, LoadOptions};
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
    let duration = cfg.duration_s.unwrap_or(script.duration_s() + 0.5);
    std::fs::create_dir_all(&cfg.out).map_err(|e| format!("{}: {e}", cfg.out.display()))?;
    let file = cfg.out.join(format!("scenario_{}.mcap", sc.name().to_lowercase()));
    let mut core = CoreConfig::default();
    // This shared VM stalls threads for tens of ms now and then; a real
    // robot PC keeps the 3 ms default.
    core.supervisor.state_timeout_ns = 200_000_000;
    if let Some(h) = cfg.horizon_knots {
        core.solver.mode = rt_core::solver::SolverMode::Horizon;
        core.solver.horizon.knots = h;
        core.solver.validate().map_err(|e| format!("--horizon: {e}"))?;
    }
    let session = SessionConfig {
        robot: "fr3".into(),
        model: model.clone(),
        core,
        q0,
        duration_s: duration,
        plant: PlantLink::InProcess(PlantConfig { block_width_m: 0.05, ..Default::default() }),
        record: Some(file.clone()),
        // SCHED_FIFO where the process may (warn otherwise), so perception
        // on the other thread cannot delay the control cycle.
        rt: RtSettings::realtime(80, rt_core::rt_setup::RtPolicy::Warn),
        period_ns: 1_000_000,
        watchdog_stall_periods: 1000,
        operator_hz: 90.0,
        perception_hz: 30.0,
        stop: None,
        operator_link: None,
        live: None,
        reseed: cfg.reseed.map(crate::reseed::ReseedWorkerConfig::new),
    };
    let mut session = session;
    let link = match cfg.operator_link.as_deref() {
        Some(transport) => {
            let l = DemoLink::start(transport, model, OperatorScript::pick_and_place(start), duration)?;
            session.operator_link = Some(l.endpoints.link.clone());
            session.live = Some(l.live.clone());
            Some(l)
        }
        None => None,
    };
    let op_script = OperatorScript::pick_and_place(start);
    let operator = Box::new(move |t: f64| Some(op_script.at(t)));
    let obstacles: ObstacleScript = match &cfg.perception {
        Some(make) => make(sc, model),
        None => Box::new(move |t: f64, _: &RobotState| Some(scene_truth(sc, t))),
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
    let rep: SessionReport = run_session(session, operator, obstacles)?;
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
    let names = ["Idle", "Tracking", "Hold", "SafePosture", "Fault"];
    let transitions = rep
        .transitions
        .iter()
        .map(|(c, a, b, r)| {
            format!(
                "{:.3}s {}->{} ({})",
                *c as f64 * 1e-3,
                names.get(*a as usize).unwrap_or(&"?"),
                names.get(*b as usize).unwrap_or(&"?"),
                rt_core::supervisor::Reason::requirement_of(*r)
            )
        })
        .collect();
    let plots = crate::plots::write_scenario_plots(&cfg.out, sc.name(), &series, &scene_truth(sc, 0.0))?;
    let ex = rep.executor.unwrap_or_default();
    Ok(ScenarioResult {
        name: sc.name().into(),
        description: sc.description().into(),
        latency_us: crate::timing::percentiles_us(&compute),
        tracking_rmse_m: if n_track > 0 { (se / n_track as f64).sqrt() } else { f64::NAN },
        min_clearance_m: min_c,
        collisions,
        deadline_misses: ex.missed_periods,
        transitions,
        cycles: inp.cycles.len() as u64,
        placement_error_m: placement_error,
        placement_reached: placement_error < 0.01,
        plant_reflex: rep.plant_reflex,
        telemetry_dropped: rep.telemetry_dropped,
        jitter_us: crate::timing::percentiles_us(&jitter),
        recording: file.display().to_string(),
        plots: plots.iter().map(|p| p.display().to_string()).collect(),
        operator_link,
        reseed: cfg.reseed.map(|_| rep.reseed),
        reseed_worker: rep.reseed_worker.clone(),
    })
}

/// The demo's operator through the live link: the pick-and-place script
/// becomes VR messages (absolute mapping, identity calibration) sent over a
/// real loopback ZMQ or WebSocket connection. Not real-time.
struct DemoLink {
    endpoints: crate::operator::Endpoints,
    live: std::sync::Arc<crate::operator::live::LiveView>,
    sender: std::thread::JoinHandle<Result<(), String>>,
}

impl DemoLink {
    fn start(transport: &str, model: &RobotModel, script: OperatorScript, duration_s: f64) -> Result<Self, String> {
        use crate::operator::link::LinkConfig;
        use crate::operator::mapping::{MappingConfig, MappingMode};
        use crate::operator::message::{to_json, Buttons};
        let live = std::sync::Arc::new(crate::operator::live::LiveView::new(model.clone()));
        let ep = crate::operator::EndpointConfig {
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
        let endpoints = crate::operator::start(&ep, link_cfg, Some(live.clone()))?;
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
            while t0.elapsed().as_secs_f64() < duration_s {
                let (target, deadman, clutch, closed) = script.at(t0.elapsed().as_secs_f64());
                seq += 1;
                // The button is a press: one message with it down toggles the gripper.
                let press = closed != gripper;
                gripper = closed;
                let b = Buttons { deadman, clutch, gripper: press };
                let m = to_json(
                    seq,
                    crate::timing::monotonic_ns(),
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
        Ok(Self { endpoints, live, sender })
    }

    fn finish(self) -> crate::operator::link::LinkCounters {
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
