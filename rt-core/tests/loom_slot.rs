//! Loom model checks of `rt_core::slot` and `rt_core::spsc`.
//!
//! Under `--cfg loom` those modules are built on loom's atomics and
//! `UnsafeCell` (see `rt-core/src/sync.rs`), so these tests explore the
//! interleavings (and the weak-memory behaviours loom models) of the shipped
//! code, and loom fails a test on any data race on a buffer or handle state.
//!
//! Run with `scripts/loom.sh` (or
//! `RUSTFLAGS="--cfg loom" cargo test -p rt-core --test loom_slot --release`).
//! `LOOM_MAX_PREEMPTIONS` bounds the search; it defaults to 3 here.
#![cfg(loom)]

use loom::sync::Arc;
use loom::thread;
use rt_core::slot::Slot;
use rt_core::spsc::Spsc;

/// Runs `f` under loom, bounded to `LOOM_MAX_PREEMPTIONS` (default 3).
fn model<F: Fn() + Sync + Send + 'static>(f: F) {
    let mut b = loom::model::Builder::new();
    if b.preemption_bound.is_none() {
        b.preemption_bound = Some(3);
    }
    b.check(f);
}

/// Checks one read of a `[u64; 2]` slot whose publications are `[seq; 2]`
/// stamped `seq * 10`; returns the seq seen.
fn check_read(v: &rt_core::slot::Stamped<[u64; 2]>, fresh: bool, last: u64) -> u64 {
    assert_eq!(v.value, [v.seq; 2], "torn or stale value");
    assert_eq!(v.stamp_ns, v.seq * 10);
    if fresh {
        assert!(v.seq > last, "seq went back: {} after {last}", v.seq);
    } else {
        assert_eq!(v.seq, last, "a non-fresh read must repeat the last value");
    }
    v.seq
}

#[test]
fn slot_publish_vs_latest() {
    model(|| {
        let slot = Arc::new(Slot::new([0u64; 2]));
        let writer = {
            let slot = slot.clone();
            thread::spawn(move || {
                let mut w = slot.writer().unwrap();
                let mut not_overwritten = 0;
                // Three publications cycle every buffer through every role.
                for seq in 1..=3u64 {
                    let out = w.publish(seq * 10, [seq; 2]);
                    assert_eq!(out.seq, seq);
                    not_overwritten += usize::from(!out.overwrote_unread);
                }
                not_overwritten
            })
        };
        let mut r = slot.reader().unwrap();
        let mut last = 0;
        let mut fresh_reads = 0;
        for _ in 0..2 {
            let (v, fresh) = r.latest();
            last = check_read(v, fresh, last);
            fresh_reads += usize::from(fresh);
        }
        let not_overwritten = writer.join().unwrap();
        let (v, fresh) = r.latest();
        last = check_read(v, fresh, last);
        fresh_reads += usize::from(fresh);
        assert_eq!(last, 3, "after the writer finished, the last value is visible");
        // Each publication that found FRESH clear set it; each fresh read
        // cleared it; it ends clear.
        assert_eq!(not_overwritten, fresh_reads);
    });
}

#[test]
fn slot_write_in_place_vs_latest() {
    model(|| {
        let slot = Arc::new(Slot::new([0u64; 2]));
        let writer = {
            let slot = slot.clone();
            thread::spawn(move || {
                let mut w = slot.writer().unwrap();
                assert_eq!(w.publish(10, [1; 2]).seq, 1);
                // Each in-place edit must start from the previous publication
                // (`[seq - 1; 2]`), which the reader may be reading meanwhile.
                for seq in 2..=3u64 {
                    let out = w.write_in_place(seq * 10, |v| {
                        assert_eq!(*v, [seq - 1; 2]);
                        for x in v.iter_mut() {
                            *x += 1;
                        }
                    });
                    assert_eq!(out.seq, seq);
                }
            })
        };
        let mut r = slot.reader().unwrap();
        let mut last = 0;
        for _ in 0..2 {
            let (v, fresh) = r.latest();
            last = check_read(v, fresh, last);
        }
        writer.join().unwrap();
        let (v, fresh) = r.latest();
        assert_eq!(check_read(v, fresh, last), 3);
    });
}

#[test]
fn slot_handles_hand_over_between_threads() {
    model(|| {
        let slot = Arc::new(Slot::new([0u64; 2]));
        // Two threads race for the writer handle; whoever gets it publishes
        // one value and drops it. The handle state must pass between them.
        let spawn_writer = |slot: Arc<Slot<[u64; 2]>>| {
            thread::spawn(move || match slot.writer() {
                Some(mut w) => {
                    let seq = w.next_seq();
                    assert_eq!(w.publish(seq * 10, [seq; 2]).seq, seq);
                    1
                }
                None => 0,
            })
        };
        let a = spawn_writer(slot.clone());
        let b = spawn_writer(slot.clone());
        // Meanwhile the reader handle is taken, used and dropped, twice.
        let mut last = 0;
        for _ in 0..2 {
            let mut r = slot.reader().unwrap();
            let (v, fresh) = r.latest();
            last = check_read(v, fresh, last);
        }
        let published = a.join().unwrap() + b.join().unwrap();
        assert!(published >= 1);
        let mut r = slot.reader().unwrap();
        let (v, fresh) = r.latest();
        assert_eq!(check_read(v, fresh, last), published);
        assert_eq!(slot.writer().unwrap().next_seq(), published + 1);
    });
}

