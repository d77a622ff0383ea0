//! A bounded, wait-free, single-producer/single-consumer ring queue.
//!
//! [`Spsc<T, N>`] carries telemetry from the real-time core to non-real-time
//! consumers (loggers, recorders, UIs). The producer never blocks: when the
//! ring is full, [`SpscProducer::try_push`] drops the value, returns `false`
//! and counts it in [`Spsc::dropped`]. Storage is a fixed array of `N`
//! entries inside the queue (`N` a power of two, checked at compile time);
//! [`Spsc::new`] is `const`, so a queue can be a `static`.
//!
//! Like [`crate::slot::Slot`], the queue hands out at most one
//! [`SpscProducer`] and one [`SpscConsumer`] at a time (an atomic flag per
//! side, cleared when the handle drops).
//!
//! # Algorithm
//! `head` (next entry to pop, written only by the consumer) and `tail` (next
//! entry to push, written only by the producer) are free-running counters
//! that wrap at `usize::MAX`; the entry index is `counter & (N - 1)` and the
//! fill level is `tail - head` (wrapping), always in `0..=N`. Each side keeps
//! a cached copy of the other side's counter and reloads it only when the
//! cache says full (producer) or empty (consumer), so in steady state each
//! operation touches the other side's cache line rarely. A side never loads
//! its own atomic: its counters live in its handle (and, between handles, in
//! a private cell guarded by its flag), so each atomic counter is stored by
//! one side and loaded only by the other (which also lets loom's race
//! detection see every producer/consumer conflict).
//!
//! # Real-time contract
//! * [`SpscProducer::try_push`]: wait-free, O(1), no allocation, one copy of `T`.
//! * [`SpscConsumer::pop`]: wait-free, O(1), no allocation, one copy of `T`.
//! * Everything else: wait-free, O(1).
//!
//! ```
//! use rt_core::spsc::Spsc;
//!
//! static TELEMETRY: Spsc<(u64, f64), 4> = Spsc::new();
//!
//! let mut tx = TELEMETRY.producer().unwrap();
//! let mut rx = TELEMETRY.consumer().unwrap();
//! for i in 0..6 {
//!     tx.try_push((i, i as f64));
//! }
//! assert_eq!(TELEMETRY.dropped(), 2); // 4 fit, 2 dropped
//! assert_eq!(rx.len(), 4);
//! assert_eq!(rx.pop(), Some((0, 0.0)));
//! ```
//!
//! `N` must be a power of two:
//! ```compile_fail
//! let q = rt_core::spsc::Spsc::<u32, 3>::new();
//! ```

use core::mem::MaybeUninit;

use crate::sync::{maybe_const, AtomicBool, AtomicU64, AtomicUsize, CachePadded, Cell, Ordering};

/// A bounded single-producer/single-consumer ring of `N` values of `T`.
/// See the [module documentation](self).
pub struct Spsc<T, const N: usize> {
    /// Next counter to pop; written only by the consumer.
    head: CachePadded<AtomicUsize>,
    /// Next counter to push; written only by the producer.
    tail: CachePadded<AtomicUsize>,
    /// Values dropped because the ring was full; written only by the producer.
    dropped: AtomicU64,
    producer_taken: AtomicBool,
    consumer_taken: AtomicBool,
    /// The producer's private counters between handles; only accessed by
    /// the holder of the producer flag.
    producer_state: Cell<Counters>,
    /// The consumer's private counters between handles; only accessed by
    /// the holder of the consumer flag.
    consumer_state: Cell<Counters>,
    buf: [Cell<MaybeUninit<T>>; N],
}

/// One side's private counters: its own (`own`, the value it last stored in
/// its atomic) and its cached copy of the other side's (`other`).
#[derive(Clone, Copy)]
struct Counters {
    own: usize,
    other: usize,
}

// SAFETY: an entry is accessed by the producer only while it is outside
// `head..tail`, and by the consumer only while it is inside; the Release /
// Acquire pairs on `head` and `tail` order those accesses. Values move from
// the producer's thread to the consumer's, hence `T: Send`.
unsafe impl<T: Send, const N: usize> Sync for Spsc<T, N> {}

impl<T: Copy, const N: usize> Spsc<T, N> {
    /// Fails to compile (when `new` is instantiated) unless `N` is a power of two.
    const N_IS_POWER_OF_TWO: () = assert!(N.is_power_of_two(), "Spsc: N must be a power of two");
    const MASK: usize = N - 1;

