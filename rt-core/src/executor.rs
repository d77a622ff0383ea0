//! The fixed-rate executor (feature `std`, Linux only): one thread that runs a
//! user [`Cycle`] every period on absolute deadlines of `CLOCK_MONOTONIC`.
//!
//! # Real-time contract
//!
//! * Set-up ([`Executor::spawn`]) is **not real-time**: it spawns the thread,
//!   applies the [`RtSettings`] on it ([`crate::rt_setup::apply`]), allocates
//!   the shared statistics and boxes the cycle, all before the first cycle.
//! * The loop itself allocates nothing, formats nothing and takes no lock: per
//!   cycle it makes one `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` (
//!   restarted on `EINTR`), reads the clock twice (vDSO), calls the cycle and
//!   does a bounded number of atomic operations.
//! * Deadlines are `start + k * period`. When a cycle ends at or after the
//!   next deadline, the deadlines that have already passed are counted as
//!   [`ExecutorStats::missed_periods`] and skipped: the loop resumes at the
//!   first deadline still in the future, and never runs cycles back to back to
//!   catch up. The cycle sees the skip in [`CycleInfo::missed_before`].
//! * Readers on other threads ([`ExecutorHandle::stats`],
//!   [`ExecutorHandle::heartbeat`]) only load atomics, so they never block or
//!   slow the loop.

use crate::rt_setup::{self, RtError, RtReport, RtSettings};
use core::fmt;
use core::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::boxed::Box;
use std::string::String;
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;

/// Nanoseconds of `CLOCK_MONOTONIC`. Wait-free (a vDSO read, no system call
/// on x86_64 and aarch64), no allocation.
#[inline]
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleep until `CLOCK_MONOTONIC` reaches `deadline_ns` with an absolute-time
/// `clock_nanosleep`, restarted on `EINTR` (the deadline does not drift).
/// Returns at once for a deadline in the past. Blocks by design (it is the
/// loop's only wait); no allocation.
#[inline]
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec { tv_sec: (deadline_ns / 1_000_000_000) as _, tv_nsec: (deadline_ns % 1_000_000_000) as _ };
    loop {
        // SAFETY: `ts` is a valid timespec; the remainder pointer may be null with TIMER_ABSTIME.
        let rc =
            unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, core::ptr::null_mut()) };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Width of one histogram bucket, ns (1 us).
pub const BUCKET_NS: u64 = 1_000;
/// Buckets below the overflow bucket: they cover `0..BUCKETS * BUCKET_NS`
/// (0 to 2 ms); larger samples go to one overflow bucket.
pub const BUCKETS: usize = 2_000;

/// A histogram of durations in 1 us buckets from 0 to 2 ms plus an overflow
/// bucket, with count, sum and max, all atomic. Fixed size (about 16 KiB), no
/// allocation after construction.
///
/// Recording ([`record`](Self::record)) is wait-free for a single recording
/// thread (readers only load, so they never make it retry); reading
/// ([`percentile`](Self::percentile), [`summary`](Self::summary)) is
/// lock-free, O([`BUCKETS`]), and may run on any thread while the recorder
/// runs (a read taken mid-record can be off by that one sample).
pub struct TimingHistogram {
    buckets: [AtomicU64; BUCKETS + 1],
    count: AtomicU64,
    sum_ns: AtomicU64,
    max_ns: AtomicU64,
}

/// What a [`TimingHistogram`] holds, in ns. Percentiles are the upper edge of
/// the 1 us bucket holding them (never above `max_ns`), so the true value is
/// within 1 us below; a percentile in the overflow bucket (>= 2 ms) is `max_ns`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HistogramSummary {
    /// Samples.
    pub count: u64,
    /// Mean, ns (0 without samples).
    pub mean_ns: u64,
    /// Median, ns.
    pub p50_ns: u64,
    /// 99th percentile, ns.
    pub p99_ns: u64,
    /// 99.9th percentile, ns.
    pub p999_ns: u64,
    /// Largest sample, ns (exact).
    pub max_ns: u64,
    /// Samples at or above 2 ms (the overflow bucket).
    pub overflow: u64,
}

