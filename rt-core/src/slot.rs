//! A latest-value, wait-free, single-writer/single-reader triple buffer.
//!
//! [`Slot<T>`] carries the *newest* value from one thread to another: the
//! writer never waits for the reader, the reader never waits for the writer,
//! and a value that is overwritten before it was read is simply lost (the
//! writer is told so, through [`PublishOutcome::overwrote_unread`]). It is
//! what the real-time loop uses for its inputs (VR targets, obstacle sets):
//! each cycle wants the latest input, not a backlog.
//!
//! # Layout
//! Three buffers of [`Stamped<T>`] live inside the `Slot` itself (no
//! allocation), with one atomic *state word* holding the index of the
//! **middle** buffer plus a `FRESH` bit ("the middle holds a value the reader
//! has not taken yet"). At any moment each buffer has exactly one role:
//!
//! * **back**: owned by the writer, which fills it;
//! * **middle**: owned by nobody; the most recent publication (if `FRESH`) or
//!   the reader's previously returned buffer;
//! * **front**: owned by the reader, which reads it.
//!
//! Publishing swaps back and middle (one atomic `swap`); reading swaps front
//! and middle when `FRESH` is set (one atomic `swap`). Neither side loops, so
//! both are wait-free and O(1).
//!
//! # Handles
//! Without allocation the slot cannot be split into owned halves, so it hands
//! out borrowed handles instead: [`Slot::writer`] and [`Slot::reader`] each
//! succeed at most once at a time (an atomic flag per side; dropping the
//! handle clears it, and a later handle, in any thread, continues where the
//! last one stopped). A `Slot` can therefore live in a `static` or be shared
//! by reference between threads.
//!
//! # Real-time contract
//! * [`SlotWriter::publish`]: wait-free, O(1) plus one write of `Stamped<T>`
//!   into the back buffer; no allocation.
//! * [`SlotWriter::write_in_place`]: wait-free, O(`size_of::<T>()`): it first
//!   copies the most recently published value into the back buffer (one copy
//!   of `T`, inside the writer, off the reader's path) so that `f` can edit it
//!   incrementally, then publishes with one atomic swap.
//! * [`SlotReader::latest`] / [`SlotReader::read_fresh`]: wait-free, O(1),
//!   **never copies `T`**: they return a reference into the reader's own
//!   buffer, valid until the next call on that handle.
//! * [`Slot::writer`] / [`Slot::reader`] and dropping handles: wait-free, O(1).
//!
//! ```
//! use rt_core::slot::Slot;
//!
//! static TARGET: Slot<[f64; 7]> = Slot::new([0.0; 7]);
//!
//! let mut w = TARGET.writer().unwrap();
//! let mut r = TARGET.reader().unwrap();
//! assert!(TARGET.writer().is_none()); // one writer at a time
//!
//! let (s, fresh) = r.latest();
//! assert_eq!((s.seq, fresh), (0, false)); // the initial value
//!
//! w.publish(1_000, [1.0; 7]);
//! let out = w.publish(2_000, [2.0; 7]);
//! assert_eq!(out.seq, 2);
//! assert!(out.overwrote_unread); // seq 1 was never read
//!
//! let (s, fresh) = r.latest();
//! assert_eq!((s.seq, s.stamp_ns, s.value[0], fresh), (2, 2_000, 2.0, true));
//! assert!(r.read_fresh().is_none()); // nothing new since
//! ```

use crate::sync::{maybe_const, AtomicBool, AtomicUsize, CachePadded, Cell, Ordering, ReadGuard};

/// A value with its publication sequence number and timestamp.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Stamped<T> {
    /// Publication number: `1` for the first publication, `+1` for each one
    /// after; `0` for the slot's initial value.
    pub seq: u64,
    /// The writer's timestamp for the value, nanoseconds (`0` for the
    /// initial value); the slot only carries it.
    pub stamp_ns: u64,
    /// The value itself.
    pub value: T,
}

/// What a publication did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PublishOutcome {
    /// The sequence number given to the value just published.
    pub seq: u64,
    /// `true` if the previous publication was overwritten before the reader
    /// took it (the reader will never see it).
    pub overwrote_unread: bool,
}

