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

pub mod bench_scene;
pub mod certify;
pub mod commands;
pub mod demo;
pub mod demo_perception;
pub mod limit_check;
pub mod plots;
