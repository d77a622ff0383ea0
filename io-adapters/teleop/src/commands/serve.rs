//! `teleop serve --config FILE`: the deployable service. The real-time core on
//! the executor (SCHED_FIFO, memory lock, affinity as configured), the robot
//! adapter (the simulated plant in-process or over UDP), the operator input,
//! perception, the recorder and the watchdog. Clean start-up checks, clean
//! shutdown on SIGINT/SIGTERM (the operator is withdrawn, the arm comes to
//! rest within the limits, the recording is finished), and an exit code per
//! failure kind:
//!
//! | code | meaning |
//! |---|---|
//! | 0 | ran and stopped cleanly |
//! | 2 | configuration invalid (the message names the key) |
//! | 3 | a real-time setting was refused under `policy = "enforce"` |
//! | 4 | the robot could not be reached or loaded |
//! | 5 | the session ended in Fault or the watchdog tripped |
//! | 6 | the robot stopped answering during the session (FCI: connection lost) |
//! | 1 | any other runtime failure |
//!
//! The configuration reference is `docs/configuration.md`.

use super::{CliError, RobotArgs};
use crate::demo::{scene_truth, OperatorScript, Scenario};
use rt_core::control_core::{CoreConfig, RobotState};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::model::MAX_JOINTS;
use rt_core::model::READY_Q;
use rt_core::rt_setup::{RtPolicy, RtSettings};
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use teleop_operator::link::LinkConfig;
use teleop_operator::live::LiveView;
use teleop_operator::mapping::{MappingConfig, MappingMode};
use teleop_operator::message::Hand;
use teleop_operator::web::DEFAULT_HTTP_ADDR;
use teleop_operator::zmq_input::DEFAULT_ZMQ_ENDPOINT;
use teleop_operator::{check_security, EndpointConfig};
use teleop_robot_link::plant::PlantConfig;
use teleop_robot_link::PlantLink;
use teleop_runtime::{
    run_session_with, ObstacleScript, ObstacleSource, OperatorScript as OpScript, OperatorSource, SessionConfig,
    TelemetrySink,
};

/// Arguments of `teleop serve`.
#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// The service configuration (TOML; see docs/configuration.md).
    #[arg(long)]
    config: PathBuf,
    /// Check the configuration and the start-up conditions, then exit.
    #[arg(long)]
    check: bool,
}

/// Where the operator's samples come from (`operator.source`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OperatorSourceKind {
    /// No operator: the arm holds.
    None,
    /// The demo's pick-and-place script.
    Scripted,
    /// VR messages over ZMQ and WebSocket.
    Live,
}

/// Where obstacles come from (`perception.source`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PerceptionSourceKind {
    /// No perception.
    None,
    /// Simulated cameras over a scenario's scene, through the perception pipeline.
    Simulated,
    /// A perception process (any host) over Zenoh (`[zenoh]`).
    Zenoh,
}

/// The robot link (`plant.kind`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlantKind {
    /// The simulated plant, stepped in the cycle.
    InProcess,
    /// A plant or bridge over UDP.
    Udp,
    /// The real robot (or an FCI simulator) over the Franka Control
    /// Interface (`[robot] link = "fci"`).
    Fci,
}

impl ServeConfig {
    /// `operator.source`, validated. Errors name the key.
    pub fn operator_source(&self) -> Result<OperatorSourceKind, String> {
        match self.operator.source.as_deref() {
            None | Some("none") => Ok(OperatorSourceKind::None),
            Some("scripted") => Ok(OperatorSourceKind::Scripted),
            Some("live") => Ok(OperatorSourceKind::Live),
            Some(v) => Err(format!("operator.source: '{v}' is not supported here (expected none, scripted or live)")),
        }
    }
    /// `perception.source`, validated. Errors name the key.
    pub fn perception_source(&self) -> Result<PerceptionSourceKind, String> {
        match self.perception.source.as_deref() {
            None | Some("none") => Ok(PerceptionSourceKind::None),
            Some("simulated") => Ok(PerceptionSourceKind::Simulated),
            Some("zenoh") if self.zenoh.is_none() => Err("perception.source: 'zenoh' needs a [zenoh] section".into()),
            Some("zenoh") => Ok(PerceptionSourceKind::Zenoh),
            Some(v) => {
                Err(format!("perception.source: '{v}' is not supported here (expected none, simulated or zenoh)"))
            }
        }
    }
    /// `perception.clock` (with a Zenoh source), validated. Errors name the key.
    pub fn stamp_clock(&self) -> Result<teleop_zenoh::obstacles::StampClock, String> {
        use teleop_zenoh::obstacles::{StampClock, DEFAULT_MAX_AHEAD_NS};
        let ahead = match self.perception.max_clock_ahead_ms {
            None => DEFAULT_MAX_AHEAD_NS,
            Some(ms) if (0.0..=100.0).contains(&ms) => (ms * 1e6) as u64,
            Some(ms) => return Err(format!("perception.max_clock_ahead_ms: {ms} (expected 0 to 100)")),
        };
        match self.perception.clock.as_deref() {
            None | Some("synchronized") => Ok(StampClock::Synchronized { max_ahead_ns: ahead }),
            Some("receipt") => Ok(StampClock::Receipt),
            Some(v) => Err(format!("perception.clock: '{v}' (expected \"synchronized\" or \"receipt\")")),
        }
    }
    /// The `[zenoh]` section as the link's configuration (robot id: the
    /// section's, else the robot's name), validated. Errors name the key.
    pub fn zenoh_config(&self, robot_name: &str) -> Result<Option<teleop_zenoh::ZenohConfig>, String> {
        use teleop_zenoh::{ZenohConfig, ZenohMode, DEFAULT_LISTEN};
        let Some(z) = &self.zenoh else { return Ok(None) };
        let mode = match z.mode.as_deref() {
            None | Some("peer") => ZenohMode::Peer,
            Some("client") => ZenohMode::Client,
            Some(v) => return Err(format!("zenoh.mode: '{v}' (expected \"peer\" or \"client\")")),
        };
        let c = ZenohConfig {
            robot_id: z.robot_id.clone().unwrap_or_else(|| robot_name.to_string()),
            mode,
            connect: z.connect.clone().unwrap_or_default(),
            listen: z.listen.clone().unwrap_or_else(|| {
                if mode == ZenohMode::Peer {
                    vec![DEFAULT_LISTEN.to_string()]
                } else {
                    Vec::new()
                }
            }),
            multicast_scouting: z.multicast_scouting,
            lowlatency: z.lowlatency,
        };
        c.validate().map_err(|e| format!("zenoh.{e}"))?;
        if let Some(hz) = z.telemetry_hz {
            if !(hz.is_finite() && hz > 0.0 && hz <= 1000.0) {
                return Err(format!("zenoh.telemetry_hz: {hz} (expected 0 < hz <= 1000)"));
            }
        }
        if self.operator.zenoh && self.operator_source().ok() != Some(OperatorSourceKind::Live) {
            return Err("operator.zenoh: needs operator.source = \"live\"".into());
        }
        Ok(Some(c))
    }
    /// `perception.scenario` (default `a`), validated. Errors name the key.
    pub fn scenario(&self) -> Result<Scenario, String> {
        match self.perception.scenario.as_deref() {
            None | Some("a") => Ok(Scenario::A),
            Some("b") => Ok(Scenario::B),
            Some("c") => Ok(Scenario::C),
            Some(v) => Err(format!("perception.scenario: '{v}' (expected a, b or c)")),
        }
    }
    /// `plant.kind`, validated. Errors name the key.
    pub fn plant_kind(&self) -> Result<PlantKind, String> {
        match (self.robot.link.as_deref(), &self.plant) {
            (Some("fci"), None) => Ok(PlantKind::Fci),
            (Some("fci"), Some(_)) => {
                Err("plant: give no [plant] section with robot.link = \"fci\" (the robot is the plant)".into())
            }
            (Some("plant") | None, Some(p)) => match p.kind.as_str() {
                "in-process" => Ok(PlantKind::InProcess),
                "udp" => Ok(PlantKind::Udp),
                other => Err(format!("plant.kind: '{other}' (expected \"in-process\" or \"udp\")")),
            },
            (Some("plant") | None, None) => {
                Err("plant: a [plant] section is required unless robot.link = \"fci\"".into())
            }
            (Some(other), _) => Err(format!("robot.link: '{other}' (expected \"fci\" or \"plant\")")),
        }
    }
}

