//! `teleop demo`: the whole system in simulation (see [`crate::demo`]).
//!
//! Contract: prints a table like the paper's Table 1; `--json` prints
//! `{"scenarios": [{"name", "latency_us": {"min", "avg", "p99", "p999", "max"},
//! "tracking_rmse_m", "min_clearance_m", "collisions", "deadline_misses", ...,
//! "reseed": {"requests", "suggestions", "accepted_gpu", "accepted_cpu", "rejected"} | null,
//! "reseed_worker": {"backend", "adapter", "solved", "published", ...} | null,
//! "operator_recoveries"}]}` (`operator_recoveries`: holds the simulated
//! operator did not ask for and re-engaged from, `crate::demo::ScriptedOperator`).
//! Writes an MCAP per scenario and SVG plots into `--out DIR`.

use super::CliError;
use crate::demo::{default_out, demo_model, run_scenario, table, DemoConfig, Scenario};
use std::path::PathBuf;
use teleop_gpu_ik::BackendChoice;

/// Arguments of `teleop demo`.
#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Which scenario: a, b, c or all.
    #[arg(long, default_value = "all")]
    scenario: String,
    /// Seconds per scenario (default: the pick-and-place script's length, about 19 s).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Output directory for the MCAP recordings and plots.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the results as one JSON object.
    #[arg(long)]
    json: bool,
    /// Obstacles from ground truth instead of the simulated cameras and perception.
    #[arg(long)]
    ground_truth: bool,
    /// Send the operator through the live operator link over a loopback
    /// socket: `zmq` or `websocket` (default: straight into the slot).
    #[arg(long)]
    operator_link: Option<String>,
    /// Horizon mode (the default) with H knots, 2-16.
    #[arg(long, value_name = "H", default_value_t = crate::DEFAULT_HORIZON_KNOTS)]
    horizon: u32,
    /// Single-step mode instead of horizon mode.
    #[arg(long, conflicts_with = "horizon")]
    single_step: bool,
    /// Re-seed the controller from batched IK off the deadline path: `auto`,
    /// `gpu`, `cpu` or `off` (default; the demo as without it).
    #[arg(long, default_value = "off")]
    reseed: String,
    /// Lose the operator's messages for LENGTH_S seconds from START_S
    /// seconds after it starts (`START_S:LENGTH_S`, e.g. `5:0.3`): the
    /// supervisor holds (SUP-02) and the simulated operator re-engages at the
    /// arm and carries on.
    #[arg(long, value_name = "START_S:LENGTH_S")]
    operator_dropout: Option<String>,
    /// The robot: `plant` (the in-process simulated plant, the default) or
    /// `fci` (a Franka over the Franka Control Interface, or franka-sim, at
    /// `--fci-host`; each scenario first moves it to the ready pose).
    #[arg(long, default_value = "plant")]
    robot_link: String,
    /// The FCI robot's address (with `--robot-link fci`).
    #[arg(long, value_name = "HOST")]
    fci_host: Option<String>,
    /// FCI control: `joint_position` (default) or `joint_velocity`.
    #[arg(long, default_value = "joint_position")]
    fci_control: String,
    /// Publish the live session over Zenoh (peer mode, loopback only by
    /// default): `teleop/<robot-id>/state` and `/scene`, so another process
    /// can watch the demo; and start a Foxglove WebSocket server on loopback
    /// (`--foxglove-port`) with the recording's channels.
    #[arg(long)]
    live: bool,
    /// Obstacles from a perception process over Zenoh (`teleop perceive
    /// --publish zenoh --scenario S`, started separately) instead of the
    /// in-process pipeline: `zenoh`. Implies --live (perception needs the
    /// robot state).
    #[arg(long, value_name = "zenoh", value_parser = ["zenoh"], conflicts_with = "ground_truth")]
    perception_link: Option<String>,
    /// With --live: the Zenoh endpoint to listen on.
    #[arg(long, value_name = "tcp/HOST:PORT", default_value = teleop_zenoh::DEFAULT_LISTEN)]
    zenoh_listen: String,
    /// With --live: Zenoh's low-latency transport (`zenoh.lowlatency`; the
    /// perception process must set it too: `teleop perceive --zenoh-lowlatency`).
    #[arg(long)]
    zenoh_lowlatency: bool,
    /// With --live: the keys' robot id (`teleop/ID/...`).
    #[arg(long, value_name = "ID", default_value = "fr3")]
    robot_id: String,
    /// With --live: the Foxglove WebSocket server's port on 127.0.0.1 (0: any free one).
    #[arg(long, value_name = "PORT", default_value_t = teleop_foxglove::DEFAULT_PORT)]
    foxglove_port: u16,
}

/// Parses `--operator-dropout START_S:LENGTH_S`.
fn parse_dropout(v: &str) -> Result<(f64, f64), String> {
    let bad = |why: &str| format!("--operator-dropout: '{v}' {why} (expected START_S:LENGTH_S, e.g. 5:0.3)");
    let (a, b) = v.split_once(':').ok_or_else(|| bad("has no ':'"))?;
    let start: f64 = a.trim().parse().map_err(|_| bad("has a start that is not a number"))?;
    let len: f64 = b.trim().parse().map_err(|_| bad("has a length that is not a number"))?;
    if !(start.is_finite() && (0.0..=3600.0).contains(&start)) {
        return Err(bad("has a start outside [0, 3600] s"));
    }
    if !(len.is_finite() && len > 0.0 && len <= 60.0) {
        return Err(bad("has a length outside (0, 60] s"));
    }
    Ok((start, len))
}

