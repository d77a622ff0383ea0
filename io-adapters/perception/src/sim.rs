//! A simulated RGB-D camera for demos and tests: it renders a scene of
//! analytic solids by ray casting, depth ([`render`]) and, from the same
//! pixels, colour ([`shade_rgb`]).
//!
//! A scene is a table top (the plane `z = table_height`, seen from above),
//! objects (spheres, oriented boxes, finite cylinders, capsules), each static,
//! moving at a constant velocity, or riding a conveyor (a line it travels
//! along at a constant speed, wrapping around), each present over a time
//! window; and optionally the robot, drawn as its collision spheres at a
//! configuration. [`render`] casts one ray per pixel (through the pixel
//! centre) and keeps the nearest hit's planar depth; optional noise adds
//! Gaussian depth error (`sigma_m + sigma_per_m2 * z^2`) and drops readings
//! with a probability (depth 0).

use super::camera::CameraModel;
use rt_core::geometry::{Box3, Capsule, Sphere};
use rt_core::kinematics::{forward_kinematics, sphere_centers, Kinematics};
use rt_core::math::Vec3;
use rt_core::model::{JointVector, RobotModel, MAX_SPHERES};

/// A solid of a simulated scene, world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// A ball.
    Sphere(Sphere),
    /// An oriented box.
    Box(Box3),
    /// A capsule.
    Capsule(Capsule),
    /// A finite cylinder with flat caps: axis `a` to `b`.
    Cylinder {
        /// One end of the axis.
        a: Vec3,
        /// The other end.
        b: Vec3,
        /// Radius.
        radius: f64,
    },
}

impl Shape {
    /// The shape moved by `offset`.
    pub fn translated(&self, offset: &Vec3) -> Shape {
        match *self {
            Shape::Sphere(s) => Shape::Sphere(Sphere { center: s.center + offset, ..s }),
            Shape::Box(b) => Shape::Box(Box3 { center: b.center + offset, ..b }),
            Shape::Capsule(c) => Shape::Capsule(Capsule { a: c.a + offset, b: c.b + offset, ..c }),
            Shape::Cylinder { a, b, radius } => Shape::Cylinder { a: a + offset, b: b + offset, radius },
        }
    }

    /// The centre (of the bounding ball).
    pub fn center(&self) -> Vec3 {
        self.bounding_ball().0
    }

    /// A ball containing the shape.
    pub fn bounding_ball(&self) -> (Vec3, f64) {
        match self {
            Shape::Sphere(s) => (s.center, s.radius),
            Shape::Box(b) => (b.center, b.half_extents.norm()),
            Shape::Capsule(c) => ((c.a + c.b) * 0.5, 0.5 * (c.b - c.a).norm() + c.radius),
            Shape::Cylinder { a, b, radius } => {
                ((a + b) * 0.5, (0.25 * (b - a).norm_squared() + radius * radius).sqrt())
            }
        }
    }