/// The service configuration file.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServeConfig {
    /// File format version (1).
    pub version: u32,
    /// The robot.
    pub robot: RobotSection,
    /// The robot link.
    pub plant: Option<PlantSection>,
    /// Real-time settings of the control thread.
    #[serde(default)]
    pub realtime: RealtimeSection,
    /// Operator input.
    #[serde(default)]
    pub operator: OperatorSection,
    /// Perception.
    #[serde(default)]
    pub perception: SourceSection,
    /// Zenoh: perception, the operator and telemetry across processes and hosts.
    pub zenoh: Option<ZenohSection>,
    /// The live session in Foxglove (a WebSocket server).
    pub foxglove: Option<FoxgloveSection>,
    /// Recording.
    #[serde(default)]
    pub recording: RecordingSection,
    /// The calibration file (robot_T_vr, ee_T_controller, cameras); validated at start-up.
    #[serde(default)]
    pub calibration: CalibrationSection,
    /// Core configuration (solver, shaping, supervisor, safe_q), overrides of the defaults.
    #[serde(default)]
    pub core: CoreConfig,
    /// Re-seeding from batched IK (`[reseed] backend = "auto"`).
    #[serde(default)]
    pub reseed: ReseedSection,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    pub duration_s: Option<f64>,
}

/// `[robot]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSection {
    /// `fr3` or `panda` (or leave out and give `urdf`).
    pub name: Option<String>,
    /// A URDF file.
    pub urdf: Option<PathBuf>,
    /// Tip link.
    pub tip: Option<String>,
    /// Sphere file.
    pub spheres: Option<PathBuf>,
    /// Acceleration/jerk limits sidecar.
    pub limits: Option<PathBuf>,
    /// `fci`: the real robot over the Franka Control Interface; `plant`
    /// (the default): the `[plant]` section's.
    pub link: Option<String>,
    /// fci: the robot's address (`172.16.0.2`, or `host:port`).
    pub host: Option<String>,
    /// fci: `enforce` (the default: a PREEMPT_RT kernel, SCHED_FIFO and
    /// locked memory, or no start) or `ignore` (run anyway: CI, simulators).
    pub realtime: Option<String>,
    /// fci: `joint_position` (the default) or `joint_velocity`.
    pub control: Option<String>,
    /// fci: collision thresholds, joint torques (Nm, 7 values).
    pub collision_torque_nm: Option<Vec<f64>>,
    /// fci: collision thresholds, Cartesian forces and torques (N, Nm, 6 values).
    pub collision_force_n: Option<Vec<f64>>,
    /// fci: the load's mass, kg (with `load_com_m`, `load_inertia_kg_m2`).
    pub load_mass_kg: Option<f64>,
    /// fci: the load's centre of mass in the flange frame, m (3 values).
    pub load_com_m: Option<Vec<f64>>,
    /// fci: the load's inertia, kg m^2 (9 values, column-major).
    pub load_inertia_kg_m2: Option<Vec<f64>>,
    /// fci: drive the Franka Hand from the gripper button (default true).
    pub gripper: Option<bool>,
}

