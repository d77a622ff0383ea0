//! `teleop plant --listen 127.0.0.1:PORT`: the simulated robot as its own
//! process, answering commands over UDP at 1 kHz. Not real-time (a
//! simulation), though its loop allocates nothing.

use super::{parse_numbers, CliError, RobotArgs};
use rt_core::model::MAX_JOINTS;
use rt_core::model::READY_Q;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use teleop_robot_link::plant::{PlantConfig, SimPlant};
use teleop_robot_link::udp_link::{reflex_code, StatePacket, UdpPlantServer};
use teleop_runtime::timing::{monotonic_ns, sleep_until_ns};

/// Arguments of `teleop plant`.
#[derive(clap::Args, Debug)]
pub struct PlantArgs {
    #[command(flatten)]
    robot: RobotArgs,
    /// Address to listen on (loopback by default).
    #[arg(long, default_value = "127.0.0.1:47000")]
    listen: SocketAddr,
    /// Start configuration (default: the ready pose).
    #[arg(long, allow_hyphen_values = true)]
    q0: Option<String>,
    /// Tracking lag (first-order time constant), milliseconds.
    #[arg(long, default_value_t = 0.0)]
    lag_ms: f64,
    /// Measurement noise, radians (standard deviation).
    #[arg(long, default_value_t = 0.0)]
    noise_rad: f64,
    /// Command delay, periods.
    #[arg(long, default_value_t = 0)]
    delay_cycles: usize,
    /// Width of the block the gripper closes on, metres.
    #[arg(long, default_value_t = 0.05)]
    block_width_m: f64,
    /// Consecutive missing commands that abort the motion (Franka: 20).
    #[arg(long, default_value_t = teleop_robot_link::plant::MAX_MISSED_COMMANDS)]
    max_missed: u32,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration_s: Option<f64>,
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Install SIGINT/SIGTERM handlers that set a flag. Not real-time.
pub fn install_stop_handlers() -> &'static AtomicBool {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
    &STOP
}

/// Run `teleop plant`.
pub fn run(args: &PlantArgs) -> Result<(), CliError> {
    let mut robot = args.robot.clone();
    if robot.robot.is_none() && robot.urdf.is_none() {
        robot.robot = Some("fr3".into());
    }
    let model = robot.load(false)?.model;
    if !model.dynamic_limits_known() {
        return Err(CliError::usage("the plant needs acceleration and jerk limits: give --limits FILE"));
    }
    let mut q0 = [0.0; MAX_JOINTS];
    match &args.q0 {
        Some(s) => {
            let v = parse_numbers(s, "--q0")?;
            if v.len() != model.dof() {
                return Err(CliError::usage(format!(
                    "--q0: got {} values, the chain has {} joints",
                    v.len(),
                    model.dof()
                )));
            }
            q0[..v.len()].copy_from_slice(&v);
        }
        None => q0[..7].copy_from_slice(&READY_Q),
    }
    for (name, v, ok) in [
        ("--lag-ms", args.lag_ms, args.lag_ms >= 0.0 && args.lag_ms < 1000.0),
        ("--noise-rad", args.noise_rad, args.noise_rad >= 0.0 && args.noise_rad < 0.1),
        ("--block-width-m", args.block_width_m, args.block_width_m >= 0.0 && args.block_width_m <= 0.08),
    ] {
        if !ok || !v.is_finite() {
            return Err(CliError::usage(format!("{name}: {v} is out of range")));
        }
    }
    let cfg = PlantConfig {
        lag_s: args.lag_ms * 1e-3,
        noise_rad: args.noise_rad,
        delay_cycles: args.delay_cycles.min(60),
        block_width_m: args.block_width_m,
        max_missed: args.max_missed,
        ..Default::default()
    };
    let mut plant = SimPlant::new(&model, cfg, &q0);
    let mut server =
        UdpPlantServer::bind(args.listen).map_err(|e| CliError::runtime(format!("--listen {}: {e}", args.listen)))?;
    let stop = install_stop_handlers();
    eprintln!("teleop plant: listening on {}", server.local_addr().map(|a| a.to_string()).unwrap_or_default());
    let period = 1_000_000u64;
    let t_start = monotonic_ns();
    let end = args.duration_s.map(|d| t_start + (d * 1e9) as u64);
    let mut next = t_start + period;
    let mut started = false;
    let mut cmds = Vec::with_capacity(64);
    let mut last = rt_core::control_core::RobotState::at_rest(0, q0);
    while !stop.load(Ordering::SeqCst) && end.is_none_or(|e| monotonic_ns() < e) {
        sleep_until_ns(next);
        next += period;
        // Every command that arrived, in order: the plant steps once per
        // command (the link's timing jitter is not the robot's motion).
        server.poll_all(&mut cmds);
        if server.stop_requested() {
            // The controller's watchdog (SUP-08): brake, follow nothing more.
            plant.stop();
        }
        for c in &cmds {
            if started {
                plant.note_gap(c.seq.saturating_sub(server.last_seq() + 1));
            }
            started = true;
            plant.set_gripper(c.gripper);
            last = plant.step(Some(&c.q_rad));
            server.set_applied(c.seq);
        }
        if cmds.is_empty() && started {
            last = plant.step(None);
        }
        let st = last;
        let pkt = StatePacket {
            seq: server.last_seq(),
            stamp_ns: st.stamp_ns,
            dof: model.dof() as u8,
            reflex: reflex_code(plant.reflex()),
            q_rad: st.q,
            qd_rad_s: st.qd,
            gripper_width_m: st.gripper_width_m,
            missed_total: plant.missed_total(),
            received_total: plant.received(),
        };
        server.reply(&pkt);
        let now = monotonic_ns();
        while next < now {
            next += period;
        }
    }
    let s = server.stats();
    println!(
        "{}",
        serde_json::json!({
            "received": plant.received(),
            "missed": plant.missed_total(),
            "malformed_packets": s.malformed,
            "stale_packets": s.stale,
            "foreign_packets": s.foreign,
            "reflex": plant.reflex().map(|r| r.to_string()),
        })
    );
    Ok(())
}
