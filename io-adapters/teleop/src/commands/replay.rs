//! `teleop replay FILE`: feed a recording's inputs back through the core with
//! the recorded clock; the commands must come out bit-identical. Prints
//! `{"file", "cycles", "identical", "first_divergence"}`; exit code 1 on a
//! divergence, 2 on an unreadable file. Not real-time.

use super::CliError;
use std::path::PathBuf;
use teleop_recording::{read_file, replay};

/// Arguments of `teleop replay`.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// The MCAP recording.
    file: PathBuf,
}

/// Run `teleop replay`.
pub fn run(args: &ReplayArgs) -> Result<(), CliError> {
    let bytes = read_file(&args.file).map_err(CliError::usage)?;
    let r = replay(&bytes).map_err(|e| CliError::usage(format!("{}: {e}", args.file.display())))?;
    let div = r.first_divergence.map(
        |d| serde_json::json!({"cycle": d.cycle, "joint": d.joint, "recorded": d.recorded, "replayed": d.replayed}),
    );
    println!(
        "{}",
        serde_json::json!({"file": args.file.display().to_string(), "cycles": r.cycles, "identical": div.is_none(), "first_divergence": div})
    );
    match r.first_divergence {
        None => Ok(()),
        Some(d) => Err(CliError::runtime(format!(
            "replay diverged at cycle {} joint {}: recorded {} replayed {}",
            d.cycle,
            d.joint + 1,
            d.recorded,
            d.replayed
        ))),
    }
}
