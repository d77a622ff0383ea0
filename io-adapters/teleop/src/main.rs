//! `teleop`: the teleop-rt command-line tool. Not real-time itself; the
//! real-time core runs on its own thread inside the commands that need it.

use clap::{Parser, Subcommand};
use teleop::commands;

#[derive(Parser)]
#[command(name = "teleop", version, about = "Real-time VR teleoperation of a 7-DoF arm (Franka FR3 / Panda)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Forward kinematics (and the tip Jacobian) of a configuration, as JSON.
    Fk(commands::fk::FkArgs),
    /// Inverse kinematics of one or more targets, as JSON.
    Ik(commands::ik::IkArgs),
    /// Benchmarks (solve cycle latency, IK success and time), as JSON.
    #[command(subcommand)]
    Bench(commands::bench::BenchCommand),
    /// Calibration: VR-to-robot registration, ee_T_controller, camera extrinsics, the calibration file.
    #[command(subcommand)]
    Calibrate(commands::calibrate::CalibrateCommand),
    /// The simulated robot as a separate process over UDP (loopback).
    Plant(commands::plant::PlantArgs),
    /// The whole system in simulation: pick-and-place in scenarios A, B, C.
    Demo(commands::demo::DemoArgs),
    /// The deployable service: core, robot link, operator input, perception, recorder, watchdog.
    Serve(commands::serve::ServeArgs),
    /// The fallback certification suite: every supervisor requirement against its bound.
    Certify(commands::certify::CertifyArgs),
    /// Replay a recording through the core and check the commands are bit-identical.
    Replay(commands::replay::ReplayArgs),
    /// The robot over FCI: clear its reflex (the explicit reset, SUP-09), read its state.
    #[command(subcommand)]
    Fci(commands::fci::FciCommand),
    /// Depth frames (a frames directory or an MCAP recording) to obstacle primitives, as JSON.
    Perceive(Box<commands::perceive::PerceiveArgs>),
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Fk(a) => commands::fk::run(a),
        Command::Ik(a) => commands::ik::run(a),
        Command::Bench(a) => commands::bench::run(a),
        Command::Calibrate(a) => commands::calibrate::run(a),
        Command::Plant(a) => commands::plant::run(a),
        Command::Replay(a) => commands::replay::run(a),
        Command::Perceive(a) => commands::perceive::run(a),
        Command::Demo(a) => commands::demo::run(a),
        Command::Certify(a) => commands::certify::run(a),
        Command::Serve(a) => commands::serve::run(a),
        Command::Fci(a) => commands::fci::run(a),
    };
    if let Err(e) = result {
        eprintln!("teleop: {}", e.message);
        std::process::exit(e.code);
    }
}
