//! `hil-tests`: scenario runs, timing tests and the fallback certification of
//! teleop-rt. The library holds what the tests share: an independent limit
//! checker and closed-loop runners. Not real-time.
#![deny(missing_docs)]

pub mod closed_loop;
pub mod core_sim;
/// The independent limit checker (shared with `teleop certify`).
pub use teleop::limit_check;
