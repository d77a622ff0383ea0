//! `teleop-runtime`: a session of the controller. The real-time cycle
//! ([`session::RtCycle`]: read the robot and the slots, `ControlCore::cycle`,
//! write the command and one telemetry record) on rt-core's fixed-rate
//! executor, the slots that connect it to the non-real-time threads, one
//! function per thread, and the [`ports`] every adapter implements.
//!
//! **Real-time:** [`session::RtCycle::cycle`] and the robot port's
//! `read`/`write` it calls run on the control thread every period (no
//! allocation, no lock, non-blocking I/O only). Everything else here (set-up,
//! the operator, perception, telemetry, watchdog and re-seeding threads,
//! [`timing`]'s statistics) is not real-time.
//!
//! It depends on `rt-core` and nothing heavy: no GPU, no ZMQ, no HTTP.
#![deny(missing_docs)]
#![allow(clippy::needless_range_loop)]

pub mod error;
pub mod ports;
pub mod session;
pub mod timing;

pub use error::SessionError;
pub use ports::{
    AttachObstacles, AttachOperator, LinkStats, ObstacleScript, ObstacleSource, OperatorCommand, OperatorScript,
    OperatorSource, ReseedWorker, ReseedWorkerReport, RobotInterface, RobotReport, RobotStop, TelemetrySink,
};
pub use session::{run_session, run_session_with, ReseedCounts, SessionConfig, SessionReport, TransitionAt};
