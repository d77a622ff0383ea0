//! `teleop certify --out DIR`: run the fallback certification suite and write
//! `certification.md` and `certification.json` (requirement ID, stimulus,
//! bound, measured worst case over N trials, pass or fail). Exit code 1 when
//! a requirement fails. Not real-time.

use super::CliError;
use crate::certify::{markdown, run_suite_on, Backend};
use crate::demo::demo_model;
use rt_core::optimizer::{SolverConfig, SolverMode};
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
    /// `fci`: also run the FCI section, SUP-01..SUP-09 through the FCI link
    /// against the robot (or franka-sim) at `--fci-host` (each trial first
    /// moves it to the ready pose; the reflex trial resets it with
    /// automatic error recovery).
    #[arg(long, default_value = "none")]
    robot_link: String,
    /// The FCI robot's address (with `--robot-link fci`).
    #[arg(long, value_name = "HOST")]
    fci_host: Option<String>,
    /// Trials per requirement of the FCI section (default: 2).
    #[arg(long, default_value_t = 2)]
    fci_trials: u32,
    /// Run the core in horizon mode (the default) with H knots, 2-16. The
    /// reports name the mode.
    #[arg(long, value_name = "H", default_value_t = crate::DEFAULT_HORIZON_KNOTS)]
    horizon: u32,
    /// Run the core in single-step mode instead.
    #[arg(long, conflicts_with = "horizon")]
    single_step: bool,
}

/// Run `teleop certify`.
pub fn run(args: &CertifyArgs) -> Result<(), CliError> {
    if args.trials == 0 || args.trials > 10_000 {
        return Err(CliError::usage("--trials: between 1 and 10000"));
    }
    let model = demo_model().map_err(CliError::runtime)?;
    // The whole-process stall trial runs this executable as `teleop serve`.
    let exe = std::env::current_exe().ok();
    let fci = match (args.robot_link.as_str(), &args.fci_host) {
        ("none", None) => None,
        ("fci", Some(h)) => {
            let mut c = teleop_robot_link::fci::FciConfig::new(h);
            c.gripper = false;
            Some(c)
        }
        ("fci", None) => return Err(CliError::usage("--robot-link fci: --fci-host is required".to_string())),
        ("none", Some(_)) => return Err(CliError::usage("--fci-host: only with --robot-link fci".to_string())),
        (o, _) => return Err(CliError::usage(format!("--robot-link: '{o}' (expected fci)"))),
    };
    if args.fci_trials == 0 || args.fci_trials > 100 {
        return Err(CliError::usage("--fci-trials: between 1 and 100"));
    }
    let mut solver = SolverConfig::default();
    let horizon = crate::knots_or_single_step(args.single_step, args.horizon);
    if let Some(h) = horizon {
        solver.mode = SolverMode::Horizon;
        solver.horizon.knots = h;
        solver.validate().map_err(|e| CliError::usage(format!("--horizon: {e}")))?;
    }
    let mut results = run_suite_on(&model, args.trials, exe.as_deref(), &Backend::Ideal, &solver);
    if let Some(c) = fci {
        // A robot that cannot be reached or moved ends the section with its
        // message (the trials stop at the first such failure).
        let be = crate::certify::Backend::Fci(Box::new(c));
        // The message is printed once, below, not as a panic with its backtrace.
        let hook = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {}));
        let section = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            crate::certify::run_suite_on(&model, args.fci_trials, None, &be, &solver)
        }))
        .map_err(|p| {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "certify over FCI: a trial failed".into());
            CliError::runtime(format!("the FCI section stopped: {msg}"))
        });
        std::panic::set_hook(hook);
        let section = section?;
        for mut r in section {
            if !r.stimulus.starts_with("FCI: ") {
                r.stimulus = format!("FCI: {}", r.stimulus);
            }
            results.push(r);
        }
    }
    std::fs::create_dir_all(&args.out).map_err(|e| CliError::runtime(format!("{}: {e}", args.out.display())))?;
    let mode = match horizon {
        Some(h) => format!("horizon mode, H = {h}"),
        None => "single-step mode".to_string(),
    };
    let md = format!("{}\nSolver: {mode}.\n", markdown(&results));
    let json = serde_json::json!({
        "requirements": results,
        "all_pass": results.iter().all(|r| r.pass),
        "horizon": horizon.unwrap_or(0),
    });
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
