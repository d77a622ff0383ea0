//! Robot self-filtering: the robot's collision spheres at the joint state of
//! a frame's timestamp (interpolated from a short history of robot states),
//! padded, remove the arm from depth images before integration and from the
//! occupied voxels before clustering.

use super::camera::{CameraCache, CameraModel};
use rt_core::kinematics::{forward_kinematics, sphere_centers, Kinematics};
use rt_core::math::Vec3;
use rt_core::model::{JointVector, RobotModel, MAX_SPHERES};
use std::collections::VecDeque;

/// A short history of robot joint states `(stamp_ns, q)`, oldest first, to
/// look up the configuration at a depth frame's timestamp.
#[derive(Clone, Debug)]
pub struct RobotStateHistory {
    states: VecDeque<(u64, JointVector)>,
    capacity: usize,
}

impl Default for RobotStateHistory {
    fn default() -> Self {
        Self::new(256)
    }
}

impl RobotStateHistory {
    /// An empty history keeping the latest `capacity` states (at least 2).
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(2);
        Self { states: VecDeque::with_capacity(capacity), capacity }
    }

    /// A history holding one state (a robot at rest).
    pub fn at_rest(q: &JointVector) -> Self {
        let mut h = Self::new(2);
        h.push(0, q);
        h
    }

    /// Record a state. States are kept sorted by stamp (an out-of-order state
    /// is inserted in place; one with an existing stamp replaces it); the
    /// oldest is dropped when full. No allocation once full.
    pub fn push(&mut self, stamp_ns: u64, q: &JointVector) {
        let pos = self.states.partition_point(|(s, _)| *s < stamp_ns);
        if self.states.get(pos).is_some_and(|(s, _)| *s == stamp_ns) {
            self.states[pos].1 = *q;
            return;
        }
        if self.states.len() == self.capacity {
            if pos == 0 {
                return; // Older than everything kept.
            }
            self.states.pop_front();
            self.states.insert(pos - 1, (stamp_ns, *q));
        } else {
            self.states.insert(pos, (stamp_ns, *q));
        }
    }

    /// Number of states held.
    pub fn len(&self) -> usize {
        self.states.len()
    }

    /// True when no state is held.
    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    /// Forget every state.
    pub fn clear(&mut self) {
        self.states.clear();
    }

    /// The newest state.
    pub fn latest(&self) -> Option<(u64, JointVector)> {
        self.states.back().copied()
    }

    /// The configuration at `stamp_ns`: linear interpolation between the two
    /// states around it; outside the history, the nearest end state (no
    /// extrapolation). `None` when the history is empty.
    pub fn interpolate(&self, stamp_ns: u64) -> Option<JointVector> {
        let n = self.states.len();
        if n == 0 {
            return None;
        }
        let pos = self.states.partition_point(|(s, _)| *s <= stamp_ns);
        if pos == 0 {
            return Some(self.states[0].1);
        }
        if pos == n {
            return Some(self.states[n - 1].1);
        }
        let (s0, q0) = &self.states[pos - 1];
        let (s1, q1) = &self.states[pos];
        let a = (stamp_ns - s0) as f64 / (s1 - s0) as f64;
        let mut q = *q0;
        for i in 0..q.len() {
            q[i] = q0[i] + a * (q1[i] - q0[i]);
        }
        Some(q)
    }
}

/// The robot's collision spheres in the world at one configuration, with a
/// bounding ball per link for fast rejection.
#[derive(Clone, Debug)]
pub(crate) struct WorldSpheres {
    pub centers: Vec<Vec3>,
    pub radii: Vec<f64>,
    /// `(center, radius, first sphere, end)` per group of consecutive spheres of one link.
    pub groups: Vec<(Vec3, f64, usize, usize)>,
    kin: Kinematics,
    scratch: [Vec3; MAX_SPHERES],
}

impl WorldSpheres {
    pub fn new() -> Self {
        Self {
            centers: Vec::with_capacity(MAX_SPHERES),
            radii: Vec::with_capacity(MAX_SPHERES),
            groups: Vec::with_capacity(MAX_SPHERES),
            kin: Kinematics::new(),
            scratch: [Vec3::zeros(); MAX_SPHERES],
        }
    }

