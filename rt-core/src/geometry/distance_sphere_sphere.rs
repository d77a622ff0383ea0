//! Sphere (query) vs sphere (obstacle).

use super::{length_and_direction, Sphere, SphereDistance, FALLBACK_DIRECTION_WORLD};
use crate::math::Vec3;

/// Signed distance between the query sphere (`center_world`, `radius`) and
/// the obstacle ball `sphere`; gradient `(center_world - sphere.center) /
/// |..|`, or [`FALLBACK_DIRECTION_WORLD`] when the centres (nearly) coincide.
///
/// Wait-free, O(1), no allocation, no panic; NaN input gives a NaN
/// distance.
#[inline]
pub fn distance_sphere_sphere(center_world: &Vec3, radius: f64, sphere: &Sphere) -> SphereDistance {
    let d_world = center_world - sphere.center;
    let (len, gradient) = length_and_direction(&d_world, FALLBACK_DIRECTION_WORLD);
    SphereDistance { distance: len - sphere.radius - radius, gradient }
}
