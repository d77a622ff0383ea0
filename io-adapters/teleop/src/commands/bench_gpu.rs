//! `teleop bench gpu-ik --problems N --seeds S --json`: the batched
//! multi-seed IK solver on the GPU (wgpu) against its CPU fallback, on the
//! same batch, measured in one run. Not real-time.
//!
//! Prints `{"problems", "seeds", "iterations", "repeats", "backend",
//! "adapter", "device_type", "gpu_ms_p50", "gpu_ms_p99", "cpu_ms_p50",
//! "cpu_ms_p99", "cpu_threads", "speedup", "success_rate_gpu",
//! "success_rate_cpu", "agreement", "agreement_q_max_abs_diff_rad",
//! "agreement_q_p99_abs_diff_rad", "gpu_repeatable", "note"}`:
//!
//! * `gpu_ms_*`: wall time of one whole batch on the wgpu device (upload,
//!   both dispatches, readback), over `repeats` batches after one warm-up;
//!   `cpu_ms_*`: the CPU fallback on the same batch (all cores);
//!   `speedup = cpu_ms_p50 / gpu_ms_p50`. `null` when no adapter was found
//!   (`backend` is then `"cpu"`). The batch (targets, seeds drawn on the host)
//!   is prepared once, outside both timings; device and pipeline creation are
//!   outside too (done once per solver).
//! * `success_rate_*`: fraction of problems whose chosen answer meets the
//!   success criteria of `teleop ik`, checked with rt-core's `f64` FK.
//! * `agreement`: fraction of problems where both backends chose the same
//!   seed; the `agreement_q_*` figures: the largest and the 99th-percentile
//!   per-problem max-abs joint difference over those problems.
//! * `gpu_repeatable`: every timed GPU batch returned the same answers.
//! * `obstacles`, `collision_margin_m` (added fields): with `--obstacles K`,
//!   K primitives from [`crate::bench_scene::obstacle_scene`] around the
//!   ready pose (a table half-space, a quarter of them 5-12 cm from the arm,
//!   the rest spread over the workspace), shared by the batch; targets are
//!   then FK of random configurations at least 1 cm beyond the margin from
//!   every obstacle, and success also needs the `f64` clearance `>=
//!   collision_margin_m`.
//! * `targets_outside_box` (added field): how many targets are FK of a
//!   configuration outside the joint box the solver keeps to (the limits
//!   inset by `joint_limit_margin_rad`); such a target may be reachable only
//!   inside that inset, by no answer the solver can give.
//!
//! On a machine without a GPU, wgpu finds Mesa's lavapipe, a Vulkan driver
//! that runs the shader on the CPU cores: the "gpu" figures are then not GPU
//! figures (`device_type` says `Cpu`, and `note` says so).

use super::{CliError, RobotArgs};
use crate::bench_scene::obstacle_scene;
use crate::commands::ik::default_reference;
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::model::RobotModel;
use rt_core::obstacles::{ObstacleBuffer, MAX_OBSTACLES};
use rt_core::optimizer::SeedRng;
use std::time::Instant;
use teleop_gpu_ik::{
    clearance, joint_box, prepare_batch, verify_with_obstacles, BackendChoice, BackendKind, BatchAnswer, BatchIk,
    BatchIkConfig, Capacity, CpuIk, IkProblem,
};
use teleop_runtime::timing::percentiles_us;