    /// Signed distance from `p` to the surface (negative inside). Exact for
    /// every shape.
    pub fn signed_distance(&self, p: &Vec3) -> f64 {
        match self {
            Shape::Sphere(s) => (p - s.center).norm() - s.radius,
            Shape::Box(b) => {
                let q = b.rot.transpose() * (p - b.center);
                let d = q.abs() - b.half_extents;
                let outside = Vec3::new(d.x.max(0.0), d.y.max(0.0), d.z.max(0.0)).norm();
                outside + d.x.max(d.y).max(d.z).min(0.0)
            }
            Shape::Capsule(c) => {
                let ab = c.b - c.a;
                let t = if ab.norm_squared() > 0.0 {
                    ((p - c.a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                (p - (c.a + ab * t)).norm() - c.radius
            }
            Shape::Cylinder { a, b, radius } => {
                let ab = b - a;
                let len = ab.norm();
                let n = ab / len;
                let s = (p - a).dot(&n);
                let radial = ((p - a) - n * s).norm();
                let dr = radial - radius;
                let dz = (s - 0.5 * len).abs() - 0.5 * len;
                Vec3::new(dr.max(0.0), dz.max(0.0), 0.0).norm() + dr.max(dz).min(0.0)
            }
        }
    }

    /// The smallest `t > 0` with `o + t d` on the surface (`d` need not be
    /// unit); `None` if the ray misses (or starts inside).
    pub fn ray(&self, o: &Vec3, d: &Vec3) -> Option<f64> {
        match self {
            Shape::Sphere(s) => ray_sphere(o, d, &s.center, s.radius),
            Shape::Box(b) => {
                let ob = b.rot.transpose() * (o - b.center);
                let db = b.rot.transpose() * d;
                let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
                for k in 0..3 {
                    let h = b.half_extents[k];
                    if db[k].abs() < 1e-15 {
                        if ob[k].abs() > h {
                            return None;
                        }
                    } else {
                        let (a, c) = ((-h - ob[k]) / db[k], (h - ob[k]) / db[k]);
                        t0 = t0.max(a.min(c));
                        t1 = t1.min(a.max(c));
                    }
                }
                (t0 <= t1 && t0 > 0.0).then_some(t0)
            }
            Shape::Capsule(c) => {
                let side = ray_cylinder_side(o, d, &c.a, &c.b, c.radius);
                let sa = ray_sphere(o, d, &c.a, c.radius);
                let sb = ray_sphere(o, d, &c.b, c.radius);
                [side, sa, sb].into_iter().flatten().reduce(f64::min)
            }
            Shape::Cylinder { a, b, radius } => {
                let side = ray_cylinder_side(o, d, a, b, *radius);
                let ab = b - a;
                let n = ab.normalize();
                let mut best = side;
                let dn = d.dot(&n);
                if dn.abs() > 1e-15 {
                    for (cap, _) in [(a, 0), (b, 1)] {
                        let t = (cap - o).dot(&n) / dn;
                        if t > 0.0 && best.is_none_or(|x| t < x) {
                            let p = o + d * t - cap;
                            if (p - n * p.dot(&n)).norm_squared() <= radius * radius {
                                best = Some(t);
                            }
                        }
                    }
                }
                best
            }
        }
    }
}

fn ray_sphere(o: &Vec3, d: &Vec3, c: &Vec3, r: f64) -> Option<f64> {
    let oc = o - c;
    let a = d.norm_squared();
    let b = d.dot(&oc);
    let c0 = oc.norm_squared() - r * r;
    let disc = b * b - a * c0;
    if disc < 0.0 || c0 < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    (t > 0.0).then_some(t)
}

/// The open side of the cylinder `a`-`b`.
fn ray_cylinder_side(o: &Vec3, d: &Vec3, a: &Vec3, b: &Vec3, r: f64) -> Option<f64> {
    let ab = b - a;
    let len2 = ab.norm_squared();
    if len2 <= 0.0 {
        return None;
    }
    let n = ab / len2.sqrt();
    let oa = o - a;
    let dp = d - n * d.dot(&n);
    let op = oa - n * oa.dot(&n);
    let qa = dp.norm_squared();
    if qa < 1e-18 {
        return None;
    }
    let qb = dp.dot(&op);
    let qc = op.norm_squared() - r * r;
    let disc = qb * qb - qa * qc;
    if disc < 0.0 || qc < 0.0 {
        return None;
    }
    let t = (-qb - disc.sqrt()) / qa;
    if t <= 0.0 {
        return None;
    }
    let s = (oa + d * t).dot(&n);
    (s >= 0.0 && s * s <= len2).then_some(t)
}

/// How an object moves.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Motion {
    /// It stays.
    Static,
    /// Constant velocity (m/s) from its pose at t = 0.
    Linear {
        /// Velocity, world frame.
        velocity: Vec3,
    },
    /// A conveyor: the object's reference point (its centre) travels from
    /// `start` to `end` at `speed` (m/s) and starts again at `start`; at t = 0
    /// it is at `start`. The shape is given centred at `start`.
    Conveyor {
        /// Where the object enters.
        start: Vec3,
        /// Where it leaves.
        end: Vec3,
        /// Belt speed, m/s.
        speed: f64,
    },
}

/// An object of a scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimObject {
    /// The shape at t = 0.
    pub shape: Shape,
    /// Its motion.
    pub motion: Motion,
    /// Present from this time (s) ...
    pub appear_s: f64,
    /// ... until this time (s, exclusive).
    pub vanish_s: f64,
}

impl SimObject {
    /// A static object present all the time.
    pub fn fixed(shape: Shape) -> Self {
        Self { shape, motion: Motion::Static, appear_s: f64::NEG_INFINITY, vanish_s: f64::INFINITY }
    }

