//! Validation of target poses before they reach the solver.
//!
//! Wait-free, O(1), no allocation.

use crate::math::Transform;

/// Largest accepted deviation of a quaternion's norm from 1.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Why a pose was rejected.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PoseError {
    /// A position or quaternion component is NaN or infinite.
    NonFinite,
    /// The quaternion's norm differs from 1 by more than [`QUATERNION_NORM_TOLERANCE`].
    NonUnitQuaternion {
        /// The norm found.
        norm: f64,
    },
}

impl core::fmt::Display for PoseError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            PoseError::NonFinite => write!(f, "pose has a NaN or infinite component"),
            PoseError::NonUnitQuaternion { norm } => {
                write!(f, "quaternion_xyzw has norm {norm}, not 1 (tolerance {QUATERNION_NORM_TOLERANCE})")
            }
        }
    }
}

/// Check a position (metres) and a quaternion `[x, y, z, w]` and build the
/// transform (the quaternion renormalised). Wait-free, O(1), no allocation.
pub fn validate_pose(position: [f64; 3], quaternion_xyzw: [f64; 4]) -> Result<Transform, PoseError> {
    if !position.iter().chain(quaternion_xyzw.iter()).all(|v| v.is_finite()) {
        return Err(PoseError::NonFinite);
    }
    let q = quaternion_xyzw;
    let norm = crate::math::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(PoseError::NonUnitQuaternion { norm });
    }
    Ok(Transform::from_position_quaternion(position, quaternion_xyzw))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_nan_infinite_and_non_unit() {
        assert_eq!(validate_pose([f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]), Err(PoseError::NonFinite));
        assert_eq!(validate_pose([0.0; 3], [0.0, f64::INFINITY, 0.0, 1.0]), Err(PoseError::NonFinite));
        assert!(matches!(validate_pose([0.0; 3], [0.0, 0.0, 0.0, 1.1]), Err(PoseError::NonUnitQuaternion { .. })));
        assert!(matches!(validate_pose([0.0; 3], [0.0; 4]), Err(PoseError::NonUnitQuaternion { norm }) if norm == 0.0));
        let t = validate_pose([0.1, 0.2, 0.3], [0.0, 0.0, 0.0, 1.0004]).unwrap();
        assert!((t.rot.determinant() - 1.0).abs() < 1e-12);
        assert_eq!(t.pos.x, 0.1);
    }
}
