//! `teleop bench`: benchmarks that print JSON figures.
//!
//! * `teleop bench solve --obstacles N --json`: one full control cycle
//!   (solver, all seven costs, warm start, command shaping) timed inside a
//!   real 1 ms loop that sleeps between cycles (absolute-time sleeps), so
//!   caches are as cold as in deployment. Prints `{"obstacles", "cycles",
//!   "p50_us", "p99_us", "p999_us", "max_us", ...}`. With `--horizon H` the
//!   controller runs in horizon mode with `H` knots (the JSON gains
//!   `"horizon": H`; 0 means single-step).
//! * `teleop bench zenoh --messages N --json`: obstacle messages over Zenoh
//!   on loopback beside the in-process path ([`super::bench_zenoh`]).
//! * `teleop bench ik --targets N --json`: single-pose IK from random seeds
//!   over random reachable targets; success rate and mean time.

use super::{CliError, RobotArgs};
use crate::bench_scene::{circle_target, obstacle_scene};
use crate::commands::ik::{solve_one, success};
use rt_core::controller::{Controller, UpdateMode};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::model::MAX_JOINTS;
use rt_core::model::READY_Q;
use rt_core::obstacles::ObstacleBuffer;
use rt_core::optimizer::{SeedRng, Solver, SolverConfig};
use rt_core::shaping::ShapingConfig;
use teleop_runtime::timing::{monotonic_ns, percentiles_us, sleep_until_ns, MonotonicClock};

/// `teleop bench` subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// Per-cycle latency of the controller inside a real 1 ms loop.
    Solve(SolveArgs),
    /// Single-pose IK success rate and time over random reachable targets.
    Ik(IkBenchArgs),
    /// Operator-link latency over loopback ZMQ and WebSocket.
    OperatorLink(super::bench_operator::OperatorBenchArgs),
    /// Batched multi-seed IK: the GPU (wgpu) against its CPU fallback on one batch.
    GpuIk(super::bench_gpu::GpuIkBenchArgs),
    /// Obstacle messages over Zenoh on loopback (publish -> slot) beside the
    /// in-process path, and the control loop with and without the traffic.
    Zenoh(super::bench_zenoh::ZenohBenchArgs),
}