#[test]
fn slot_reader_hands_over_between_threads() {
    model(|| {
        let slot = Arc::new(Slot::new([0u64; 2]));
        // Two threads race for the reader handle; whoever gets it reads once
        // and drops it. The front-buffer index must pass between them.
        let spawn_reader = |slot: Arc<Slot<[u64; 2]>>| {
            thread::spawn(move || match slot.reader() {
                Some(mut r) => {
                    let (v, _) = r.latest();
                    assert_eq!(v.value, [v.seq; 2], "torn or stale value");
                    v.seq
                }
                None => 0,
            })
        };
        let a = spawn_reader(slot.clone());
        let b = spawn_reader(slot.clone());
        let mut w = slot.writer().unwrap();
        for seq in 1..=2u64 {
            w.publish(seq * 10, [seq; 2]);
        }
        let (sa, sb) = (a.join().unwrap(), b.join().unwrap());
        assert!(sa <= 2 && sb <= 2);
        let mut r = slot.reader().unwrap();
        let (v, _) = r.latest();
        assert_eq!(check_read(v, false, 2), 2);
    });
}

#[test]
fn spsc_push_vs_pop() {
    model(|| {
        let q = Arc::new(Spsc::<[u64; 2], 2>::new());
        let producer = {
            let q = q.clone();
            thread::spawn(move || {
                let mut tx = q.producer().unwrap();
                // One more than fits: the last push drops unless the consumer
                // has popped by then.
                let mut accepted = [false; 3];
                for (i, ok) in accepted.iter_mut().enumerate() {
                    *ok = tx.try_push([i as u64; 2]);
                }
                accepted
            })
        };
        let mut rx = q.consumer().unwrap();
        let mut got = [u64::MAX; 3];
        let mut n = 0;
        for _ in 0..2 {
            if let Some(v) = rx.pop() {
                assert_eq!(v[0], v[1], "torn entry");
                got[n] = v[0];
                n += 1;
            }
        }
        let accepted = producer.join().unwrap();
        while let Some(v) = rx.pop() {
            assert_eq!(v[0], v[1], "torn entry");
            got[n] = v[0];
            n += 1;
        }
        assert!(accepted[0] && accepted[1], "the first N pushes always fit");
        let expect: Vec<u64> = (0..3u64).filter(|&i| accepted[i as usize]).collect();
        assert_eq!(&got[..n], &expect[..], "FIFO, and exactly the accepted values");
        assert_eq!(q.dropped(), 3 - n as u64);
        assert!(q.is_empty());
    });
}

#[test]
fn spsc_producer_hands_over_between_threads() {
    model(|| {
        let q = Arc::new(Spsc::<[u64; 2], 2>::new());
        // Two threads race for the producer handle; whoever gets it pushes
        // its id and drops it. The producer's counters must pass between
        // them, while the consumer pops concurrently.
        let push = |q: Arc<Spsc<[u64; 2], 2>>, id: u64| {
            thread::spawn(move || match q.producer() {
                Some(mut tx) => u64::from(tx.try_push([id; 2])),
                None => 0,
            })
        };
        let p1 = push(q.clone(), 1);
        let p2 = push(q.clone(), 2);
        let mut rx = q.consumer().unwrap();
        let mut popped = u64::from(rx.pop().is_some());
        let pushed = p1.join().unwrap() + p2.join().unwrap();
        while let Some(v) = rx.pop() {
            assert_eq!(v[0], v[1], "torn entry");
            popped += 1;
        }
        assert!(pushed >= 1);
        assert_eq!(pushed, popped);
        assert_eq!(q.dropped(), 0);
        assert_eq!(q.producer().unwrap().free(), 2);
    });
}

#[test]
fn spsc_consumer_hands_over_between_threads() {
    model(|| {
        let q = Arc::new(Spsc::<[u64; 2], 2>::new());
        // Two threads race for the consumer handle; whoever gets it pops
        // once and drops it, while the producer pushes concurrently.
        let pop = |q: Arc<Spsc<[u64; 2], 2>>| {
            thread::spawn(move || {
                q.consumer().and_then(|mut rx| rx.pop()).map(|v| {
                    assert_eq!(v[0], v[1], "torn entry");
                    v[0]
                })
            })
        };
        let c1 = pop(q.clone());
        let c2 = pop(q.clone());
        let mut tx = q.producer().unwrap();
        assert!(tx.try_push([1; 2]));
        assert!(tx.try_push([2; 2]));
        let (v1, v2) = (c1.join().unwrap(), c2.join().unwrap());
        // FIFO: a single popped value is the first one pushed.
        match (v1, v2) {
            (Some(a), Some(b)) => assert_eq!((a.min(b), a.max(b)), (1, 2)),
            (Some(a), None) | (None, Some(a)) => assert_eq!(a, 1),
            (None, None) => {}
        }
        let taken = usize::from(v1.is_some()) + usize::from(v2.is_some());
        let mut rx = q.consumer().unwrap();
        assert_eq!(rx.len(), 2 - taken);
        assert_eq!(tx.free(), taken);
    });
}