impl RobotSection {
    /// The FCI link's configuration (for `link = "fci"`), validated; errors
    /// name the key. Not real-time.
    pub fn fci(&self) -> Result<teleop_robot_link::fci::FciConfig, String> {
        use teleop_robot_link::fci::{CollisionThresholds, FciConfig, FciControl, Load, TestHooks};
        let host =
            self.host.as_deref().ok_or("robot.host: required with robot.link = \"fci\" (the robot's address)")?;
        if host.trim().is_empty() || host.len() > 253 {
            return Err(format!("robot.host: '{host}' is not an address"));
        }
        let mut c = FciConfig::new(host.trim());
        c.control = match self.control.as_deref() {
            None | Some("joint_position") => FciControl::JointPosition,
            Some("joint_velocity") => FciControl::JointVelocity,
            Some(o) => return Err(format!("robot.control: '{o}' (expected \"joint_position\" or \"joint_velocity\")")),
        };
        let fixed = |key: &str, v: &Option<Vec<f64>>, n: usize, max: f64| -> Result<Option<Vec<f64>>, String> {
            match v {
                None => Ok(None),
                Some(v) if v.len() != n => Err(format!("robot.{key}: {} values given, {n} expected", v.len())),
                Some(v) => match v.iter().position(|x| !(x.is_finite() && *x >= 0.0 && *x <= max)) {
                    Some(i) => Err(format!("robot.{key}[{i}]: {} is outside [0, {max}]", v[i])),
                    None => Ok(Some(v.clone())),
                },
            }
        };
        let tau = fixed("collision_torque_nm", &self.collision_torque_nm, 7, 1000.0)?;
        let force = fixed("collision_force_n", &self.collision_force_n, 6, 1000.0)?;
        c.collision = match (tau, force) {
            (None, None) => None,
            (Some(t), Some(f)) => Some(CollisionThresholds {
                torque_nm: t.try_into().expect("7 values"),
                force_n: f.try_into().expect("6 values"),
            }),
            _ => return Err("robot.collision_torque_nm and robot.collision_force_n: give both or neither".into()),
        };
        c.load = match self.load_mass_kg {
            None => {
                if self.load_com_m.is_some() || self.load_inertia_kg_m2.is_some() {
                    return Err("robot.load_com_m / load_inertia_kg_m2: given without robot.load_mass_kg".into());
                }
                None
            }
            Some(m) if !(m.is_finite() && (0.0..=3.0).contains(&m)) => {
                return Err(format!("robot.load_mass_kg: {m} is outside [0, 3] kg (the FR3's payload)"))
            }
            Some(m) => {
                let com = self.load_com_m.clone().unwrap_or_else(|| vec![0.0; 3]);
                if com.len() != 3 || com.iter().any(|x| !(x.is_finite() && x.abs() <= 1.0)) {
                    return Err("robot.load_com_m: 3 values, each within 1 m".into());
                }
                let inertia = self.load_inertia_kg_m2.clone().unwrap_or_else(|| vec![0.0; 9]);
                if inertia.len() != 9 || inertia.iter().any(|x| !(x.is_finite() && x.abs() <= 10.0)) {
                    return Err("robot.load_inertia_kg_m2: 9 values, each within 10 kg m^2".into());
                }
                Some(Load {
                    mass_kg: m,
                    flange_x_com_m: com.try_into().expect("3"),
                    inertia_kg_m2: inertia.try_into().expect("9"),
                })
            }
        };
        c.gripper = self.gripper.unwrap_or(true);
        c.test = TestHooks::from_env()?;
        Ok(c)
    }

    /// `robot.realtime` is `enforce` (the default). Errors name the key.
    pub fn fci_realtime_enforced(&self) -> Result<bool, String> {
        match self.realtime.as_deref() {
            None | Some("enforce") => Ok(true),
            Some("ignore") => Ok(false),
            Some(o) => Err(format!("robot.realtime: '{o}' (expected \"enforce\" or \"ignore\")")),
        }
    }
}

/// Whether this kernel is PREEMPT_RT (`/sys/kernel/realtime` reads 1).
/// Not real-time.
pub fn kernel_is_preempt_rt() -> bool {
    std::fs::read_to_string("/sys/kernel/realtime").map(|s| s.trim() == "1").unwrap_or(false)
}

/// `[plant]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSection {
    /// `in-process` or `udp`.
    pub kind: String,
    /// UDP address of the robot's bridge (for `udp`; loopback by default).
    pub address: Option<String>,
    /// Allow a non-loopback address.
    #[serde(default)]
    pub allow_remote: bool,
}

/// `[realtime]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RealtimeSection {
    /// SCHED_FIFO priority (1-99).
    pub fifo_priority: Option<i32>,
    /// CPUs of the control thread.
    pub cpus: Option<Vec<usize>>,
    /// mlockall.
    #[serde(default)]
    pub lock_memory: bool,
    /// Stack to prefault, KiB.
    #[serde(default)]
    pub prefault_stack_kib: usize,
    /// PM QoS CPU wake-up latency bound, microseconds (0: idle CPUs poll).
    pub cpu_latency_us: Option<u32>,
    /// `enforce` or `warn` (default).
    pub policy: Option<String>,
    /// Period, microseconds (default 1000).
    pub period_us: Option<u64>,
    /// Watchdog bound, periods (default 10).
    pub watchdog_stall_periods: Option<u32>,
}

/// `[operator]` / `[perception]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct SourceSection {
    /// `none`, `scripted` (operator: the demo's pick-and-place) or
    /// `simulated` (perception: simulated cameras over the scenario's scene,
    /// through the perception pipeline).
    pub source: Option<String>,
    /// Scenario for simulated perception: `a`, `b`, `c`.
    pub scenario: Option<String>,
    /// Zenoh perception: how the publisher's stamps map onto this host's
    /// clock: `synchronized` (default: the wall clocks agree, one host or
    /// PTP) or `receipt` (unknown offset: stamped at arrival).
    pub clock: Option<String>,
    /// Zenoh perception, synchronized clock: the most a stamp may lead this
    /// host's wall clock, ms (default 5); more and the message is refused.
    pub max_clock_ahead_ms: Option<f64>,
}

/// `[foxglove]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct FoxgloveSection {
    /// Start the server (default true when the section is given).
    pub enable: Option<bool>,
    /// The address to bind (default `127.0.0.1`).
    pub host: Option<String>,
    /// The port (default 8765; 0: any free one).
    pub port: Option<u16>,
    /// Allow binding off loopback.
    #[serde(default)]
    pub allow_remote: bool,
    /// The every-cycle channels every this many cycles (default 10).
    pub decimation: Option<u32>,
}

impl FoxgloveSection {
    /// The server's host, port and decimation, when enabled; validated.
    /// Errors name the key.
    pub fn resolved(&self) -> Result<Option<(String, u16, u32)>, String> {
        if !self.enable.unwrap_or(true) {
            return Ok(None);
        }
        let host = self.host.clone().unwrap_or_else(|| "127.0.0.1".into());
        let ip: std::net::IpAddr = host.parse().map_err(|_| format!("foxglove.host: '{host}' is not an IP address"))?;
        if !ip.is_loopback() && !self.allow_remote {
            return Err(format!("foxglove.host: {host} is off loopback (set foxglove.allow_remote = true)"));
        }
        let d = self.decimation.unwrap_or(teleop_foxglove::DEFAULT_DECIMATION);
        if !(1..=1000).contains(&d) {
            return Err(format!("foxglove.decimation: {d} (expected 1-1000)"));
        }
        Ok(Some((host, self.port.unwrap_or(teleop_foxglove::DEFAULT_PORT), d)))
    }
}