/// Arguments of `teleop bench solve`.
#[derive(clap::Args, Debug)]
pub struct SolveArgs {
    /// Obstacle primitives in the scene (table + near + far).
    #[arg(long, default_value_t = 64)]
    obstacles: usize,
    /// Obstacles placed 5-12 cm from the arm.
    #[arg(long, default_value_t = 6)]
    near: usize,
    /// Cycles to time.
    #[arg(long, default_value_t = 100_000)]
    cycles: usize,
    /// Period, microseconds.
    #[arg(long, default_value_t = 1000)]
    period_us: u64,
    /// Horizon mode with H knots (2-16); without it, single-step mode.
    #[arg(long, value_name = "H")]
    horizon: Option<u32>,
    /// PM QoS CPU wake-up latency bound held during the run, microseconds
    /// (`/dev/cpu_dma_latency`, as cyclictest does; 0: idle CPUs poll).
    /// Not granted (not root): the run goes on without it, and the JSON says null.
    #[arg(long, value_name = "US", default_value_t = 0)]
    cpu_latency_us: u32,
    /// Do not ask for a CPU latency bound (idle CPUs may sleep deeply between cycles).
    #[arg(long)]
    no_cpu_latency: bool,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Arguments of `teleop bench ik`.
#[derive(clap::Args, Debug)]
pub struct IkBenchArgs {
    /// Random reachable targets.
    #[arg(long, default_value_t = 10_000)]
    targets: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
    /// Random starts per target (at most; a target stops at its first converged start).
    #[arg(long, default_value_t = 32)]
    starts: u32,
    /// Iterations per start.
    #[arg(long, default_value_t = 60)]
    iterations: u32,
}

/// The built-in FR3 with its limits. Not real-time.
pub(crate) fn fr3() -> Result<rt_core::model::RobotModel, CliError> {
    let args = RobotArgs { robot: Some("fr3".into()), urdf: None, base: None, tip: None, spheres: None, limits: None };
    Ok(args.load(true)?.model)
}

/// Run `teleop bench`.
pub fn run(cmd: &BenchCommand) -> Result<(), CliError> {
    match cmd {
        BenchCommand::Solve(a) => bench_solve(a),
        BenchCommand::Ik(a) => bench_ik(a),
        BenchCommand::OperatorLink(a) => super::bench_operator::run(a),
        BenchCommand::GpuIk(a) => super::bench_gpu::run(a),
        BenchCommand::Zenoh(a) => super::bench_zenoh::run(a),
    }
}

fn bench_solve(a: &SolveArgs) -> Result<(), CliError> {
    if a.obstacles > rt_core::obstacles::MAX_OBSTACLES {
        return Err(CliError::usage(format!("--obstacles: at most {}", rt_core::obstacles::MAX_OBSTACLES)));
    }
    let cpu_latency = if a.no_cpu_latency {
        None
    } else {
        match rt_core::rt_setup::hold_cpu_latency(a.cpu_latency_us) {
            Ok(()) => Some(a.cpu_latency_us),
            Err(e) => {
                eprintln!("teleop bench solve: warning: {e}");
                None
            }
        }
    };
    let model = fr3()?;
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    let obstacles = obstacle_scene(&model, &q0, a.obstacles, a.near.min(a.obstacles.saturating_sub(1)), 42);
    let mut cfg = SolverConfig::default();
    if let Some(h) = a.horizon {
        cfg.mode = rt_core::optimizer::SolverMode::Horizon;
        cfg.horizon.knots = h;
        cfg.validate().map_err(|e| CliError::usage(format!("--horizon: {e}")))?;
    }
    let mut ctl =
        Controller::new(&model, cfg, ShapingConfig::default(), &q0).map_err(|e| CliError::usage(e.to_string()))?;
    let mut kin = Kinematics::new();
    forward_kinematics(&model, &q0, &mut kin);
    let start = kin.world_t_tip;
    let period = a.period_us * 1000;
    let mut samples = Vec::with_capacity(a.cycles);
    let mut rows = 0u64;
    let mut min_clear = f64::INFINITY;
    let mut iterations = 0u64;
    let mut over_budget = 0u64;
    let mut next = monotonic_ns() + period;
    let warmup = 1000;
    for k in 0..(a.cycles + warmup) {
        sleep_until_ns(next);
        next += period;
        let target = circle_target(&start, k as f64 * 1e-3);
        let t0 = monotonic_ns();
        let out = ctl.update(&model, &target, &obstacles, 1.0, UpdateMode::Track, &MonotonicClock);
        let dt = monotonic_ns() - t0;
        if k >= warmup {
            samples.push(dt);
            if let Some(r) = out.report {
                rows += r.active_rows as u64;
                iterations += r.iterations as u64;
                over_budget += (r.status == rt_core::optimizer::SolveStatus::TimeBudget) as u64;
                min_clear = min_clear.min(r.min_clearance_m);
            }
        }
        // Skip missed periods rather than bursting.
        let now = monotonic_ns();
        while next < now {
            next += period;
        }
    }
    let p = percentiles_us(&samples);
    let json = serde_json::json!({
        "obstacles": a.obstacles,
        "horizon": a.horizon.unwrap_or(0),
        "cycles": samples.len(),
        "p50_us": p.p50,
        "p99_us": p.p99,
        "p999_us": p.p999,
        "max_us": p.max,
        "mean_us": p.avg,
        "near_obstacles": a.near.min(a.obstacles.saturating_sub(1)),
        "mean_active_rows": rows as f64 / samples.len().max(1) as f64,
        "min_clearance_m": min_clear,
        "mean_iterations": iterations as f64 / samples.len().max(1) as f64,
        "time_budget_cycles": over_budget,
        "cpu_latency_us": cpu_latency,
    });
    if a.json {
        println!("{json}");
    } else {
        println!(
            "solve cycle ({}), {} obstacles, {} cycles: p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us",
            a.horizon.map_or("single-step".to_string(), |h| format!("horizon H={h}")),
            a.obstacles,
            samples.len(),
            p.p50,
            p.p99,
            p.p999,
            p.max
        );
    }
    Ok(())
}

fn bench_ik(a: &IkBenchArgs) -> Result<(), CliError> {
    let model = fr3()?;
    let mut rng = SeedRng::new(7);
    let mut solver =
        Solver::new(&model, SolverConfig::default(), &[0.0; MAX_JOINTS]).map_err(|e| CliError::usage(e.to_string()))?;
    let mut kin = Kinematics::new();
    let empty = ObstacleBuffer::new();
    let (mut ok, mut total_us, mut iters, mut starts) = (0usize, 0.0, 0u64, 0u64);
    let mut times = Vec::with_capacity(a.targets);
    for _ in 0..a.targets {
        // A reachable target: FK of a random configuration.
        let q = rng.config(&model);
        forward_kinematics(&model, &q, &mut kin);
        let target = kin.world_t_tip;
        let (o, us) = solve_one(&mut solver, &model, &target, None, &empty, &mut rng, a.starts, a.iterations);
        if success(&o) {
            ok += 1;
        }
        total_us += us;
        iters += o.total_iterations as u64;
        starts += o.starts as u64;
        times.push((us * 1e3) as u64);
    }
    let p = percentiles_us(&times);
    let n = a.targets.max(1) as f64;
    let json = serde_json::json!({
        "targets": a.targets,
        "success_rate": ok as f64 / n,
        "mean_us": total_us / n,
        "p50_us": p.p50,
        "p99_us": p.p99,
        "max_us": p.max,
        "mean_iterations": iters as f64 / n,
        "mean_starts": starts as f64 / n,
        "max_starts": a.starts,
        "criteria": {"position_m": crate::commands::ik::SUCCESS_POSITION_M, "rotation_rad": crate::commands::ik::SUCCESS_ROTATION_RAD},
    });
    if a.json {
        println!("{json}");
    } else {
        println!("ik: {} targets, success {:.2} %, mean {:.1} us", a.targets, 100.0 * ok as f64 / n, total_us / n);
    }
    Ok(())
}