impl Default for TimingHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl TimingHistogram {
    /// An empty histogram. No allocation (it is returned by value; box it to
    /// keep it off the stack). Not real-time only in that it is 16 KiB to zero.
    pub const fn new() -> Self {
        Self {
            buckets: [const { AtomicU64::new(0) }; BUCKETS + 1],
            count: AtomicU64::new(0),
            sum_ns: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
        }
    }

    /// Add one sample of `ns`. Wait-free for a single recording thread,
    /// no allocation.
    #[inline]
    pub fn record(&self, ns: u64) {
        let b = ((ns / BUCKET_NS) as usize).min(BUCKETS);
        self.buckets[b].fetch_add(1, Ordering::Relaxed);
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
        self.max_ns.fetch_max(ns, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Release);
    }

    /// Samples recorded. Wait-free.
    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Acquire)
    }

    /// Largest sample, ns (0 without samples). Wait-free.
    pub fn max_ns(&self) -> u64 {
        self.max_ns.load(Ordering::Relaxed)
    }

    /// The `q`-quantile (`q` in 0..=1, e.g. 0.99), ns: the upper edge of the
    /// bucket holding the sample of rank `ceil(q * count)`, capped at the max;
    /// `max_ns` when it lies in the overflow bucket; 0 without samples.
    /// Lock-free, O(BUCKETS), no allocation.
    pub fn percentile(&self, q: f64) -> u64 {
        let mut counts = [0u64; BUCKETS + 1];
        let total = self.load_buckets(&mut counts);
        Self::percentile_of(&counts, total, q, self.max_ns())
    }

    /// Count, mean, p50/p99/p99.9 and max in one pass over the buckets.
    /// Lock-free, O(BUCKETS), no allocation (16 KiB of stack).
    pub fn summary(&self) -> HistogramSummary {
        let mut counts = [0u64; BUCKETS + 1];
        let total = self.load_buckets(&mut counts);
        let max = self.max_ns();
        let sum = self.sum_ns.load(Ordering::Relaxed);
        HistogramSummary {
            count: total,
            mean_ns: sum.checked_div(total).unwrap_or(0),
            p50_ns: Self::percentile_of(&counts, total, 0.50, max),
            p99_ns: Self::percentile_of(&counts, total, 0.99, max),
            p999_ns: Self::percentile_of(&counts, total, 0.999, max),
            max_ns: max,
            overflow: counts[BUCKETS],
        }
    }

    fn load_buckets(&self, out: &mut [u64; BUCKETS + 1]) -> u64 {
        let mut total = 0;
        for (o, b) in out.iter_mut().zip(&self.buckets) {
            *o = b.load(Ordering::Relaxed);
            total += *o;
        }
        total
    }

    fn percentile_of(counts: &[u64; BUCKETS + 1], total: u64, q: f64, max: u64) -> u64 {
        if total == 0 {
            return 0;
        }
        let q = if q.is_nan() { 1.0 } else { q.clamp(0.0, 1.0) };
        let rank = ((q * total as f64).ceil() as u64).clamp(1, total);
        let mut seen = 0;
        for (b, &c) in counts.iter().enumerate().take(BUCKETS) {
            seen += c;
            if seen >= rank {
                return ((b as u64 + 1) * BUCKET_NS - 1).min(max);
            }
        }
        max
    }
}

/// What one cycle is told. All times are `CLOCK_MONOTONIC` ns
/// ([`monotonic_ns`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CycleInfo {
    /// 0 for the first cycle, then +1 per cycle run (skipped periods do not
    /// count).
    pub index: u64,
    /// The deadline this cycle was scheduled for.
    pub scheduled_ns: u64,
    /// When the thread woke for it (`woke_ns - scheduled_ns` is the wake-up
    /// jitter).
    pub woke_ns: u64,
    /// Periods skipped right before this cycle because the previous one
    /// overran them (0 normally); the time since the previous cycle's deadline
    /// is `(missed_before + 1) * period`.
    pub missed_before: u64,
}

