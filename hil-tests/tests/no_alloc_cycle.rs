//! The control cycle allocates nothing: a counting global allocator watches
//! 20,000 cycles with every input changing (targets, obstacles near and far,
//! stop/track switches, a non-finite solver input).

use hil_tests::closed_loop::{fr3, ready, tip_pose};
use rt_core::clock::NoClock;
use rt_core::controller::{Controller, UpdateMode};
use rt_core::math::Transform;
use rt_core::optimizer::{SolverConfig, SolverMode};
use rt_core::shaping::ShapingConfig;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};
use teleop::bench_scene::{circle_target, obstacle_scene};

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);
static FREES: AtomicU64 = AtomicU64::new(0);

// Only the measuring thread counts (tests run in parallel threads).
thread_local! {
    static COUNT_HERE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

struct CountingFlag;
impl CountingFlag {
    fn load(&self, _: Ordering) -> bool {
        COUNT_HERE.with(|c| c.get())
    }
    fn store(&self, on: bool, _: Ordering) {
        if on {
            ALLOCS.store(0, Ordering::SeqCst);
            FREES.store(0, Ordering::SeqCst);
        }
        COUNT_HERE.with(|c| c.set(on));
    }
}
static COUNTING: CountingFlag = CountingFlag;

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

fn horizon_config() -> SolverConfig {
    SolverConfig { mode: SolverMode::Horizon, ..Default::default() }
}

#[test]
fn twenty_thousand_cycles_allocate_nothing() {
    cycles_allocate_nothing(SolverConfig::default());
}

#[test]
fn twenty_thousand_horizon_cycles_allocate_nothing() {
    cycles_allocate_nothing(horizon_config());
}

fn cycles_allocate_nothing(cfg: SolverConfig) {
    let m = fr3();
    let q0 = ready();
    let start = tip_pose(&m, &q0);
    let scenes =
        [obstacle_scene(&m, &q0, 0, 0, 1), obstacle_scene(&m, &q0, 8, 6, 2), obstacle_scene(&m, &q0, 64, 6, 3)];
    let mut ctl = Controller::new(&m, cfg, ShapingConfig::default(), &q0).unwrap();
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

/// A clock that, when armed, makes every solve overrun its budget.
struct SometimesLate {
    t: std::cell::Cell<u64>,
    late: std::cell::Cell<bool>,
}
impl rt_core::clock::Clock for SometimesLate {
    fn now_ns(&self) -> u64 {
        let step = if self.late.get() { 1_000_000 } else { 1 };
        self.t.set(self.t.get() + step);
        self.t.get()
    }
}

#[test]
fn hundred_thousand_core_cycles_with_every_input_changing_allocate_nothing() {
    core_cycles_allocate_nothing(rt_core::control_core::CoreConfig::default(), 100_000);
}

#[test]
fn horizon_core_cycles_with_every_input_changing_allocate_nothing() {
    let cfg = rt_core::control_core::CoreConfig { solver: horizon_config(), ..Default::default() };
    core_cycles_allocate_nothing(cfg, 30_000);
}

fn core_cycles_allocate_nothing(cfg: rt_core::control_core::CoreConfig, cycles: u64) {
    use hil_tests::core_sim::CoreSim;
    use rt_core::control_core::RobotState;
    let m = fr3();
    let q0 = ready();
    let start = tip_pose(&m, &q0);
    let scenes =
        [obstacle_scene(&m, &q0, 0, 0, 1), obstacle_scene(&m, &q0, 8, 6, 2), obstacle_scene(&m, &q0, 64, 6, 3)];
    let mut sim = CoreSim::new(&m, cfg, &q0);
    sim.record = false;
    let clock = SometimesLate { t: std::cell::Cell::new(0), late: std::cell::Cell::new(false) };
    let mut states = [0u32; 5];
    COUNTING.store(true, Ordering::SeqCst);
    for k in 0..cycles {
        let phase = k % 10_000;
        // Operator: engage, move, release (Hold), pause (timeouts -> SafePosture), invalid samples.
        if !(6000..7500).contains(&phase) {
            let mut t = circle_target(&start, (phase as f64) * 1e-3);
            if phase < 50 {
                t = tip_pose(&m, sim.core.last_command());
            }
            let deadman = phase >= 10 && !(3000..3300).contains(&phase);
            sim.send_operator(&t, deadman, (4000..4100).contains(&phase));
            if phase % 777 == 0 {
                let mut s = sim.operator.unwrap();
                s.quaternion_xyzw = [f64::NAN, 0.0, 0.0, 1.0];
                sim.operator = Some(s);
            }
        }
        // Perception: changing scenes, a stale period.
        if !(8000..8700).contains(&phase) && phase % 33 == 0 {
            sim.send_obstacles(scenes[((k / 2500) % 3) as usize]);
        }
        // Overruns now and then; a robot-state fault and reset once per phase.
        clock.late.set((5000..5050).contains(&phase));
        if phase == 9000 {
            let mut q = *sim.core.last_command();
            q[1] += 0.3;
            sim.robot = Some(RobotState::at_rest(sim.now_ns(), q));
            sim.plant_publishes = false;
        }
        if phase == 9500 {
            let q = *sim.core.last_command();
            sim.core.reset_fault(&q);
            sim.plant_publishes = true;
            sim.robot = Some(RobotState::at_rest(sim.now_ns(), q));
        }
        let out = sim.step_with_clock(&clock);
        states[out.decision.state as usize] += 1;
    }
    COUNTING.store(false, Ordering::SeqCst);
    eprintln!("cycles per state (Idle, Tracking, Hold, SafePosture, Fault): {states:?}");
    assert!(states.iter().all(|n| *n > 0), "every state visited: {states:?}");
    assert_eq!(ALLOCS.load(Ordering::SeqCst), 0, "allocations during the core cycles");
    assert_eq!(FREES.load(Ordering::SeqCst), 0, "deallocations during the core cycles");
}

#[test]
fn core_cycles_that_emit_requests_and_receive_suggestions_allocate_nothing() {
    use hil_tests::core_sim::CoreSim;
    use rt_core::control_core::CoreConfig;
    use rt_core::math::{rot_from_axis_angle, Vec3};
    use rt_core::reseed::{IkSuggestion, SuggestionSource, SuggestionVerdict};
    let m = fr3();
    let q0 = ready();
    let start = tip_pose(&m, &q0);
    let mut cfg = CoreConfig::default();
    cfg.supervisor.perception_required = false;
    let mut sim = CoreSim::new(&m, cfg, &q0);
    sim.record = false;
    let far = Transform::new(
        start.rot * rot_from_axis_angle(&Vec3::new(0.0, 0.0, 1.0), 2.0),
        start.pos + Vec3::new(0.0, 0.1, -0.1),
    );
    let (mut requests, mut accepted, mut rejected) = (0u32, 0u32, 0u32);
    let mut pending = None;
    COUNTING.store(true, Ordering::SeqCst);
    for k in 0..6000u64 {
        let phase = k % 3000;
        let t = if phase < 400 { tip_pose(&m, sim.core.last_command()) } else { far };
        sim.send_operator(&t, (20..2900).contains(&phase), false);
        if let Some((due, id, q)) = pending {
            if sim.cycle >= due {
                // The answer: the command it was asked from (valid), every other one spoiled (wrong id).
                let request_id = if k % 2 == 0 { id } else { id + 100 };
                let s = IkSuggestion {
                    request_id,
                    q,
                    source: SuggestionSource::Gpu,
                    position_error_m: 1e-4,
                    rotation_error_rad: 1e-4,
                    stamp_ns: sim.now_ns(),
                };
                sim.suggestion = Some(s);
                pending = None;
            }
        }
        let out = sim.step();
        if let Some(r) = out.ik_request {
            requests += 1;
            pending = Some((sim.cycle + 10, r.id, r.q_from));
        }
        match out.suggestion_verdict {
            Some(SuggestionVerdict::Accepted) => accepted += 1,
            Some(_) => rejected += 1,
            None => {}
        }
    }
    COUNTING.store(false, Ordering::SeqCst);
    eprintln!("requests {requests}, suggestions accepted {accepted}, ignored {rejected}");
    assert!(requests > 0 && accepted > 0 && rejected > 0, "requests {requests}, verdicts {accepted} + {rejected}");
    assert_eq!(ALLOCS.load(Ordering::SeqCst), 0, "allocations during the core cycles");
    assert_eq!(FREES.load(Ordering::SeqCst), 0, "deallocations during the core cycles");
}