    maybe_const! {
        /// An empty queue. `const`, so a queue can be a `static`.
        pub fn new() -> Self {
            #[allow(clippy::let_unit_value)]
            let () = Self::N_IS_POWER_OF_TWO;
            Self {
                head: CachePadded(AtomicUsize::new(0)),
                tail: CachePadded(AtomicUsize::new(0)),
                dropped: AtomicU64::new(0),
                producer_taken: AtomicBool::new(false),
                consumer_taken: AtomicBool::new(false),
                producer_state: Cell::new(Counters { own: 0, other: 0 }),
                consumer_state: Cell::new(Counters { own: 0, other: 0 }),
                buf: new_buf(),
            }
        }
    }

    /// The capacity `N`.
    #[inline]
    pub const fn capacity(&self) -> usize {
        N
    }

    /// How many values were dropped because the queue was full. Any thread;
    /// a snapshot (Relaxed: it is a statistic and orders nothing).
    #[inline]
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Number of values in the queue, as seen from any thread: a snapshot
    /// that may be stale by the time it is used, always in `0..=N`.
    #[inline]
    pub fn len(&self) -> usize {
        // Acquire on `head`: pairs with the consumer's Release store, so the
        // consumer's load of `tail` that preceded that store happens-before
        // our load of `tail` below, which therefore sees a `tail >= head`.
        let head = self.head.load(Ordering::Acquire);
        // Relaxed: we only need a value at least as new as the one above.
        let tail = self.tail.load(Ordering::Relaxed);
        tail.wrapping_sub(head).min(N)
    }

    /// `true` if [`len`](Self::len) is `0`.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The producer handle, or `None` if one is already out. Wait-free, O(1).
    pub fn producer(&self) -> Option<SpscProducer<'_, T, N>> {
        // Acquire: pairs with the Release store in `SpscProducer::drop`, so
        // the previous producer's entry writes, `producer_state` and
        // `dropped` updates happen-before this handle's accesses, whichever
        // thread it ran in. Failure ordering Relaxed: we then touch nothing.
        self.producer_taken.compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed).ok()?;
        // SAFETY: we hold the producer flag, which guards `producer_state`.
        // (The cached head may be stale; that is allowed, see `try_push`.)
        let c = unsafe { self.producer_state.with(|c| *c) };
        Some(SpscProducer { q: self, tail: c.own, head_cache: c.other })
    }

    /// The consumer handle, or `None` if one is already out. Wait-free, O(1).
    pub fn consumer(&self) -> Option<SpscConsumer<'_, T, N>> {
        // Acquire: pairs with the Release store in `SpscConsumer::drop`, so
        // the previous consumer's entry reads and `consumer_state` write
        // happen-before this handle's accesses.
        self.consumer_taken.compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed).ok()?;
        // SAFETY: we hold the consumer flag, which guards `consumer_state`.
        // The cached tail was loaded with Acquire by the previous handle,
        // so the entries below it are visible to us through the flag.
        let c = unsafe { self.consumer_state.with(|c| *c) };
        Some(SpscConsumer { q: self, head: c.own, tail_cache: c.other })
    }
}

impl<T: Copy, const N: usize> Default for Spsc<T, N> {
    fn default() -> Self {
        Self::new()
    }
}

maybe_const! {
    /// The uninitialised entry array.
    fn new_buf<T, const N: usize>() -> [Cell<MaybeUninit<T>>; N] {
        #[cfg(not(loom))]
        {
            [const { Cell::new(MaybeUninit::uninit()) }; N]
        }
        #[cfg(loom)]
        {
            core::array::from_fn(|_| Cell::new(MaybeUninit::uninit()))
        }
    }
}

/// The pushing side of an [`Spsc`]; at most one exists at a time.
pub struct SpscProducer<'a, T: Copy, const N: usize> {
    q: &'a Spsc<T, N>,
    /// Our own counter (mirrors `q.tail`).
    tail: usize,
    /// Last `q.head` we loaded; `<=` the real one.
    head_cache: usize,
}

