//! The monotonic clock the optimizers read for their time budget, and the
//! clock that never advances (deterministic runs and tests). The recording
//! and replaying clocks of a recording are in [`crate::telemetry`].

/// A monotonic clock for the time budget.
pub trait Clock {
    /// Nanoseconds since an arbitrary origin. Implementations used on the
    /// real-time path must be wait-free, O(1) and allocation-free.
    fn now_ns(&self) -> u64;
}

/// A clock that never advances: no time budget (deterministic runs, tests).
pub struct NoClock;
impl Clock for NoClock {
    /// Always 0. Wait-free, O(1), no allocation.
    fn now_ns(&self) -> u64 {
        0
    }
}