    /// An object moving at `velocity`, present all the time.
    pub fn moving(shape: Shape, velocity: Vec3) -> Self {
        Self { motion: Motion::Linear { velocity }, ..Self::fixed(shape) }
    }

    /// The shape at time `t_s`, or `None` while absent.
    pub fn at(&self, t_s: f64) -> Option<Shape> {
        if t_s < self.appear_s || t_s >= self.vanish_s {
            return None;
        }
        Some(match self.motion {
            Motion::Static => self.shape,
            Motion::Linear { velocity } => self.shape.translated(&(velocity * t_s)),
            Motion::Conveyor { start, end, speed } => {
                let len = (end - start).norm();
                if len <= 0.0 {
                    return Some(self.shape);
                }
                let s = (speed * t_s).rem_euclid(len);
                self.shape.translated(&((end - start) * (s / len)))
            }
        })
    }

    /// The velocity at time `t_s` (m/s).
    pub fn velocity(&self) -> Vec3 {
        match self.motion {
            Motion::Static => Vec3::zeros(),
            Motion::Linear { velocity } => velocity,
            Motion::Conveyor { start, end, speed } => (end - start).normalize() * speed,
        }
    }
}

/// A scene: table, objects, robot.
#[derive(Clone, Debug, Default)]
pub struct SimScene {
    /// Height of the table top plane (`None`: no table).
    pub table_height: Option<f64>,
    /// The objects.
    pub objects: Vec<SimObject>,
}

/// The solids of a scene at one instant (what [`render`] draws).
#[derive(Clone, Debug, Default)]
pub struct Snapshot {
    /// Height of the table top.
    pub table_height: Option<f64>,
    /// The objects present, with the index of their [`SimObject`].
    pub shapes: Vec<(usize, Shape)>,
    /// The robot's collision spheres `(centre, radius)`.
    pub robot: Vec<(Vec3, f64)>,
}

impl SimScene {
    /// The scene at `t_s`, with the robot (its collision spheres) at `q` if given.
    pub fn snapshot(&self, t_s: f64, robot: Option<(&RobotModel, &JointVector)>) -> Snapshot {
        let shapes = self.objects.iter().enumerate().filter_map(|(i, o)| o.at(t_s).map(|s| (i, s))).collect();
        Snapshot { table_height: self.table_height, shapes, robot: robot.map(robot_spheres).unwrap_or_default() }
    }
}

/// The robot's collision spheres at `q`, world frame.
pub fn robot_spheres((model, q): (&RobotModel, &JointVector)) -> Vec<(Vec3, f64)> {
    let mut kin = Kinematics::new();
    forward_kinematics(model, q, &mut kin);
    let mut c = [Vec3::zeros(); MAX_SPHERES];
    sphere_centers(model, &kin, &mut c);
    model.spheres().iter().enumerate().map(|(k, s)| (c[k], s.radius)).collect()
}

/// Depth noise of the simulated camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoiseModel {
    /// Constant part of the depth standard deviation, metres.
    pub sigma_m: f64,
    /// Quadratic part: `sigma = sigma_m + sigma_per_m2 * z^2`.
    pub sigma_per_m2: f64,
    /// Probability that a pixel has no reading.
    pub dropout: f64,
    /// Random seed (the same seed gives the same noise).
    pub seed: u64,
}

impl Default for NoiseModel {
    /// Structured-light-like: 1 mm + 2 mm/m^2, 1 % dropouts.
    fn default() -> Self {
        Self { sigma_m: 0.001, sigma_per_m2: 0.002, dropout: 0.01, seed: 1 }
    }
}

/// What a pixel of [`render`]'s label image saw.
pub mod label {
    /// Nothing (no reading).
    pub const NONE: i32 = -1;
    /// The table.
    pub const TABLE: i32 = -2;
    /// The robot.
    pub const ROBOT: i32 = -3;
}

