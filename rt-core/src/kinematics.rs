//! Forward kinematics, geometric Jacobians and collision-sphere positions.
//!
//! Everything here is wait-free, O(dof) (O(spheres) for sphere positions),
//! allocation-free and panic-free for any input, including NaN joint values
//! (which propagate into NaN poses that callers must check).
//!
//! Jacobians are world-aligned with rows `vx vy vz wx wy wz`: the linear
//! velocity of the chosen point and the angular velocity of its link, both in
//! the world (base) frame.

use crate::math::{sincos, Transform, Vec3};
use crate::model::{JointKind, JointVector, LinkEntry, RobotModel, MAX_FRAMES, MAX_JOINTS, MAX_SPHERES};

/// A 6 x [`MAX_JOINTS`] geometric Jacobian (columns past the chain's DoF are 0).
pub type Jacobian = nalgebra::SMatrix<f64, 6, MAX_JOINTS>;

/// The result of forward kinematics: the pose of every frame and of the tip.
#[derive(Clone, Copy, Debug)]
pub struct Kinematics {
    /// `world_T_frame_i`, `i = 0..=dof` (frame 0 is the base, the identity).
    pub world_t_frame: [Transform; MAX_FRAMES],
    /// `world_T_tip`.
    pub world_t_tip: Transform,
}

impl Default for Kinematics {
    fn default() -> Self {
        Self::new()
    }
}

impl Kinematics {
    /// All frames at the identity.
    pub const fn new() -> Self {
        Self { world_t_frame: [Transform::IDENTITY; MAX_FRAMES], world_t_tip: Transform::IDENTITY }
    }
}

/// Forward kinematics of every frame and the tip at `q` (chain order; radians
/// or metres). Wait-free, O(dof), no allocation.
#[inline]
pub fn forward_kinematics(model: &RobotModel, q: &JointVector, out: &mut Kinematics) {
    let mut r = crate::math::Mat3::identity();
    let mut p = Vec3::zeros();
    out.world_t_frame[0] = Transform::IDENTITY;
    for (i, joint) in model.joints().iter().enumerate() {
        let o = &joint.origin;
        let mut pn = p + r * o.pos;
        let m = match &joint.origin_perm {
            Some(perm) => {
                let mut m = r;
                for c in 0..3 {
                    m.set_column(c, &(r.column(perm.index[c] as usize) * perm.sign[c]));
                }
                m
            }
            None => r * o.rot,
        };
        match joint.kind {
            JointKind::Revolute | JointKind::Continuous => {
                let (s, c) = sincos(q[i]);
                let c0 = m.column(0) * c + m.column(1) * s;
                let c1 = m.column(1) * c - m.column(0) * s;
                r.set_column(0, &c0);
                r.set_column(1, &c1);
                r.set_column(2, &m.column(2));
            }
            JointKind::Prismatic => {
                r = m;
                pn += m.column(2) * q[i];
            }
        }
        p = pn;
        out.world_t_frame[i + 1] = Transform::new(r, p);
    }
    out.world_t_tip = out.world_t_frame[model.dof()].mul(model.tip_offset());
}

/// The Jacobian at `point_world`, a point rigidly attached to `frame`
/// (`0..=dof`). Columns of joints that do not move `frame` are zero.
/// Wait-free, O(dof), no allocation. A `frame` past the chain is clamped.
#[inline]
pub fn jacobian_at_point(model: &RobotModel, kin: &Kinematics, frame: usize, point_world: &Vec3, out: &mut Jacobian) {
    let frame = frame.min(model.dof());
    out.fill(0.0);
    for (j, joint) in model.joints().iter().enumerate().take(frame) {
        let f = &kin.world_t_frame[j + 1];
        let z = f.rot.column(2).into_owned();
        let mut col = out.column_mut(j);
        match joint.kind {
            JointKind::Revolute | JointKind::Continuous => {
                let lin = z.cross(&(point_world - f.pos));
                col[0] = lin.x;
                col[1] = lin.y;
                col[2] = lin.z;
                col[3] = z.x;
                col[4] = z.y;
                col[5] = z.z;
            }
            JointKind::Prismatic => {
                col[0] = z.x;
                col[1] = z.y;
                col[2] = z.z;
            }
        }
    }
}

/// The Jacobian at the tip link's origin. Wait-free, O(dof), no allocation.
#[inline]
pub fn tip_jacobian(model: &RobotModel, kin: &Kinematics, out: &mut Jacobian) {
    let p = kin.world_t_tip.pos;
    jacobian_at_point(model, kin, model.dof(), &p, out);
}

/// `g^T J_v(p)`: how the distance along world direction `g` of point
/// `point_world` on `frame` changes with each joint. This is the linear part
/// of [`jacobian_at_point`] projected on `g`, computed without forming it.
/// Wait-free, O(dof), no allocation.
#[inline]
pub fn directional_point_jacobian(
    model: &RobotModel,
    kin: &Kinematics,
    frame: usize,
    point_world: &Vec3,
    g_world: &Vec3,
    out: &mut JointVector,
) {
    *out = [0.0; MAX_JOINTS];
    let frame = frame.min(model.dof());
    for (j, joint) in model.joints().iter().enumerate().take(frame) {
        let f = &kin.world_t_frame[j + 1];
        let z = f.rot.column(2).into_owned();
        out[j] = match joint.kind {
            // g . (z x (p - o)) = (p - o) . (g x z)
            JointKind::Revolute | JointKind::Continuous => (point_world - f.pos).dot(&g_world.cross(&z)),
            JointKind::Prismatic => g_world.dot(&z),
        };
    }
}

/// World positions of all collision spheres (same order as
/// [`RobotModel::spheres`]). Wait-free, O(spheres), no allocation.
#[inline]
pub fn sphere_centers(model: &RobotModel, kin: &Kinematics, out: &mut [Vec3; MAX_SPHERES]) {
    for (k, s) in model.spheres().iter().enumerate() {
        out[k] = kin.world_t_frame[s.frame as usize].transform_point(&s.center_frame);
    }
}

/// `world_T_link` of a link known to the model. Wait-free, O(1).
#[inline]
pub fn link_pose(kin: &Kinematics, link: &LinkEntry) -> Transform {
    kin.world_t_frame[link.frame as usize].mul(&link.frame_t_link)
}
