//! The optimizer: what the controller runs each cycle to turn the target
//! into a desired configuration, in one of two modes ([`SolverMode`]), and
//! stand-alone IK on the same iteration.
//!
//! | module | what |
//! |---|---|
//! | [`config`] | [`SolverConfig`], [`SolverMode`], [`HorizonConfig`], [`ConfigError`] |
//! | [`cycle`] | a cycle's input and report: [`StepInput`], [`SolveStatus`], [`SolveReport`]; the per-cycle box |
//! | `costs` | the cost terms at one configuration (pose, limits, posture, manipulability) |
//! | `collision` | the collision model, once: spheres by frame, broad phase, narrow phase, hard rows |
//! | `damping` | the damped Gauss-Newton / Levenberg-Marquardt machinery: merit, schedules, tolerances, QP warm start |
//! | [`single_step`] | [`Solver`]: one configuration per cycle |
//! | [`horizon`] | [`HorizonSolver`]: a receding horizon of knots per cycle |
//! | [`ik`] | [`Solver::solve_ik`], [`ik_multistart`], [`SeedRng`] |
//!
//! The modules depend on each other in that order only (no cycle): config
//! and cycle on nothing here; costs on config; collision on config; damping
//! on nothing here; single-step and horizon on those; IK on single-step.
//!
//! # Real-time contract
//! [`Solver::step`], [`HorizonSolver::step`], [`Solver::solve_ik`] and
//! [`ik_multistart`] are wait-free, bounded and allocation-free (each states
//! its bound); construction and configuration validation are not real-time.

pub mod config;
pub mod cycle;
pub mod horizon;
pub mod ik;
pub mod single_step;

mod collision;
mod costs;
mod damping;

pub use config::{ConfigError, HorizonConfig, KnotPrediction, SolverConfig, SolverMode, MAX_KNOTS};
pub use cycle::{SolveReport, SolveStatus, StepInput};
pub use horizon::{predict_obstacle, HorizonSolver, MAX_HORIZON_CANDIDATES};
pub use ik::{ik_multistart, IkOutcome, SeedRng};
pub use single_step::{Solver, MAX_CANDIDATES};