/// `[zenoh]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ZenohSection {
    /// The keys' prefix `teleop/<robot_id>/` (default: the robot's name).
    pub robot_id: Option<String>,
    /// `peer` (default) or `client` (through a router in `connect`).
    pub mode: Option<String>,
    /// Endpoints to connect to (`tcp/HOST:PORT`).
    pub connect: Option<Vec<String>>,
    /// Endpoints to listen on (default, peer mode: `tcp/127.0.0.1:7447`).
    pub listen: Option<Vec<String>>,
    /// Zenoh's multicast scouting (default off).
    #[serde(default)]
    pub multicast_scouting: bool,
    /// Zenoh's low-latency transport (default off; every peer alike).
    #[serde(default)]
    pub lowlatency: bool,
    /// Publish telemetry (`state`, `scene`; default true).
    pub telemetry: Option<bool>,
    /// The `state` rate, Hz (default 100).
    pub telemetry_hz: Option<f64>,
}

/// `[operator]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct OperatorSection {
    /// `none` (default: the arm holds), `scripted` (the demo's
    /// pick-and-place) or `live` (VR messages over ZMQ and WebSocket).
    pub source: Option<String>,
    /// Live: the ZMQ SUB endpoint to bind (default `tcp://127.0.0.1:5555`; `""`: none).
    pub zmq: Option<String>,
    /// Live: the HTTP + WebSocket address (default `127.0.0.1:8787`; `""`: none).
    pub http: Option<String>,
    /// Live: the operator page's files (`web/`), relative to this file.
    pub web_root: Option<PathBuf>,
    /// Live: `clutch` (default) or `absolute`.
    pub mapping: Option<String>,
    /// Live, clutch mapping: controller translation scale (default 1).
    pub motion_scale: Option<f64>,
    /// Live: `right` (default) or `left`.
    pub hand: Option<String>,
    /// Live: the pairing token (or the `TELEOP_OPERATOR_TOKEN` environment variable).
    pub token: Option<String>,
    /// Live: allow binding off loopback (needs the token).
    #[serde(default)]
    pub allow_remote: bool,
    /// Live: also take VR messages over Zenoh (`teleop/<robot_id>/operator`; needs `[zenoh]`).
    #[serde(default)]
    pub zenoh: bool,
    /// Live: control passes on after the holder is silent this long (default 500 ms).
    pub control_timeout_ms: Option<u64>,
    /// Live: largest controller speed between messages, m/s (default 3).
    #[serde(alias = "max_speed_m_s")]
    pub max_speed_m_per_s: Option<f64>,
    /// Live: largest controller angular speed, rad/s (default 12).
    pub max_angular_speed_rad_s: Option<f64>,
    /// Live: target workspace, lower corner (robot frame, m).
    pub workspace_min_m: Option<[f64; 3]>,
    /// Live: target workspace, upper corner (robot frame, m).
    pub workspace_max_m: Option<[f64; 3]>,
    /// Live: messages per second per identity (ZMQ `operator` name, WebSocket connection; default 500).
    pub max_rate_hz: Option<f64>,
    /// Live: burst above the rate, messages (default 100).
    pub burst: Option<f64>,
}

/// The live operator link's settings from `[operator]` and the calibration
/// file. Errors name the key.
pub fn live_link_config(
    cfg: &ServeConfig,
    config_path: &Path,
    robot_name: &str,
) -> Result<(EndpointConfig, LinkConfig), CliError> {
    let o = &cfg.operator;
    let key = |k: &str, m: String| cfg_err(config_path, format!("operator.{k}: {m}"));
    let base = config_path.parent().unwrap_or(Path::new("."));
    let mode: MappingMode = o.mapping.as_deref().unwrap_or("clutch").parse().map_err(|e| key("mapping", e))?;
    let mut mapping = MappingConfig { mode, motion_scale: o.motion_scale.unwrap_or(1.0), ..Default::default() };
    match &cfg.calibration.path {
        Some(p) => {
            let full = if p.is_absolute() { p.clone() } else { base.join(p) };
            let c = calibration::file::CalibrationFile::load(&full)
                .map_err(|e| cfg_err(config_path, format!("calibration.path: {e}")))?;
            mapping.robot_t_vr = c.robot_t_vr.to_transform();
            mapping.ee_t_controller = c.ee_t_controller.to_transform();
            mapping.vr_scale = c.vr_scale;
        }
        None if mode == MappingMode::Absolute => {
            return Err(key("mapping", "\"absolute\" needs the calibration ([calibration] path)".into()))
        }
        None => {}
    }
    let hand = match o.hand.as_deref().unwrap_or("right") {
        "right" => Hand::Right,
        "left" => Hand::Left,
        h => return Err(key("hand", format!("'{h}' (expected \"right\" or \"left\")"))),
    };
    let d = LinkConfig::default();
    let token = o.token.clone().or_else(|| std::env::var("TELEOP_OPERATOR_TOKEN").ok().filter(|t| !t.is_empty()));
    let link = LinkConfig {
        mapping,
        hand,
        token,
        control_timeout_ns: o.control_timeout_ms.map(|m| m.saturating_mul(1_000_000)).unwrap_or(d.control_timeout_ns),
        max_speed_m_per_s: o.max_speed_m_per_s.unwrap_or(d.max_speed_m_per_s),
        max_angular_speed_rad_s: o.max_angular_speed_rad_s.unwrap_or(d.max_angular_speed_rad_s),
        workspace_min_m: o.workspace_min_m.unwrap_or(d.workspace_min_m),
        workspace_max_m: o.workspace_max_m.unwrap_or(d.workspace_max_m),
        max_rate_hz: o.max_rate_hz.unwrap_or(d.max_rate_hz),
        burst: o.burst.unwrap_or(d.burst),
    };
    // The error names the key, e.g. "motion_scale: -1 must be > 0".
    link.validate().map_err(|e| cfg_err(config_path, format!("operator.{e}")))?;
    let zmq = match o.zmq.as_deref() {
        None => Some(DEFAULT_ZMQ_ENDPOINT.to_string()),
        Some("") => None,
        Some(z) => Some(z.to_string()),
    };
    let http = match o.http.as_deref() {
        None => Some(DEFAULT_HTTP_ADDR.parse().expect("a valid default")),
        Some("") => None,
        Some(h) => Some(h.parse::<SocketAddr>().map_err(|e| key("http", format!("'{h}': {e}")))?),
    };
    let web_root = match &o.web_root {
        Some(p) => {
            let full = if p.is_absolute() { p.clone() } else { base.join(p) };
            if !full.join("index.html").is_file() {
                return Err(key("web_root", format!("{}: no index.html there", full.display())));
            }
            Some(full)
        }
        None => None,
    };
    let ep = EndpointConfig { zmq, http, web_root, allow_remote: o.allow_remote, robot_name: robot_name.to_string() };
    check_security(&ep, &link).map_err(|e| cfg_err(config_path, format!("operator.{e}")))?;
    Ok((ep, link))
}