/// Low two bits of the state word: index of the middle buffer.
const INDEX_MASK: usize = 0b011;
/// Bit of the state word set by each publication and cleared when the reader
/// takes the middle buffer.
const FRESH: usize = 0b100;

/// The writer's private bookkeeping, kept in the slot between handles.
#[derive(Clone, Copy)]
struct WriterState {
    /// Index of the back buffer (the one the writer fills next).
    back: usize,
    /// Index of the buffer holding the most recent publication (or the
    /// initial value). It is the middle or the front buffer, never the back.
    last: usize,
    /// Sequence number of the next publication.
    next_seq: u64,
}

/// A latest-value triple buffer for one writer and one reader.
/// See the [module documentation](self).
pub struct Slot<T> {
    bufs: [CachePadded<Cell<Stamped<T>>>; 3],
    /// Middle index | `FRESH`. Written by both sides, so on its own line.
    state: CachePadded<AtomicUsize>,
    writer_taken: AtomicBool,
    reader_taken: AtomicBool,
    /// Only accessed by the holder of the writer flag.
    writer_state: Cell<WriterState>,
    /// Index of the front buffer; only accessed by the holder of the reader flag.
    reader_front: Cell<usize>,
}

// SAFETY: all shared mutable state is either atomic or a `Cell` whose access
// is serialised by the protocol above (each buffer has one owner at a time;
// the handle states are only touched by the holder of the matching flag).
// Values of `T` move from the writer's thread to the reader's (`T: Send`),
// and in `write_in_place` the writer reads the latest published buffer
// while the reader may be reading it too (`T: Sync`).
unsafe impl<T: Send + Sync> Sync for Slot<T> {}

impl<T: Copy> Slot<T> {
    maybe_const! {
        /// A slot whose three buffers hold `init` with `seq == 0` and
        /// `stamp_ns == 0`. `const`, so a slot can be a `static` (for a large
        /// `T` prefer that: a `static` is built at compile time, not on the
        /// stack).
        pub fn new(init: T) -> Self {
            let s = Stamped { seq: 0, stamp_ns: 0, value: init };
            Self {
                bufs: [
                    CachePadded(Cell::new(s)),
                    CachePadded(Cell::new(s)),
                    CachePadded(Cell::new(s)),
                ],
                // Front 0, middle 1, back 2; nothing fresh.
                state: CachePadded(AtomicUsize::new(1)),
                writer_taken: AtomicBool::new(false),
                reader_taken: AtomicBool::new(false),
                writer_state: Cell::new(WriterState { back: 2, last: 1, next_seq: 1 }),
                reader_front: Cell::new(0),
            }
        }
    }

    /// The writer handle, or `None` if one is already out. Wait-free, O(1).
    pub fn writer(&self) -> Option<SlotWriter<'_, T>> {
        // Acquire: pairs with the Release store in `SlotWriter::drop`, so the
        // previous handle's write of `writer_state` (and of its back buffer)
        // happens-before our reads of them, whichever thread it ran in.
        // Failure ordering Relaxed: on failure we touch nothing.
        self.writer_taken.compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed).ok()?;
        // SAFETY: we hold the writer flag, which guards `writer_state`.
        let st = unsafe { self.writer_state.with(|s| *s) };
        Some(SlotWriter { slot: self, st })
    }

    /// The reader handle, or `None` if one is already out. Wait-free, O(1).
    pub fn reader(&self) -> Option<SlotReader<'_, T>> {
        // Acquire: pairs with the Release store in `SlotReader::drop`, so the
        // previous handle's reads of its front buffer and its write of
        // `reader_front` happen-before what this handle does.
        self.reader_taken.compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed).ok()?;
        // SAFETY: we hold the reader flag, which guards `reader_front`.
        let front = unsafe { self.reader_front.with(|f| *f) };
        Some(SlotReader { slot: self, front, guard: ReadGuard::new() })
    }
}

/// The writing side of a [`Slot`]; at most one exists at a time.
pub struct SlotWriter<'a, T: Copy> {
    slot: &'a Slot<T>,
    st: WriterState,
}

