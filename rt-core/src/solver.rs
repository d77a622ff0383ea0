//! Compatibility re-exports; downstream imports move to `optimizer`.
//!
//! The single-step solver, IK and their types are in [`crate::optimizer`];
//! the clock in [`crate::clock`], the ready pose in [`crate::model`], the
//! pose error in [`crate::math`].

pub use crate::clock::{Clock, NoClock};
pub use crate::math::pose_error;
pub use crate::model::READY_Q;
pub use crate::optimizer::{
    ik_multistart, ConfigError, IkOutcome, SeedRng, SolveReport, SolveStatus, Solver, SolverConfig, SolverMode,
    StepInput, MAX_CANDIDATES,
};