/// Render `snap` with `cam`: planar depth in metres into `depth` (resized to
/// `width * height`, 0 where nothing is hit within `max_range`), and, if
/// given, into `labels` the index of the [`SimObject`] hit (or a [`label`]).
pub fn render(
    cam: &CameraModel,
    snap: &Snapshot,
    max_range: f64,
    noise: Option<&NoiseModel>,
    depth: &mut Vec<f32>,
    labels: Option<&mut Vec<i32>>,
) {
    let (w, h) = (cam.width, cam.height);
    let n = w * h;
    let wt = &cam.world_t_camera;
    let ct = wt.inverse();
    let o = wt.pos;
    let mut best = vec![f64::INFINITY; n];
    let mut lab = vec![label::NONE; n];
    if let Some(th) = snap.table_height {
        for v in 0..h {
            for u in 0..w {
                let d = wt.rot * cam.pixel_ray(u, v);
                if d.z < -1e-12 {
                    let t = (th - o.z) / d.z;
                    if t > 0.0 {
                        best[v * w + u] = t;
                        lab[v * w + u] = label::TABLE;
                    }
                }
            }
        }
    }
    let robot = snap.robot.iter().map(|(c, r)| (label::ROBOT, Shape::Sphere(Sphere { center: *c, radius: *r })));
    let objects = snap.shapes.iter().map(|(i, s)| (*i as i32, *s));
    for (id, shape) in objects.chain(robot) {
        let (c, r) = shape.bounding_ball();
        let Some((u0, u1, v0, v1)) = cam.ball_rect(&ct.transform_point(&c), r * 1.0001 + 1e-6, 1e-3) else {
            continue;
        };
        for v in v0..=v1 {
            for u in u0..=u1 {
                let d = wt.rot * cam.pixel_ray(u, v);
                if let Some(t) = shape.ray(&o, &d) {
                    let i = v * w + u;
                    if t < best[i] {
                        best[i] = t;
                        lab[i] = id;
                    }
                }
            }
        }
    }
    depth.clear();
    depth.resize(n, 0.0);
    let mut rng = noise.map(|m| Rng(m.seed ^ 0x5851_f42d_4c95_7f2d));
    for i in 0..n {
        let mut z = best[i];
        if !(z.is_finite() && z <= max_range) {
            lab[i] = label::NONE;
            continue;
        }
        if let (Some(m), Some(r)) = (noise, rng.as_mut()) {
            if r.unit() < m.dropout {
                continue;
            }
            z += r.gaussian() * (m.sigma_m + m.sigma_per_m2 * z * z);
        }
        depth[i] = z.max(0.0) as f32;
    }
    if let Some(l) = labels {
        l.clear();
        l.extend_from_slice(&lab);
    }
}

/// SplitMix64 with Box-Muller Gaussians.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn gaussian(&mut self) -> f64 {
        let u1 = self.unit().max(1e-300);
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// The demo scene: the table top at z = 0, a yawed box and an upright
/// cylinder standing on it, a floating ball, a tilted box in the air, and a
/// box riding a conveyor along y (0.2 m/s) in front of the robot.
pub fn demo_scene() -> SimScene {
    use rt_core::math::rot_from_axis_angle;
    let conveyor_start = Vec3::new(0.82, -0.5, 0.06);
    SimScene {
        table_height: Some(0.0),
        objects: vec![
            SimObject::fixed(Shape::Box(Box3 {
                center: Vec3::new(0.55, -0.25, 0.1),
                half_extents: Vec3::new(0.06, 0.04, 0.1),
                rot: rot_from_axis_angle(&Vec3::z(), 0.5),
            })),
            SimObject::fixed(Shape::Sphere(Sphere { center: Vec3::new(0.5, 0.3, 0.25), radius: 0.06 })),
            SimObject::fixed(Shape::Cylinder {
                a: Vec3::new(0.3, 0.4, 0.0),
                b: Vec3::new(0.3, 0.4, 0.25),
                radius: 0.04,
            }),
            SimObject::fixed(Shape::Box(Box3 {
                center: Vec3::new(0.75, 0.1, 0.35),
                half_extents: Vec3::new(0.05, 0.08, 0.03),
                rot: rot_from_axis_angle(&Vec3::new(1.0, 1.0, 0.0).normalize(), 0.6),
            })),
            SimObject {
                shape: Shape::Box(Box3 {
                    center: conveyor_start,
                    half_extents: Vec3::new(0.04, 0.04, 0.04),
                    rot: rt_core::math::Mat3::identity(),
                }),
                motion: Motion::Conveyor { start: conveyor_start, end: Vec3::new(0.82, 0.5, 0.06), speed: 0.2 },
                appear_s: f64::NEG_INFINITY,
                vanish_s: f64::INFINITY,
            },
        ],
    }
}

