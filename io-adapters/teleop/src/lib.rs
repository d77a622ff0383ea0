//! `teleop`: the command-line tool of teleop-rt and what only it needs: the
//! subcommands, the simulated demo (scripted operator, scenarios, perception
//! over simulated cameras), the fallback certification suite, benchmark
//! scenes, plots and the independent limit checker.
//!
//! Nothing in this crate runs on the real-time path. It wires the ports
//! (`teleop-robot-link`, `teleop-operator`, `teleop-perception`,
//! `teleop-gpu-ik`, `teleop-recording`) into a `teleop-runtime` session,
//! whose cycle runs on its own real-time thread.
#![deny(missing_docs)]
#![allow(clippy::needless_range_loop)]

/// Knots of horizon mode, the controller's default in `teleop demo`,
/// `teleop serve` and `teleop certify` (`--single-step`, or
/// `core.solver.mode = "single-step"`, selects single-step mode).
pub const DEFAULT_HORIZON_KNOTS: u32 = 8;

/// The solver mode the commands run without being told: horizon mode,
/// `knots` knots (`None`: single-step). Not real-time.
pub fn knots_or_single_step(single_step: bool, knots: u32) -> Option<u32> {
    (!single_step).then_some(knots)
}

pub mod bench_scene;
pub mod certify;
pub mod commands;
pub mod demo;
pub mod demo_perception;
pub mod limit_check;
pub mod plots;
