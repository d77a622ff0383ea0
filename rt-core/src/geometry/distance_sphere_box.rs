//! Sphere (query) vs oriented box (obstacle).

use super::{Box3, SphereDistance, GRADIENT_EPS};
use crate::math::{sqrt, Vec3};

/// `-1` for negative `x`, else `+1` (so `+0`, `-0` and NaN give `+1`).
#[inline(always)]
fn sign(x: f64) -> f64 {
    if x < 0.0 {
        -1.0
    } else {
        1.0
    }
}

/// `1.0` if `c`, else `0.0` (a `setcc` and a convert, no branch).
#[inline(always)]
fn weight(c: bool) -> f64 {
    f64::from(u8::from(c))
}

/// Signed distance between the query sphere (`center_world`, `radius`) and
/// the oriented box `bx` (exact everywhere: outside, the Euclidean distance
/// to the box; inside, minus the distance to the nearest face).
///
/// Branch-free: the centre is mapped into the box frame once, folded into
/// the positive octant, the distance follows from componentwise `max`/`min`,
/// and the gradient candidates are blended with 0/1 weights (no jumps in the
/// x86-64 release build). Gradient: outside, the direction from the closest box point
/// to the centre; inside (or on the surface, or closer to it than
/// [`super::GRADIENT_EPS`]), the outward normal of the nearest face (ties:
/// x before y before z, `+` before `-` at the exact mid-plane), so a centre
/// exactly at the box centre is pushed out through the nearest face.
///
/// Wait-free, O(1), no allocation, no panic; NaN input gives a NaN
/// distance.
#[inline]
pub fn distance_sphere_box(center_world: &Vec3, radius: f64, bx: &Box3) -> SphereDistance {
    let p_box = bx.rot.tr_mul(&(center_world - bx.center));
    let h = &bx.half_extents;
    // Per-axis signed distance to the slab of each face pair.
    let q = Vec3::new(p_box.x.abs() - h.x, p_box.y.abs() - h.y, p_box.z.abs() - h.z);
    let outside = Vec3::new(q.x.max(0.0), q.y.max(0.0), q.z.max(0.0));
    let outside_len = sqrt(outside.norm_squared());
    let inside = q.x.max(q.y).max(q.z).min(0.0);
    // `f64::max`/`min` drop NaNs; this restores them (0 for finite q, else NaN).
    let nan_guard = (q.x + q.y + q.z) * 0.0;
    let s = Vec3::new(sign(p_box.x), sign(p_box.y), sign(p_box.z));
    let outward_box = outside.component_mul(&s) * (1.0 / outside_len.max(GRADIENT_EPS));
    // Nearest face (largest q; ties x, y, z). Both candidates are blended
    // with 0/1 weights instead of branching (exact: one weight is 0, the
    // other 1, and both candidates are finite for finite input).
    let wx = weight(q.x >= q.y) * weight(q.x >= q.z);
    let wy = (1.0 - wx) * weight(q.y >= q.z);
    let wz = 1.0 - wx - wy;
    let face_box = Vec3::new(s.x * wx, s.y * wy, s.z * wz);
    let w_out = weight(outside_len > GRADIENT_EPS);
    let gradient_box = outward_box * w_out + face_box * (1.0 - w_out);
    SphereDistance { distance: outside_len + inside + nan_guard - radius, gradient: bx.rot * gradient_box }
}
