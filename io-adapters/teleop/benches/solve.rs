//! One full control cycle (solver with all seven costs, warm start, command
//! shaping) with 0, 8, 32 and 64 obstacle primitives, hot caches; then the
//! horizon mode with 4, 8 and 16 knots and 64 primitives. The
//! cold-cache figure inside a real 1 ms loop is `teleop bench solve`.
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use rt_core::clock::NoClock;
use rt_core::controller::{Controller, UpdateMode};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::model::MAX_JOINTS;
use rt_core::model::READY_Q;
use rt_core::optimizer::{SolverConfig, SolverMode};
use rt_core::shaping::ShapingConfig;
use teleop::bench_scene::{circle_target, obstacle_scene};

fn bench(c: &mut Criterion) {
    let model = teleop::demo::demo_model().unwrap();
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    let mut kin = Kinematics::new();
    forward_kinematics(&model, &q0, &mut kin);
    let start = kin.world_t_tip;
    let mut group = c.benchmark_group("control_cycle");
    for n in [0usize, 8, 32, 64] {
        let obstacles = obstacle_scene(&model, &q0, n, 6.min(n.saturating_sub(1)), 42);
        let mut ctl = Controller::new(&model, SolverConfig::default(), ShapingConfig::default(), &q0).unwrap();
        let mut k = 0u64;
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| {
                k += 1;
                let target = circle_target(&start, (k % 60_000) as f64 * 1e-3);
                std::hint::black_box(ctl.update(&model, &target, &obstacles, 1.0, UpdateMode::Track, &NoClock))
            })
        });
    }
    group.finish();
    let mut group = c.benchmark_group("control_cycle_horizon_64_obstacles");
    let obstacles = obstacle_scene(&model, &q0, 64, 6, 42);
    for h in [4u32, 8, 16] {
        let cfg = SolverConfig {
            mode: SolverMode::Horizon,
            horizon: rt_core::optimizer::HorizonConfig { knots: h, ..Default::default() },
            ..Default::default()
        };
        let mut ctl = Controller::new(&model, cfg, ShapingConfig::default(), &q0).unwrap();
        let mut k = 0u64;
        group.bench_with_input(BenchmarkId::from_parameter(h), &h, |b, _| {
            b.iter(|| {
                k += 1;
                let target = circle_target(&start, (k % 60_000) as f64 * 1e-3);
                std::hint::black_box(ctl.update(&model, &target, &obstacles, 1.0, UpdateMode::Track, &NoClock))
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
