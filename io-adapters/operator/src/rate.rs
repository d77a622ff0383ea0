//! A token bucket: each identity (a ZMQ `operator` name, a WebSocket
//! connection; after the token check, see [`crate::link`]) may send `rate`
//! messages per second sustained, `burst` above it; the rest are dropped and
//! counted.
//! Not real-time; O(1), no allocation.

/// A token bucket.
#[derive(Clone, Copy, Debug)]
pub struct RateLimiter {
    rate_per_s: f64,
    burst: f64,
    tokens: f64,
    last_ns: u64,
}

impl RateLimiter {
    /// A full bucket.
    pub fn new(rate_per_s: f64, burst: f64) -> Self {
        Self { rate_per_s, burst, tokens: burst, last_ns: 0 }
    }

    /// Take one token at `now_ns`; false: drop the message.
    pub fn allow(&mut self, now_ns: u64) -> bool {
        if self.last_ns != 0 {
            let dt = now_ns.saturating_sub(self.last_ns) as f64 * 1e-9;
            self.tokens = (self.tokens + dt * self.rate_per_s).min(self.burst);
        }
        self.last_ns = now_ns;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn allows_the_rate_and_a_burst_only() {
        let mut r = RateLimiter::new(100.0, 10.0);
        // A burst at one instant: 10 pass.
        let passed = (0..50).filter(|_| r.allow(1_000_000_000)).count();
        assert_eq!(passed, 10);
        // Then one per 10 ms.
        let mut t = 1_000_000_000u64;
        let mut n = 0;
        for _ in 0..1000 {
            t += 1_000_000; // 1 kHz offered
            n += r.allow(t) as usize;
        }
        assert!((99..=101).contains(&n), "{n} of 1000 at 1 kHz offered, 100 Hz allowed");
    }
}
