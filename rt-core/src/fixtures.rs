//! Test-only robot fixtures: the FR3 arm from its published kinematics and
//! limits (`shared/reference/franka-facts.md`), with collision spheres along
//! its coarse capsules, and helpers the unit tests share.

use crate::kinematics::{forward_kinematics, Kinematics};
use crate::math::{Transform, Vec3};
use crate::model::{JointKind, JointLimits, JointVector, RobotModel, RobotModelBuilder, MAX_JOINTS, READY_Q};
use core::f64::consts::{FRAC_PI_2, FRAC_PI_4};

/// The FR3 chain (Franka's kinematic parameters as URDF-style origins, FR3
/// position and velocity limits, the Hand's TCP), no collision spheres and
/// no dynamic-limits table.
pub(crate) fn fr3_chain() -> RobotModel {
    let origins: [([f64; 3], [f64; 3]); 7] = [
        ([0.0, 0.0, 0.333], [0.0, 0.0, 0.0]),
        ([0.0, 0.0, 0.0], [-FRAC_PI_2, 0.0, 0.0]),
        ([0.0, -0.316, 0.0], [FRAC_PI_2, 0.0, 0.0]),
        ([0.0825, 0.0, 0.0], [FRAC_PI_2, 0.0, 0.0]),
        ([-0.0825, 0.384, 0.0], [-FRAC_PI_2, 0.0, 0.0]),
        ([0.0, 0.0, 0.0], [FRAC_PI_2, 0.0, 0.0]),
        ([0.088, 0.0, 0.0], [FRAC_PI_2, 0.0, 0.0]),
    ];
    let q_min = [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159];
    let q_max = [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159];
    let qd = [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26];
    let names = [("j1", "l1"), ("j2", "l2"), ("j3", "l3"), ("j4", "l4"), ("j5", "l5"), ("j6", "l6"), ("j7", "l7")];
    let mut b = RobotModelBuilder::new("base").unwrap();
    for i in 0..7 {
        let lim = JointLimits { q_min: q_min[i], q_max: q_max[i], qd_max: qd[i], qdd_max: 10.0, jerk_max: 5000.0 };
        let (xyz, rpy) = origins[i];
        b.add_joint(names[i].0, JointKind::Revolute, Transform::from_xyz_rpy(xyz, rpy), Vec3::z(), lim, names[i].1)
            .unwrap();
    }
    b.add_fixed("tcp", Transform::from_xyz_rpy([0.0, 0.0, 0.107 + 0.1034], [0.0, 0.0, -FRAC_PI_4]), "tcp").unwrap();
    b.build().unwrap()
}

/// [`fr3_chain`] with the FR3's acceleration and jerk limits (10 rad/s^2,
/// 5000 rad/s^3) and collision spheres: three along each coarse capsule of
/// links 1 to 7 and the hand (on the TCP link).
pub(crate) fn fr3() -> RobotModel {
    let mut m = fr3_chain();
    let caps: [(&str, [f64; 3], f64, f64); 10] = [
        ("l1", [0.0, 0.0, -0.1915], 0.06, 0.283),
        ("l2", [0.0, 0.0, 0.0], 0.06, 0.12),
        ("l3", [0.0, 0.0, -0.145], 0.06, 0.15),
        ("l4", [0.0, 0.0, 0.0], 0.06, 0.12),
        ("l5", [0.0, 0.0, -0.26], 0.06, 0.10),
        ("l5", [0.0, 0.08, -0.13], 0.025, 0.14),
        ("l6", [0.0, 0.0, -0.03], 0.05, 0.08),
        ("l7", [0.0, 0.0, 0.01], 0.04, 0.14),
        ("tcp", [0.0, 0.0, -0.06], 0.04, 0.10),
        ("tcp", [0.0, 0.0, 0.0], 0.02, 0.10),
    ];
    for (link, c, r, len) in caps {
        for s in [-0.5, 0.0, 0.5] {
            m.add_sphere(link, Vec3::new(c[0], c[1], c[2] + s * len), r).unwrap();
        }
    }
    m.set_dynamic_limits(&[10.0; 7], &[5000.0; 7]).unwrap();
    m
}

/// The ready pose as a joint vector.
pub(crate) fn ready() -> JointVector {
    let mut q = [0.0; MAX_JOINTS];
    q[..7].copy_from_slice(&READY_Q);
    q
}

/// The tip pose of `model` at `q`.
pub(crate) fn tip(model: &RobotModel, q: &JointVector) -> Transform {
    let mut kin = Kinematics::new();
    forward_kinematics(model, q, &mut kin);
    kin.world_t_tip
}
