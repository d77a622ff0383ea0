//! The fixed-rate executor, its real-time set-up and the watchdog
//! (rt-core's `std` feature): period accuracy, missed-period skipping without
//! catch-up bursts, histogram percentiles, Enforce/Warn policies, heartbeat
//! stalls, and that the executor's own loop allocates nothing.
//!
//! The timing tests take a process-wide lock so they do not disturb each
//! other on a 2-core machine, and ask for SCHED_FIFO under `Warn` (applied
//! where permitted, a warning elsewhere).

use rt_core::executor::{
    monotonic_ns, CycleInfo, Executor, ExecutorConfig, ExecutorError, TimingHistogram, BUCKETS, BUCKET_NS,
};
use rt_core::rt_setup::{current_scheduling, RtPolicy, RtSettings};
use rt_core::watchdog::{Watchdog, WatchdogConfig};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

const MS: u64 = 1_000_000;

// Counts allocations made on threads that switched counting on (the executor
// thread, from its first cycle to its last).
struct Counting;
thread_local! {
    static COUNT_HERE: Cell<bool> = const { Cell::new(false) };
}
static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNT_HERE.with(Cell::get) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if COUNT_HERE.with(Cell::get) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// SCHED_FIFO where permitted (a warning where not).
fn fifo(priority: i32) -> RtSettings {
    RtSettings { fifo_priority: Some(priority), policy: RtPolicy::Warn, ..RtSettings::none() }
}

fn busy_until(t_ns: u64) {
    while monotonic_ns() < t_ns {
        std::hint::spin_loop();
    }
}

