//! The perception pipeline on one core, 640 x 480 depth frames of the
//! simulated demo scene (`sim::demo_scene`: 5 objects on and above the
//! table, the FR3 in view, structured-light-like noise),
//! at 2 cm and 1 cm voxels.
//!
//! `per_frame/*`: one frame per update (each update integrates one camera's
//! frame, then clusters and fits: the cost of one frame when every frame
//! triggers an update). `four_cameras/*`: one update with the frames of 4
//! cameras. The stage benches (`integrate`, `filter`, `cluster`, `fit`)
//! measure the pipeline's own per-stage timers (`PerceptionOutput::timing_ms`)
//! through `iter_custom`; `total` is the wall time of `process`.
//!
//! Run on one core: `taskset -c 0 cargo bench -p teleop-perception --bench perception`.

use criterion::{criterion_group, criterion_main, Criterion};
use std::f64::consts::PI;
use std::hint::black_box;
use std::time::Duration;
use teleop_description::robot_description::{load_builtin, BuiltinRobot, CollisionSource, LoadOptions};
use teleop_perception::sim::{demo_cameras, demo_scene, render, NoiseModel};
use teleop_perception::{CameraModel, DepthFrame, PerceptionConfig, PerceptionPipeline, RobotStateHistory, TimingMs};

struct Setup {
    model: rt_core::model::RobotModel,
    cams: Vec<CameraModel>,
    depth: Vec<Vec<f32>>,
    hist: RobotStateHistory,
}

fn setup() -> Setup {
    let model = load_builtin(
        BuiltinRobot::Fr3,
        &LoadOptions {
            base: None,
            tip: BuiltinRobot::Fr3.default_tip(),
            collision: CollisionSource::Urdf { tolerance_m: 0.005 },
            dynamic_limits: None,
        },
    )
    .unwrap()
    .model;
    let mut q = [0.0; 8];
    q[..7].copy_from_slice(&[0.0, -PI / 4.0, 0.0, -3.0 * PI / 4.0, 0.0, PI / 2.0, PI / 4.0]);
    let cams = demo_cameras(640, 480);
    let scene = demo_scene();
    let snap = scene.snapshot(0.0, Some((&model, &q)));
    let depth = cams
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let mut d = Vec::new();
            render(c, &snap, 4.0, Some(&NoiseModel { seed: i as u64, ..Default::default() }), &mut d, None);
            d
        })
        .collect();
    Setup { model, cams, depth, hist: RobotStateHistory::at_rest(&q) }
}

fn stage(t: &TimingMs, which: &str) -> f64 {
    match which {
        "integrate" => t.integrate,
        "filter" => t.filter,
        "cluster" => t.cluster,
        "fit" => t.fit,
        _ => t.total(),
    }
}

fn bench(c: &mut Criterion) {
    let s = setup();
    for (voxel, name) in [(0.02, "2cm"), (0.01, "1cm")] {
        for per_update in [1usize, 4] {
            let group_name = if per_update == 1 { format!("per_frame_{name}") } else { format!("four_cameras_{name}") };
            let mut g = c.benchmark_group(group_name);
            g.sample_size(20).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
            let mut p = PerceptionPipeline::new(PerceptionConfig::new(s.cams.clone(), voxel), &s.model).unwrap();
            let mut k = 0u64;
            // One update: `per_update` frames, cycling through the cameras.
            let mut step = |p: &mut PerceptionPipeline| {
                let frames: Vec<DepthFrame> = (0..per_update)
                    .map(|j| {
                        let cam = (k as usize * per_update + j) % s.cams.len();
                        DepthFrame { camera: cam, stamp_ns: k * 33_333_333, depth_m: &s.depth[cam] }
                    })
                    .collect();
                k += 1;
                p.process(&frames, &s.hist).unwrap()
            };
            for _ in 0..8 {
                step(&mut p); // steady state of the map
            }
            for which in ["integrate", "filter", "cluster", "fit"] {
                g.bench_function(which, |b| {
                    b.iter_custom(|iters| {
                        let mut ms = 0.0;
                        for _ in 0..iters {
                            ms += stage(&black_box(step(&mut p)).timing_ms, which);
                        }
                        Duration::from_secs_f64(ms * 1e-3)
                    })
                });
            }
            g.bench_function("total", |b| b.iter(|| black_box(step(&mut p))));
            g.finish();
        }
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
