//! Sphere (query) vs capsule (obstacle).

use super::{any_perpendicular, Capsule, SphereDistance, FALLBACK_DIRECTION_WORLD, GRADIENT_EPS};
use crate::math::{sqrt, Vec3};

/// Gradient direction for a centre on the axis segment: a fixed unit
/// perpendicular to the axis, or [`FALLBACK_DIRECTION_WORLD`] for a point
/// capsule.
#[cold]
fn on_axis_direction(ab_world: &Vec3, ab2: f64) -> Vec3 {
    if ab2 > GRADIENT_EPS * GRADIENT_EPS {
        any_perpendicular(ab_world)
    } else {
        FALLBACK_DIRECTION_WORLD
    }
}

/// Signed distance between the query sphere (`center_world`, `radius`) and
/// `capsule`: the distance from the centre to the axis segment, minus both
/// radii (exact everywhere, penetration included).
///
/// Gradient: from the closest axis point towards the centre. With the centre
/// on the axis (closer than [`super::GRADIENT_EPS`]), a fixed unit vector
/// perpendicular to the axis (the same one all along the axis); for a point
/// capsule (`a == b`) [`FALLBACK_DIRECTION_WORLD`].
///
/// Wait-free, O(1), no allocation, no panic; NaN input gives a NaN
/// distance.
#[inline]
pub fn distance_sphere_capsule(center_world: &Vec3, radius: f64, capsule: &Capsule) -> SphereDistance {
    let ab_world = capsule.b - capsule.a;
    let ac_world = center_world - capsule.a;
    let ab2 = ab_world.norm_squared();
    // Axis parameter of the closest point; `clamp` keeps NaN, and `0 * ab2`
    // is 0 for a point capsule but NaN for a NaN axis.
    let t = if ab2 > 0.0 { (ac_world.dot(&ab_world) / ab2).clamp(0.0, 1.0) } else { 0.0 * ab2 };
    let closest_world = capsule.a + ab_world * t;
    let d_world = center_world - closest_world;
    let len = sqrt(d_world.norm_squared());
    // The fallback is needed only on the axis: keep it off the common path.
    let gradient = if len > GRADIENT_EPS { d_world * (1.0 / len) } else { on_axis_direction(&ab_world, ab2) };
    SphereDistance { distance: len - capsule.radius - radius, gradient }
}
