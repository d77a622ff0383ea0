//! `teleop ik`: inverse kinematics with the project's optimizer.
//!
//! Contract: prints `{"q": [...], "success": bool, "position_error_m": e,
//! "rotation_error_rad": e, "iterations": n, "solve_time_us": t}` per
//! target. Success: within 1 mm and 0.01 rad, joint limits and (with
//! `--obstacles`) the collision margin respected. Without `--seed` it uses
//! multiple random starts.
//!
//! With `--batch FILE` (targets as JSON, see [`teleop_gpu_ik::parse_batch`])
//! or `--backend gpu|cpu|auto`, the targets are solved together by the
//! batched multi-seed solver ([`teleop_gpu_ik`]): `--starts` seeds per
//! target, `--iterations` Levenberg-Marquardt iterations per seed, on the GPU
//! (wgpu) or its CPU fallback; `--seed` becomes every target's first seed and
//! its reference. Each result line then also carries `seed_index`,
//! `converged_seeds`, `seeds`, `backend` and `adapter` (and `id` when the
//! batch file gives one); the errors are recomputed in `f64` with rt-core's
//! forward kinematics, and `solve_time_us` is the batch's wall time divided by
//! its targets. With `--obstacles` the batched solver avoids them too
//! (clearance >= `BatchIkConfig::collision_margin_m`, 0.03 m, checked again
//! in `f64`); every batched line carries `min_clearance_m` (`null` without
//! obstacles).

use super::{parse_numbers, CliError, RobotArgs};
use rt_core::math::Transform;
use rt_core::model::{RobotModel, MAX_JOINTS};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::optimizer::{ik_multistart, IkOutcome, SeedRng, SolveStatus, Solver, SolverConfig};
use rt_core::target::validate_pose;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;
use teleop_description::obstacles_file;
use teleop_gpu_ik::{
    parse_batch, prepare_batch_from, verify_with_obstacles, BackendChoice, BatchIk, BatchIkConfig, Capacity, IkProblem,
};

pub use teleop_gpu_ik::{SUCCESS_POSITION_M, SUCCESS_ROTATION_RAD, TOL_POSITION_M, TOL_ROTATION_RAD};

/// Arguments of `teleop ik`.
#[derive(clap::Args, Debug)]
pub struct IkArgs {
    #[command(flatten)]
    robot: RobotArgs,
    /// Target `x,y,z,qx,qy,qz,qw` (metres, unit quaternion), tip in the base frame.
    #[arg(
        long,
        allow_hyphen_values = true,
        required_unless_present_any = ["targets_file", "batch"],
        conflicts_with_all = ["targets_file", "batch"]
    )]
    target: Option<String>,
    /// One target per line (same 7 numbers).
    #[arg(long, value_name = "FILE", conflicts_with = "batch")]
    targets_file: Option<PathBuf>,
    /// Target poses as JSON (one object per line, or an array), solved together by the
    /// batched multi-seed solver (GPU or its CPU fallback; see docs/gpu-ik.md).
    #[arg(long, value_name = "FILE")]
    batch: Option<PathBuf>,
    /// Solve with the batched multi-seed solver on this backend (default with --batch:
    /// $TELEOP_GPU_IK_BACKEND, else auto).
    #[arg(long, value_enum)]
    backend: Option<BackendChoice>,
    /// Start configuration (single start); without it, multiple random starts.
    #[arg(long, allow_hyphen_values = true)]
    seed: Option<String>,
    /// Obstacles file (`{"frame": "world", "obstacles": [...]}`); with --batch/--backend the
    /// batched solver avoids them too (collision residual, clearance >= 0.03 m).
    #[arg(long, value_name = "FILE")]
    obstacles: Option<PathBuf>,
    /// Random starts without --seed; with --batch/--backend, seeds per target (--seed as the first).
    #[arg(long, default_value_t = 16)]
    starts: u32,
    /// Iterations per start (per seed with --batch/--backend).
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
    if args.batch.is_some() || args.backend.is_some() {
        return run_batched(args);
    }
    let obstacles = match &args.obstacles {
        Some(p) => obstacles_file::read(p).map_err(CliError::usage)?,
        None => ObstacleBuffer::new(),
    };
    let loaded = args.robot.load(!obstacles.is_empty())?;
    let model = &loaded.model;
    let seed = parse_seed(args, model)?;
    let targets = read_targets(args)?;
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

fn parse_seed(args: &IkArgs, model: &RobotModel) -> Result<Option<[f64; MAX_JOINTS]>, CliError> {
    match &args.seed {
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
            Ok(Some(q))
        }
        None => Ok(None),
    }
}