/// Arguments of `teleop bench gpu-ik`.
#[derive(clap::Args, Debug)]
pub struct GpuIkBenchArgs {
    /// Target poses per batch (random reachable ones: FK of random configurations).
    #[arg(long, default_value_t = 256)]
    problems: usize,
    /// Seeds per target.
    #[arg(long, default_value_t = 16)]
    seeds: usize,
    /// Levenberg-Marquardt iterations per seed.
    #[arg(long, default_value_t = 100)]
    iterations: u32,
    /// Timed batches per backend (after one warm-up batch each).
    #[arg(long, default_value_t = 10)]
    repeats: usize,
    /// The backend of the "gpu" side: auto (wgpu if an adapter is found) or gpu (fail without one).
    #[arg(long, value_enum)]
    backend: Option<BackendChoice>,
    /// Obstacle primitives shared by the batch (0 = none; at most 64).
    #[arg(long, default_value_t = 0)]
    obstacles: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

fn time_batches(
    repeats: usize,
    mut solve: impl FnMut() -> Result<Vec<BatchAnswer>, CliError>,
) -> Result<(Vec<BatchAnswer>, Vec<u64>, bool), CliError> {
    let first = solve()?; // warm-up
    let mut times = Vec::with_capacity(repeats);
    let mut repeatable = true;
    for _ in 0..repeats {
        let t0 = Instant::now();
        let a = solve()?;
        times.push(t0.elapsed().as_nanos() as u64);
        repeatable &= a == first;
    }
    Ok((first, times, repeatable))
}

fn success_rate(
    model: &RobotModel,
    problems: &[IkProblem],
    answers: &[BatchAnswer],
    obstacles: &ObstacleBuffer,
    margin: f64,
) -> f64 {
    let ok = answers
        .iter()
        .zip(problems)
        .filter(|(a, p)| verify_with_obstacles(model, &p.target, &a.q, obstacles, margin).success)
        .count();
    ok as f64 / problems.len().max(1) as f64
}

/// Run `teleop bench gpu-ik`.
pub fn run(a: &GpuIkBenchArgs) -> Result<(), CliError> {
    if a.problems == 0 || a.seeds == 0 || a.repeats == 0 {
        return Err(CliError::usage("--problems, --seeds and --repeats must be at least 1"));
    }
    let choice = BackendChoice::resolve(a.backend).map_err(|e| CliError::usage(e.to_string()))?;
    if choice == BackendChoice::Cpu {
        return Err(CliError::usage("--backend cpu: the bench always measures the CPU fallback; choose auto or gpu"));
    }
    if a.obstacles > MAX_OBSTACLES {
        return Err(CliError::usage(format!("--obstacles: at most {MAX_OBSTACLES}, got {}", a.obstacles)));
    }
    let robot = RobotArgs { robot: Some("fr3".into()), ..RobotArgs::default() };
    let model = robot.load(a.obstacles > 0)?.model;
    let cfg = BatchIkConfig { max_iterations: a.iterations, ..BatchIkConfig::default() };
    let margin = cfg.collision_margin_m as f64;
    let reference = default_reference(&model);
    let obstacles = obstacle_scene(&model, &reference, a.obstacles, a.obstacles / 4, 3);
    let mut rng = SeedRng::new(7);
    let mut kin = Kinematics::new();
    let mut problems: Vec<IkProblem> = Vec::with_capacity(a.problems);
    let mut tries = 0usize;
    let (lb, ub) = joint_box(&model, cfg.joint_limit_margin_rad);
    let mut outside_box = 0usize;
    while problems.len() < a.problems {
        tries += 1;
        if tries > 1000 * a.problems {
            return Err(CliError::runtime("bench gpu-ik: cannot find collision-free random targets in this scene"));
        }
        let q = rng.config(&model);
        forward_kinematics(&model, &q, &mut kin);
        if clearance(&model, &kin, &obstacles) >= margin + 0.01 {
            outside_box += usize::from((0..model.dof()).any(|i| q[i] < lb[i] || q[i] > ub[i]));
            problems.push(IkProblem { target: kin.world_t_tip, reference, seed: None });
        }
    }
    let capacity = Capacity { max_problems: a.problems, max_seeds: a.seeds };
    let batch = prepare_batch(&model, &problems, a.seeds, 1)
        .and_then(|b| b.with_obstacles(&obstacles))
        .map_err(|e| CliError::usage(e.to_string()))?;
    let err = |e: teleop_gpu_ik::GpuIkError| CliError::runtime(e.to_string());

    let mut gpu = BatchIk::new(&model, cfg, capacity, choice).map_err(err)?;
    let (backend, adapter) = (gpu.kind(), gpu.adapter());
    let device_type = match &gpu {
        BatchIk::Gpu(g) => Some(format!("{:?}", g.adapter_info().device_type)),
        BatchIk::Cpu(_) => None,
    };
    let gpu_run = match backend {
        BackendKind::Gpu => Some(time_batches(a.repeats, || gpu.solve(&batch).map_err(err))?),
        BackendKind::Cpu => None,
    };
    let mut cpu = CpuIk::new(&model, cfg, capacity).map_err(err)?;
    let (cpu_answers, cpu_times, _) = time_batches(a.repeats, || cpu.solve(&batch).map_err(err))?;

    let ms = |t: &[u64]| {
        let p = percentiles_us(t);
        (p.p50 / 1e3, p.p99 / 1e3)
    };
    let (cpu_p50, cpu_p99) = ms(&cpu_times);
    let success_cpu = success_rate(&model, &problems, &cpu_answers, &obstacles, margin);
    let mut json = serde_json::json!({
        "problems": a.problems,
        "seeds": a.seeds,
        "iterations": a.iterations,
        "repeats": a.repeats,
        "backend": backend.as_str(),
        "adapter": adapter,
        "device_type": device_type,
        "gpu_ms_p50": null,
        "gpu_ms_p99": null,
        "cpu_ms_p50": cpu_p50,
        "cpu_ms_p99": cpu_p99,
        "cpu_threads": cpu.threads(),
        "speedup": null,
        "success_rate_gpu": null,
        "success_rate_cpu": success_cpu,
        "agreement": null,
        "agreement_q_max_abs_diff_rad": null,
        "agreement_q_p99_abs_diff_rad": null,
        "gpu_repeatable": null,
        "obstacles": obstacles.len(),
        "collision_margin_m": margin,
        "targets_outside_box": outside_box,
        "criteria": {"position_m": super::ik::SUCCESS_POSITION_M, "rotation_rad": super::ik::SUCCESS_ROTATION_RAD},
        "note": null,
    });
    if let Some((gpu_answers, gpu_times, repeatable)) = &gpu_run {
        let (gpu_p50, gpu_p99) = ms(gpu_times);
        let dof = model.dof();
        let mut same = 0usize;
        let mut diffs: Vec<f64> = Vec::new();
        for (g, c) in gpu_answers.iter().zip(&cpu_answers) {
            if g.seed_index == c.seed_index {
                same += 1;
                diffs.push((0..dof).map(|i| (g.q[i] - c.q[i]).abs()).fold(0.0, f64::max));
            }
        }
        diffs.sort_by(f64::total_cmp);
        let p99 = diffs.get(((diffs.len() as f64 * 0.99).ceil() as usize).saturating_sub(1)).copied();
        json["gpu_ms_p50"] = gpu_p50.into();
        json["gpu_ms_p99"] = gpu_p99.into();
        json["speedup"] = (cpu_p50 / gpu_p50).into();
        json["success_rate_gpu"] = success_rate(&model, &problems, gpu_answers, &obstacles, margin).into();
        json["agreement"] = (same as f64 / a.problems as f64).into();
        json["agreement_q_max_abs_diff_rad"] = diffs.last().copied().into();
        json["agreement_q_p99_abs_diff_rad"] = p99.into();
        json["gpu_repeatable"] = (*repeatable).into();
        if device_type.as_deref() == Some("Cpu") {
            json["note"] = "the adapter is a CPU (software) Vulkan driver such as lavapipe: the gpu_ms figures \
                            are the shader running on this machine's CPU cores, not GPU figures"
                .into();
        }
    }
    if a.json {
        println!("{json}");
    } else {
        println!(
            "gpu-ik: {} problems x {} seeds; {} ({}): p50 {} ms; cpu fallback ({} threads): p50 {:.2} ms; \
             success gpu {} cpu {:.3}; same seed {}",
            a.problems,
            a.seeds,
            backend.as_str(),
            adapter,
            json["gpu_ms_p50"],
            cpu.threads(),
            cpu_p50,
            json["success_rate_gpu"],
            success_cpu,
            json["agreement"]
        );
    }
    Ok(())
}