impl<T: Copy> SlotWriter<'_, T> {
    /// Publishes `value` with timestamp `stamp_ns`, replacing whatever the
    /// reader has not taken yet. Wait-free, O(1) (one write of `Stamped<T>`
    /// and one atomic swap), no allocation.
    #[inline]
    pub fn publish(&mut self, stamp_ns: u64, value: T) -> PublishOutcome {
        let seq = self.st.next_seq;
        // SAFETY: the back buffer is owned by the writer: it is neither the
        // middle (named by the state word) nor the reader's front.
        unsafe {
            self.slot.bufs[self.st.back].with_mut(|b| *b = Stamped { seq, stamp_ns, value });
        }
        self.commit()
    }

    /// Publishes a value edited in place: the back buffer is first set to the
    /// most recently published value (or the initial value), then `f` edits
    /// it, then it is published with timestamp `stamp_ns`.
    ///
    /// This is for large values (e.g. the obstacle set) that change a little
    /// at a time. Cost: one copy of `T` from the latest buffer into the back
    /// buffer, inside the writer (the reader never copies), plus `f`;
    /// wait-free, O(`size_of::<T>()`) plus `f`, no allocation.
    ///
    /// If `f` panics nothing is published, and the next write starts again
    /// from the latest published value.
    #[inline]
    pub fn write_in_place(&mut self, stamp_ns: u64, f: impl FnOnce(&mut T)) -> PublishOutcome {
        let seq = self.st.next_seq;
        let bufs = &self.slot.bufs;
        // SAFETY: `back` is the writer's own buffer (see `publish`). `last` is
        // a different buffer (the middle or the reader's front): the reader
        // only ever reads buffers and the writer writes only its back buffer,
        // so a shared read of `last` cannot overlap a write.
        unsafe {
            bufs[self.st.back].with_mut(|b| {
                bufs[self.st.last].with(|l| b.value = l.value);
                b.seq = seq;
                b.stamp_ns = stamp_ns;
                f(&mut b.value);
            });
        }
        self.commit()
    }

    /// The sequence number the next publication will get.
    #[inline]
    pub fn next_seq(&self) -> u64 {
        self.st.next_seq
    }

    /// Swaps the filled back buffer into the middle.
    #[inline(always)]
    fn commit(&mut self) -> PublishOutcome {
        // AcqRel:
        // * Release: our writes to the back buffer happen-before the reader's
        //   Acquire swap that takes this index out of the middle, so it sees
        //   the complete value (no torn reads).
        // * Acquire: the index we get back may be the reader's old front,
        //   given up by its Release swap; acquiring it makes the reader's
        //   last reads of that buffer happen-before our next write into it.
        let prev = self.slot.state.swap(self.st.back | FRESH, Ordering::AcqRel);
        let seq = self.st.next_seq;
        self.st.last = self.st.back;
        self.st.back = prev & INDEX_MASK;
        self.st.next_seq = seq.wrapping_add(1);
        PublishOutcome { seq, overwrote_unread: prev & FRESH != 0 }
    }
}

impl<T: Copy> Drop for SlotWriter<'_, T> {
    fn drop(&mut self) {
        // SAFETY: we still hold the writer flag.
        unsafe { self.slot.writer_state.with_mut(|s| *s = self.st) };
        // Release: pairs with the Acquire in `Slot::writer`; publishes the
        // state write above (and our back-buffer writes) to the next handle.
        self.slot.writer_taken.store(false, Ordering::Release);
    }
}

/// The reading side of a [`Slot`]; at most one exists at a time.
pub struct SlotReader<'a, T: Copy> {
    slot: &'a Slot<T>,
    /// Index of the front buffer (the reader's own).
    front: usize,
    /// How long the reference last returned by `latest` lasts (loom only).
    guard: ReadGuard<Stamped<T>>,
}

