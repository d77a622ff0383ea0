//! `teleop fci recover --fci-host HOST`: the explicit reset (SUP-09) of the
//! robot's own errors over FCI: libfranka's `automatic_error_recovery`,
//! which takes the robot from Reflex back to Idle. The FCI link never
//! recovers the robot by itself; this is how an operator does, once the
//! cause is understood (docs/deployment-rt.md, the real-robot checklist).
//! `teleop fci state --fci-host HOST` prints the robot's mode and errors as JSON.
//! Not real-time.

use super::CliError;

/// `teleop fci ...`.
#[derive(clap::Subcommand, Debug)]
pub enum FciCommand {
    /// Clear the robot's reflex (`automatic_error_recovery`): Reflex -> Idle.
    Recover(FciHostArgs),
    /// The robot's mode, errors and joint positions, as JSON.
    State(FciHostArgs),
}

/// The robot's address.
#[derive(clap::Args, Debug)]
pub struct FciHostArgs {
    /// The robot's (or franka-sim's) address, optionally `host:port`.
    #[arg(long, value_name = "HOST")]
    fci_host: String,
}

/// Run `teleop fci ...`; exit code 4 when the robot cannot be reached or refuses.
pub fn run(cmd: &FciCommand) -> Result<(), CliError> {
    let unreachable = |message: String| CliError { code: 4, message };
    match cmd {
        FciCommand::Recover(a) => {
            teleop_robot_link::fci::FciRecovery::recover(&a.fci_host).map_err(unreachable)?;
            println!("{}", serde_json::json!({"fci_host": a.fci_host, "recovered": true}));
        }
        FciCommand::State(a) => {
            let s = teleop_robot_link::fci::read_state(&a.fci_host).map_err(unreachable)?;
            println!("{s}");
        }
    }
    Ok(())
}