/// `[calibration]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct CalibrationSection {
    /// Path of the calibration TOML (`calibration/example.toml`, docs/calibration.md).
    pub path: Option<PathBuf>,
}

/// `[reseed]`: the batched-IK worker that answers the core's requests.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReseedSection {
    /// `off` (default), `auto`, `gpu` or `cpu`.
    #[serde(default = "reseed_off")]
    pub backend: String,
    /// Seeds per request.
    #[serde(default = "reseed_seeds")]
    pub seeds: usize,
}

fn reseed_off() -> String {
    "off".into()
}
fn reseed_seeds() -> usize {
    32
}

impl Default for ReseedSection {
    fn default() -> Self {
        Self { backend: reseed_off(), seeds: reseed_seeds() }
    }
}

impl ReseedSection {
    /// The worker's settings (`None`: off); errors name the key.
    pub fn worker(&self) -> Result<Option<teleop_gpu_ik::reseed::ReseedWorkerConfig>, String> {
        use teleop_gpu_ik::BackendChoice;
        let backend = match self.backend.as_str() {
            "off" => return Ok(None),
            "auto" => BackendChoice::Auto,
            "gpu" => BackendChoice::Gpu,
            "cpu" => BackendChoice::Cpu,
            other => return Err(format!("reseed.backend: '{other}' (expected off, auto, gpu or cpu)")),
        };
        if !(1..=4096).contains(&self.seeds) {
            return Err(format!("reseed.seeds: {} is out of range [1, 4096]", self.seeds));
        }
        Ok(Some(teleop_gpu_ik::reseed::ReseedWorkerConfig {
            seeds: self.seeds,
            ..teleop_gpu_ik::reseed::ReseedWorkerConfig::new(backend)
        }))
    }
}

/// `[recording]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RecordingSection {
    /// MCAP output path (the first part; the next ones beside it, `teleop_recording::part_path`).
    pub path: Option<PathBuf>,
    /// Start a new part after this many megabytes (10^6 bytes); 0: no size limit. Default 256.
    pub max_file_mb: Option<i64>,
    /// Start a new part after this many seconds of recorded time; default: no time limit.
    pub max_file_s: Option<f64>,
    /// Chunk compression: `zstd` (default), `lz4` or `none`.
    pub compression: Option<String>,
}

/// The service's part size when `recording.max_file_mb` is not given, MB.
pub const DEFAULT_MAX_FILE_MB: u64 = 256;

impl RecordingSection {
    /// The recording's options; errors name the key.
    pub fn options(&self) -> Result<teleop_recording::RecordingOptions, String> {
        use teleop_recording::{Compression, RecordingOptions};
        let compression = match self.compression.as_deref() {
            None => Compression::Zstd,
            Some(c) => Compression::parse(c)
                .ok_or_else(|| format!("recording.compression: '{c}' (expected \"zstd\", \"lz4\" or \"none\")"))?,
        };
        let max_file_bytes = match self.max_file_mb {
            None => Some(DEFAULT_MAX_FILE_MB * 1_000_000),
            Some(0) => None,
            Some(mb) if (1..=1_000_000).contains(&mb) => Some(mb as u64 * 1_000_000),
            Some(mb) => return Err(format!("recording.max_file_mb: {mb} is outside 1..=1000000 (0: no size limit)")),
        };
        let max_file_ns = match self.max_file_s {
            None => None,
            Some(s) if s.is_finite() && (1.0..=1e7).contains(&s) => Some((s * 1e9) as u64),
            Some(s) => return Err(format!("recording.max_file_s: {s} is outside [1, 1e7] s")),
        };
        Ok(RecordingOptions { compression, max_file_bytes, max_file_ns })
    }
}

fn cfg_err(path: &Path, msg: impl std::fmt::Display) -> CliError {
    CliError::usage(format!("{}: {msg}", path.display()))
}

/// Whether a file can be written at `file` (its directory exists and takes a
/// new file), without touching `file` itself: a probe file beside it is
/// created and removed. Not real-time.
pub fn check_writable(file: &Path) -> Result<(), String> {
    if file.is_dir() {
        return Err(format!("{} is a directory", file.display()));
    }
    let dir = file.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if !dir.is_dir() {
        return Err(format!("{}: the directory {} does not exist", file.display(), dir.display()));
    }
    let probe = dir.join(format!(".teleop-write-probe-{}", std::process::id()));
    match std::fs::File::create(&probe) {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(format!("{}: cannot write in {}: {e}", file.display(), dir.display())),
    }
}

/// The control period when `realtime.period_us` is not given, microseconds.
pub const DEFAULT_PERIOD_US: u64 = 1000;

