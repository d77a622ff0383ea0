//! The demo's perception: four simulated RGB-D cameras (320 x 240, noisy)
//! render the scenario's scene with the robot in it by ray casting, and the
//! real perception pipeline (TSDF at 2 cm, robot self-filter, DBSCAN,
//! primitive fitting, tracking) turns the frames into the obstacle buffer,
//! with the table as a half-space. Runs on the perception thread at about
//! 30 Hz. Not real-time.

use crate::demo::{scene_truth, PerceptionFactory, Scenario};
use rt_core::control_core::RobotState;
use rt_core::geometry::{HalfSpace, Primitive};
use rt_core::math::Vec3;
use rt_core::model::RobotModel;
use rt_core::obstacles::{Obstacle, ObstacleBuffer};
use teleop_perception::sim::{demo_cameras, render, robot_spheres, NoiseModel, Shape, Snapshot};
use teleop_perception::{DepthFrame, PerceptionConfig, PerceptionPipeline, RobotStateHistory};
use teleop_runtime::ObstacleScript;

/// Camera resolution used by the demo.
pub const DEMO_CAMERA_SIZE: (usize, usize) = (320, 240);
/// Voxel size used by the demo, metres.
pub const DEMO_VOXEL_M: f64 = 0.02;

/// The obstacle script of one scenario, backed by simulated cameras and the pipeline.
pub fn perception_script(sc: Scenario, model: &RobotModel) -> Result<ObstacleScript, String> {
    let cams = demo_cameras(DEMO_CAMERA_SIZE.0, DEMO_CAMERA_SIZE.1);
    let cfg = PerceptionConfig::new(cams.clone(), DEMO_VOXEL_M);
    let mut pipeline = PerceptionPipeline::new(cfg, model)?;
    let model = model.clone();
    let mut history = RobotStateHistory::new(64);
    let mut depth: Vec<Vec<f32>> = vec![Vec::new(); cams.len()];
    let mut frame_no = 0u64;
    Ok(Box::new(move |t: f64, state: &RobotState| {
        // The scene the cameras see: the scenario's objects (not the table:
        // the controller has it as a half-space) and the robot.
        let truth = scene_truth(sc, t);
        let shapes: Vec<(usize, Shape)> = truth
            .as_slice()
            .iter()
            .enumerate()
            .filter_map(|(i, o)| match o.primitive {
                Primitive::Box(b) => Some((i, Shape::Box(b))),
                Primitive::Sphere(s) => Some((i, Shape::Sphere(s))),
                Primitive::Capsule(c) => Some((i, Shape::Capsule(c))),
                Primitive::HalfSpace(_) => None,
            })
            .collect();
        let snap = Snapshot { table_height: Some(0.0), shapes, robot: robot_spheres((&model, &state.q)) };
        let stamp = state.stamp_ns.max(1);
        history.push(stamp, &state.q);
        frame_no += 1;
        for (i, c) in cams.iter().enumerate() {
            let noise = NoiseModel { seed: frame_no * 7 + i as u64, ..NoiseModel::default() };
            render(c, &snap, 4.0, Some(&noise), &mut depth[i], None);
        }
        let frames: Vec<DepthFrame> =
            depth.iter().enumerate().map(|(i, d)| DepthFrame { camera: i, stamp_ns: stamp, depth_m: d }).collect();
        let out = pipeline.process(&frames, &history).ok()?;
        let mut buf = ObstacleBuffer::new();
        let table = Primitive::HalfSpace(HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0), offset: 0.0 });
        buf.push(Obstacle { id: u32::MAX, primitive: table, velocity: Vec3::zeros() }).ok()?;
        for o in out.obstacles.as_slice() {
            if buf.push(*o).is_err() {
                break;
            }
        }
        Some(buf)
    }))
}

/// A factory of per-scenario obstacle scripts backed by perception.
pub fn factory() -> Option<PerceptionFactory> {
    Some(Box::new(|sc, model| {
        perception_script(sc, model).unwrap_or_else(|e| {
            eprintln!("perception unavailable ({e}); using ground truth");
            Box::new(move |t: f64, _: &RobotState| Some(scene_truth(sc, t)))
        })
    }))
}
