//! Why a session could not run, by kind, each with the `teleop serve` exit
//! code that names it (docs/deployment-rt.md, "Exit codes"). Not real-time.

use std::fmt;

/// Why a session could not start or finish.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SessionError {
    /// The session's configuration is inconsistent (two periods that
    /// disagree, a core configuration the core refuses). Exit code 2.
    Config(String),
    /// A real-time setting was refused under `policy = "enforce"`
    /// (SCHED_FIFO, mlockall, CPU affinity). Exit code 3.
    RealTime(String),
    /// The robot link could not be opened (no plant, no first state). Exit code 4.
    Robot(String),
    /// A thread could not be started or panicked. Exit code 1.
    Runtime(String),
}

impl SessionError {
    /// The process exit code of this kind of failure.
    pub fn exit_code(&self) -> i32 {
        match self {
            Self::Runtime(_) => 1,
            Self::Config(_) => 2,
            Self::RealTime(_) => 3,
            Self::Robot(_) => 4,
        }
    }
}

impl fmt::Display for SessionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Config(m) | Self::RealTime(m) | Self::Robot(m) | Self::Runtime(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for SessionError {}

impl From<rt_core::executor::ExecutorError> for SessionError {
    fn from(e: rt_core::executor::ExecutorError) -> Self {
        use rt_core::executor::ExecutorError as E;
        match e {
            E::Rt(_) => Self::RealTime(e.to_string()),
            E::InvalidPeriod(_) => Self::Config(e.to_string()),
            E::Spawn(_) | E::Panicked => Self::Runtime(e.to_string()),
        }
    }
}

/// Set-up failures of slots and threads are runtime failures.
impl From<&str> for SessionError {
    fn from(m: &str) -> Self {
        Self::Runtime(m.into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt_core::executor::ExecutorError;

    #[test]
    fn each_kind_has_its_exit_code() {
        assert_eq!(SessionError::Config("x".into()).exit_code(), 2);
        assert_eq!(SessionError::RealTime("x".into()).exit_code(), 3);
        assert_eq!(SessionError::Robot("x".into()).exit_code(), 4);
        assert_eq!(SessionError::Runtime("x".into()).exit_code(), 1);
        assert_eq!(SessionError::from(ExecutorError::InvalidPeriod(5)).exit_code(), 2);
        assert_eq!(SessionError::from(ExecutorError::Panicked).exit_code(), 1);
        let e = SessionError::from(ExecutorError::InvalidPeriod(5));
        assert!(e.to_string().contains("5 ns"), "{e}");
    }
}
