//! A heartbeat watchdog (feature `std`, Linux only): a separate thread that
//! wakes every period and judges the **elapsed monotonic time** since the
//! watched loop's last heartbeat (its time stamp,
//! [`crate::executor::ExecutorHandle::heartbeat_time`]); when that exceeds
//! `stall_periods` periods it calls a stop action exactly once and latches
//! a fault flag. Judging time, not its own wake-ups, means a stall of the
//! whole process (the watchdog stalled too) is seen at the first check
//! after it resumes.
//!
//! # Real-time contract
//!
//! * [`Watchdog::spawn`] is **not real-time** (spawns a thread, applies its
//!   optional [`RtSettings`]).
//! * Its loop sleeps on absolute deadlines ([`sleep_until_ns`]) and does one
//!   atomic load per check: no allocation, no lock. The stop action runs on
//!   the watchdog thread, once; it should itself be bounded (e.g. command the
//!   robot adapter to stop, or [`crate::executor::StopSignal::stop`]).
//! * The fault flag is readable from any thread, wait-free.
//! * Detection latency: the stop action fires between `stall_periods` and
//!   `stall_periods + 1` watchdog periods after the last heartbeat (plus the
//!   watchdog's own wake-up jitter). Before the first heartbeat, time counts
//!   from the watchdog's start, so spawn it after the executor (whose first
//!   beat comes one period after its set-up). Give the watchdog a higher
//!   SCHED_FIFO priority than the loop it watches, or another core, so a
//!   runaway loop cannot starve it. A stall of the whole process cannot be
//!   caught while it lasts (nothing runs); the loop itself should also check
//!   its own gap between cycles when it resumes (the runtime's cycle does).

use crate::executor::{monotonic_ns, sleep_until_ns};
use crate::rt_setup::{self, RtError, RtSettings};
use core::fmt;
use core::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::boxed::Box;
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;

/// How a watchdog checks. Plain data.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WatchdogConfig {
    /// Time between checks, ns (default 1 ms; at least 10 us).
    pub period_ns: u64,
    /// The longest time without a heartbeat that is tolerated, in periods:
    /// more than `stall_periods * period_ns` since the last heartbeat is a
    /// stall (default 10).
    pub stall_periods: u32,
    /// Real-time settings of the watchdog thread (default: none). Give it a
    /// higher priority than the watched loop.
    pub rt: RtSettings,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        Self { period_ns: 1_000_000, stall_periods: 10, rt: RtSettings::none() }
    }
}

/// Why a watchdog could not start.
#[derive(Debug)]
pub enum WatchdogError {
    /// A real-time setting failed under [`crate::rt_setup::RtPolicy::Enforce`].
    Rt(RtError),
    /// `period_ns` below 10 us or `stall_periods` of 0.
    InvalidConfig(&'static str),
    /// The thread could not be spawned (or died during set-up).
    Spawn(std::io::Error),
}

impl fmt::Display for WatchdogError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Rt(e) => write!(f, "watchdog real-time set-up failed: {e}"),
            Self::InvalidConfig(what) => write!(f, "invalid watchdog configuration: {what}"),
            Self::Spawn(e) => write!(f, "cannot spawn the watchdog thread: {e}"),
        }
    }
}

impl std::error::Error for WatchdogError {}

/// The watchdog; see the [module docs](self).
pub struct Watchdog;

impl Watchdog {
    /// Start watching `heartbeat_ns`: the [`monotonic_ns`] time of the
    /// watched loop's last heartbeat (0: none yet), e.g.
    /// [`crate::executor::ExecutorHandle::heartbeat_time`]. `on_stall` is
    /// called once, on the watchdog thread, at the first stall, after the
    /// fault is latched; the thread then exits. **Not real-time.**
    pub fn spawn<F: FnMut() + Send + 'static>(
        heartbeat_ns: Arc<AtomicU64>,
        config: &WatchdogConfig,
        on_stall: F,
    ) -> Result<WatchdogHandle, WatchdogError> {
        if config.period_ns < 10_000 {
            return Err(WatchdogError::InvalidConfig("period_ns must be at least 10 us"));
        }
        if config.stall_periods == 0 {
            return Err(WatchdogError::InvalidConfig("stall_periods must be at least 1"));
        }
        let fault = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let (period, stall_periods, rt) = (config.period_ns, config.stall_periods, config.rt.clone());
        let (f2, s2) = (fault.clone(), stop.clone());
        let mut action: Box<F> = Box::new(on_stall);
        let (tx, rx) = mpsc::sync_channel::<Result<(), RtError>>(1);
        let thread = std::thread::Builder::new()
            .name("rt-watchdog".into())
            .spawn(move || {
                let r = rt_setup::apply(&rt).map(drop);
                let ok = r.is_ok();
                let _ = tx.send(r);
                drop(tx);
                if ok {
                    watch(&heartbeat_ns, period, stall_periods, &f2, &s2, &mut *action);
                }
            })
            .map_err(WatchdogError::Spawn)?;
        match rx.recv() {
            Ok(Ok(())) => Ok(WatchdogHandle { thread: Some(thread), fault, stop }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(WatchdogError::Rt(e))
            }
            Err(_) => {
                let _ = thread.join();
                Err(WatchdogError::Spawn(std::io::Error::other("the watchdog thread died during set-up")))
            }
        }
    }
}

/// The loop: no allocation, no lock.
fn watch(
    heartbeat_ns: &AtomicU64,
    period: u64,
    stall_periods: u32,
    fault: &AtomicBool,
    stop: &AtomicBool,
    action: &mut dyn FnMut(),
) {
    let start = monotonic_ns();
    let bound = period.saturating_mul(stall_periods as u64);
    let mut next = start + period;
    while !stop.load(Ordering::Acquire) {
        sleep_until_ns(next);
        next += period;
        let now = monotonic_ns();
        if now >= next {
            // The watchdog itself was late: skip to the next future deadline.
            next += (now - next) / period * period + period;
        }
        // Elapsed time since the last beat (or since the start, before one).
        let beat = heartbeat_ns.load(Ordering::Acquire).max(start);
        if now.saturating_sub(beat) > bound {
            fault.store(true, Ordering::Release);
            action();
            return;
        }
    }
}

/// A running watchdog. Dropping it stops it like [`stop`](Self::stop).
pub struct WatchdogHandle {
    thread: Option<JoinHandle<()>>,
    fault: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
}

impl WatchdogHandle {
    /// Whether a stall was detected (latched: it never clears). Wait-free.
    pub fn faulted(&self) -> bool {
        self.fault.load(Ordering::Acquire)
    }

    /// The latched fault flag, to hand to other threads. Not real-time
    /// (clones an `Arc`); reading it is wait-free.
    pub fn fault_flag(&self) -> Arc<AtomicBool> {
        self.fault.clone()
    }

    /// Stop watching and join the thread (returns within one period).
    /// **Blocks**; not real-time.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for WatchdogHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}
