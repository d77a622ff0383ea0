//! The control cycle allocates nothing: a counting global allocator watches
//! 20,000 cycles with every input changing (targets, obstacles near and far,
//! stop/track switches, a non-finite solver input).

use hil_tests::closed_loop::{fr3, ready, tip_pose};
use io_adapters::bench_scene::{circle_target, obstacle_scene};
use rt_core::controller::{Controller, UpdateMode};
use rt_core::math::Transform;
use rt_core::shaping::ShapingConfig;
use rt_core::solver::{NoClock, SolverConfig};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

struct Counting;
static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicU64 = AtomicU64::new(0);
static FREES: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if COUNTING.load(Ordering::Relaxed) {
            FREES.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn twenty_thousand_cycles_allocate_nothing() {
    let m = fr3();
    let q0 = ready();
    let start = tip_pose(&m, &q0);
    let scenes =
        [obstacle_scene(&m, &q0, 0, 0, 1), obstacle_scene(&m, &q0, 8, 6, 2), obstacle_scene(&m, &q0, 64, 6, 3)];
    let mut ctl = Controller::new(&m, SolverConfig::default(), ShapingConfig::default(), &q0).unwrap();
    let mut nan_target = start;
    nan_target.pos.x = f64::NAN;
    let mut sink = 0.0;
    COUNTING.store(true, Ordering::SeqCst);
    for k in 0..20_000u32 {
        let target: Transform = if k % 997 == 0 { nan_target } else { circle_target(&start, k as f64 * 1e-3) };
        let mode = if (k / 1500) % 4 == 3 { UpdateMode::Stop } else { UpdateMode::Track };
        let obstacles = &scenes[(k / 700) as usize % 3];
        let out = ctl.update(&m, &target, obstacles, if k % 3000 < 1500 { 1.0 } else { 0.4 }, mode, &NoClock);
        sink += out.q_cmd[0];
    }
    COUNTING.store(false, Ordering::SeqCst);
    assert!(sink.is_finite());
    assert_eq!(ALLOCS.load(Ordering::SeqCst), 0, "allocations during the cycle");
    assert_eq!(FREES.load(Ordering::SeqCst), 0, "deallocations during the cycle");
}