impl<T: Copy> SlotReader<'_, T> {
    /// The newest published value (the initial value, `seq == 0`, if nothing
    /// was published), and whether it is *fresh*: published since the
    /// previous `latest`/`read_fresh` call (by any reader handle).
    ///
    /// Wait-free, O(1), no copy of `T`: the reference points into the
    /// reader's own buffer, which the writer cannot touch until the next call
    /// on this handle (the borrow checker enforces that).
    #[inline]
    pub fn latest(&mut self) -> (&Stamped<T>, bool) {
        // Relaxed is enough to *check* the bit: only the reader clears FRESH,
        // so if this load sees it, the swap below sees it too (an RMW reads
        // the newest value). If it misses a publication racing with us, we
        // return our current front, which linearises this read just before
        // that publication. No data is read on the strength of this load.
        let fresh = self.slot.state.load(Ordering::Relaxed) & FRESH != 0;
        if fresh {
            // The old front is about to be handed to the writer: end our
            // (loom-tracked) access to it first.
            self.guard.release();
            // AcqRel:
            // * Acquire: pairs with the writer's Release swap that put this
            //   buffer in the middle, so its contents are fully visible.
            // * Release: our reads of the old front (now the middle) happen-
            //   before the writer's Acquire swap that makes it its back
            //   buffer and writes into it.
            let prev = self.slot.state.swap(self.front, Ordering::AcqRel);
            debug_assert!(prev & FRESH != 0, "only the reader clears FRESH");
            self.front = prev & INDEX_MASK;
        }
        // SAFETY: the front buffer is owned by the reader: the writer writes
        // only its back buffer, and the front can become the back only after
        // we hand it over in a later call, which needs `&mut self` and so
        // ends this borrow (and, under loom, releases `guard` first).
        let v = unsafe { self.slot.bufs[self.front].borrow(&mut self.guard) };
        (v, fresh)
    }

    /// The newest value if it is fresh (published since the previous
    /// `latest`/`read_fresh` call), else `None`. Same contract as
    /// [`latest`](Self::latest).
    #[inline]
    pub fn read_fresh(&mut self) -> Option<&Stamped<T>> {
        match self.latest() {
            (v, true) => Some(v),
            (_, false) => None,
        }
    }
}

impl<T: Copy> Drop for SlotReader<'_, T> {
    fn drop(&mut self) {
        self.guard.release();
        // SAFETY: we still hold the reader flag.
        unsafe { self.slot.reader_front.with_mut(|f| *f = self.front) };
        // Release: pairs with the Acquire in `Slot::reader`.
        self.slot.reader_taken.store(false, Ordering::Release);
    }
}