impl<T: Copy, const N: usize> SpscProducer<'_, T, N> {
    /// Appends `value`, or drops it and returns `false` if the queue is full
    /// (the drop is counted in [`Spsc::dropped`]). Never blocks; wait-free,
    /// O(1), no allocation.
    #[inline]
    pub fn try_push(&mut self, value: T) -> bool {
        let q = self.q;
        if self.tail.wrapping_sub(self.head_cache) >= N {
            // Acquire: pairs with the consumer's Release store of `head`, so
            // its reads of the entries it freed happen-before our writes to
            // them below.
            self.head_cache = q.head.load(Ordering::Acquire);
            if self.tail.wrapping_sub(self.head_cache) >= N {
                // Relaxed load + store instead of `fetch_add`: only the
                // producer writes `dropped` (producers are serialised by the
                // flag), so no update can be lost, and readers only want a
                // statistic. This avoids a locked RMW on the hot path.
                let d = q.dropped.load(Ordering::Relaxed);
                q.dropped.store(d.wrapping_add(1), Ordering::Relaxed);
                return false;
            }
        }
        // SAFETY: `tail` is outside `head..tail` (the queue is not full), so
        // the consumer does not access this entry until we publish it below.
        unsafe { q.buf[self.tail & Spsc::<T, N>::MASK].with_mut(|e| *e = MaybeUninit::new(value)) };
        self.tail = self.tail.wrapping_add(1);
        // Release: pairs with the consumer's Acquire load of `tail`, so the
        // entry write above happens-before its read of the entry.
        q.tail.store(self.tail, Ordering::Release);
        true
    }

    /// Free entries right now, as far as the producer can tell (a lower
    /// bound: the consumer may free more at any moment). Wait-free, O(1).
    #[inline]
    pub fn free(&mut self) -> usize {
        // Acquire: same reason as in `try_push`; refreshing the cache lets
        // the next pushes skip the reload.
        self.head_cache = self.q.head.load(Ordering::Acquire);
        N - self.tail.wrapping_sub(self.head_cache)
    }
}

impl<T: Copy, const N: usize> Drop for SpscProducer<'_, T, N> {
    fn drop(&mut self) {
        let c = Counters { own: self.tail, other: self.head_cache };
        // SAFETY: we still hold the producer flag.
        unsafe { self.q.producer_state.with_mut(|s| *s = c) };
        // Release: pairs with the Acquire in `Spsc::producer`; publishes the
        // state write above to the next handle.
        self.q.producer_taken.store(false, Ordering::Release);
    }
}

/// The popping side of an [`Spsc`]; at most one exists at a time.
pub struct SpscConsumer<'a, T: Copy, const N: usize> {
    q: &'a Spsc<T, N>,
    /// Our own counter (mirrors `q.head`).
    head: usize,
    /// Last `q.tail` we loaded; `<=` the real one.
    tail_cache: usize,
}

impl<T: Copy, const N: usize> SpscConsumer<'_, T, N> {
    /// Removes and returns the oldest value, or `None` if the queue is
    /// empty. Wait-free, O(1), no allocation.
    #[inline]
    pub fn pop(&mut self) -> Option<T> {
        let q = self.q;
        if self.head == self.tail_cache {
            // Acquire: pairs with the producer's Release store of `tail`, so
            // the entry writes before it happen-before our reads below.
            self.tail_cache = q.tail.load(Ordering::Acquire);
            if self.head == self.tail_cache {
                return None;
            }
        }
        // SAFETY: `head` is inside `head..tail`: the producer wrote the entry
        // (ordered by the Acquire above, now or earlier) and will not touch
        // it again until we release it below. `T: Copy`, so reading it out
        // leaves nothing to drop.
        let v = unsafe { q.buf[self.head & Spsc::<T, N>::MASK].with(|e| e.assume_init()) };
        self.head = self.head.wrapping_add(1);
        // Release: pairs with the producer's Acquire load of `head`, so our
        // read of the entry happens-before the producer overwrites it.
        q.head.store(self.head, Ordering::Release);
        Some(v)
    }

    /// Values waiting right now, as far as the consumer can tell (a lower
    /// bound: the producer may push more at any moment). Wait-free, O(1).
    #[inline]
    pub fn len(&mut self) -> usize {
        // Acquire: same reason as in `pop`; refreshing the cache lets the
        // next pops skip the reload.
        self.tail_cache = self.q.tail.load(Ordering::Acquire);
        self.tail_cache.wrapping_sub(self.head)
    }

    /// `true` if [`len`](Self::len) is `0`.
    #[inline]
    pub fn is_empty(&mut self) -> bool {
        self.len() == 0
    }
}