/// Parse and validate a configuration. Errors name the key.
pub fn load_config(path: &Path) -> Result<ServeConfig, CliError> {
    let text = std::fs::read_to_string(path).map_err(|e| cfg_err(path, format!("cannot read: {e}")))?;
    let mut cfg: ServeConfig = toml::from_str(&text).map_err(|e| cfg_err(path, e))?;
    if cfg.version != 1 {
        return Err(cfg_err(path, format!("version: {} is not supported (expected 1)", cfg.version)));
    }
    if let Some(p) = cfg.realtime.period_us {
        if !(100..=100_000).contains(&p) {
            return Err(cfg_err(path, format!("realtime.period_us: {p} is outside 100..=100000")));
        }
    }
    // One period: the shaper and the solver follow realtime.period_us; a
    // configuration that also gives either one must agree with it.
    let raw: toml::Table = toml::from_str(&text).map_err(|e| cfg_err(path, e))?;
    let period_us = cfg.realtime.period_us.unwrap_or(DEFAULT_PERIOD_US);
    let period_s = period_us as f64 * 1e-6;
    let core = &mut cfg.core;
    for (section, key, v) in
        [("shaping", "dt_s", &mut core.shaping.dt_s), ("solver", "cycle_s", &mut core.solver.cycle_s)]
    {
        let given = raw.get("core").and_then(|c| c.get(section)).and_then(|t| t.get(key)).is_some();
        if given && (*v - period_s).abs() > 1e-12 {
            return Err(cfg_err(
                path,
                format!(
                    "core.{section}.{key}: {} s disagrees with realtime.period_us = {period_us} (the control period); give the period once, in realtime.period_us",
                    *v
                ),
            ));
        }
        *v = period_s;
    }
    // Horizon mode is the service's default; `core.solver.mode = "single-step"` selects the other.
    let mode_given = raw.get("core").and_then(|c| c.get("solver")).and_then(|t| t.get("mode")).is_some();
    if !mode_given {
        cfg.core.solver.mode = rt_core::optimizer::SolverMode::Horizon;
    }
    cfg.core.solver.validate().map_err(|e| cfg_err(path, format!("core.{e}")))?;
    cfg.core.shaping.validate().map_err(|e| cfg_err(path, format!("core.{e}")))?;
    cfg.core.supervisor.validate().map_err(|e| cfg_err(path, format!("core.{e}")))?;
    cfg.core.reseed.validate().map_err(|e| cfg_err(path, format!("core.{e}")))?;
    cfg.reseed.worker().map_err(|e| cfg_err(path, e))?;
    let kind = cfg.plant_kind().map_err(|e| cfg_err(path, e))?;
    if kind == PlantKind::Fci {
        cfg.robot.fci().map_err(|e| cfg_err(path, e))?;
        cfg.robot.fci_realtime_enforced().map_err(|e| cfg_err(path, e))?;
    } else if cfg.robot.host.is_some() || cfg.robot.control.is_some() || cfg.robot.realtime.is_some() {
        return Err(cfg_err(path, "robot.host / control / realtime: only with robot.link = \"fci\""));
    }
    if let (PlantKind::Udp, Some(plant)) = (kind, &cfg.plant) {
        let a = plant.address.as_deref().ok_or_else(|| cfg_err(path, "plant.address: required for kind = \"udp\""))?;
        let addr: SocketAddr = a.parse().map_err(|e| cfg_err(path, format!("plant.address: '{a}': {e}")))?;
        if !addr.ip().is_loopback() && !plant.allow_remote {
            return Err(cfg_err(
                path,
                format!("plant.address: {addr} is not loopback; set plant.allow_remote = true to use it"),
            ));
        }
    }
    if let Some(w) = cfg.realtime.watchdog_stall_periods {
        if !(1..=100_000).contains(&w) {
            return Err(cfg_err(
                path,
                format!("realtime.watchdog_stall_periods: {w} is outside 1..=100000 (periods without a cycle before SUP-08)"),
            ));
        }
    }
    if let Some(p) = cfg.realtime.fifo_priority {
        if !(1..=99).contains(&p) {
            return Err(cfg_err(path, format!("realtime.fifo_priority: {p} is outside 1..=99 (SCHED_FIFO)")));
        }
    }
    if let Some(c) = &cfg.realtime.cpus {
        if c.is_empty() {
            return Err(cfg_err(path, "realtime.cpus: empty (leave it out for no pinning)"));
        }
    }
    if let Some(rec) = &cfg.recording.path {
        let full = if rec.is_absolute() { rec.clone() } else { std::env::current_dir().unwrap_or_default().join(rec) };
        check_writable(&full).map_err(|e| cfg_err(path, format!("recording.path: {e}")))?;
    }
    if let Some(p) = &cfg.realtime.policy {
        if p != "enforce" && p != "warn" {
            return Err(cfg_err(path, format!("realtime.policy: '{p}' (expected \"enforce\" or \"warn\")")));
        }
    }
    cfg.recording.options().map_err(|e| cfg_err(path, e))?;
    cfg.operator_source().map_err(|e| cfg_err(path, e))?;
    cfg.perception_source().map_err(|e| cfg_err(path, e))?;
    cfg.scenario().map_err(|e| cfg_err(path, e))?;
    cfg.stamp_clock().map_err(|e| cfg_err(path, e))?;
    if let Some(f) = &cfg.foxglove {
        f.resolved().map_err(|e| cfg_err(path, e))?;
    }
    cfg.zenoh_config(cfg.robot.name.as_deref().unwrap_or("robot")).map_err(|e| cfg_err(path, e))?;
    if cfg.operator.zenoh && cfg.zenoh.is_none() {
        return Err(cfg_err(path, "operator.zenoh: needs a [zenoh] section"));
    }
    if let Some(p) = &cfg.calibration.path {
        // Relative to the configuration file.
        let full = if p.is_absolute() { p.clone() } else { path.parent().unwrap_or(Path::new(".")).join(p) };
        calibration::file::CalibrationFile::load(&full).map_err(|e| cfg_err(path, format!("calibration.path: {e}")))?;
    }
    if cfg.operator_source().ok() == Some(OperatorSourceKind::Live) {
        let robot = cfg.robot.name.as_deref().unwrap_or("robot");
        let (_, link) = live_link_config(&cfg, path, robot)?;
        if let (true, Ok(Some(z))) = (cfg.operator.zenoh, cfg.zenoh_config(robot)) {
            teleop_zenoh::operator::check_token(&z, link.token.as_deref()).map_err(|e| cfg_err(path, e))?;
        }
    }
    if let Some(d) = cfg.duration_s {
        if !(d > 0.0 && d.is_finite()) {
            return Err(cfg_err(path, format!("duration_s: {d} must be > 0")));
        }
    }
    Ok(cfg)
}

