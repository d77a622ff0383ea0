//! The perception pipeline on simulated scenes: known boxes, spheres and
//! cylinders on and above the table, seen by 2 to 4 depth cameras, with the
//! FR3 in view (drawn as its collision spheres).
//!
//! What is checked:
//! * every object is recovered, the centre of its primitive within 2 cm of the
//!   centre of the object's part inside the workspace;
//! * covering: every depth point of the latest frames that lies on an object,
//!   inside the workspace and farther than `robot_padding_m + voxel
//!   half-diagonal` from the robot's spheres, is inside the union of the
//!   primitives carrying that object's id (exactly, no tolerance);
//! * the arm is never an obstacle: no extra obstacle, and every primitive is
//!   clear of the robot's collision spheres at the frame's configuration
//!   (distance > 0), at several configurations and while the arm moves;
//! * a moving box keeps one id and its velocity is within 20 % of the truth;
//! * a removed obstacle is gone within 0.5 s at 30 Hz.

use rt_core::geometry::{Box3, Primitive, Sphere};
use rt_core::math::{rot_from_axis_angle, Mat3, Vec3};
use rt_core::model::{JointVector, RobotModel};
use std::f64::consts::PI;
use teleop_description::robot_description::{load_builtin, BuiltinRobot, CollisionSource, LoadOptions};
use teleop_perception::sim::{label, render, robot_spheres, Motion, NoiseModel, Shape, SimObject, SimScene};
use teleop_perception::{
    look_at, CameraModel, DepthFrame, PerceptionConfig, PerceptionOutput, PerceptionPipeline, RobotStateHistory,
};

const READY: [f64; 7] = [0.0, -PI / 4.0, 0.0, -3.0 * PI / 4.0, 0.0, PI / 2.0, PI / 4.0];
const FRAME_NS: u64 = 33_333_333;

fn fr3() -> RobotModel {
    let opts = LoadOptions {
        base: None,
        tip: BuiltinRobot::Fr3.default_tip(),
        collision: CollisionSource::Urdf { tolerance_m: 0.005 },
        dynamic_limits: None,
    };
    load_builtin(BuiltinRobot::Fr3, &opts).unwrap().model
}

fn qv(a: [f64; 7]) -> JointVector {
    let mut q = [0.0; 8];
    q[..7].copy_from_slice(&a);
    q
}

/// Up to 4 cameras around the table, looking at the objects (front, left,
/// right, and one over the robot's shoulder).
fn cameras(n: usize, width: usize, height: usize) -> Vec<CameraModel> {
    let target = Vec3::new(0.45, 0.0, 0.15);
    [Vec3::new(1.4, 0.0, 0.9), Vec3::new(0.5, 1.1, 0.9), Vec3::new(0.5, -1.1, 0.9), Vec3::new(-0.4, 0.2, 1.3)]
        .iter()
        .take(n)
        .enumerate()
        .map(|(i, e)| CameraModel::with_fov(&format!("cam{i}"), width, height, 1.2, look_at(*e, target, Vec3::z())))
        .collect()
}

fn static_objects() -> Vec<SimObject> {
    vec![
        // A box standing on the table, yawed.
        SimObject::fixed(Shape::Box(Box3 {
            center: Vec3::new(0.55, -0.25, 0.1),
            half_extents: Vec3::new(0.06, 0.04, 0.1),
            rot: rot_from_axis_angle(&Vec3::z(), 0.5),
        })),
        // A floating ball.
        SimObject::fixed(Shape::Sphere(Sphere { center: Vec3::new(0.5, 0.3, 0.25), radius: 0.06 })),
        // An upright cylinder on the table.
        SimObject::fixed(Shape::Cylinder { a: Vec3::new(0.3, 0.4, 0.0), b: Vec3::new(0.3, 0.4, 0.25), radius: 0.04 }),
        // A tilted box in the air.
        SimObject::fixed(Shape::Box(Box3 {
            center: Vec3::new(0.75, 0.1, 0.35),
            half_extents: Vec3::new(0.05, 0.08, 0.03),
            rot: rot_from_axis_angle(&Vec3::new(1.0, 1.0, 0.0).normalize(), 0.6),
        })),
    ]
}