#[test]
fn thousand_cycles_at_one_ms_take_one_second() {
    let _g = serial();
    const N: u64 = 1000;
    let t0 = std::time::Instant::now();
    let ex = Executor::spawn(&ExecutorConfig::with_rt(fifo(50)), |i: &CycleInfo| i.index < N - 1).unwrap();
    while !ex.is_finished() {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let wall = t0.elapsed().as_secs_f64();
    let stats = ex.stats();
    let _ = ex.join().unwrap();
    assert_eq!(stats.cycles, N);
    // Shared VMs stall now and then; each stall shows up as missed periods.
    assert!(stats.missed_periods < N / 3, "{} periods missed in 1 s of an empty cycle", stats.missed_periods);
    // First deadline one period after set-up, then 999 more periods plus any skipped ones.
    let expected = (N + stats.missed_periods) as f64 * 1e-3;
    assert!(wall > expected - 0.002 && wall < expected + 0.5, "1000 cycles at 1 ms took {wall} s, expected {expected}");
}

#[test]
fn deadlines_are_exact_multiples_and_jitter_is_small() {
    let _g = serial();
    const N: usize = 1000;
    let (tx, rx) = std::sync::mpsc::channel();
    let cycle = {
        let mut sched = vec![0u64; N];
        let mut woke = vec![0u64; N];
        let mut missed = vec![0u64; N];
        let mut tx = Some(tx);
        move |i: &CycleInfo| {
            let k = i.index as usize;
            sched[k] = i.scheduled_ns;
            woke[k] = i.woke_ns;
            missed[k] = i.missed_before;
            if k == N - 1 {
                // After the measured cycles: hand the records over (allocation is fine here).
                let _ = tx.take().unwrap().send((sched.clone(), woke.clone(), missed.clone()));
                return false;
            }
            true
        }
    };
    let ex = Executor::spawn(&ExecutorConfig::with_rt(fifo(50)), cycle).unwrap();
    let (sched, woke, missed) = rx.recv().unwrap();
    let _ = ex.join().unwrap();
    let total_missed: u64 = missed.iter().sum();
    for k in 1..N {
        assert_eq!(sched[k] - sched[k - 1], (missed[k] + 1) * MS, "deadline {k} is not on the 1 ms grid");
        assert!(woke[k] >= sched[k], "woke before the deadline at {k}");
    }
    let span = sched[N - 1] - sched[0];
    assert_eq!(span, (N as u64 - 1 + total_missed) * MS);
    // Shared VMs stall now and then; each stall shows up as missed periods.
    assert!(total_missed < N as u64 / 3, "{total_missed} periods missed in 1 s of an empty cycle");
    let mut jitter: Vec<u64> = (0..N).map(|k| woke[k] - sched[k]).collect();
    jitter.sort_unstable();
    assert!(jitter[N / 2] < 200_000, "median wake-up jitter {} ns", jitter[N / 2]);
}

#[test]
fn an_overrun_of_three_and_a_half_periods_skips_three_without_a_burst() {
    let _g = serial();
    const N: usize = 40;
    const OVERRUN_AT: usize = 10;
    let (tx, rx) = std::sync::mpsc::channel();
    let cycle = {
        let mut rec = vec![(0u64, 0u64, 0u64, 0u64); N]; // scheduled, woke, end, missed_before
        let mut tx = Some(tx);
        move |i: &CycleInfo| {
            let k = i.index as usize;
            if k == OVERRUN_AT {
                // 3.5 ms counted from the deadline: ends between deadlines +3 and +4.
                busy_until(i.scheduled_ns + 3_500_000);
            }
            rec[k] = (i.scheduled_ns, i.woke_ns, monotonic_ns(), i.missed_before);
            if k == N - 1 {
                let _ = tx.take().unwrap().send(rec.clone());
                return false;
            }
            true
        }
    };
    let ex = Executor::spawn(&ExecutorConfig::with_rt(fifo(50)), cycle).unwrap();
    let rec = rx.recv().unwrap();
    let stats = ex.stats();
    let _ = ex.join().unwrap();
    let (s10, _, e10, _) = rec[OVERRUN_AT];
    let (s11, w11, _, m11) = rec[OVERRUN_AT + 1];
    assert_eq!(m11, 3, "cycle after the overrun must report 3 skipped periods");
    assert_eq!(s11, s10 + 4 * MS, "resumes at the first future deadline");
    assert!(s11 > e10, "next deadline must lie after the overrunning cycle's end");
    assert!(w11 >= s11);
    let others: u64 = rec.iter().enumerate().filter(|(k, _)| *k != OVERRUN_AT + 1).map(|(_, r)| r.3).sum();
    assert_eq!(stats.missed_periods, 3 + others);
    assert!(others < 20, "{others} periods missed apart from the overrun");
    // No catch-up: every cycle after the overrun starts on its own deadline,
    // after the previous one ended, and no two starts are closer than half a
    // period unless the first of them woke late itself (the machine's jitter,
    // not a catch-up).
    for k in OVERRUN_AT + 1..N {
        let (s, w, _, m) = rec[k];
        let (sp, wp, ep, _) = rec[k - 1];
        assert_eq!(s - sp, (m + 1) * MS, "cycle {k} off the grid");
        assert!(s > ep, "cycle {k} was scheduled before cycle {} ended", k - 1);
        assert!(w - wp >= MS / 2 || wp - sp > MS / 2, "cycles {} and {k} started {} ns apart (a burst)", k - 1, w - wp);
    }
    assert!(stats.compute.max_ns >= 3_400_000, "{:?}", stats.compute);
}

#[test]
fn histogram_percentiles_from_known_samples() {
    let h = Box::new(TimingHistogram::new());
    assert_eq!(h.summary().count, 0);
    assert_eq!(h.percentile(0.99), 0);
    // 1, 2, ..., 1000 us.
    for us in 1..=1000u64 {
        h.record(us * 1000);
    }
    let s = h.summary();
    assert_eq!(s.count, 1000);
    assert_eq!(s.max_ns, 1_000_000);
    assert_eq!(s.mean_ns, 500_500);
    assert_eq!(s.overflow, 0);
    // The upper edge of the bucket holding the sample: within 1 us above it.
    let within = |got: u64, want: u64| got >= want && got < want + BUCKET_NS;
    assert!(within(s.p50_ns, 500_000), "p50 {}", s.p50_ns);
    assert!(within(s.p99_ns, 990_000), "p99 {}", s.p99_ns);
    assert!(within(s.p999_ns, 999_000), "p99.9 {}", s.p999_ns);
    assert_eq!(h.percentile(1.0), 1_000_000, "p100 is the max");
    assert!(within(h.percentile(0.0), 1_000));
    // Ten samples past 2 ms: p99.9 and above fall in the overflow bucket -> the max.
    for k in 0..10u64 {
        h.record(5_000_000 + k);
    }
    let s = h.summary();
    assert_eq!(s.count, 1010);
    assert_eq!(s.overflow, 10);
    assert_eq!(s.max_ns, 5_000_009);
    assert_eq!(s.p999_ns, 5_000_009);
    assert!(within(s.p50_ns, 505_000), "p50 {}", s.p50_ns);
    assert!(within(s.p99_ns, 1_000_000), "p99 {}", s.p99_ns);
    // Sub-microsecond samples go to bucket 0, whose edge is capped by the max.
    let h2 = TimingHistogram::new();
    h2.record(300);
    h2.record(700);
    assert_eq!(h2.summary().p50_ns, 700);
    assert_eq!(BUCKETS as u64 * BUCKET_NS, 2 * MS);
}

#[test]
fn stats_and_heartbeat_are_readable_while_running() {
    let _g = serial();
    let ex = Executor::spawn(&ExecutorConfig::with_rt(fifo(50)), |_: &CycleInfo| true).unwrap();
    let mut last = 0;
    for _ in 0..20 {
        std::thread::sleep(std::time::Duration::from_millis(10));
        let s = ex.stats();
        assert!(s.cycles >= last);
        // The loop records jitter, then compute: a snapshot may fall between the two.
        assert!(s.jitter.count.abs_diff(s.compute.count) <= 1, "{} vs {}", s.jitter.count, s.compute.count);
        assert!(s.cycles.abs_diff(s.jitter.count) <= 1);
        last = s.cycles;
    }
    assert!(last >= 150, "only {last} cycles in 200 ms");
    ex.stop();
    let _ = ex.join().unwrap();
}

#[test]
fn the_executor_loop_allocates_nothing() {
    let _g = serial();
    const LAST: u64 = 2000;
    let cycle = |i: &CycleInfo| {
        if i.index == 0 {
            COUNT_HERE.with(|c| c.set(true));
        }
        if i.index == LAST {
            COUNT_HERE.with(|c| c.set(false));
            return false;
        }
        true
    };
    let before = ALLOCS.load(Ordering::SeqCst);
    let ex = Executor::spawn(&ExecutorConfig::with_rt(fifo(50)), cycle).unwrap();
    let _ = ex.join().unwrap();
    assert_eq!(ALLOCS.load(Ordering::SeqCst) - before, 0, "the executor loop allocated");
}

#[test]
fn invalid_priority_fails_under_enforce_and_warns_under_warn() {
    let bad = RtSettings { fifo_priority: Some(1000), policy: RtPolicy::Enforce, ..RtSettings::none() };
    let err = match Executor::spawn(&ExecutorConfig::with_rt(bad.clone()), |_: &CycleInfo| false) {
        Err(ExecutorError::Rt(e)) => e,
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("priority 1000 was accepted"),
    };
    let msg = err.to_string();
    assert!(msg.starts_with("SCHED_FIFO priority 1000: Invalid argument (EINVAL): "), "{msg}");
    assert!(msg.contains("1..=99"), "the fix names the range: {msg}");

    let warn = RtSettings { policy: RtPolicy::Warn, ..bad };
    let ex = Executor::spawn(&ExecutorConfig::with_rt(warn), |i: &CycleInfo| i.index < 5).unwrap();
    let report = ex.rt_report().clone();
    let _ = ex.join().unwrap();
    assert_eq!(report.fifo_priority, None);
    assert_eq!(report.warnings.len(), 1);
    assert!(report.warnings[0].starts_with("SCHED_FIFO priority 1000"), "{:?}", report.warnings);

    assert!(matches!(
        Executor::spawn(&ExecutorConfig { period_ns: 5_000, ..ExecutorConfig::default() }, |_: &CycleInfo| false),
        Err(ExecutorError::InvalidPeriod(5_000))
    ));
}

#[test]
fn full_realtime_settings_apply_or_warn_and_the_report_tells_the_truth() {
    let _g = serial();
    let rt = RtSettings::realtime(80, RtPolicy::Warn);
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    let ex = Executor::spawn(&ExecutorConfig::with_rt(rt), move |_: &CycleInfo| {
        let _ = tx.try_send(current_scheduling());
        false
    })
    .unwrap();
    let report = ex.rt_report().clone();
    let _ = ex.join().unwrap();
    let (policy, prio) = rx.recv().unwrap();
    eprintln!("realtime(80, Warn) here: {report:?}");
    match report.fifo_priority {
        Some(p) => assert_eq!((policy, prio), (libc_sched_fifo(), p)),
        None => assert!(report.warnings.iter().any(|w| w.starts_with("SCHED_FIFO priority 80: ")), "{report:?}"),
    }
    assert!(report.memory_locked || report.warnings.iter().any(|w| w.starts_with("mlockall")), "{report:?}");
    assert!(report.stack_prefaulted_kib == 256 || report.warnings.iter().any(|w| w.starts_with("stack prefault")));
}

/// SCHED_FIFO's value on Linux (1), without a libc dependency here.
fn libc_sched_fifo() -> i32 {
    1
}

#[test]
fn a_30_ms_stall_trips_the_watchdog_once_within_the_bound() {
    let _g = serial();
    const STALL_AT: u64 = 100;
    let stall_start = Arc::new(AtomicU64::new(0));
    let ss = stall_start.clone();
    let ex = Executor::spawn(&ExecutorConfig::with_rt(fifo(50)), move |i: &CycleInfo| {
        if i.index == STALL_AT {
            ss.store(monotonic_ns(), Ordering::SeqCst);
            std::thread::sleep(std::time::Duration::from_millis(30));
        }
        i.index < STALL_AT + 100
    })
    .unwrap();
    let fired_at = Arc::new(AtomicU64::new(0));
    let fired_count = Arc::new(AtomicU64::new(0));
    let (fa, fc) = (fired_at.clone(), fired_count.clone());
    let cfg = WatchdogConfig { period_ns: MS, stall_periods: 10, rt: fifo(60) };
    let wd = Watchdog::spawn(ex.heartbeat_time(), &cfg, move || {
        fa.store(monotonic_ns(), Ordering::SeqCst);
        fc.fetch_add(1, Ordering::SeqCst);
    })
    .unwrap();
    let _ = ex.join().unwrap();
    assert!(wd.faulted());
    let flag = wd.fault_flag();
    wd.stop();
    assert!(flag.load(Ordering::SeqCst), "the fault stays latched");
    assert_eq!(fired_count.load(Ordering::SeqCst), 1, "the stop action runs exactly once");
    let latency = fired_at.load(Ordering::SeqCst) - stall_start.load(Ordering::SeqCst);
    // Last beat ~1 ms before the stall began; fires at the first check more
    // than 10 ms after it (plus wake-up jitter), and in any case before the
    // stall ends.
    assert!((9 * MS..25 * MS).contains(&latency), "watchdog fired {} us after the stall began", latency / 1000);
}

#[test]
fn a_healthy_loop_never_trips_the_watchdog_and_the_action_can_stop_the_executor() {
    let _g = serial();
    let ex = Executor::spawn(&ExecutorConfig::with_rt(fifo(50)), |_: &CycleInfo| {
        busy_until(monotonic_ns() + 50_000); // 50 us of work
        true
    })
    .unwrap();
    let stop = ex.stop_signal();
    // 50 periods: shared CI VMs stall a single vCPU for 10-20 ms now and then
    // (cyclictest sees it too); a real deployment uses ~10.
    let cfg = WatchdogConfig { period_ns: MS, stall_periods: 50, rt: fifo(60) };
    let wd = Watchdog::spawn(ex.heartbeat_time(), &cfg, move || stop.stop()).unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    assert!(!wd.faulted(), "a healthy loop tripped the watchdog");
    assert!(!ex.is_finished());
    let cycles = ex.heartbeat();
    assert!(cycles >= 1300, "{cycles} cycles in 1.5 s");
    wd.stop();
    ex.stop();
    let _ = ex.join().unwrap();
}

#[test]
fn the_watchdog_stop_action_stops_a_hung_executor() {
    let _g = serial();
    let ex = Executor::spawn(&ExecutorConfig::with_rt(fifo(50)), |i: &CycleInfo| {
        if i.index == 20 {
            std::thread::sleep(std::time::Duration::from_millis(40));
        }
        true
    })
    .unwrap();
    let stop = ex.stop_signal();
    let wd = Watchdog::spawn(ex.heartbeat_time(), &WatchdogConfig::default(), move || stop.stop()).unwrap();
    let t0 = std::time::Instant::now();
    let _ = ex.join().unwrap(); // returns only because the watchdog stopped it
    assert!(t0.elapsed().as_millis() < 1000);
    assert!(wd.faulted());
    wd.stop();
}

/// `Cycle::prepare` runs once, on the executor's thread, before `spawn`
/// returns (so before a watchdog started after `spawn` can judge the
/// heartbeat), and the cycles follow it; an external clock never sleeps.
#[test]
fn prepare_runs_on_the_executor_thread_before_spawn_returns_and_an_external_clock_does_not_sleep() {
    let _g = serial();
    struct Prepared {
        prepared_on: Arc<Mutex<Option<String>>>,
        prepared_at_ns: Arc<AtomicU64>,
        cycles: u64,
    }
    impl rt_core::executor::Cycle for Prepared {
        fn prepare(&mut self) {
            // A slow set-up (the FCI motion's TCP exchange on a real robot).
            std::thread::sleep(std::time::Duration::from_millis(30));
            *self.prepared_on.lock().unwrap() = std::thread::current().name().map(str::to_string);
            self.prepared_at_ns.store(monotonic_ns(), Ordering::SeqCst);
        }
        fn cycle(&mut self, _info: &CycleInfo) -> bool {
            self.cycles += 1;
            self.cycles < 200
        }
    }
    let on = Arc::new(Mutex::new(None));
    let at = Arc::new(AtomicU64::new(0));
    let cfg = ExecutorConfig { clock: rt_core::executor::LoopClock::External, ..ExecutorConfig::default() };
    let t0 = monotonic_ns();
    let h = Executor::spawn(&cfg, Prepared { prepared_on: on.clone(), prepared_at_ns: at.clone(), cycles: 0 }).unwrap();
    let returned = monotonic_ns();
    assert!(
        at.load(Ordering::SeqCst) != 0 && at.load(Ordering::SeqCst) <= returned,
        "prepare had not run when spawn returned"
    );
    assert_eq!(on.lock().unwrap().as_deref(), Some("rt-executor"));
    let c = h.join().unwrap();
    assert_eq!(c.cycles, 200);
    // 200 cycles with an external clock and nothing to wait for: no 1 ms
    // sleeps (230 ms in all at a 1 ms timer), just the 30 ms set-up and the
    // cycles; 100 ms of slack for this shared VM's stalls (tens of ms seen).
    let total_ms = (monotonic_ns() - t0) as f64 / 1e6;
    assert!(total_ms < 30.0 + 100.0, "{total_ms} ms");
}
