//! The `teleop` subcommands. Not real-time.

pub mod bench;
pub mod bench_gpu;
pub mod bench_operator;
pub mod bench_zenoh;
pub mod calibrate;
pub mod certify;
pub mod demo;
pub mod fci;
pub mod fk;
pub mod ik;
pub mod perceive;
pub mod plant;
pub mod replay;
pub mod serve;

use std::path::PathBuf;
use teleop_description::robot_description::{
    load_builtin, load_urdf_file, BuiltinRobot, CollisionSource, DynamicLimits, LoadOptions, LoadedRobot,
};

/// A command failure with its exit code (2: bad usage or bad input; 1: runtime failure).
#[derive(Debug)]
pub struct CliError {
    /// Process exit code.
    pub code: i32,
    /// Message for stderr.
    pub message: String,
}

impl CliError {
    /// Bad usage or bad input (exit code 2).
    pub fn usage(message: impl Into<String>) -> Self {
        Self { code: 2, message: message.into() }
    }
    /// A failure while running (exit code 1).
    pub fn runtime(message: impl Into<String>) -> Self {
        Self { code: 1, message: message.into() }
    }
}

/// A session's failure exits with the code of its kind (docs/deployment-rt.md, "Exit codes").
impl From<teleop_runtime::SessionError> for CliError {
    fn from(e: teleop_runtime::SessionError) -> Self {
        Self { code: e.exit_code(), message: e.to_string() }
    }
}

/// Robot selection shared by commands: `--robot fr3|panda` or `--urdf PATH`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct RobotArgs {
    /// A built-in robot: fr3 or panda (with the Franka Hand).
    #[arg(long, value_name = "fr3|panda", conflicts_with = "urdf")]
    pub robot: Option<String>,
    /// A URDF file (mesh files it names are not opened).
    #[arg(long, value_name = "PATH")]
    pub urdf: Option<PathBuf>,
    /// Base link of the chain (default: the URDF root).
    #[arg(long, value_name = "LINK")]
    pub base: Option<String>,
    /// Tip link of the chain (default for built-in robots: the hand TCP).
    #[arg(long, value_name = "LINK")]
    pub tip: Option<String>,
    /// Collision spheres from a file (`LINK X Y Z RADIUS` per line) instead of the URDF.
    #[arg(long, value_name = "FILE")]
    pub spheres: Option<PathBuf>,
    /// Acceleration and jerk limits sidecar (`{"qdd_max": [...], "jerk_max": [...]}`).
    #[arg(long, value_name = "FILE")]
    pub limits: Option<PathBuf>,
}

pub use teleop_description::DEFAULT_SPHERE_TOLERANCE_M;

impl RobotArgs {
    /// Load the selected robot; `need_spheres` asks for collision spheres.
    pub fn load(&self, need_spheres: bool) -> Result<LoadedRobot, CliError> {
        let collision = match (&self.spheres, need_spheres) {
            (Some(p), _) => CollisionSource::SphereFile(p.clone()),
            (None, true) => CollisionSource::Urdf { tolerance_m: DEFAULT_SPHERE_TOLERANCE_M },
            (None, false) => CollisionSource::None,
        };
        let dynamic_limits = match &self.limits {
            Some(p) => Some(DynamicLimits::from_file(p).map_err(|e| CliError::usage(e.to_string()))?),
            None => None,
        };
        match (&self.robot, &self.urdf) {
            (Some(r), None) => {
                let robot = BuiltinRobot::parse(r)
                    .ok_or_else(|| CliError::usage(format!("--robot: unknown robot '{r}' (expected fr3 or panda)")))?;
                let tip = self.tip.clone().unwrap_or_else(|| robot.default_tip());
                let opts = LoadOptions { base: self.base.clone(), tip, collision, dynamic_limits };
                load_builtin(robot, &opts).map_err(|e| CliError::usage(e.to_string()))
            }
            (None, Some(path)) => {
                let tip = self.tip.clone().ok_or_else(|| CliError::usage("--tip LINK is required with --urdf"))?;
                let opts = LoadOptions { base: self.base.clone(), tip, collision, dynamic_limits };
                load_urdf_file(path, &opts).map_err(|e| CliError::usage(e.to_string()))
            }
            (None, None) => Err(CliError::usage("choose a robot with --robot fr3|panda or --urdf PATH")),
            (Some(_), Some(_)) => Err(CliError::usage("--robot and --urdf are exclusive")),
        }
    }
}

/// Parse a comma-separated list of numbers (`what` names it in errors).
pub fn parse_numbers(text: &str, what: &str) -> Result<Vec<f64>, CliError> {
    text.split(',')
        .map(|t| t.trim())
        .enumerate()
        .map(|(i, t)| match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(CliError::usage(format!("{what}: value {} ('{t}') is not a finite number", i + 1))),
        })
        .collect()
}