/// The work the executor runs every period.
///
/// Its contract is the loop's: `cycle` must be bounded, allocate nothing and
/// take no lock that a non-real-time thread can hold. Closures
/// `FnMut(&CycleInfo) -> bool + Send + 'static` implement it.
pub trait Cycle: Send + 'static {
    /// Run one cycle; return `false` to stop the executor after it.
    fn cycle(&mut self, info: &CycleInfo) -> bool;
    /// Once, on the executor's thread, after the real-time settings and
    /// before [`Executor::spawn`] returns (so before anything watches the
    /// heartbeat): set-up that must happen on this thread (FCI: starting
    /// the robot's motion). Not real-time.
    fn prepare(&mut self) {}
}

impl<F: FnMut(&CycleInfo) -> bool + Send + 'static> Cycle for F {
    fn cycle(&mut self, info: &CycleInfo) -> bool {
        self(info)
    }
}

/// How to run an executor. Plain data.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ExecutorConfig {
    /// The period, ns (default 1 ms). Must be at least 10 us.
    pub period_ns: u64,
    /// Real-time settings applied on the executor thread before the first
    /// cycle (default: none).
    pub rt: RtSettings,
    /// The thread's stack, KiB (default 1024). The cycle object itself is
    /// boxed, so only the cycle's locals live here.
    pub stack_kib: usize,
    /// The thread's name (default `"rt-executor"`; Linux keeps 15 bytes).
    pub thread_name: String,
    /// What starts each cycle (default [`LoopClock::Timer`]).
    pub clock: LoopClock,
}

/// What starts each cycle.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LoopClock {
    /// An absolute-time sleep to the next deadline, every `period_ns`.
    #[default]
    Timer,
    /// The cycle itself: it waits inside [`Cycle::cycle`] for its own
    /// clock (the robot's state packet, with FCI), so the executor does not
    /// sleep. `scheduled_ns` is then the previous cycle's start plus one
    /// period, `woke_ns` the time the executor called the cycle, and missed
    /// periods are the clock's to count.
    External,
}

impl Default for ExecutorConfig {
    fn default() -> Self {
        Self {
            period_ns: 1_000_000,
            rt: RtSettings::none(),
            stack_kib: 1024,
            thread_name: "rt-executor".into(),
            clock: LoopClock::Timer,
        }
    }
}

impl ExecutorConfig {
    /// The default configuration with `rt` settings. Not real-time.
    pub fn with_rt(rt: RtSettings) -> Self {
        Self { rt, ..Self::default() }
    }
}

/// Why an executor could not start or finish.
#[derive(Debug)]
pub enum ExecutorError {
    /// A real-time setting failed under [`crate::rt_setup::RtPolicy::Enforce`].
    Rt(RtError),
    /// `period_ns` below 10 us.
    InvalidPeriod(u64),
    /// The thread could not be spawned.
    Spawn(std::io::Error),
    /// The thread panicked (in the cycle, or in set-up).
    Panicked,
}

impl fmt::Display for ExecutorError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Rt(e) => write!(f, "executor real-time set-up failed: {e}"),
            Self::InvalidPeriod(p) => write!(f, "executor period of {p} ns is below the 10 us minimum"),
            Self::Spawn(e) => write!(f, "cannot spawn the executor thread: {e}"),
            Self::Panicked => f.write_str("the executor thread panicked"),
        }
    }
}

impl std::error::Error for ExecutorError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Rt(e) => Some(e),
            Self::Spawn(e) => Some(e),
            _ => None,
        }
    }
}

/// A snapshot of an executor's counters, read while it runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ExecutorStats {
    /// Cycles run (the heartbeat).
    pub cycles: u64,
    /// Deadlines skipped because a cycle ended at or after them.
    pub missed_periods: u64,
    /// Wake-up jitter, `woke - scheduled`.
    pub jitter: HistogramSummary,
    /// Compute time of the cycle, `end - woke`.
    pub compute: HistogramSummary,
}

