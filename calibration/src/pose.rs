//! `Pose`: a rigid transform as it appears in files and JSON,
//! `{position = [x, y, z], quaternion_xyzw = [x, y, z, w]}`.

use crate::error::{CalibError, Problem};
use rt_core::math::{quaternion_from_rot, rot_from_rpy, Transform, Vec3};
use rt_core::target::QUATERNION_NORM_TOLERANCE;
use serde::{Deserialize, Serialize};

/// Largest accepted magnitude of a translation coordinate, metres: a cell is
/// a few metres across (the FR3 reaches 0.855 m, a VR tracking origin sits
/// within a room), so a value past this is a typo or a hostile file (issue 17
/// item 13: 1e308 was accepted).
pub const MAX_TRANSLATION_M: f64 = 10.0;

/// Largest accepted `|R^T R - I|` (max entry) of a rotation matrix turned into a [`Pose`].
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-6;

/// A rigid transform `parent_T_child`: the child origin in the parent frame
/// (metres) and the child's orientation as a unit quaternion, scalar last.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Child origin in the parent frame, metres.
    pub position: [f64; 3],
    /// Child orientation, `[x, y, z, w]`, unit norm (within
    /// [`QUATERNION_NORM_TOLERANCE`]).
    pub quaternion_xyzw: [f64; 4],
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose {
    /// The identity.
    pub const IDENTITY: Pose = Pose { position: [0.0; 3], quaternion_xyzw: [0.0, 0.0, 0.0, 1.0] };

    /// The pose of a transform (quaternion with `w >= 0`). The rotation is
    /// taken as given; use [`Pose::try_from_transform`] to check it.
    pub fn from_transform(t: &Transform) -> Pose {
        Pose { position: [t.pos.x, t.pos.y, t.pos.z], quaternion_xyzw: quaternion_from_rot(&t.rot) }
    }

    /// The pose of a transform after checking that its entries are finite and
    /// its rotation is proper (orthonormal within [`ORTHONORMAL_TOLERANCE`],
    /// determinant +1).
    pub fn try_from_transform(t: &Transform) -> Result<Pose, CalibError> {
        if !t.is_finite() {
            return Err(CalibError::BadInput("transform has non-finite entries".into()));
        }
        let err = (t.rot.transpose() * t.rot - rt_core::math::Mat3::identity()).abs().max();
        if err > ORTHONORMAL_TOLERANCE {
            return Err(CalibError::BadInput(format!("rotation is not orthonormal (|R^T R - I| = {err:e})")));
        }
        let det = t.rot.determinant();
        if det < 0.0 {
            return Err(CalibError::BadInput(format!("rotation is improper (determinant {det:.6}, a reflection)")));
        }
        Ok(Pose::from_transform(t))
    }

    /// From a translation and URDF roll-pitch-yaw (`Rz(yaw) Ry(pitch) Rx(roll)`),
    /// for configuration written by hand.
    pub fn from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Pose {
        Pose::from_transform(&Transform { rot: rot_from_rpy(rpy[0], rpy[1], rpy[2]), pos: Vec3::from(xyz) })
    }

    /// The transform (the quaternion normalised).
    pub fn to_transform(&self) -> Transform {
        Transform::from_position_quaternion(self.position, self.quaternion_xyzw)
    }

    /// Everything wrong with this pose, each named `key.position[i]` or
    /// `key.quaternion_xyzw`: non-finite entries, a translation coordinate
    /// beyond +-[`MAX_TRANSLATION_M`], a quaternion whose norm is not 1 within
    /// [`QUATERNION_NORM_TOLERANCE`].
    pub fn problems(&self, key: &str) -> Vec<Problem> {
        let mut out = Vec::new();
        for (i, v) in self.position.iter().enumerate() {
            if !v.is_finite() {
                out.push(Problem::new(format!("{key}.position[{i}]"), format!("{v} is not finite")));
            } else if v.abs() > MAX_TRANSLATION_M {
                out.push(Problem::new(
                    format!("{key}.position[{i}]"),
                    format!("{} m is outside [-{MAX_TRANSLATION_M}, {MAX_TRANSLATION_M}] m", short(*v)),
                ));
            }
        }
        let mut finite = true;
        for (i, v) in self.quaternion_xyzw.iter().enumerate() {
            if !v.is_finite() {
                finite = false;
                out.push(Problem::new(format!("{key}.quaternion_xyzw[{i}]"), format!("{v} is not finite")));
            }
        }
        if finite {
            let q = self.quaternion_xyzw;
            let norm = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
            if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
                out.push(Problem::new(
                    format!("{key}.quaternion_xyzw"),
                    format!("norm {} is not 1 (tolerance {QUATERNION_NORM_TOLERANCE})", short(norm)),
                ));
            }
        }
        out
    }
}

/// A number in few characters for messages: up to 6 decimals, trailing zeros trimmed.
pub(crate) fn short(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    if v.abs() >= 1e6 {
        return format!("{v:e}");
    }
    let s = format!("{v:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn problems_name_their_key() {
        let p = Pose { position: [0.0, f64::NAN, 0.0], quaternion_xyzw: [0.0, 0.0, 0.0, 1.2] };
        let msgs: Vec<String> = p.problems("robot_T_vr").iter().map(|p| p.to_string()).collect();
        assert_eq!(msgs.len(), 2, "{msgs:?}");
        assert!(msgs[0].starts_with("robot_T_vr.position[1]: NaN is not finite"), "{msgs:?}");
        assert!(msgs[1].starts_with("robot_T_vr.quaternion_xyzw: norm 1.2 is not 1"), "{msgs:?}");
        assert!(Pose::IDENTITY.problems("x").is_empty());
    }

    #[test]
    fn improper_rotations_are_refused() {
        let mut t = Transform::IDENTITY;
        t.rot[(2, 2)] = -1.0;
        assert!(matches!(Pose::try_from_transform(&t), Err(CalibError::BadInput(m)) if m.contains("improper")));
        t.rot[(2, 2)] = 1.1;
        assert!(matches!(Pose::try_from_transform(&t), Err(CalibError::BadInput(m)) if m.contains("orthonormal")));
        let p = Pose::from_xyz_rpy([0.1, 0.2, 0.3], [0.1, -0.2, 0.3]);
        let back = Pose::try_from_transform(&p.to_transform()).unwrap();
        assert!(back.quaternion_xyzw.iter().zip(p.quaternion_xyzw).all(|(a, b)| (a - b).abs() < 1e-12));
    }

    #[test]
    fn short_numbers() {
        assert_eq!(short(1.2000000000000002), "1.2");
        assert_eq!(short(1.0), "1");
        assert_eq!(short(0.0000001), "0");
        assert_eq!(short(1e308), "1e308");
    }
}
