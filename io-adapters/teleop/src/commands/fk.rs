//! `teleop fk`: forward kinematics (and the tip Jacobian) as JSON.
//!
//! Contract: prints one JSON object per configuration,
//! `{"tip", "joint_names", "position_m", "quaternion_xyzw"}` plus
//! `"jacobian"` (6 rows `vx vy vz wx wy wz` of `dof` values, world-aligned,
//! at the tip origin) with `--jacobian`. Exit code 2 on bad input.

use super::{parse_numbers, CliError, RobotArgs};
use rt_core::kinematics::{forward_kinematics, tip_jacobian, Jacobian, Kinematics};
use rt_core::model::{RobotModel, MAX_JOINTS};
use std::io::Write;
use std::path::PathBuf;

/// Arguments of `teleop fk`.
#[derive(clap::Args, Debug)]
pub struct FkArgs {
    #[command(flatten)]
    robot: RobotArgs,
    /// Joint values in radians (metres for prismatic joints), chain order, comma-separated.
    #[arg(
        long,
        value_name = "Q1,Q2,...",
        allow_hyphen_values = true,
        required_unless_present = "q_file",
        conflicts_with = "q_file"
    )]
    q: Option<String>,
    /// A file with one comma-separated configuration per line.
    #[arg(long, value_name = "FILE")]
    q_file: Option<PathBuf>,
    /// Also print the 6 x dof tip Jacobian.
    #[arg(long)]
    jacobian: bool,
}

/// The JSON object for one configuration.
pub fn fk_json(model: &RobotModel, q_in: &[f64], with_jacobian: bool) -> serde_json::Value {
    let mut q = [0.0; MAX_JOINTS];
    q[..q_in.len()].copy_from_slice(q_in);
    let mut kin = Kinematics::new();
    forward_kinematics(model, &q, &mut kin);
    let t = kin.world_t_tip;
    let mut obj = serde_json::json!({
        "tip": model.tip_link().name.as_str(),
        "joint_names": model.joints().iter().map(|j| j.name.as_str()).collect::<Vec<_>>(),
        "position_m": [t.pos.x, t.pos.y, t.pos.z],
        "quaternion_xyzw": t.quaternion_xyzw(),
    });
    if with_jacobian {
        let mut j = Jacobian::zeros();
        tip_jacobian(model, &kin, &mut j);
        let rows: Vec<Vec<f64>> = (0..6).map(|r| (0..model.dof()).map(|c| j[(r, c)]).collect()).collect();
        obj["jacobian"] = serde_json::json!(rows);
    }
    obj
}

fn check_count(model: &RobotModel, q: &[f64], where_: &str) -> Result<(), CliError> {
    if q.len() != model.dof() {
        return Err(CliError::usage(format!(
            "{where_}: got {} joint values, the chain to '{}' has {} joints ({})",
            q.len(),
            model.tip_link().name,
            model.dof(),
            model.joints().iter().map(|j| j.name.as_str()).collect::<Vec<_>>().join(", ")
        )));
    }
    Ok(())
}

/// Run `teleop fk`.
pub fn run(args: &FkArgs) -> Result<(), CliError> {
    let loaded = args.robot.load(false)?;
    let model = &loaded.model;
    let mut configs = Vec::new();
    if let Some(q) = &args.q {
        let v = parse_numbers(q, "--q")?;
        check_count(model, &v, "--q")?;
        configs.push(v);
    } else if let Some(path) = &args.q_file {
        let text = std::fs::read_to_string(path)
            .map_err(|e| CliError::usage(format!("--q-file {}: cannot read: {e}", path.display())))?;
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() || line.trim_start().starts_with('#') {
                continue;
            }
            let where_ = format!("{}:{}", path.display(), i + 1);
            let v = parse_numbers(line, &where_)?;
            check_count(model, &v, &where_)?;
            configs.push(v);
        }
    }
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    for q in &configs {
        writeln!(out, "{}", fk_json(model, q, args.jacobian)).map_err(|e| CliError::runtime(e.to_string()))?;
    }
    Ok(())
}