    /// The spheres at `q`. No allocation.
    pub fn update(&mut self, model: &RobotModel, q: &JointVector) {
        forward_kinematics(model, q, &mut self.kin);
        sphere_centers(model, &self.kin, &mut self.scratch);
        self.centers.clear();
        self.radii.clear();
        self.groups.clear();
        let spheres = model.spheres();
        let mut start = 0;
        for k in 0..spheres.len() {
            self.centers.push(self.scratch[k]);
            self.radii.push(spheres[k].radius);
            if k + 1 == spheres.len() || spheres[k + 1].link != spheres[start].link {
                // Bounding ball of spheres start..=k: centroid of centres, max reach.
                let mut c = Vec3::zeros();
                for j in start..=k {
                    c += self.scratch[j];
                }
                c /= (k + 1 - start) as f64;
                let mut r: f64 = 0.0;
                for j in start..=k {
                    r = r.max((self.scratch[j] - c).norm() + spheres[j].radius);
                }
                self.groups.push((c, r, start, k + 1));
                start = k + 1;
            }
        }
    }

    /// True when `p` lies within `pad` of some sphere (inside the sphere
    /// grown by `pad`).
    #[inline]
    pub fn contains(&self, p: &Vec3, pad: f64) -> bool {
        for &(c, r, a, b) in &self.groups {
            let rr = r + pad;
            if (p - c).norm_squared() > rr * rr {
                continue;
            }
            for k in a..b {
                let rk = self.radii[k] + pad;
                if (p - self.centers[k]).norm_squared() <= rk * rk {
                    return true;
                }
            }
        }
        false
    }

    /// Smallest signed distance from `primitive` to any sphere.
    pub fn min_distance(&self, primitive: &rt_core::geometry::Primitive) -> f64 {
        let mut best = f64::INFINITY;
        for k in 0..self.centers.len() {
            best = best.min(primitive.distance_to_sphere(&self.centers[k], self.radii[k]).distance);
        }
        best
    }
}

/// Copy `depth_in` to `depth_out`, dropping readings outside
/// `[min_depth, max_depth]` (set to 0), and mark every pixel whose 3D point
/// lies within `pad` of a robot sphere as robot: its value becomes `-depth`
/// (the ray is still free up to there). Returns the number of robot pixels.
/// O(pixels + footprint of the spheres), no allocation.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
pub(crate) fn filter_depth(
    cam: &CameraModel,
    cache: &CameraCache,
    spheres: &WorldSpheres,
    pad: f64,
    min_depth: f32,
    max_depth: f32,
    depth_in: &[f32],
    depth_out: &mut [f32],
) -> usize {
    for (o, &d) in depth_out.iter_mut().zip(depth_in) {
        *o = if d >= min_depth && d <= max_depth { d } else { 0.0 };
    }
    let w = cam.width;
    let mut robot = 0;
    for k in 0..spheres.centers.len() {
        let c = cache.camera_t_world.transform_point(&spheres.centers[k]);
        let r = spheres.radii[k] + pad;
        let Some((u0, u1, v0, v1)) = cam.ball_rect(&c, r, min_depth as f64) else {
            continue;
        };
        let (cx, cy, cz) = (c.x as f32, c.y as f32, c.z as f32);
        let r2 = (r * r) as f32;
        for v in v0..=v1 {
            let ry = cache.ray_y[v];
            let row = &mut depth_out[v * w + u0..v * w + u1 + 1];
            for (i, d) in row.iter_mut().enumerate() {
                let z = *d;
                if z <= 0.0 {
                    continue;
                }
                let rx = cache.ray_x[u0 + i];
                let (dx, dy, dz) = (rx * z - cx, ry * z - cy, z - cz);
                if dx * dx + dy * dy + dz * dz <= r2 {
                    *d = -z;
                    robot += 1;
                }
            }
        }
    }
    robot
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn history_interpolates_and_clamps() {
        let mut h = RobotStateHistory::new(3);
        assert_eq!(h.interpolate(5), None);
        let q = |x: f64| {
            let mut q = [0.0; 8];
            q[0] = x;
            q
        };
        h.push(100, &q(1.0));
        h.push(300, &q(3.0));
        h.push(200, &q(2.5)); // out of order
        assert_eq!(h.interpolate(150).unwrap()[0], 1.75);
        assert_eq!(h.interpolate(250).unwrap()[0], 2.75);
        assert_eq!(h.interpolate(0).unwrap()[0], 1.0);
        assert_eq!(h.interpolate(1000).unwrap()[0], 3.0);
        h.push(400, &q(4.0)); // drops the oldest
        assert_eq!(h.len(), 3);
        assert_eq!(h.interpolate(0).unwrap()[0], 2.5);
        h.push(50, &q(9.0)); // older than everything: ignored
        assert_eq!(h.interpolate(0).unwrap()[0], 2.5);
        h.push(300, &q(3.5)); // same stamp replaces
        assert_eq!(h.interpolate(300).unwrap()[0], 3.5);
        assert_eq!(h.latest().unwrap().0, 400);
    }
}
