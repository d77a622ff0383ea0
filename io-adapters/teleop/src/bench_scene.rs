//! Deterministic benchmark scenes: a table, obstacles close to the arm
//! (inside the collision influence distance) and obstacles spread over the
//! workspace, plus a moving target. Not real-time (built once).

use rt_core::geometry::{Box3, Capsule, HalfSpace, Primitive, Sphere};
use rt_core::kinematics::{forward_kinematics, sphere_centers, Kinematics};
use rt_core::math::{rot_from_rpy, Transform, Vec3};
use rt_core::model::{JointVector, RobotModel, MAX_SPHERES};
use rt_core::obstacles::{Obstacle, ObstacleBuffer};
use rt_core::optimizer::SeedRng;

fn arm_clearance(model: &RobotModel, centres: &[Vec3], p: &Primitive) -> f64 {
    model
        .spheres()
        .iter()
        .enumerate()
        .filter(|(_, s)| s.frame >= 2)
        .map(|(k, s)| p.distance_to_sphere(&centres[k], s.radius).distance)
        .fold(f64::INFINITY, f64::min)
}

fn random_primitive(rng: &mut SeedRng, centre: Vec3, size: f64) -> Primitive {
    match (rng.next_f64() * 3.0) as u32 {
        0 => Primitive::Sphere(Sphere { center: centre, radius: size }),
        1 => {
            let d = Vec3::new(rng.next_f64() - 0.5, rng.next_f64() - 0.5, rng.next_f64() - 0.5).normalize() * size;
            Primitive::Capsule(Capsule { a: centre - d, b: centre + d, radius: size * 0.5 })
        }
        _ => Primitive::Box(Box3 {
            center: centre,
            half_extents: Vec3::new(size, size * 0.7, size * 0.5),
            rot: rot_from_rpy(rng.next_f64() * 3.0, rng.next_f64() * 3.0, rng.next_f64() * 3.0),
        }),
    }
}

/// `n` obstacles around the arm at `q`: a table half-space at z = 0 (if
/// `n >= 1`), up to `near` primitives 5-12 cm from the arm, the rest at least
/// 30 cm away inside a 1.6 x 1.6 x 1.0 m workspace.
pub fn obstacle_scene(model: &RobotModel, q: &JointVector, n: usize, near: usize, seed: u64) -> ObstacleBuffer {
    let mut kin = Kinematics::new();
    forward_kinematics(model, q, &mut kin);
    let mut centres = [Vec3::zeros(); MAX_SPHERES];
    sphere_centers(model, &kin, &mut centres);
    let mut rng = SeedRng::new(seed);
    let mut buf = ObstacleBuffer::new();
    if n == 0 {
        return buf;
    }
    let table = Primitive::HalfSpace(HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0), offset: 0.0 });
    buf.push(Obstacle { id: 0, primitive: table, velocity: Vec3::zeros() }).expect("table fits");
    let spheres: Vec<usize> =
        model.spheres().iter().enumerate().filter(|(_, s)| s.frame >= 3).map(|(k, _)| k).collect();
    let mut id = 1;
    let mut tries = 0;
    while buf.len() < n && tries < 100_000 {
        tries += 1;
        let want_near = (buf.len() - 1) < near && !spheres.is_empty();
        let size = 0.02 + 0.04 * rng.next_f64();
        let centre = if want_near {
            let k = spheres[(rng.next_f64() * spheres.len() as f64) as usize % spheres.len()];
            let dir = Vec3::new(rng.next_f64() - 0.5, rng.next_f64() - 0.5, rng.next_f64() - 0.5).normalize();
            centres[k] + dir * (model.spheres()[k].radius + size * 2.0 + 0.08)
        } else {
            Vec3::new(-0.8 + 1.6 * rng.next_f64(), -0.8 + 1.6 * rng.next_f64(), 1.0 * rng.next_f64())
        };
        let p = random_primitive(&mut rng, centre, size);
        let c = arm_clearance(model, &centres, &p);
        let ok = if want_near { (0.05..0.12).contains(&c) } else { c >= 0.3 };
        if ok && p.bounding_sphere().is_some_and(|(c, r)| c.z - r > 0.0) {
            buf.push(Obstacle { id, primitive: p, velocity: Vec3::zeros() }).expect("capacity checked by the loop");
            id += 1;
        }
    }
    buf
}

/// A target circling `start` (radius 4 cm, 0.1 m/s) with a slow vertical wave.
pub fn circle_target(start: &Transform, t_s: f64) -> Transform {
    let a = t_s * 0.1 / 0.04;
    Transform::new(start.rot, start.pos + Vec3::new(0.04 * (a.cos() - 1.0), 0.04 * a.sin(), 0.02 * (0.3 * t_s).sin()))
}