struct Shared {
    stop: AtomicBool,
    missed: AtomicU64,
    jitter: TimingHistogram,
    compute: TimingHistogram,
}

/// A clonable handle that asks an executor to stop (e.g. from a watchdog's
/// stop action). Wait-free.
#[derive(Clone)]
pub struct StopSignal(Arc<Shared>);

impl StopSignal {
    /// Ask the executor to stop; it finishes the cycle in progress and exits
    /// before the next one. Wait-free, no allocation.
    pub fn stop(&self) {
        self.0.stop.store(true, Ordering::Release);
    }
}

/// The fixed-rate executor; see the [module docs](self).
pub struct Executor;

impl Executor {
    /// Spawn the executor thread, apply `config.rt` on it, and start running
    /// `cycle` every `config.period_ns`, the first deadline one period after
    /// set-up. Returns once set-up is done (with its [`RtReport`]), or the
    /// error when a setting failed under `Enforce`. **Not real-time.**
    pub fn spawn<C: Cycle>(config: &ExecutorConfig, cycle: C) -> Result<ExecutorHandle<C>, ExecutorError> {
        let period = config.period_ns;
        if period < 10_000 {
            return Err(ExecutorError::InvalidPeriod(period));
        }
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            missed: AtomicU64::new(0),
            jitter: TimingHistogram::new(),
            compute: TimingHistogram::new(),
        });
        let heartbeat = Arc::new(AtomicU64::new(0));
        let beat_ns = Arc::new(AtomicU64::new(0));
        let (tx, rx) = mpsc::sync_channel::<Result<RtReport, RtError>>(1);
        let rt = config.rt.clone();
        let clock = config.clock;
        let mut boxed = Box::new(cycle);
        let (sh, hb, bt) = (shared.clone(), heartbeat.clone(), beat_ns.clone());
        let thread = std::thread::Builder::new()
            .name(config.thread_name.clone())
            .stack_size(config.stack_kib.max(64) * 1024)
            .spawn(move || {
                let report = rt_setup::apply(&rt);
                let ok = report.is_ok();
                if ok {
                    boxed.prepare();
                }
                let _ = tx.send(report);
                drop(tx);
                if ok {
                    run_loop(&mut *boxed, period, clock, &sh, &hb, &bt);
                }
                boxed
            })
            .map_err(ExecutorError::Spawn)?;
        match rx.recv() {
            Ok(Ok(rt_report)) => {
                Ok(ExecutorHandle { thread: Some(thread), shared, heartbeat, beat_ns, rt_report, period_ns: period })
            }
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(ExecutorError::Rt(e))
            }
            Err(_) => {
                let _ = thread.join();
                Err(ExecutorError::Panicked)
            }
        }
    }
}

/// The loop. No allocation, no formatting, no lock.
fn run_loop<C: Cycle + ?Sized>(
    cycle: &mut C,
    period: u64,
    clock: LoopClock,
    sh: &Shared,
    heartbeat: &AtomicU64,
    beat_ns: &AtomicU64,
) {
    let mut next = monotonic_ns() + period;
    let mut index = 0u64;
    let mut missed_before = 0u64;
    while !sh.stop.load(Ordering::Acquire) {
        if clock == LoopClock::Timer {
            sleep_until_ns(next);
        }
        let woke = monotonic_ns();
        let info = CycleInfo { index, scheduled_ns: next, woke_ns: woke, missed_before };
        let go_on = cycle.cycle(&info);
        let end = monotonic_ns();
        // With an external clock the cycle waited for it inside: its wake-up
        // and compute are its own to time (FCI: state received -> command sent).
        if clock == LoopClock::Timer {
            sh.jitter.record(woke.saturating_sub(next));
            sh.compute.record(end.saturating_sub(woke));
        }
        heartbeat.fetch_add(1, Ordering::Release);
        beat_ns.store(end.max(1), Ordering::Release);
        index += 1;
        if clock == LoopClock::External {
            next = end + period;
            missed_before = 0;
            if !go_on {
                break;
            }
            continue;
        }
        // The first deadline after this cycle's; every one already reached is skipped.
        let following = next + period;
        let missed = if end >= following { (end - following) / period + 1 } else { 0 };
        if missed > 0 {
            sh.missed.fetch_add(missed, Ordering::Relaxed);
        }
        next = following + missed * period;
        missed_before = missed;
        if !go_on {
            break;
        }
    }
}