/// The targets of `--target` or `--targets-file`.
fn read_targets(args: &IkArgs) -> Result<Vec<Transform>, CliError> {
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
    Ok(targets)
}

/// Most targets the batched solver's buffers hold at once; longer lists run
/// as several batches through the same buffers.
pub const BATCH_CHUNK: usize = 4096;

/// The reference configuration when none is given: the solver's rest
/// posture (the Franka ready pose) clamped into the joint limits. O(dof), no allocation.
pub fn default_reference(model: &RobotModel) -> [f64; MAX_JOINTS] {
    let rest = SolverConfig::default().rest_q;
    let mut q = [0.0; MAX_JOINTS];
    for (i, j) in model.joints().iter().enumerate() {
        q[i] = rest[i].clamp(j.limits.q_min.max(-1e3), j.limits.q_max.min(1e3));
    }
    q
}

/// `teleop ik --batch FILE` / `teleop ik --backend ...`: the batched multi-seed solver.
fn run_batched(args: &IkArgs) -> Result<(), CliError> {
    let obstacles = match &args.obstacles {
        Some(p) => obstacles_file::read(p).map_err(CliError::usage)?,
        None => ObstacleBuffer::new(),
    };
    let loaded = args.robot.load(!obstacles.is_empty())?;
    let model = &loaded.model;
    let seed = parse_seed(args, model)?;
    let reference = seed.unwrap_or_else(|| default_reference(model));
    let mut problems = Vec::new();
    let mut ids = Vec::new();
    if let Some(path) = &args.batch {
        let text = std::fs::read_to_string(path)
            .map_err(|e| CliError::usage(format!("--batch {}: cannot read: {e}", path.display())))?;
        for t in parse_batch(&text, &path.display().to_string(), model.dof()).map_err(CliError::usage)? {
            let r = t.reference.or(seed);
            problems.push(IkProblem { target: t.target, reference: r.unwrap_or(reference), seed: r });
            ids.push(t.id);
        }
    } else {
        for t in read_targets(args)? {
            problems.push(IkProblem { target: t, reference, seed });
            ids.push(None);
        }
    }
    if args.starts == 0 {
        return Err(CliError::usage("--starts: must be at least 1"));
    }
    let choice = BackendChoice::resolve(args.backend).map_err(|e| CliError::usage(e.to_string()))?;
    let cfg = BatchIkConfig { max_iterations: args.iterations, ..BatchIkConfig::default() };
    let capacity = Capacity { max_problems: problems.len().min(BATCH_CHUNK), max_seeds: args.starts as usize };
    let mut solver = BatchIk::new(model, cfg, capacity, choice).map_err(|e| match e {
        teleop_gpu_ik::GpuIkError::BadConfig(_) => CliError::usage(e.to_string()),
        _ => CliError::runtime(e.to_string()),
    })?;
    let (backend, adapter) = (solver.kind().as_str(), solver.adapter());
    eprintln!("teleop: ik: batched solver on {backend}: {adapter}");
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    for (c, chunk) in problems.chunks(BATCH_CHUNK).enumerate() {
        let first = c * BATCH_CHUNK;
        let t0 = Instant::now();
        let batch = prepare_batch_from(model, chunk, args.starts as usize, 1, first)
            .and_then(|b| b.with_obstacles(&obstacles))
            .map_err(|e| CliError::usage(e.to_string()))?;
        let answers = solver.solve(&batch).map_err(|e| CliError::runtime(e.to_string()))?;
        // After a GPU failure `auto` has moved to the CPU fallback.
        let backend = solver.kind().as_str();
        let us = t0.elapsed().as_secs_f64() * 1e6 / chunk.len() as f64;
        for (i, (a, pr)) in answers.iter().zip(chunk).enumerate() {
            let v = verify_with_obstacles(model, &pr.target, &a.q, &obstacles, cfg.collision_margin_m as f64);
            let mut line = serde_json::json!({
                "index": first + i,
                "q": &a.q[..model.dof()],
                "success": v.success,
                "position_error_m": v.position_error_m,
                "rotation_error_rad": v.rotation_error_rad,
                "iterations": a.total_iterations,
                "solve_time_us": us,
                "seed_index": a.seed_index,
                "converged_seeds": a.converged_seeds,
                "seeds": args.starts,
                "backend": backend,
                "adapter": adapter,
                "min_clearance_m": if v.min_clearance_m.is_finite() { Some(v.min_clearance_m) } else { None },
            });
            if let Some(r) = solver.fallback_reason() {
                line["fallback_reason"] = r.into();
            }
            if let Some(id) = &ids[first + i] {
                line["id"] = id.clone();
            }
            writeln!(out, "{line}").map_err(|e| CliError::runtime(e.to_string()))?;
        }
    }
    Ok(())
}