#[cfg(all(test, not(loom)))]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicBool as StdAtomicBool;
    use std::vec::Vec;

    #[test]
    fn initial_value_is_seq_zero_and_not_fresh() {
        let slot = Slot::new(7u32);
        let mut r = slot.reader().unwrap();
        let (s, fresh) = r.latest();
        assert_eq!(*s, Stamped { seq: 0, stamp_ns: 0, value: 7 });
        assert!(!fresh);
        assert!(r.read_fresh().is_none());
    }

    #[test]
    fn overwrote_unread_single_thread() {
        let slot = Slot::new(0u32);
        let mut w = slot.writer().unwrap();
        let mut r = slot.reader().unwrap();

        assert_eq!(w.publish(10, 1), PublishOutcome { seq: 1, overwrote_unread: false });
        assert_eq!(w.publish(20, 2), PublishOutcome { seq: 2, overwrote_unread: true });
        assert_eq!(w.publish(30, 3), PublishOutcome { seq: 3, overwrote_unread: true });
        let (s, fresh) = r.latest();
        assert_eq!((*s, fresh), (Stamped { seq: 3, stamp_ns: 30, value: 3 }, true));
        let (s, fresh) = r.latest();
        assert_eq!((s.seq, fresh), (3, false));

        assert_eq!(w.publish(40, 4), PublishOutcome { seq: 4, overwrote_unread: false });
        assert_eq!(r.read_fresh().map(|s| s.value), Some(4));
        assert_eq!(w.publish(50, 5), PublishOutcome { seq: 5, overwrote_unread: false });
        assert_eq!(w.publish(60, 6), PublishOutcome { seq: 6, overwrote_unread: true });
        assert_eq!(r.read_fresh().map(|s| (s.seq, s.value)), Some((6, 6)));
        assert!(r.read_fresh().is_none());
        assert_eq!(w.next_seq(), 7);
    }

    #[test]
    fn handles_are_exclusive_and_state_survives_them() {
        let slot = Slot::new(0u8);
        let w = slot.writer().unwrap();
        assert!(slot.writer().is_none());
        let r = slot.reader().unwrap();
        assert!(slot.reader().is_none());
        drop(w);
        drop(r);

        for round in 1..=5u64 {
            let mut w = slot.writer().unwrap();
            let out = w.publish(round, round as u8);
            assert_eq!(out.seq, round);
            assert!(!out.overwrote_unread);
            drop(w);
            let mut r = slot.reader().unwrap();
            let (s, fresh) = r.latest();
            assert_eq!((s.seq, s.value, fresh), (round, round as u8, true));
        }
    }

    #[test]
    fn write_in_place_starts_from_latest_publication() {
        let slot = Slot::new([0u32; 4]);
        let mut w = slot.writer().unwrap();
        let mut r = slot.reader().unwrap();
        // Every reading pattern puts the latest value in a different role
        // (middle, front, overwritten), so walk a mix of them.
        let mut expect = [0u32; 4];
        for i in 0..200u32 {
            if i % 7 == 0 {
                let v = [i; 4];
                w.publish(u64::from(i), v);
                expect = v;
            } else {
                w.write_in_place(u64::from(i), |v| {
                    assert_eq!(*v, expect, "in-place buffer must start from the latest value");
                    v[(i % 4) as usize] += 1;
                });
                expect[(i % 4) as usize] += 1;
            }
            if i % 3 != 0 {
                let (s, fresh) = r.latest();
                assert!(fresh);
                assert_eq!(s.value, expect);
                assert_eq!(s.seq, u64::from(i) + 1);
            }
        }
        let (s, _) = r.latest();
        assert_eq!(s.value, expect);
    }

    /// A value that is torn unless all elements agree with `seq`.
    type Big = [u64; 16];

    #[test]
    fn threads_never_see_torn_values_or_seq_going_back() {
        const N: u64 = 1_000_000;
        static SLOT: Slot<Big> = Slot::new([0; 16]);
        let done = StdAtomicBool::new(false);

        let (not_overwritten, fresh_reads) = std::thread::scope(|s| {
            let writer = s.spawn(|| {
                let mut w = SLOT.writer().unwrap();
                let mut not_overwritten = 0u64;
                for seq in 1..=N {
                    let out = if seq % 2 == 0 {
                        w.publish(seq * 10, [seq; 16])
                    } else {
                        w.write_in_place(seq * 10, |v| {
                            // Starts from the previous publication.
                            assert!(v.iter().all(|&x| x == seq - 1));
                            *v = [seq; 16];
                        })
                    };
                    assert_eq!(out.seq, seq);
                    not_overwritten += u64::from(!out.overwrote_unread);
                }
                done.store(true, std::sync::atomic::Ordering::Release);
                not_overwritten
            });
            let reader = s.spawn(|| {
                let mut r = SLOT.reader().unwrap();
                let mut last = 0u64;
                let mut fresh_reads = 0u64;
                let mut seen = Vec::new();
                loop {
                    let finished = done.load(std::sync::atomic::Ordering::Acquire);
                    let (v, fresh) = r.latest();
                    assert!(v.value.iter().all(|&x| x == v.seq), "torn value at seq {}", v.seq);
                    assert_eq!(v.stamp_ns, v.seq * 10);
                    if fresh {
                        assert!(v.seq > last, "seq went back: {} after {}", v.seq, last);
                        fresh_reads += 1;
                        if seen.len() < 64 {
                            seen.push(v.seq);
                        }
                    } else {
                        assert_eq!(v.seq, last, "stale read must repeat the last value");
                    }
                    last = v.seq;
                    if finished && last == N {
                        break;
                    }
                }
                fresh_reads
            });
            (writer.join().unwrap(), reader.join().unwrap())
        });
        // Every publication that did not overwrite an unread one set FRESH
        // from clear; every fresh read cleared it; it ends clear.
        assert_eq!(not_overwritten, fresh_reads);
        assert!(fresh_reads >= 1);
    }

    #[test]
    fn handles_move_between_threads() {
        let slot = Slot::new(0u64);
        for round in 1..=50u64 {
            std::thread::scope(|s| {
                s.spawn(|| {
                    let mut w = slot.writer().unwrap();
                    assert_eq!(w.publish(0, round).seq, round);
                });
            });
            std::thread::scope(|s| {
                s.spawn(|| {
                    let mut r = slot.reader().unwrap();
                    assert_eq!(r.read_fresh().map(|v| v.value), Some(round));
                });
            });
        }
    }
}
