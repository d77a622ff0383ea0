//! `teleop certify --out DIR`: run the fallback certification suite and write
//! `certification.md` and `certification.json` (requirement ID, stimulus,
//! bound, measured worst case over N trials, pass or fail). Exit code 1 when
//! a requirement fails. Not real-time.

use super::CliError;
use crate::certify::{markdown, run_suite};
use crate::demo::demo_model;
use std::path::PathBuf;

/// Arguments of `teleop certify`.
#[derive(clap::Args, Debug)]
pub struct CertifyArgs {
    /// Output directory.
    #[arg(long, default_value = "out/certification")]
    out: PathBuf,
    /// Trials per requirement.
    #[arg(long, default_value_t = 20)]
    trials: u32,
}

/// Run `teleop certify`.
pub fn run(args: &CertifyArgs) -> Result<(), CliError> {
    if args.trials == 0 || args.trials > 10_000 {
        return Err(CliError::usage("--trials: between 1 and 10000"));
    }
    let model = demo_model().map_err(CliError::runtime)?;
    // The whole-process stall trial runs this executable as `teleop serve`.
    let exe = std::env::current_exe().ok();
    let results = run_suite(&model, args.trials, exe.as_deref());
    std::fs::create_dir_all(&args.out).map_err(|e| CliError::runtime(format!("{}: {e}", args.out.display())))?;
    let md = markdown(&results);
    let json = serde_json::json!({"requirements": results, "all_pass": results.iter().all(|r| r.pass)});
    let (m, j) = (args.out.join("certification.md"), args.out.join("certification.json"));
    std::fs::write(&m, &md).map_err(|e| CliError::runtime(format!("{}: {e}", m.display())))?;
    std::fs::write(&j, serde_json::to_string_pretty(&json).unwrap_or_default())
        .map_err(|e| CliError::runtime(format!("{}: {e}", j.display())))?;
    print!("{md}");
    println!("wrote {} and {}", m.display(), j.display());
    if results.iter().all(|r| r.pass) {
        Ok(())
    } else {
        Err(CliError::runtime("certification: some requirements fail"))
    }
}