/// The demo's four cameras (`width x height`, 1.2 rad horizontal field of
/// view): front, left, right, and one over the robot's shoulder, all looking
/// at the table in front of the robot.
pub fn demo_cameras(width: usize, height: usize) -> Vec<CameraModel> {
    let target = Vec3::new(0.45, 0.0, 0.15);
    [Vec3::new(1.4, 0.0, 0.9), Vec3::new(0.5, 1.1, 0.9), Vec3::new(0.5, -1.1, 0.9), Vec3::new(-0.4, 0.2, 1.3)]
        .iter()
        .enumerate()
        .map(|(i, e)| {
            CameraModel::with_fov(&format!("cam{i}"), width, height, 1.2, super::camera::look_at(*e, target, Vec3::z()))
        })
        .collect()
}

/// Render `n` stamps `dt_s` apart of `scene` with every camera, the robot at
/// `q_of_t(t)` (its first `dof` joints recorded with each frame), with
/// `noise` (seeded per frame) if given. Frames are ordered by stamp, then
/// camera.
pub fn simulate_frames(
    scene: &SimScene,
    cams: &[CameraModel],
    model: &RobotModel,
    q_of_t: &dyn Fn(f64) -> JointVector,
    n: usize,
    dt_s: f64,
    noise: Option<NoiseModel>,
) -> Vec<super::FrameRecord> {
    let mut out = Vec::with_capacity(n * cams.len());
    for k in 0..n {
        let t = k as f64 * dt_s;
        let q = q_of_t(t);
        let snap = scene.snapshot(t, Some((model, &q)));
        for (i, c) in cams.iter().enumerate() {
            let mut d = Vec::new();
            let nm = noise.map(|m| NoiseModel { seed: m.seed.wrapping_add((k * cams.len() + i) as u64), ..m });
            render(c, &snap, 4.0, nm.as_ref(), &mut d, None);
            out.push(super::FrameRecord {
                camera: i,
                stamp_ns: (t * 1e9).round() as u64,
                depth_m: d,
                joint_positions: q[..model.dof()].to_vec(),
            });
        }
    }
    out
}

/// The colour of what a [`render`] label shows, RGB in [0, 1]: the table a
/// warm grey, the robot (its collision spheres) off-white, each object one of
/// six distinct colours by its index (the first, the demo's block, red).
pub fn label_colour(label_id: i32) -> [f32; 3] {
    const OBJECTS: [[f32; 3]; 6] = [
        [0.85, 0.18, 0.15],
        [0.20, 0.45, 0.85],
        [0.25, 0.70, 0.30],
        [0.90, 0.70, 0.15],
        [0.60, 0.30, 0.75],
        [0.15, 0.70, 0.70],
    ];
    match label_id {
        label::TABLE => [0.55, 0.50, 0.42],
        label::ROBOT => [0.92, 0.92, 0.90],
        i if i >= 0 => OBJECTS[i as usize % OBJECTS.len()],
        _ => BACKGROUND,
    }
}

/// What a pixel that sees nothing within range shows in colour.
pub const BACKGROUND: [f32; 3] = [0.12, 0.13, 0.16];

