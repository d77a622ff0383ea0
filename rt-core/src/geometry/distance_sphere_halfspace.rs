//! Sphere (query) vs half-space (obstacle).

use super::{HalfSpace, SphereDistance};
use crate::math::Vec3;

/// Signed distance between the query sphere (`center_world`, `radius`) and
/// the solid half-space `{x : normal . x <= offset}`:
/// `normal . center_world - offset - radius`; gradient `normal` (unit when the
/// half-space is valid).
///
/// Wait-free, O(1), no allocation, no panic; NaN input gives a NaN
/// distance.
#[inline]
pub fn distance_sphere_halfspace(center_world: &Vec3, radius: f64, half_space: &HalfSpace) -> SphereDistance {
    SphereDistance {
        distance: half_space.normal.dot(center_world) - half_space.offset - radius,
        gradient: half_space.normal,
    }
}