/// The running executor. Dropping it stops and joins the thread (discarding
/// the cycle); [`join`](Self::join) returns the cycle instead.
pub struct ExecutorHandle<C: Cycle> {
    thread: Option<JoinHandle<Box<C>>>,
    shared: Arc<Shared>,
    heartbeat: Arc<AtomicU64>,
    beat_ns: Arc<AtomicU64>,
    rt_report: RtReport,
    period_ns: u64,
}

impl<C: Cycle> ExecutorHandle<C> {
    /// Counters and timing summaries so far. Lock-free (atomic loads only),
    /// O(BUCKETS), no allocation; meant for a monitoring thread, any rate.
    /// Not one consistent snapshot: the loop records a cycle's jitter, then
    /// its compute time, then its heartbeat, so the counts may differ by one.
    pub fn stats(&self) -> ExecutorStats {
        ExecutorStats {
            cycles: self.heartbeat(),
            missed_periods: self.shared.missed.load(Ordering::Relaxed),
            jitter: self.shared.jitter.summary(),
            compute: self.shared.compute.summary(),
        }
    }

    /// Wake-up jitter histogram (for other percentiles). Lock-free reads.
    pub fn jitter_histogram(&self) -> &TimingHistogram {
        &self.shared.jitter
    }

    /// Compute-time histogram. Lock-free reads.
    pub fn compute_histogram(&self) -> &TimingHistogram {
        &self.shared.compute
    }

    /// Cycles run so far; advances by one every cycle. Wait-free.
    pub fn heartbeat(&self) -> u64 {
        self.heartbeat.load(Ordering::Acquire)
    }

    /// The heartbeat counter itself. Not real-time (clones an `Arc`).
    pub fn heartbeat_counter(&self) -> Arc<AtomicU64> {
        self.heartbeat.clone()
    }

    /// When the last cycle ended, nanoseconds ([`monotonic_ns`]; 0: no cycle
    /// yet), stored after every cycle: what a [`crate::watchdog::Watchdog`]
    /// judges elapsed time against. Not real-time (clones an `Arc`);
    /// reading it is wait-free.
    pub fn heartbeat_time(&self) -> Arc<AtomicU64> {
        self.beat_ns.clone()
    }

    /// What the real-time set-up applied, and its warnings.
    pub fn rt_report(&self) -> &RtReport {
        &self.rt_report
    }

    /// The period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// A clonable stop signal for other threads. Not real-time (clones an `Arc`).
    pub fn stop_signal(&self) -> StopSignal {
        StopSignal(self.shared.clone())
    }

    /// Ask the loop to stop after the cycle in progress. Wait-free.
    pub fn stop(&self) {
        self.shared.stop.store(true, Ordering::Release);
    }

    /// Whether the thread has exited (stopped, the cycle returned `false`, or
    /// it panicked). Wait-free.
    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Wait for the thread to exit and return the cycle. Does not stop it:
    /// call [`stop`](Self::stop) first unless the cycle returns `false` by
    /// itself. **Blocks**; not real-time.
    pub fn join(mut self) -> Result<C, ExecutorError> {
        let t = self.thread.take().expect("joined once");
        t.join().map(|b| *b).map_err(|_| ExecutorError::Panicked)
    }
}

impl<C: Cycle> Drop for ExecutorHandle<C> {
    fn drop(&mut self) {
        if let Some(t) = self.thread.take() {
            self.stop();
            let _ = t.join();
        }
    }
}