/// Shade one [`render`] (its planar `depth` and `labels`, both
/// `width * height`) into 8-bit RGB, the colour image of the same camera:
/// `rgb` is resized to `3 * width * height`, row-major, R G B. Each surface
/// has its label's colour ([`label_colour`]), lit by a light at the camera
/// (Lambert's cosine on the normal estimated from the neighbouring depths
/// of the same surface), so shapes read as solids; nothing in range is
/// [`BACKGROUND`]. The pixels are those the perception pipeline sees, so
/// colour and depth line up exactly. Errors name the mismatched buffer.
/// Not real-time.
pub fn shade_rgb(cam: &CameraModel, depth: &[f32], labels: &[i32], rgb: &mut Vec<u8>) -> Result<(), String> {
    let (w, h) = (cam.width, cam.height);
    if depth.len() != w * h || labels.len() != w * h {
        return Err(format!(
            "shade_rgb: camera {} is {w}x{h} ({} pixels) but depth has {} and labels {}",
            cam.name,
            w * h,
            depth.len(),
            labels.len()
        ));
    }
    rgb.clear();
    rgb.resize(3 * w * h, 0);
    // The camera-frame point of pixel (u, v), if it saw the same surface.
    let point = |u: usize, v: usize, id: i32| -> Option<Vec3> {
        let i = v * w + u;
        (labels[i] == id && depth[i] > 0.0).then(|| cam.pixel_ray(u, v) * f64::from(depth[i]))
    };
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let id = labels[i];
            let colour = if id == label::NONE || depth[i] <= 0.0 {
                BACKGROUND
            } else {
                let p = cam.pixel_ray(u, v) * f64::from(depth[i]);
                // Central differences where both neighbours are on the
                // surface, one-sided at its edges.
                let diff = |a: Option<Vec3>, b: Option<Vec3>| match (a, b) {
                    (Some(a), Some(b)) => Some(b - a),
                    (None, Some(b)) => Some(b - p),
                    (Some(a), None) => Some(p - a),
                    (None, None) => None,
                };
                let du = diff(
                    u.checked_sub(1).and_then(|l| point(l, v, id)),
                    (u + 1 < w).then(|| point(u + 1, v, id)).flatten(),
                );
                let dv = diff(
                    v.checked_sub(1).and_then(|t| point(u, t, id)),
                    (v + 1 < h).then(|| point(u, v + 1, id)).flatten(),
                );
                let lambert = match (du, dv) {
                    (Some(a), Some(b)) => {
                        let n = a.cross(&b);
                        let (nn, pn) = (n.norm(), p.norm());
                        if nn > 0.0 && pn > 0.0 {
                            (n.dot(&p) / (nn * pn)).abs()
                        } else {
                            1.0
                        }
                    }
                    _ => 1.0,
                };
                let shade = (0.3 + 0.7 * lambert) as f32;
                label_colour(id).map(|c| c * shade)
            };
            for (k, c) in colour.iter().enumerate() {
                rgb[3 * i + k] = (c.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt_core::math::{rot_from_quaternion, Mat3};

    #[test]
    fn ray_hits_lie_on_the_surface_and_match_the_distance() {
        let shapes = [
            Shape::Sphere(Sphere { center: Vec3::new(0.5, 0.1, 0.2), radius: 0.1 }),
            Shape::Box(Box3 {
                center: Vec3::new(0.5, 0.0, 0.2),
                half_extents: Vec3::new(0.1, 0.05, 0.15),
                rot: rot_from_quaternion([0.1, 0.2, 0.3, 0.9]),
            }),
            Shape::Capsule(Capsule { a: Vec3::new(0.4, -0.1, 0.1), b: Vec3::new(0.6, 0.1, 0.3), radius: 0.05 }),
            Shape::Cylinder { a: Vec3::new(0.5, 0.0, 0.0), b: Vec3::new(0.5, 0.05, 0.3), radius: 0.08 },
        ];
        let o = Vec3::new(-0.5, 0.3, 0.9);
        for s in shapes {
            let mut hits = 0;
            for k in 0..400 {
                let target = s.center() + Vec3::new((k % 20) as f64 * 0.02 - 0.2, (k / 20) as f64 * 0.02 - 0.2, 0.0);
                let d = (target - o) * 0.7;
                if let Some(t) = s.ray(&o, &d) {
                    hits += 1;
                    let p = o + d * t;
                    assert!(s.signed_distance(&p).abs() < 1e-9, "{s:?} {}", s.signed_distance(&p));
                    // Nothing of the shape in front of the hit along the ray.
                    for j in 1..50 {
                        assert!(s.signed_distance(&(o + d * (t * j as f64 / 50.0))) > -1e-9);
                    }
                } else {
                    // A miss: the ray's samples stay outside.
                    for j in 1..200 {
                        assert!(s.signed_distance(&(o + d * (j as f64 * 0.02))) > -1e-9, "{s:?}");
                    }
                }
            }
            assert!(hits > 20, "{s:?}");
        }
        let _ = Mat3::identity();
    }

    #[test]
    fn conveyor_wraps() {
        let o = SimObject {
            shape: Shape::Sphere(Sphere { center: Vec3::new(0.0, -0.5, 0.1), radius: 0.05 }),
            motion: Motion::Conveyor { start: Vec3::new(0.0, -0.5, 0.1), end: Vec3::new(0.0, 0.5, 0.1), speed: 0.25 },
            appear_s: 0.0,
            vanish_s: 100.0,
        };
        assert!((o.at(2.0).unwrap().center().y - 0.0).abs() < 1e-12);
        assert!((o.at(5.0).unwrap().center().y + 0.25).abs() < 1e-12);
        assert!(o.at(-1.0).is_none());
        assert!((o.velocity() - Vec3::new(0.0, 0.25, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn colour_lines_up_with_depth_and_shades_a_ball_as_a_solid() {
        let eye = rt_core::math::Transform::IDENTITY;
        let cam = CameraModel::with_fov("c", 64, 48, 1.0, eye);
        // A red ball (object 0) straight ahead, in front of nothing.
        let ball = Shape::Sphere(Sphere { center: Vec3::new(0.0, 0.0, 1.0), radius: 0.2 });
        let snap = Snapshot { table_height: None, shapes: vec![(0, ball)], robot: vec![] };
        let (mut depth, mut labels, mut rgb) = (Vec::new(), Vec::new(), Vec::new());
        render(&cam, &snap, 4.0, None, &mut depth, Some(&mut labels));
        shade_rgb(&cam, &depth, &labels, &mut rgb).unwrap();
        assert_eq!(rgb.len(), 3 * 64 * 48);
        let px = |u: usize, v: usize| [rgb[3 * (v * 64 + u)], rgb[3 * (v * 64 + u) + 1], rgb[3 * (v * 64 + u) + 2]];
        let bg = BACKGROUND.map(|c| (c * 255.0).round() as u8);
        for i in 0..64 * 48 {
            let hit = depth[i] > 0.0;
            let p = [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]];
            // Colour where depth saw the ball, background elsewhere.
            assert_eq!(p == bg, !hit, "pixel {i}: {p:?}, depth {}", depth[i]);
            if hit {
                assert!(p[0] > 2 * p[1] && p[0] > 2 * p[2], "red: {p:?}");
            }
        }
        // Facing the light at the centre, grazing at the rim: darker there.
        let centre = px(32, 24);
        let row: Vec<usize> = (0..64).filter(|&u| depth[24 * 64 + u] > 0.0).collect();
        let rim = px(row[0], 24);
        assert!(centre[0] >= 210 && rim[0] < centre[0] - 40, "centre {centre:?}, rim {rim:?}");
        // A mismatched buffer is an error naming the camera.
        let e = shade_rgb(&cam, &depth[1..], &labels, &mut rgb).unwrap_err();
        assert!(e.contains("camera c") && e.contains("3071"), "{e}");
    }

    #[test]
    fn the_demo_cameras_see_table_robot_and_block_in_their_colours() {
        use teleop_description::robot_description::{load_builtin, BuiltinRobot, CollisionSource, LoadOptions};
        let opts = LoadOptions {
            base: None,
            tip: BuiltinRobot::Fr3.default_tip(),
            collision: CollisionSource::Urdf { tolerance_m: 0.005 },
            dynamic_limits: None,
        };
        let model = load_builtin(BuiltinRobot::Fr3, &opts).unwrap().model;
        let mut q = [0.0; rt_core::model::MAX_JOINTS];
        q[..7].copy_from_slice(&rt_core::model::READY_Q);
        let scene = demo_scene();
        let snap = scene.snapshot(0.0, Some((&model, &q)));
        let (mut depth, mut labels, mut rgb) = (Vec::new(), Vec::new(), Vec::new());
        for cam in demo_cameras(160, 120) {
            render(&cam, &snap, 4.0, None, &mut depth, Some(&mut labels));
            shade_rgb(&cam, &depth, &labels, &mut rgb).unwrap();
            for want in [label::TABLE, label::ROBOT] {
                let n = labels.iter().filter(|&&l| l == want).count();
                assert!(n > 100, "{}: {n} pixels of label {want}", cam.name);
            }
            // Every robot pixel is a grey (R, G, B within a few levels), every
            // table pixel warmer than it is blue.
            for (i, &l) in labels.iter().enumerate() {
                let p = &rgb[3 * i..3 * i + 3];
                match l {
                    label::ROBOT => assert!(p[0].abs_diff(p[2]) <= 8, "{}: robot {p:?}", cam.name),
                    label::TABLE => assert!(p[0] > p[2], "{}: table {p:?}", cam.name),
                    _ => {}
                }
            }
        }
    }
}
