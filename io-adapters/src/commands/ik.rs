//! `teleop ik`: inverse kinematics with the project's optimizer.
//!
//! Contract: prints `{"q": [...], "success": bool, "position_error_m": e,
//! "rotation_error_rad": e, "iterations": n, "solve_time_us": t}` per
//! target. Success: within 1 mm and 0.01 rad, joint limits and (with
//! `--obstacles`) the collision margin respected. Without `--seed` it uses
//! multiple random starts.

use super::{parse_numbers, CliError, RobotArgs};
use crate::obstacles_file;
use rt_core::math::Transform;
use rt_core::model::{RobotModel, MAX_JOINTS};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::solver::{ik_multistart, IkOutcome, SeedRng, SolveStatus, Solver, SolverConfig};
use rt_core::target::validate_pose;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// Success thresholds of the contract.
pub const SUCCESS_POSITION_M: f64 = 1e-3;
/// Success thresholds of the contract.
pub const SUCCESS_ROTATION_RAD: f64 = 0.01;
/// The solver's own convergence tolerance (tighter than success).
pub const TOL_POSITION_M: f64 = 1e-4;
/// The solver's own convergence tolerance (tighter than success).
pub const TOL_ROTATION_RAD: f64 = 1e-3;

/// Arguments of `teleop ik`.
#[derive(clap::Args, Debug)]
pub struct IkArgs {
    #[command(flatten)]
    robot: RobotArgs,
    /// Target `x,y,z,qx,qy,qz,qw` (metres, unit quaternion), tip in the base frame.
    #[arg(long, allow_hyphen_values = true, required_unless_present = "targets_file", conflicts_with = "targets_file")]
    target: Option<String>,
    /// One target per line (same 7 numbers).
    #[arg(long, value_name = "FILE")]
    targets_file: Option<PathBuf>,
    /// Start configuration (single start); without it, multiple random starts.
    #[arg(long, allow_hyphen_values = true)]
    seed: Option<String>,
    /// Obstacles file (`{"frame": "world", "obstacles": [...]}`).
    #[arg(long, value_name = "FILE")]
    obstacles: Option<PathBuf>,
    /// Random starts without --seed.
    #[arg(long, default_value_t = 16)]
    starts: u32,
    /// Iterations per start.
    #[arg(long, default_value_t = 60)]
    iterations: u32,
}

/// Parse `x,y,z,qx,qy,qz,qw` into a validated pose.
pub fn parse_target(text: &str, what: &str) -> Result<Transform, CliError> {
    let v = parse_numbers(text, what)?;
    if v.len() != 7 {
        return Err(CliError::usage(format!("{what}: expected 7 numbers x,y,z,qx,qy,qz,qw, got {}", v.len())));
    }
    validate_pose([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]]).map_err(|e| CliError::usage(format!("{what}: {e}")))
}

/// Solve one target; returns the outcome and the wall time in microseconds.
#[allow(clippy::too_many_arguments)]
pub fn solve_one(
    solver: &mut Solver,
    model: &RobotModel,
    target: &Transform,
    seed: Option<&[f64; MAX_JOINTS]>,
    obstacles: &ObstacleBuffer,
    rng: &mut SeedRng,
    starts: u32,
    iterations: u32,
) -> (IkOutcome, f64) {
    let t0 = Instant::now();
    let out = ik_multistart(
        solver,
        model,
        target,
        seed,
        obstacles,
        rng,
        if seed.is_some() { 1 } else { starts },
        iterations,
        TOL_POSITION_M,
        TOL_ROTATION_RAD,
    );
    (out, t0.elapsed().as_secs_f64() * 1e6)
}

/// Whether an outcome meets the contract's success criteria.
pub fn success(out: &IkOutcome) -> bool {
    out.report.position_error_m <= SUCCESS_POSITION_M
        && out.report.rotation_error_rad <= SUCCESS_ROTATION_RAD
        && (out.report.status == SolveStatus::Converged
            || out.report.min_clearance_m.is_infinite()
            || out.report.min_clearance_m >= 0.0)
}

/// Run `teleop ik`.
pub fn run(args: &IkArgs) -> Result<(), CliError> {
    let obstacles = match &args.obstacles {
        Some(p) => obstacles_file::read(p).map_err(CliError::usage)?,
        None => ObstacleBuffer::new(),
    };
    let loaded = args.robot.load(!obstacles.is_empty())?;
    let model = &loaded.model;
    let seed = match &args.seed {
        Some(s) => {
            let v = parse_numbers(s, "--seed")?;
            if v.len() != model.dof() {
                return Err(CliError::usage(format!(
                    "--seed: got {} values, the chain has {} joints",
                    v.len(),
                    model.dof()
                )));
            }
            let mut q = [0.0; MAX_JOINTS];
            q[..v.len()].copy_from_slice(&v);
            Some(q)
        }
        None => None,
    };
    let mut targets = Vec::new();
    if let Some(t) = &args.target {
        targets.push(parse_target(t, "--target")?);
    } else if let Some(path) = &args.targets_file {
        let text = std::fs::read_to_string(path)
            .map_err(|e| CliError::usage(format!("--targets-file {}: cannot read: {e}", path.display())))?;
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() || line.trim_start().starts_with('#') {
                continue;
            }
            targets.push(parse_target(line, &format!("{}:{}", path.display(), i + 1))?);
        }
    }
    let mut solver = Solver::new(model, SolverConfig::default(), &seed.unwrap_or([0.0; MAX_JOINTS]))
        .map_err(|e| CliError::usage(e.to_string()))?;
    let mut rng = SeedRng::new(1);
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    for t in &targets {
        let (o, us) =
            solve_one(&mut solver, model, t, seed.as_ref(), &obstacles, &mut rng, args.starts, args.iterations);
        let line = serde_json::json!({
            "q": &o.q[..model.dof()],
            "success": success(&o),
            "position_error_m": o.report.position_error_m,
            "rotation_error_rad": o.report.rotation_error_rad,
            "iterations": o.total_iterations,
            "solve_time_us": us,
        });
        writeln!(out, "{line}").map_err(|e| CliError::runtime(e.to_string()))?;
    }
    Ok(())
}