struct Views {
    depth: Vec<Vec<f32>>,
    labels: Vec<Vec<i32>>,
}

fn render_all(
    cams: &[CameraModel],
    scene: &SimScene,
    t: f64,
    q: &JointVector,
    model: &RobotModel,
    noise: Option<NoiseModel>,
) -> Views {
    let snap = scene.snapshot(t, Some((model, q)));
    let mut v = Views { depth: Vec::new(), labels: Vec::new() };
    for (i, c) in cams.iter().enumerate() {
        let (mut d, mut l) = (Vec::new(), Vec::new());
        let n = noise.map(|n| NoiseModel { seed: n.seed + 1000 * i as u64 + (t * 1000.0) as u64, ..n });
        render(c, &snap, 4.0, n.as_ref(), &mut d, Some(&mut l));
        v.depth.push(d);
        v.labels.push(l);
    }
    v
}

fn frames(v: &Views, stamp_ns: u64) -> Vec<DepthFrame<'_>> {
    v.depth.iter().enumerate().map(|(i, d)| DepthFrame { camera: i, stamp_ns, depth_m: d }).collect()
}

fn center_of(p: &Primitive) -> Vec3 {
    p.bounding_sphere().map(|(c, _)| c).unwrap_or_default()
}

/// The centre of the object's part above `zmin` (the objects are upright or
/// floating: clip the vertical extent of the bounding box).
fn clipped_center(s: &Shape, zmin: f64) -> Vec3 {
    let c = s.center();
    let (lo, hi) = match s {
        Shape::Box(b) => {
            let ext = (0..3).map(|k| b.rot.row(2)[k].abs() * b.half_extents[k]).sum::<f64>();
            (c.z - ext, c.z + ext)
        }
        Shape::Cylinder { a, b, .. } => (a.z.min(b.z), a.z.max(b.z)),
        _ => return c,
    };
    Vec3::new(c.x, c.y, 0.5 * (lo.max(zmin) + hi))
}

fn clearance(out: &PerceptionOutput, model: &RobotModel, q: &JointVector) -> f64 {
    let spheres = robot_spheres((model, q));
    let mut best = f64::INFINITY;
    for o in out.obstacles.as_slice() {
        for (c, r) in &spheres {
            best = best.min(o.primitive.distance_to_sphere(c, *r).distance);
        }
    }
    best
}