/// Run `teleop serve`.
pub fn run(args: &ServeArgs) -> Result<(), CliError> {
    let cfg = load_config(&args.config)?;
    let robot_args = RobotArgs {
        robot: cfg.robot.name.clone(),
        urdf: cfg.robot.urdf.clone(),
        base: None,
        tip: cfg.robot.tip.clone(),
        spheres: cfg.robot.spheres.clone(),
        limits: cfg.robot.limits.clone(),
    };
    let loaded = robot_args.load(true).map_err(|e| CliError { code: 4, message: format!("robot: {}", e.message) })?;
    let model = loaded.model;
    if !model.dynamic_limits_known() {
        return Err(cfg_err(&args.config, "robot.limits: acceleration and jerk limits are required (give a sidecar)"));
    }
    let policy = if cfg.realtime.policy.as_deref() == Some("enforce") { RtPolicy::Enforce } else { RtPolicy::Warn };
    let mut rt = RtSettings::none();
    rt.policy = policy;
    rt.fifo_priority = cfg.realtime.fifo_priority;
    rt.lock_memory = cfg.realtime.lock_memory;
    rt.prefault_stack_kib = cfg.realtime.prefault_stack_kib;
    rt.cpu_latency_us = cfg.realtime.cpu_latency_us;
    if let Some(c) = &cfg.realtime.cpus {
        let mut v = heapless::Vec::new();
        for x in c {
            v.push(*x).map_err(|_| cfg_err(&args.config, "realtime.cpus: at most 16"))?;
        }
        rt.cpus = Some(v);
    }
    // Start-up check of the real-time settings on this thread, so a refusal is reported before anything moves.
    match rt_core::rt_setup::apply(&RtSettings { fifo_priority: None, cpus: None, ..rt.clone() }) {
        Ok(rep) => {
            for w in &rep.warnings {
                eprintln!("teleop serve: warning: {w}");
            }
        }
        Err(e) => return Err(CliError { code: 3, message: format!("realtime: {e}") }),
    }
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..model.dof().min(7)].copy_from_slice(&READY_Q[..model.dof().min(7)]);
    let (operator_source, perception_source, scenario) = (
        cfg.operator_source().map_err(CliError::usage)?,
        cfg.perception_source().map_err(CliError::usage)?,
        cfg.scenario().map_err(CliError::usage)?,
    );
    let plant = match cfg.plant_kind().map_err(CliError::usage)? {
        PlantKind::Fci => {
            if cfg.robot.fci_realtime_enforced().map_err(CliError::usage)? {
                if !kernel_is_preempt_rt() {
                    return Err(CliError {
                        code: 3,
                        message: "robot.realtime = \"enforce\": this kernel is not PREEMPT_RT (/sys/kernel/realtime); \
                                  the FCI loop would miss the robot's 1 ms deadlines (set robot.realtime = \"ignore\" \
                                  only for a simulator)"
                            .into(),
                    });
                }
                if rt.policy != RtPolicy::Enforce || rt.fifo_priority.is_none() || !rt.lock_memory {
                    return Err(CliError::usage(
                        "robot.realtime = \"enforce\" needs realtime.policy = \"enforce\", a realtime.fifo_priority \
                         and realtime.lock_memory = true"
                            .to_string(),
                    ));
                }
            }
            PlantLink::Fci(Box::new(cfg.robot.fci().map_err(CliError::usage)?))
        }
        PlantKind::Udp => PlantLink::Udp(
            cfg.plant.as_ref().and_then(|p| p.address.as_deref()).unwrap_or_default().parse().expect("validated"),
        ),
        PlantKind::InProcess => PlantLink::InProcess(PlantConfig {
            block_width_m: 0.05,
            dt_s: cfg.realtime.period_us.unwrap_or(DEFAULT_PERIOD_US) as f64 * 1e-6,
            ..Default::default()
        }),
    };
    // Every validation the service runs, before --check answers: the core
    // (safe_q within the limits and finite, the start state) with this model.
    let mut core_checked = cfg.core;
    if cfg.perception_source().ok() == Some(PerceptionSourceKind::None) {
        core_checked.supervisor.perception_required = false;
    }
    rt_core::control_core::ControlCore::new(&model, core_checked, &q0)
        .map_err(|e| cfg_err(&args.config, format!("core: {e}")))?;
    if args.check {
        println!(
            "{}",
            serde_json::json!({"config": args.config.display().to_string(), "ok": true, "robot": loaded.robot_name})
        );
        return Ok(());
    }
    let stop = Arc::new(AtomicBool::new(false));
    let flag = super::plant::install_stop_handlers();
    let s2 = stop.clone();
    std::thread::spawn(move || loop {
        if flag.load(Ordering::SeqCst) {
            s2.store(true, Ordering::SeqCst);
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    });
    let mut kin = Kinematics::new();
    forward_kinematics(&model, &q0, &mut kin);
    let start = kin.world_t_tip;
    // The scripted operator sees the arm (it re-engages after a hold it did
    // not ask for, like a person: crate::demo::ScriptedOperator).
    let scripted_live =
        (operator_source == OperatorSourceKind::Scripted).then(|| Arc::new(LiveView::new(model.clone())));
    let operator: OpScript = match &scripted_live {
        Some(live) => Box::new(crate::demo::demo_operator(
            OperatorScript::pick_and_place(start),
            live.clone(),
            None,
            Arc::new(std::sync::atomic::AtomicU32::new(0)),
            None,
        )),
        None => Box::new(|_| None),
    };
    let robot_id = cfg.robot.name.clone().unwrap_or_else(|| loaded.robot_name.clone());
    let zenoh_cfg = cfg.zenoh_config(&robot_id).map_err(CliError::usage)?;
    // One Zenoh session for every link of this process, opened before the
    // core so an unusable endpoint is reported before anything moves.
    let zenoh_session = match &zenoh_cfg {
        Some(z) => {
            let s = z.open().map_err(CliError::runtime)?;
            eprintln!("teleop serve: zenoh {} on {:?} (keys teleop/{}/...)", s.zid(), z.listen, z.robot_id);
            Some(s)
        }
        None => None,
    };
    let zenoh_obstacles = match (&zenoh_cfg, &zenoh_session, perception_source) {
        (Some(z), Some(s), PerceptionSourceKind::Zenoh) => {
            Some(Arc::new(teleop_zenoh::obstacles::ObstacleSubscriber::with_session(
                s.clone(),
                z,
                cfg.stamp_clock().map_err(CliError::usage)?,
            )))
        }
        _ => None,
    };
    let perception_on = perception_source != PerceptionSourceKind::None;
    let obstacles: ObstacleScript = if perception_source == PerceptionSourceKind::Simulated {
        // Simulated cameras over the scenario's scene, through the real perception pipeline.
        crate::demo_perception::perception_script(scenario, &model).unwrap_or_else(|e| {
            eprintln!("teleop serve: perception unavailable ({e}); using the scene's ground truth");
            Box::new(move |t: f64, _: &RobotState| Some(scene_truth(scenario, t)))
        })
    } else {
        Box::new(|_, _| None)
    };
    // The live operator link: its endpoints start before the core, so a
    // bind failure is reported before anything moves.
    let live_endpoints = if operator_source == OperatorSourceKind::Live {
        let (ep, link_cfg) = live_link_config(&cfg, &args.config, &loaded.robot_name)?;
        let live = Arc::new(LiveView::new(model.clone()));
        let e = teleop_operator::start(&ep, link_cfg, Some(live.clone()))
            .map_err(|e| CliError::runtime(format!("operator: {e}")))?;
        if let Some(z) = &e.zmq {
            eprintln!("teleop serve: operator ZMQ SUB bound at {}", z.endpoint);
        }
        if let Some(w) = &e.web {
            eprintln!("teleop serve: operator page and WebSocket at http://{}/", w.local_addr);
        }
        let zen = match (&zenoh_cfg, &zenoh_session, cfg.operator.zenoh) {
            (Some(z), Some(s), true) => {
                let sub = teleop_zenoh::operator::ZenohOperator::spawn(s, z, e.link.clone())
                    .map_err(|m| cfg_err(&args.config, m))?;
                eprintln!("teleop serve: operator over zenoh on {}", sub.key);
                Some(sub)
            }
            _ => None,
        };
        Some((e, live, zen))
    } else {
        None
    };
    let mut core = cfg.core;
    if !perception_on {
        core.supervisor.perception_required = false;
    }
    if matches!(plant, PlantLink::Fci(_)) && core.shaping.hard_fraction > teleop_robot_link::fci::FCI_MAX_HARD_FRACTION
    {
        // The robot judges its measured velocity too (fci::FCI_MAX_HARD_FRACTION).
        eprintln!(
            "teleop serve: core.shaping.hard_fraction {} -> {} with the FCI link",
            core.shaping.hard_fraction,
            teleop_robot_link::fci::FCI_MAX_HARD_FRACTION
        );
        core.shaping.hard_fraction = teleop_robot_link::fci::FCI_MAX_HARD_FRACTION;
    }
    let robot = plant.open(&model, &q0)?;
    let mut telemetry: Vec<Box<dyn TelemetrySink>> = Vec::new();
    if let Some(live) = live_endpoints.as_ref().map(|(_, l, _)| l.clone()).or(scripted_live) {
        telemetry.push(Box::new(teleop_operator::live::LiveSink(live)));
    }
    if let Some(path) = &cfg.recording.path {
        let opts = cfg.recording.options().map_err(CliError::usage)?;
        telemetry.push(Box::new(
            teleop_recording::RecordingSink::new(path, &model, &loaded.robot_name, &core).with_options(opts),
        ));
    }
    if let (Some(z), Some(s)) = (&zenoh_cfg, &zenoh_session) {
        if cfg.zenoh.as_ref().and_then(|z| z.telemetry).unwrap_or(true) {
            let hz =
                cfg.zenoh.as_ref().and_then(|z| z.telemetry_hz).unwrap_or(teleop_zenoh::telemetry::DEFAULT_STATE_HZ);
            telemetry.push(Box::new(
                teleop_zenoh::telemetry::ZenohTelemetry::new(s.clone(), z, model.dof(), hz).map_err(CliError::usage)?,
            ));
        }
    }
    let foxglove = match cfg.foxglove.as_ref().map(|f| f.resolved()).transpose().map_err(CliError::usage)?.flatten() {
        Some((host, port, decimation)) => {
            let f = teleop_foxglove::FoxgloveLive::start(&host, port, "teleop serve").map_err(CliError::runtime)?;
            eprintln!("teleop serve: Foxglove at ws://{host}:{}", f.port());
            telemetry.push(Box::new(f.sink(&model, &loaded.robot_name, decimation)));
            Some(f)
        }
        None => None,
    };
    let rt_asked = rt.clone();
    let session =
        SessionConfig {
            model: model.clone(),
            core,
            duration_s: cfg.duration_s.unwrap_or(f64::INFINITY),
            robot,
            rt,
            period_ns: cfg.realtime.period_us.unwrap_or(DEFAULT_PERIOD_US) * 1000,
            watchdog_stall_periods: cfg.realtime.watchdog_stall_periods.unwrap_or(10),
            operator_hz: 90.0,
            perception_hz: 30.0,
            stop: Some(stop),
            telemetry,
            keep_commands: false,
            reseed: cfg.reseed.worker().map_err(CliError::usage)?.map(|w| {
                Box::new(teleop_gpu_ik::reseed::Worker::new(&model, w)) as Box<dyn teleop_runtime::ReseedWorker>
            }),
        };
    let operator = match &live_endpoints {
        Some((e, _, _)) => OperatorSource::Attached(e.link.clone()),
        None => OperatorSource::Script(operator),
    };
    eprintln!("teleop serve: running ({}; SIGINT/SIGTERM stops)", loaded.robot_name);
    let obstacle_source = match &zenoh_obstacles {
        Some(sub) => ObstacleSource::Attached(sub.clone()),
        None => ObstacleSource::Script(obstacles),
    };
    let rep = run_session_with(session, operator, obstacle_source)?;
    let operator_counters = live_endpoints.map(|(e, _, zen)| {
        let c = e.link.counters();
        drop(zen);
        drop(e.zmq);
        drop(e.web);
        c
    });
    let ex = rep.executor.unwrap_or_default();
    let summary = serde_json::json!({
        "operator": operator_counters,
        "zenoh_obstacles": zenoh_obstacles.as_ref().map(|s| s.intake().counters()),
        "cycles": ex.cycles,
        "missed_periods": ex.missed_periods,
        "jitter_p99_us": ex.jitter.p99_ns as f64 / 1e3,
        "compute_p99_us": ex.compute.p99_ns as f64 / 1e3,
        "cycles_per_state": rep.cycles_per_state,
        "telemetry_dropped": rep.telemetry_dropped,
        "watchdog_tripped": rep.watchdog_tripped,
        "max_cycle_gap_us": rep.max_cycle_gap_ns as f64 / 1e3,
        "transitions": rep.transitions_total,
        "realtime": rep.rt.as_ref().map(|r| serde_json::json!({
            "fifo_priority": r.fifo_priority,
            "cpus": r.cpus.as_ref().map(|c| c.to_vec()),
            "memory_locked": r.memory_locked,
            "refused": teleop_runtime::session::rt_refusals(&rt_asked, r),
        })),
        "plant_reflex": rep.robot.reflex,
        "robot_errors": crate::demo::robot_error_names(&rep.robot),
        "robot_failure": rep.robot_failure,
        "fci": crate::demo::fci_json(&rep.robot),
        "recording": cfg.recording.path.as_ref().map(|p| p.display().to_string()),
        "calibration": cfg.calibration.path.as_ref().map(|p| p.display().to_string()),
    });
    println!("{summary}");
    drop(foxglove);
    if let Some(e) = rep.recorder_error {
        return Err(CliError::runtime(format!("recorder: {e}")));
    }
    if let Some(f) = &rep.robot_failure {
        eprintln!("teleop serve: {f}");
    }
    if crate::demo::robot_link_lost(&rep) {
        return Err(CliError {
            code: 6,
            message: format!(
                "the robot stopped answering: {} (the session ended in Fault)",
                rep.robot_failure.as_deref().unwrap_or("no state")
            ),
        });
    }
    if rep.watchdog_tripped || rep.fault_cycles() > 0 || rep.robot.reflex != 0 {
        return Err(CliError { code: 5, message: "the session ended in Fault (see the summary)".into() });
    }
    Ok(())
}
