//! `teleop replay FILE...`: feed a recording's inputs back through the core
//! with the recorded clock; the commands must come out bit-identical. A
//! recording split into parts is replayed whole through one core: give its
//! first part (the others are found beside it, `session.0001.mcap`, ...) or
//! every part in order. Prints `{"file", "parts", "cycles", "identical",
//! "first_divergence"}`; exit code 1 on a divergence, 2 on an unreadable
//! file or a part missing or out of order. Not real-time.

use super::CliError;
use std::path::PathBuf;
use teleop_recording::{recording_parts, replay_files};

/// Arguments of `teleop replay`.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// The MCAP recording: its first part, or all its parts in order.
    #[arg(required = true)]
    files: Vec<PathBuf>,
}

/// Run `teleop replay`.
pub fn run(args: &ReplayArgs) -> Result<(), CliError> {
    let parts = match args.files.as_slice() {
        [one] => recording_parts(one),
        many => many.to_vec(),
    };
    let r = replay_files(&parts).map_err(CliError::usage)?;
    let div = r.first_divergence.map(
        |d| serde_json::json!({"cycle": d.cycle, "joint": d.joint, "recorded": d.recorded, "replayed": d.replayed}),
    );
    println!(
        "{}",
        serde_json::json!({"file": args.files[0].display().to_string(), "parts": parts.len(), "cycles": r.cycles, "identical": div.is_none(), "first_divergence": div})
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
