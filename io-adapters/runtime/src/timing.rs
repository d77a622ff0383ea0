//! Clocks, absolute-time sleeps and latency statistics for benchmarks and
//! tools. Not real-time itself (the statistics allocate); the real-time
//! executor lives in rt-core's `std` feature.

/// `CLOCK_MONOTONIC` in nanoseconds (the executor's own clock).
pub use rt_core::executor::monotonic_ns;

/// Sleep until the absolute `CLOCK_MONOTONIC` time `deadline_ns`
/// (`clock_nanosleep` with `TIMER_ABSTIME`, restarted on EINTR).
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; the remaining-time pointer may be null with TIMER_ABSTIME.
        let rc =
            unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
        if rc != libc::EINTR {
            break;
        }
    }
}

/// The monotonic clock as the solver's time-budget clock.
pub struct MonotonicClock;
impl rt_core::clock::Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        monotonic_ns()
    }
}

/// Percentiles of a sample set (nearest rank), microseconds.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Percentiles {
    /// Smallest.
    pub min: f64,
    /// Mean.
    pub avg: f64,
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest.
    pub max: f64,
}

/// Percentiles of `samples_ns`, reported in microseconds.
pub fn percentiles_us(samples_ns: &[u64]) -> Percentiles {
    if samples_ns.is_empty() {
        return Percentiles { min: 0.0, avg: 0.0, p50: 0.0, p99: 0.0, p999: 0.0, max: 0.0 };
    }
    let mut s = samples_ns.to_vec();
    s.sort_unstable();
    let at = |p: f64| {
        let idx = ((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1;
        s[idx] as f64 / 1e3
    };
    let avg = s.iter().map(|x| *x as f64).sum::<f64>() / s.len() as f64 / 1e3;
    Percentiles {
        min: s[0] as f64 / 1e3,
        avg,
        p50: at(0.50),
        p99: at(0.99),
        p999: at(0.999),
        max: *s.last().unwrap() as f64 / 1e3,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn percentiles_by_nearest_rank() {
        let v: Vec<u64> = (1..=1000).map(|x| x * 1000).collect();
        let p = percentiles_us(&v);
        assert_eq!((p.min, p.p50, p.p99, p.p999, p.max), (1.0, 500.0, 990.0, 999.0, 1000.0));
        assert!((p.avg - 500.5).abs() < 1e-9);
    }
    #[test]
    fn absolute_sleep_reaches_its_deadline() {
        let t0 = monotonic_ns();
        sleep_until_ns(t0 + 2_000_000);
        assert!(monotonic_ns() >= t0 + 2_000_000);
    }
}