/// Run `teleop demo`.
pub fn run(args: &DemoArgs) -> Result<(), CliError> {
    let scenarios = match args.scenario.to_ascii_lowercase().as_str() {
        "a" => vec![Scenario::A],
        "b" => vec![Scenario::B],
        "c" => vec![Scenario::C],
        "all" => vec![Scenario::A, Scenario::B, Scenario::C],
        other => return Err(CliError::usage(format!("--scenario: '{other}' is not a, b, c or all"))),
    };
    if let Some(d) = args.duration_s {
        if !(d > 0.5 && d <= 3600.0) {
            return Err(CliError::usage(format!("--duration-s: {d} is out of range (0.5, 3600]")));
        }
    }
    let horizon = crate::knots_or_single_step(args.single_step, args.horizon);
    if let Some(h) = horizon {
        if !(2..=rt_core::optimizer::MAX_KNOTS as u32).contains(&h) {
            return Err(CliError::usage(format!(
                "--horizon: {h} knots is out of range [2, {}]",
                rt_core::optimizer::MAX_KNOTS
            )));
        }
    }
    let reseed = match args.reseed.to_ascii_lowercase().as_str() {
        "off" => None,
        "auto" => Some(BackendChoice::Auto),
        "gpu" => Some(BackendChoice::Gpu),
        "cpu" => Some(BackendChoice::Cpu),
        other => return Err(CliError::usage(format!("--reseed: '{other}' (expected auto, gpu, cpu or off)"))),
    };
    let operator_dropout = args.operator_dropout.as_deref().map(parse_dropout).transpose().map_err(CliError::usage)?;
    let fci = match (args.robot_link.as_str(), &args.fci_host) {
        ("plant", None) => None,
        ("plant", Some(_)) => return Err(CliError::usage("--fci-host: only with --robot-link fci".to_string())),
        ("fci", None) => return Err(CliError::usage("--robot-link fci: --fci-host is required".to_string())),
        ("fci", Some(h)) => {
            let mut c = teleop_robot_link::fci::FciConfig::new(h);
            c.control = match args.fci_control.as_str() {
                "joint_position" => teleop_robot_link::fci::FciControl::JointPosition,
                "joint_velocity" => teleop_robot_link::fci::FciControl::JointVelocity,
                o => {
                    return Err(CliError::usage(format!(
                        "--fci-control: '{o}' (expected joint_position or joint_velocity)"
                    )))
                }
            };
            c.test = teleop_robot_link::fci::TestHooks::from_env().map_err(CliError::usage)?;
            Some(c)
        }
        (o, _) => return Err(CliError::usage(format!("--robot-link: '{o}' (expected plant or fci)"))),
    };
    let model = demo_model().map_err(CliError::runtime)?;
    let perception =
        if args.ground_truth || args.perception_link.is_some() { None } else { crate::demo_perception::factory() };
    let zenoh = if args.live || args.perception_link.is_some() {
        let zc = teleop_zenoh::ZenohConfig {
            listen: vec![args.zenoh_listen.clone()],
            lowlatency: args.zenoh_lowlatency,
            ..teleop_zenoh::ZenohConfig::loopback(&args.robot_id)
        };
        zc.validate().map_err(|e| CliError::usage(format!("--live: {e}")))?;
        let session = zc.open().map_err(CliError::runtime)?;
        eprintln!(
            "teleop demo: live on zenoh {} at {} (keys teleop/{}/...)",
            session.zid(),
            args.zenoh_listen,
            zc.robot_id
        );
        let foxglove = if args.live {
            let f = teleop_foxglove::FoxgloveLive::start("127.0.0.1", args.foxglove_port, "teleop demo")
                .map_err(CliError::runtime)?;
            eprintln!("teleop demo: Foxglove at ws://127.0.0.1:{} (layout: docs/foxglove-layout.json)", f.port());
            Some(f)
        } else {
            None
        };
        Some(crate::demo::DemoZenoh {
            cfg: zc,
            session,
            perception: args.perception_link.is_some(),
            telemetry_hz: teleop_zenoh::telemetry::DEFAULT_STATE_HZ,
            foxglove,
        })
    } else {
        None
    };
    let cfg = DemoConfig {
        zenoh,
        out: args.out.clone().unwrap_or_else(default_out),
        duration_s: args.duration_s,
        perception,
        progress: true,
        operator_link: args.operator_link.clone(),
        horizon_knots: horizon,
        reseed,
        operator_dropout,
        fci,
    };
    if let Some(t) = &args.operator_link {
        if t != "zmq" && t != "websocket" {
            return Err(CliError::usage(format!("--operator-link: '{t}' (expected zmq or websocket)")));
        }
    }
    let mut results = Vec::new();
    for sc in scenarios {
        eprintln!("scenario {} ({})...", sc.name(), sc.description());
        let r = run_scenario(sc, &model, &cfg).map_err(CliError::runtime)?;
        results.push(r);
    }
    if args.json {
        println!("{}", serde_json::json!({"scenarios": results, "horizon": horizon.unwrap_or(0)}));
    } else {
        print!("{}", table(&results));
        for r in &results {
            println!("{}: {} | plots {}", r.name, r.recording, r.plots.join(", "));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::parse_dropout;

    #[test]
    fn dropout_values_parse_and_bad_ones_name_the_flag() {
        assert_eq!(parse_dropout("5:0.3"), Ok((5.0, 0.3)));
        assert_eq!(parse_dropout(" 0 : 1 "), Ok((0.0, 1.0)));
        for bad in ["5", "x:1", "5:y", "5:0", "5:-1", "-1:1", "nan:1", "5:inf", "5:61"] {
            let e = parse_dropout(bad).unwrap_err();
            assert!(e.starts_with("--operator-dropout: '") && e.contains(bad), "{bad}: {e}");
        }
    }
}