impl<T: Copy, const N: usize> Drop for SpscConsumer<'_, T, N> {
    fn drop(&mut self) {
        let c = Counters { own: self.head, other: self.tail_cache };
        // SAFETY: we still hold the consumer flag.
        unsafe { self.q.consumer_state.with_mut(|s| *s = c) };
        // Release: pairs with the Acquire in `Spsc::consumer`; publishes the
        // state write above to the next handle.
        self.q.consumer_taken.store(false, Ordering::Release);
    }
}

#[cfg(all(test, not(loom)))]
mod tests {
    use super::*;

    #[test]
    fn fifo_order_across_wraparound() {
        let q: Spsc<u32, 8> = Spsc::new();
        let mut tx = q.producer().unwrap();
        let mut rx = q.consumer().unwrap();
        assert_eq!(rx.pop(), None);
        let mut next_in = 0u32;
        let mut next_out = 0u32;
        for round in 0..100 {
            for _ in 0..(round % 8 + 1) {
                assert!(tx.try_push(next_in));
                next_in += 1;
            }
            assert_eq!(q.len(), (next_in - next_out) as usize);
            while let Some(v) = rx.pop() {
                assert_eq!(v, next_out);
                next_out += 1;
            }
            assert!(rx.is_empty());
            assert!(q.is_empty());
        }
        assert_eq!(next_in, next_out);
        assert_eq!(q.dropped(), 0);
    }

    #[test]
    fn n_plus_k_pushes_drop_exactly_k() {
        const N: usize = 16;
        let q: Spsc<u64, N> = Spsc::new();
        let mut tx = q.producer().unwrap();
        let mut rx = q.consumer().unwrap();
        for k in [0usize, 1, 5, 40] {
            let before = q.dropped();
            let results: std::vec::Vec<bool> = (0..N + k).map(|i| tx.try_push(i as u64)).collect();
            assert!(results[..N].iter().all(|&ok| ok));
            assert!(results[N..].iter().all(|&ok| !ok));
            assert_eq!(q.dropped() - before, k as u64);
            assert_eq!(rx.len(), N);
            assert_eq!(tx.free(), 0);
            for i in 0..N {
                assert_eq!(rx.pop(), Some(i as u64));
            }
            assert_eq!(rx.pop(), None);
            assert_eq!(tx.free(), N);
        }
    }

    #[test]
    fn handles_are_exclusive_and_resume() {
        let q: Spsc<u8, 4> = Spsc::default();
        assert_eq!(q.capacity(), 4);
        {
            let mut tx = q.producer().unwrap();
            assert!(q.producer().is_none());
            assert!(tx.try_push(1));
            assert!(tx.try_push(2));
        }
        {
            let mut rx = q.consumer().unwrap();
            assert!(q.consumer().is_none());
            assert_eq!(rx.pop(), Some(1));
        }
        let mut tx = q.producer().unwrap();
        assert!(tx.try_push(3));
        let mut rx = q.consumer().unwrap();
        assert_eq!(rx.pop(), Some(2));
        assert_eq!(rx.pop(), Some(3));
        assert_eq!(rx.pop(), None);
    }

    #[test]
    fn threads_keep_order_and_count_every_value() {
        const TOTAL: u64 = 500_000;
        static Q: Spsc<[u64; 4], 64> = Spsc::new();
        let done = std::sync::atomic::AtomicBool::new(false);
        let (pushed, popped) = std::thread::scope(|s| {
            let producer = s.spawn(|| {
                let mut tx = Q.producer().unwrap();
                let mut pushed = 0u64;
                for i in 0..TOTAL {
                    // Never retries: a full queue drops the value.
                    pushed += u64::from(tx.try_push([i; 4]));
                }
                done.store(true, std::sync::atomic::Ordering::Release);
                pushed
            });
            let consumer = s.spawn(|| {
                let mut rx = Q.consumer().unwrap();
                let mut popped = 0u64;
                let mut last: Option<u64> = None;
                loop {
                    let finished = done.load(std::sync::atomic::Ordering::Acquire);
                    match rx.pop() {
                        Some(v) => {
                            assert!(v.iter().all(|&x| x == v[0]), "torn entry");
                            assert!(last.is_none_or(|l| v[0] > l), "out of order");
                            last = Some(v[0]);
                            popped += 1;
                        }
                        // Empty after the producer's last push was visible.
                        None if finished => break,
                        None => std::hint::spin_loop(),
                    }
                }
                popped
            });
            (producer.join().unwrap(), consumer.join().unwrap())
        });
        assert_eq!(pushed, popped);
        assert_eq!(pushed + Q.dropped(), TOTAL);
    }
}
