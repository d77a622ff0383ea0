//! Physically sane magnitudes for every geometry and limit value read from a
//! file (issue 17 item 13: a radius or origin of 1e308 was accepted, FK
//! printed `null` and IK returned zeros). Every bound sits far beyond what a
//! real cell reaches, so a value past it is a typo or a hostile file; each is
//! checked on load, with an error naming the file, the element and the value.
//! Not real-time.

/// Largest coordinate of any position (joint origin, collision origin or
/// sphere centre, obstacle position, half-space offset), metres: a Franka
/// reaches 0.855 m and a whole cell is a few metres across.
pub const MAX_POSITION_M: f64 = 10.0;

/// Largest radius, half-extent, length or box size of a collision or
/// obstacle primitive, metres: nothing that fits in a cell is larger (the
/// FR3's biggest link sphere is about 0.1 m).
pub const MAX_EXTENT_M: f64 = 5.0;

/// Largest magnitude of an obstacle velocity component, m/s: people and
/// carried objects move under 3 m/s, the FR3's own Cartesian limit is 3 m/s.
pub const MAX_SPEED_M_S: f64 = 10.0;

/// Largest magnitude of a URDF roll, pitch or yaw, radians: two turns (files
/// write at most one turn, e.g. 6.2832 rounded up); beyond it sin/cos lose
/// precision and the value is a typo.
pub const MAX_ANGLE_RAD: f64 = 4.0 * core::f64::consts::PI;

/// Accepted norms of a URDF joint axis: URDF axes are unit vectors (written
/// to a few digits); a norm outside [1/2, 2] is a typo, and 1e308 would
/// overflow the normalisation to a zero axis.
pub const AXIS_NORM_RANGE: (f64, f64) = (0.5, 2.0);

/// Largest magnitude of a revolute joint's position limit, radians: two
/// turns (the widest real joints, e.g. UR arms, turn +-2 pi; the FR3 +-3.04).
pub const MAX_REVOLUTE_POSITION_RAD: f64 = 4.0 * core::f64::consts::PI;

/// Largest magnitude of a prismatic joint's position limit, metres (as
/// [`MAX_POSITION_M`]: a linear axis longer than the cell does not exist).
pub const MAX_PRISMATIC_POSITION_M: f64 = MAX_POSITION_M;

/// Largest joint velocity limit, rad/s (revolute) or m/s (prismatic): the
/// fastest industrial wrist joints turn about 10 rad/s, the FR3's 5.26.
pub const MAX_JOINT_VELOCITY: f64 = 50.0;

/// Largest joint effort limit, N m or N: the FR3's biggest joints give 87 N m,
/// heavy-payload industrial joints tens of kN m.
pub const MAX_JOINT_EFFORT: f64 = 1.0e5;

/// Largest joint acceleration limit, rad/s^2 or m/s^2: 50 times the Panda's
/// largest (20 rad/s^2).
pub const MAX_JOINT_ACCELERATION: f64 = 1.0e3;

/// Largest joint jerk limit, rad/s^3 or m/s^3: 100 times the Panda's largest
/// (10,000 rad/s^3).
pub const MAX_JOINT_JERK: f64 = 1.0e6;

/// A number for an error message: short (`1e308`, not 309 digits).
pub fn show(v: f64) -> String {
    if v != 0.0 && v.is_finite() && (v.abs() >= 1e6 || v.abs() < 1e-4) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// `None` when `v` is finite and `|v| <= max`, else what is wrong
/// (`"1e308 is outside [-10, 10] m"`).
pub fn check_abs(v: f64, max: f64, unit: &str) -> Option<String> {
    if v.is_finite() && v.abs() <= max {
        None
    } else if !v.is_finite() {
        Some(format!("non-finite value {}", show(v)))
    } else {
        Some(format!("{} is outside [-{}, {}]{unit}", show(v), show(max), show(max)))
    }
}

/// `None` when `v` is finite and in `(0, max]`, else what is wrong.
pub fn check_positive(v: f64, max: f64, unit: &str) -> Option<String> {
    if v.is_finite() && v > 0.0 && v <= max {
        None
    } else if !v.is_finite() {
        Some(format!("non-finite value {}", show(v)))
    } else {
        Some(format!("{} is outside (0, {}]{unit}", show(v), show(max)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_are_short_and_name_the_value_and_the_bound() {
        assert_eq!(check_abs(1e308, MAX_POSITION_M, " m").unwrap(), "1e308 is outside [-10, 10] m");
        assert_eq!(check_positive(0.0, MAX_EXTENT_M, " m").unwrap(), "0 is outside (0, 5] m");
        assert_eq!(check_positive(f64::NAN, MAX_EXTENT_M, " m").unwrap(), "non-finite value NaN");
        assert_eq!(check_abs(-10.0, MAX_POSITION_M, " m"), None);
        assert_eq!(check_positive(5.0, MAX_EXTENT_M, " m"), None);
        assert_eq!(show(0.333), "0.333");
    }
}