/// The id of the obstacle whose primitive centre is closest to `c`, and the distance.
fn nearest(out: &PerceptionOutput, c: &Vec3) -> Option<(u32, f64)> {
    out.obstacles
        .as_slice()
        .iter()
        .map(|o| (o.id, (center_of(&o.primitive) - c).norm()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// Check the covering guarantee on the depth points of the latest frames;
/// returns (checked points, points not covered).
fn check_cover(
    out: &PerceptionOutput,
    cams: &[CameraModel],
    views: &Views,
    cfg: &PerceptionConfig,
    model: &RobotModel,
    q: &JointVector,
    ids: &[u32],
) -> (usize, usize) {
    let robot = robot_spheres((model, q));
    let keep_off = cfg.robot_padding_m + cfg.voxel_half_diagonal();
    let (lo, hi) = (cfg.workspace_min, cfg.workspace_max);
    let (mut checked, mut missed) = (0, 0);
    for (ci, c) in cams.iter().enumerate() {
        for v in 0..c.height {
            for u in 0..c.width {
                let i = v * c.width + u;
                let l = views.labels[ci][i];
                let d = views.depth[ci][i];
                if l < 0 || d <= 0.0 {
                    continue;
                }
                let p = c.world_t_camera.transform_point(&(c.pixel_ray(u, v) * d as f64));
                if (0..3).any(|k| p[k] < lo[k] || p[k] >= hi[k])
                    || robot.iter().any(|(rc, r)| (p - rc).norm() <= r + keep_off)
                {
                    continue;
                }
                checked += 1;
                let id = ids[l as usize];
                let covered = out
                    .obstacles
                    .as_slice()
                    .iter()
                    .filter(|o| o.id == id)
                    .any(|o| o.primitive.distance_to_sphere(&p, 0.0).distance <= 0.0);
                missed += !covered as usize;
            }
        }
    }
    (checked, missed)
}

/// Run `updates` updates of a static scene; return the pipeline's config and the last output.
fn run_static(
    cams: &[CameraModel],
    scene: &SimScene,
    q: &JointVector,
    voxel: f64,
    updates: u64,
    noise: Option<NoiseModel>,
) -> (PerceptionConfig, PerceptionOutput, Views) {
    let model = fr3();
    let cfg = PerceptionConfig::new(cams.to_vec(), voxel);
    let mut p = PerceptionPipeline::new(cfg.clone(), &model).unwrap();
    let hist = RobotStateHistory::at_rest(q);
    let mut last = None;
    for k in 0..updates {
        let t = k as f64 / 30.0;
        let views = render_all(cams, scene, t, q, &model, noise.map(|n| NoiseModel { seed: k, ..n }));
        let out = p.process(&frames(&views, k * FRAME_NS), &hist).unwrap();
        last = Some((out, views));
    }
    let (out, views) = last.unwrap();
    (cfg, out, views)
}

/// Recovered, centred, covering, clear of the arm: per object its track id.
fn check_static(
    cfg: &PerceptionConfig,
    out: &PerceptionOutput,
    views: &Views,
    scene: &SimScene,
    q: &JointVector,
    what: &str,
) {
    let model = fr3();
    let mut ids = Vec::new();
    for (k, o) in scene.objects.iter().enumerate() {
        let c = clipped_center(&o.shape, cfg.workspace_min.z);
        let (id, err) = nearest(out, &c).unwrap_or_else(|| panic!("{what}: no obstacles"));
        assert!(err <= 0.02, "{what}: object {k} centre error {err:.4} m; {:#?}", out.obstacles.as_slice());
        ids.push(id);
    }
    let mut distinct = ids.clone();
    distinct.sort();
    distinct.dedup();
    assert_eq!(distinct.len(), ids.len(), "{what}: two objects share a primitive: {ids:?}");
    let n_ids = {
        let mut v: Vec<u32> = out.obstacles.as_slice().iter().map(|o| o.id).collect();
        v.sort();
        v.dedup();
        v.len()
    };
    assert_eq!(n_ids, scene.objects.len(), "{what}: extra obstacles (the arm?): {:#?}", out.obstacles.as_slice());
    let cl = clearance(out, &model, q);
    assert!(cl > 0.0, "{what}: a primitive overlaps the robot by {cl}");
    let (checked, missed) = check_cover(out, &cfg.cameras, views, cfg, &model, q, &ids);
    assert!(checked > 1000, "{what}: only {checked} points checked");
    assert_eq!(missed, 0, "{what}: {missed} of {checked} visible object points are outside their primitive");
    println!(
        "{what}: {} obstacles, clearance {cl:.3} m, {checked} points covered, {:?}",
        out.obstacles.len(),
        out.timing_ms
    );
}

#[test]
fn static_objects_are_recovered_centred_and_covered_with_2_to_4_cameras() {
    let scene = SimScene { table_height: Some(0.0), objects: static_objects() };
    let q = qv(READY);
    for (n, voxel) in [(4, 0.02), (4, 0.01), (3, 0.02), (2, 0.01)] {
        let cams = cameras(n, 640, 480);
        // Cameras 0 and 1 alone do not see the box behind the sphere well: with two, use 0 and 2 ...
        let cams = if n == 2 { vec![cams[0].clone(), cameras(3, 640, 480)[2].clone()] } else { cams };
        let scene2 = if n == 2 {
            SimScene { objects: vec![scene.objects[0], scene.objects[3]], ..scene.clone() }
        } else {
            scene.clone()
        };
        let (cfg, out, views) = run_static(&cams, &scene2, &q, voxel, 3, None);
        check_static(&cfg, &out, &views, &scene2, &q, &format!("{n} cameras, {voxel} m voxels"));
    }
}

#[test]
fn noisy_depth_with_dropouts_still_covers_the_measured_points() {
    let scene = SimScene { table_height: Some(0.0), objects: static_objects() };
    let q = qv(READY);
    let cams = cameras(4, 640, 480);
    let noise = NoiseModel { sigma_m: 0.001, sigma_per_m2: 0.002, dropout: 0.02, seed: 3 };
    let (cfg, out, views) = run_static(&cams, &scene, &q, 0.01, 5, Some(noise));
    check_static(&cfg, &out, &views, &scene, &q, "noisy, 4 cameras, 0.01 m");
}

/// The largest displacement of a box corner between two boxes (corners in order).
fn corner_shift(a: &Box3, b: &Box3) -> f64 {
    let corner = |x: &Box3, k: usize| {
        let s = Vec3::new(
            if k & 1 == 0 { -1.0 } else { 1.0 },
            if k & 2 == 0 { -1.0 } else { 1.0 },
            if k & 4 == 0 { -1.0 } else { 1.0 },
        );
        x.center + x.rot * s.component_mul(&x.half_extents)
    };
    // The boxes' axes may be labelled differently: compare each corner of `a`
    // with the nearest corner of `b`.
    (0..8)
        .map(|i| (0..8).map(|j| (corner(a, i) - corner(b, j)).norm()).fold(f64::INFINITY, f64::min))
        .fold(0.0, f64::max)
}

/// Scenario B's wall, seen like the demo sees it (4 cameras, 320 x 240, 2 cm
/// voxels, depth noise), the arm at rest beside it: `hold` on or off; the
/// largest per-update corner shift of its box after the first 10 updates.
fn wall_steadiness(hold: bool) -> f64 {
    let model = fr3();
    let wall =
        Box3 { center: Vec3::new(0.5, 0.0, 0.09), half_extents: Vec3::new(0.1, 0.03, 0.09), rot: Mat3::identity() };
    let scene = SimScene { table_height: Some(0.0), objects: vec![SimObject::fixed(Shape::Box(wall))] };
    let q = qv(READY);
    let cams = cameras(4, 320, 240);
    let mut cfg = PerceptionConfig::new(cams.clone(), 0.02);
    if !hold {
        cfg.static_hold_speed_m_per_s = 0.0;
    }
    let mut p = PerceptionPipeline::new(cfg.clone(), &model).unwrap();
    let hist = RobotStateHistory::at_rest(&q);
    let (mut prev, mut worst) = (None::<Box3>, 0.0f64);
    for k in 0..60u64 {
        let noise = NoiseModel { seed: k, ..NoiseModel::default() };
        let views = render_all(&cams, &scene, k as f64 / 30.0, &q, &model, Some(noise));
        let out = p.process(&frames(&views, k * FRAME_NS), &hist).unwrap();
        let boxes: Vec<Box3> = out
            .obstacles
            .as_slice()
            .iter()
            .filter_map(|o| if let Primitive::Box(b) = o.primitive { Some(b) } else { None })
            .collect();
        assert_eq!(out.obstacles.len(), 1, "update {k}: {:#?}", out.obstacles.as_slice());
        let Some(b) = boxes.first().copied() else { panic!("update {k}: the wall is not a box: {:?}", out.obstacles) };
        // Always covering (the measured points inside the reported box).
        let (checked, missed) =
            check_cover(&out, &cfg.cameras, &views, &cfg, &model, &q, &[out.obstacles.as_slice()[0].id]);
        assert!(checked > 100 && missed == 0, "update {k}: {missed} of {checked} points outside");
        if let (Some(a), true) = (prev, k >= 10) {
            worst = worst.max(corner_shift(&a, &b));
        }
        prev = Some(b);
    }
    worst
}

#[test]
fn a_still_box_is_steady_under_depth_noise_and_still_covered() {
    let held = wall_steadiness(true);
    let raw = wall_steadiness(false);
    println!("scenario B's wall, largest per-update corner shift: held {:.1} mm, raw {:.1} mm", held * 1e3, raw * 1e3);
    assert!(held <= 0.005, "held {held}");
    assert!(held <= raw, "held {held} raw {raw}");
}

/// Configurations with the arm among the objects; the objects sit close to
/// the arm (a few centimetres) but do not touch it.
#[test]
fn the_arm_is_never_an_obstacle_at_several_configurations() {
    let model = fr3();
    let cams = cameras(4, 640, 480);
    let configs = [
        READY,
        [0.5, 0.3, 0.0, -1.8, 0.0, 2.1, 0.8],
        [-0.7, 0.1, 0.2, -2.0, 0.1, 2.0, 0.0],
        [0.3, 0.6, -0.2, -1.2, 0.2, 1.9, 0.5],
        [1.0, -0.2, -0.5, -2.4, 0.3, 1.8, 1.5],
    ];
    for (k, a) in configs.iter().enumerate() {
        let q = qv(*a);
        // Keep the objects that do not intersect the arm (at least 1 cm away).
        let spheres = robot_spheres((&model, &q));
        let objects: Vec<SimObject> = static_objects()
            .into_iter()
            .filter(|o| spheres.iter().all(|(c, r)| o.shape.signed_distance(c) > r + 0.01))
            .collect();
        let gap = objects
            .iter()
            .map(|o| spheres.iter().map(|(c, r)| o.shape.signed_distance(c) - r).fold(f64::MAX, f64::min))
            .fold(f64::MAX, f64::min);
        let scene = SimScene { table_height: Some(0.0), objects };
        let (cfg, out, views) = run_static(&cams, &scene, &q, 0.02, 2, None);
        println!("config {k}: {} objects, closest {gap:.3} m from the arm, {:?}", scene.objects.len(), out.stats);
        assert!(out.stats.robot_pixels > 10_000, "config {k}: the arm is not in view");
        check_static(&cfg, &out, &views, &scene, &q, &format!("config {k}"));
    }
}

#[test]
fn a_moving_arm_is_filtered_at_each_frames_configuration() {
    let model = fr3();
    let cams = cameras(2, 320, 240);
    let scene = SimScene { table_height: Some(0.0), objects: vec![static_objects()[0], static_objects()[1]] };
    let cfg = PerceptionConfig::new(cams.clone(), 0.02);
    let mut p = PerceptionPipeline::new(cfg, &model).unwrap();
    // Joint states at 100 Hz (ahead of the frames), frames at 30 Hz: the
    // frame's configuration is interpolated. The arm sweeps ~1 rad/s.
    let q_at = |t: f64| {
        let mut a = READY;
        a[0] = 0.8 * (1.5 * t).sin();
        a[1] = -PI / 4.0 + 0.4 * (1.1 * t).sin();
        a[3] = -3.0 * PI / 4.0 + 0.5 * (0.9 * t).sin();
        qv(a)
    };
    let mut hist = RobotStateHistory::new(64);
    let mut next_state = 0u64;
    for k in 0..45u64 {
        let stamp = k * FRAME_NS;
        while next_state <= stamp + 20_000_000 {
            hist.push(next_state, &q_at(next_state as f64 * 1e-9));
            next_state += 10_000_000;
        }
        let t = stamp as f64 * 1e-9;
        let q = q_at(t);
        let views = render_all(&cams, &scene, t, &q, &model, None);
        let out = p.process(&frames(&views, stamp), &hist).unwrap();
        let cl = clearance(&out, &model, &q);
        assert!(cl > 0.0, "frame {k}: a primitive overlaps the moving arm by {cl}: {:#?}", out.obstacles.as_slice());
        let mut ids: Vec<u32> = out.obstacles.as_slice().iter().map(|o| o.id).collect();
        ids.dedup();
        assert!(ids.len() <= 2, "frame {k}: the arm left obstacles: {:#?}", out.obstacles.as_slice());
    }
}

fn track_moving(scene: &SimScene, truth: Vec3, what: &str) {
    let model = fr3();
    let cams = cameras(2, 320, 240);
    let q = qv(READY);
    let cfg = PerceptionConfig::new(cams.clone(), 0.02);
    let mut p = PerceptionPipeline::new(cfg, &model).unwrap();
    let hist = RobotStateHistory::at_rest(&q);
    let mut id = None;
    let mut worst: f64 = 0.0;
    for k in 0..60u64 {
        let t = k as f64 / 30.0;
        let views = render_all(&cams, scene, t, &q, &model, None);
        let out = p.process(&frames(&views, k * FRAME_NS), &hist).unwrap();
        let c = scene.objects[0].at(t).unwrap().center();
        let (this, err) = nearest(&out, &c).unwrap();
        assert!(err < 0.06, "{what}: frame {k}: nearest primitive {err} m off");
        if k >= 5 {
            assert_eq!(*id.get_or_insert(this), this, "{what}: frame {k}: the id changed");
        }
        if k >= 30 {
            let o = out.obstacles.as_slice().iter().find(|o| o.id == this).unwrap();
            let rel = (o.velocity - truth).norm() / truth.norm();
            worst = worst.max(rel);
            assert!(
                rel <= 0.2,
                "{what}: frame {k}: velocity {:?}, truth {truth:?} ({:.0} % off)",
                o.velocity,
                rel * 100.0
            );
        }
    }
    println!("{what}: one id, velocity at most {:.1} % off after 1 s", worst * 100.0);
}

#[test]
fn a_moving_box_keeps_one_id_and_its_velocity() {
    let v = Vec3::new(0.0, 0.25, 0.0);
    let b = Shape::Box(Box3 {
        center: Vec3::new(0.6, -0.3, 0.08),
        half_extents: Vec3::new(0.05, 0.05, 0.06),
        rot: rot_from_axis_angle(&Vec3::z(), 0.3),
    });
    track_moving(&SimScene { table_height: Some(0.0), objects: vec![SimObject::moving(b, v)] }, v, "moving box");
    // A conveyor: a box along a diagonal line at 0.2 m/s (no wrap within the test).
    let start = Vec3::new(0.8, -0.2, 0.06);
    let end = Vec3::new(0.2, 0.4, 0.06);
    let speed = 0.2;
    let conveyor = SimObject {
        shape: Shape::Box(Box3 {
            center: start,
            half_extents: Vec3::new(0.04, 0.06, 0.04),
            rot: rot_from_axis_angle(&Vec3::z(), -PI / 4.0),
        }),
        motion: Motion::Conveyor { start, end, speed },
        appear_s: f64::NEG_INFINITY,
        vanish_s: f64::INFINITY,
    };
    track_moving(&SimScene { table_height: Some(0.0), objects: vec![conveyor] }, conveyor.velocity(), "conveyor box");
}

#[test]
fn a_removed_obstacle_is_gone_within_half_a_second() {
    let model = fr3();
    let q = qv(READY);
    for (n, voxel) in [(2, 0.02), (1, 0.01)] {
        let cams = cameras(n, 320, 240);
        let shape = Shape::Box(Box3 {
            center: Vec3::new(0.6, 0.2, 0.12),
            half_extents: Vec3::new(0.06, 0.06, 0.12),
            rot: rot_from_axis_angle(&Vec3::z(), 0.2),
        });
        let removed_at = 1.0;
        let scene = SimScene {
            table_height: Some(0.0),
            objects: vec![
                SimObject { vanish_s: removed_at, ..SimObject::fixed(shape) },
                SimObject::fixed(Shape::Sphere(Sphere { center: Vec3::new(0.5, -0.3, 0.2), radius: 0.05 })),
            ],
        };
        let cfg = PerceptionConfig::new(cams.clone(), voxel);
        let mut p = PerceptionPipeline::new(cfg, &model).unwrap();
        let hist = RobotStateHistory::at_rest(&q);
        let mut gone_after = None;
        for k in 0..60u64 {
            let t = k as f64 / 30.0;
            let views = render_all(&cams, &scene, t, &q, &model, None);
            let out = p.process(&frames(&views, k * FRAME_NS), &hist).unwrap();
            let present = out
                .obstacles
                .as_slice()
                .iter()
                .any(|o| o.primitive.distance_to_sphere(&shape.center(), 0.0).distance < 0.05);
            if t < removed_at {
                assert!(present, "{n} cameras: frame {k}: the box is not seen");
                gone_after = None;
            } else if !present && gone_after.is_none() {
                gone_after = Some(t - removed_at);
            } else if present {
                gone_after = None;
            }
            // The other obstacle stays.
            assert!(nearest(&out, &Vec3::new(0.5, -0.3, 0.2)).unwrap().1 < 0.02);
        }
        let g = gone_after.expect("the removed box never disappeared");
        println!("{n} cameras, {voxel} m: removed box gone {:.0} ms after removal", g * 1e3);
        assert!(g <= 0.5, "{n} cameras: gone only after {g} s");
    }
}

#[test]
fn bad_frames_are_refused_without_integrating() {
    let model = fr3();
    let cams = cameras(1, 64, 48);
    let mut p = PerceptionPipeline::new(PerceptionConfig::new(cams, 0.02), &model).unwrap();
    let hist = RobotStateHistory::at_rest(&qv(READY));
    let d = vec![0.0f32; 64 * 48];
    let short = vec![0.0f32; 10];
    assert!(p
        .process(&[DepthFrame { camera: 1, stamp_ns: 0, depth_m: &d }], &hist)
        .unwrap_err()
        .to_string()
        .contains("camera index 1"));
    assert!(p
        .process(&[DepthFrame { camera: 0, stamp_ns: 0, depth_m: &short }], &hist)
        .unwrap_err()
        .to_string()
        .contains("10 depth values"));
    assert!(p.process(&[DepthFrame { camera: 0, stamp_ns: 0, depth_m: &d }], &RobotStateHistory::new(4)).is_err());
    let out = p.process(&[DepthFrame { camera: 0, stamp_ns: 0, depth_m: &d }], &hist).unwrap();
    assert!(out.obstacles.is_empty());
    // A model without spheres, a bad config.
    let bare =
        load_builtin(BuiltinRobot::Fr3, &LoadOptions::kinematics(&BuiltinRobot::Fr3.default_tip())).unwrap().model;
    assert!(PerceptionPipeline::new(PerceptionConfig::new(vec![], 0.02), &bare).unwrap_err().contains("spheres"));
    let mut cfg = PerceptionConfig::new(vec![], 0.02);
    cfg.robot_padding_m = 0.01;
    assert!(PerceptionPipeline::new(cfg, &model).unwrap_err().contains("robot_padding_m"));
    let _ = label::NONE;
}

/// A box right under the hand (2 cm from its collision spheres) and a ball
/// beside the forearm: the covers must be split to stay clear of the arm, and
/// still cover every visible point outside the padding.
#[test]
fn objects_next_to_the_arm_are_covered_and_kept_clear_of_it() {
    let model = fr3();
    let cams = cameras(4, 640, 480);
    let q = qv([0.2, 0.35, 0.0, -1.9, 0.0, 2.25, 0.9]);
    let spheres = robot_spheres((&model, &q));
    let gap = |s: &Shape| spheres.iter().map(|(c, r)| s.signed_distance(c) - r).fold(f64::MAX, f64::min);
    let mut kin = rt_core::kinematics::Kinematics::new();
    rt_core::kinematics::forward_kinematics(&model, &q, &mut kin);
    let hand = kin.world_t_tip.pos;
    // Raise the box under the hand until it is 2 cm from the arm.
    let make = |z: f64| {
        Shape::Box(Box3 {
            center: Vec3::new(hand.x, hand.y, z),
            half_extents: Vec3::new(0.1, 0.1, 0.04),
            rot: rot_from_axis_angle(&Vec3::z(), 0.3),
        })
    };
    let (mut lo, mut hi) = (0.05, hand.z);
    for _ in 0..50 {
        let m = 0.5 * (lo + hi);
        if gap(&make(m)) > 0.02 {
            lo = m;
        } else {
            hi = m;
        }
    }
    let under = make(lo);
    // A wall standing on that box beside the hand, also 2 cm from the arm:
    // box and wall are one cluster, whose single cover would contain the hand.
    let top = lo + 0.04;
    let wall = |y: f64| {
        Shape::Box(Box3 {
            center: Vec3::new(hand.x, y, top + 0.12),
            half_extents: Vec3::new(0.1, 0.015, 0.12),
            rot: rt_core::math::Mat3::identity(),
        })
    };
    let (mut ylo, mut yhi) = (hand.y + 0.3, hand.y);
    for _ in 0..50 {
        let m = 0.5 * (ylo + yhi);
        if gap(&wall(m)) > 0.02 {
            ylo = m;
        } else {
            yhi = m;
        }
    }
    let wall = wall(ylo);
    assert!((gap(&wall) - 0.02).abs() < 1e-3);
    let elbow = spheres[spheres.len() / 2].0;
    let ball = Shape::Sphere(Sphere { center: elbow + Vec3::new(0.0, 0.0, -0.2), radius: 0.05 });
    assert!((gap(&under) - 0.02).abs() < 1e-3, "{}", gap(&under));
    let mut objects = vec![SimObject::fixed(under), SimObject::fixed(wall)];
    if gap(&ball) > 0.01 && ball.center().z - 0.05 > 0.03 {
        objects.push(SimObject::fixed(ball));
    }
    println!("box gap {:.3} m at z {:.3}; ball gap {:.3}", gap(&under), lo, gap(&ball));
    let scene = SimScene { table_height: Some(0.0), objects };
    for voxel in [0.02, 0.01] {
        let (cfg, out, views) = run_static(&cams, &scene, &q, voxel, 2, None);
        println!("{voxel} m: {:?}", out.stats);
        let cl = clearance(&out, &model, &q);
        assert!(cl > 0.0, "{voxel}: overlap {cl}");
        let ids: Vec<u32> = scene.objects.iter().map(|o| nearest(&out, &o.shape.center()).unwrap().0).collect();
        let (checked, missed) = check_cover(&out, &cams, &views, &cfg, &model, &q, &ids);
        assert!(checked > 1000);
        assert_eq!(missed, 0, "{voxel}: {missed} of {checked} points uncovered");
        assert_eq!(out.stats.unclear_pieces, 0);
        assert!(out.stats.split_primitives > 0, "{voxel}: expected the box-and-wall cover to be split");
    }
}

/// The pipeline can be moved into the perception thread (or an obstacle script).
#[test]
fn the_pipeline_is_send() {
    fn send<T: Send>() {}
    send::<PerceptionPipeline>();
    send::<RobotStateHistory>();
    send::<PerceptionOutput>();
}
