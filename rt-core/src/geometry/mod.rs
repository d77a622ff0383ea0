//! Obstacle primitives and the signed distance from a robot collision sphere
//! to each of them.
//!
//! All primitives are expressed in the **world** frame (the frame the control
//! core works in; see [`crate::obstacles::FrameId`]). A query is always a
//! sphere (centre `center_world`, radius `radius`: one of the robot's
//! collision spheres) against one primitive, and returns a [`SphereDistance`]:
//!
//! * `distance`: the signed distance between the sphere's surface and the
//!   primitive's surface, i.e. the signed point-to-primitive distance of the
//!   sphere centre minus `radius`. Negative means penetration; its magnitude
//!   is the penetration depth (how far the sphere must move along `gradient`
//!   to just touch).
//! * `gradient`: the unit gradient of `distance` with respect to the sphere
//!   centre, i.e. the direction that pushes the sphere away from the
//!   primitive fastest. It is unit and deterministic everywhere, including
//!   deep penetration and the non-smooth loci of the distance field (centre on
//!   a capsule axis, centre at a box's centre, coincident sphere centres),
//!   where a fixed, documented fallback direction is used.
//!
//! Files are named by shape pair (`distance_sphere_<shape>.rs`), as in parry.
//!
//! # Real-time contract
//! Every function here is wait-free, O(1), allocation-free and never panics.
//! A NaN anywhere in the input (query or primitive) gives a NaN `distance`
//! (never a panic, never a plausible-looking number); an infinite input gives
//! a NaN or infinite `distance`. The `gradient` is then unspecified. Validate primitives once with
//! [`Primitive::is_valid`] (the obstacle buffer does this on insertion).

mod distance_sphere_box;
mod distance_sphere_capsule;
mod distance_sphere_halfspace;
mod distance_sphere_sphere;

pub use distance_sphere_box::distance_sphere_box;
pub use distance_sphere_capsule::distance_sphere_capsule;
pub use distance_sphere_halfspace::distance_sphere_halfspace;
pub use distance_sphere_sphere::distance_sphere_sphere;

use crate::math::{sqrt, Mat3, Vec3};

/// Below this length (metres) a separation vector is too short to give a
/// reliable direction, and the documented fallback direction is used for the
/// gradient instead. The distance itself is always computed exactly.
pub const GRADIENT_EPS: f64 = 1e-12;

/// Tolerance of [`Primitive::is_valid`] on unit normals and on the
/// orthonormality of box rotations.
pub const VALIDITY_TOL: f64 = 1e-6;

/// The fallback gradient where the direction is arbitrary and no better
/// choice exists (coincident sphere centres, centre at a point capsule's
/// centre): world `+z`.
pub const FALLBACK_DIRECTION_WORLD: Vec3 = Vec3::new(0.0, 0.0, 1.0);

/// Result of a sphere-primitive distance query.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SphereDistance {
    /// Signed distance between the sphere surface and the primitive surface,
    /// metres (negative = penetration depth).
    pub distance: f64,
    /// Unit gradient of `distance` w.r.t. the sphere centre, world frame: the
    /// direction that moves the sphere away from the primitive.
    pub gradient: Vec3,
}

/// A solid ball (obstacle), world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sphere {
    /// Centre, world frame, metres.
    pub center: Vec3,
    /// Radius, metres (> 0).
    pub radius: f64,
}

/// A capsule: all points within `radius` of the segment `a`-`b`, world frame.
/// `a == b` is allowed and is a sphere.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Capsule {
    /// First end of the axis segment, world frame, metres.
    pub a: Vec3,
    /// Second end of the axis segment, world frame, metres.
    pub b: Vec3,
    /// Radius, metres (> 0).
    pub radius: f64,
}

/// An oriented box, world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Box3 {
    /// Centre, world frame, metres.
    pub center: Vec3,
    /// Half side lengths along the box's own x, y, z axes, metres (each > 0).
    pub half_extents: Vec3,
    /// `world_R_box`: columns are the box axes in the world frame (proper
    /// orthonormal).
    pub rot: Mat3,
}

/// A solid half-space `{x : normal . x <= offset}`, world frame. The signed
/// distance of a point `x` is `normal . x - offset`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HalfSpace {
    /// Outward unit normal, world frame.
    pub normal: Vec3,
    /// Offset along `normal`, metres.
    pub offset: f64,
}

/// One obstacle primitive, world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Primitive {
    /// A ball.
    Sphere(Sphere),
    /// A capsule (swept sphere along a segment).
    Capsule(Capsule),
    /// An oriented box.
    Box(Box3),
    /// A half-space (floor, wall, table top).
    HalfSpace(HalfSpace),
}

impl From<Sphere> for Primitive {
    fn from(s: Sphere) -> Self {
        Primitive::Sphere(s)
    }
}

impl From<Capsule> for Primitive {
    fn from(c: Capsule) -> Self {
        Primitive::Capsule(c)
    }
}

impl From<Box3> for Primitive {
    fn from(b: Box3) -> Self {
        Primitive::Box(b)
    }
}

impl From<HalfSpace> for Primitive {
    fn from(h: HalfSpace) -> Self {
        Primitive::HalfSpace(h)
    }
}

impl Primitive {
    /// The primitive moved by `offset_world` (a half-space moves along its
    /// normal by the offset's normal component). Wait-free, O(1).
    #[inline]
    pub fn translated(&self, offset_world: &Vec3) -> Primitive {
        match *self {
            Primitive::Sphere(s) => Primitive::Sphere(Sphere { center: s.center + offset_world, ..s }),
            Primitive::Capsule(c) => Primitive::Capsule(Capsule { a: c.a + offset_world, b: c.b + offset_world, ..c }),
            Primitive::Box(b) => Primitive::Box(Box3 { center: b.center + offset_world, ..b }),
            Primitive::HalfSpace(h) => {
                Primitive::HalfSpace(HalfSpace { offset: h.offset + h.normal.dot(offset_world), ..h })
            }
        }
    }

    /// The primitive grown by `pad` metres (radius, half extents; a
    /// half-space's offset). Wait-free, O(1).
    #[inline]
    pub fn inflated(&self, pad: f64) -> Primitive {
        match *self {
            Primitive::Sphere(s) => Primitive::Sphere(Sphere { radius: s.radius + pad, ..s }),
            Primitive::Capsule(c) => Primitive::Capsule(Capsule { radius: c.radius + pad, ..c }),
            Primitive::Box(b) => Primitive::Box(Box3 { half_extents: b.half_extents.add_scalar(pad), ..b }),
            Primitive::HalfSpace(h) => Primitive::HalfSpace(HalfSpace { offset: h.offset + pad, ..h }),
        }
    }

    /// Signed distance and unit gradient from the sphere (`center_world`,
    /// `radius`) to this primitive (see the [module docs](self)).
    ///
    /// Wait-free, O(1), no allocation, no panic; NaN input gives a NaN
    /// distance.
    #[inline]
    pub fn distance_to_sphere(&self, center_world: &Vec3, radius: f64) -> SphereDistance {
        match self {
            Primitive::Sphere(s) => distance_sphere_sphere(center_world, radius, s),
            Primitive::Capsule(c) => distance_sphere_capsule(center_world, radius, c),
            Primitive::Box(b) => distance_sphere_box(center_world, radius, b),
            Primitive::HalfSpace(h) => distance_sphere_halfspace(center_world, radius, h),
        }
    }

    /// A sphere `(center_world, radius)` enclosing the primitive, for
    /// broad-phase culling; `None` for the (unbounded) half-space.
    ///
    /// Wait-free, O(1), no allocation.
    #[inline]
    pub fn bounding_sphere(&self) -> Option<(Vec3, f64)> {
        match self {
            Primitive::Sphere(s) => Some((s.center, s.radius)),
            Primitive::Capsule(c) => {
                let half_len = 0.5 * sqrt((c.b - c.a).norm_squared());
                Some(((c.a + c.b) * 0.5, half_len + c.radius))
            }
            Primitive::Box(b) => Some((b.center, sqrt(b.half_extents.norm_squared()))),
            Primitive::HalfSpace(_) => None,
        }
    }

    /// True when every field is finite, radii and half extents are `> 0`, a
    /// half-space normal has unit length within [`VALIDITY_TOL`], and a box
    /// rotation is orthonormal (`|R^T R - I|` entries within
    /// [`VALIDITY_TOL`]) and proper (`det R > 0`). NaN anywhere gives `false`.
    ///
    /// Wait-free, O(1), no allocation.
    pub fn is_valid(&self) -> bool {
        match self {
            Primitive::Sphere(s) => finite_vec(&s.center) && positive_finite(s.radius),
            Primitive::Capsule(c) => finite_vec(&c.a) && finite_vec(&c.b) && positive_finite(c.radius),
            Primitive::Box(b) => {
                let h = &b.half_extents;
                finite_vec(&b.center)
                    && positive_finite(h.x)
                    && positive_finite(h.y)
                    && positive_finite(h.z)
                    && is_proper_rotation(&b.rot)
            }
            Primitive::HalfSpace(h) => {
                let n = sqrt(h.normal.norm_squared());
                finite_vec(&h.normal) && h.offset.is_finite() && (n - 1.0).abs() <= VALIDITY_TOL
            }
        }
    }
}

#[inline]
fn finite_vec(v: &Vec3) -> bool {
    v.x.is_finite() && v.y.is_finite() && v.z.is_finite()
}

#[inline]
fn positive_finite(x: f64) -> bool {
    x.is_finite() && x > 0.0
}

/// `R^T R = I` within [`VALIDITY_TOL`] per entry, and `det R > 0`.
fn is_proper_rotation(r: &Mat3) -> bool {
    if !r.iter().all(|v| v.is_finite()) {
        return false;
    }
    let e = r.transpose() * r - Mat3::identity();
    let orthonormal = e.iter().all(|v| v.abs() <= VALIDITY_TOL);
    let c0 = r.column(0).into_owned();
    let c1 = r.column(1).into_owned();
    let c2 = r.column(2).into_owned();
    let det = c0.dot(&c1.cross(&c2));
    orthonormal && det > 0.0
}

/// `(|v|, v / |v|)`, or `(|v|, fallback)` when `|v| <= GRADIENT_EPS` (or NaN).
#[inline(always)]
fn length_and_direction(v: &Vec3, fallback: Vec3) -> (f64, Vec3) {
    let len = sqrt(v.norm_squared());
    let dir = if len > GRADIENT_EPS { v * (1.0 / len) } else { fallback };
    (len, dir)
}

/// A deterministic unit vector perpendicular to the non-zero `v`: `v` crossed
/// with the world axis it is least aligned with (ties: x before y before z).
#[inline]
fn any_perpendicular(v: &Vec3) -> Vec3 {
    let (ax, ay, az) = (v.x.abs(), v.y.abs(), v.z.abs());
    let axis = if ax <= ay && ax <= az {
        Vec3::new(1.0, 0.0, 0.0)
    } else if ay <= az {
        Vec3::new(0.0, 1.0, 0.0)
    } else {
        Vec3::new(0.0, 0.0, 1.0)
    };
    let p = v.cross(&axis);
    p * (1.0 / sqrt(p.norm_squared()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::rot_from_quaternion;

    fn unit(v: &Vec3) -> bool {
        (v.norm_squared() - 1.0).abs() < 1e-12
    }

    fn rot() -> Mat3 {
        rot_from_quaternion([0.1, -0.4, 0.3, 0.8])
    }

    fn all_primitives() -> [Primitive; 5] {
        [
            Sphere { center: Vec3::new(0.1, 0.2, 0.3), radius: 0.2 }.into(),
            Capsule { a: Vec3::new(0.0, 0.0, 0.0), b: Vec3::new(0.5, 0.1, -0.2), radius: 0.1 }.into(),
            Capsule { a: Vec3::new(0.3, 0.3, 0.3), b: Vec3::new(0.3, 0.3, 0.3), radius: 0.1 }.into(),
            Box3 { center: Vec3::new(0.2, -0.1, 0.4), half_extents: Vec3::new(0.1, 0.2, 0.3), rot: rot() }.into(),
            HalfSpace { normal: Vec3::new(0.0, 0.6, 0.8), offset: 0.25 }.into(),
        ]
    }

    #[test]
    fn degenerate_capsule_is_a_sphere() {
        let c = Vec3::new(0.3, -0.2, 0.5);
        let cap = Capsule { a: c, b: c, radius: 0.15 };
        let sph = Sphere { center: c, radius: 0.15 };
        for q in [Vec3::new(1.0, 2.0, 3.0), Vec3::new(0.31, -0.2, 0.5), Vec3::new(-0.5, 0.0, 0.1)] {
            let dc = distance_sphere_capsule(&q, 0.05, &cap);
            let ds = distance_sphere_sphere(&q, 0.05, &sph);
            assert!((dc.distance - ds.distance).abs() < 1e-15);
            assert!((dc.gradient - ds.gradient).norm() < 1e-15);
        }
        // Centre exactly at the point: depth = both radii, gradient the fallback.
        let d = distance_sphere_capsule(&c, 0.05, &cap);
        assert!((d.distance + 0.2).abs() < 1e-15);
        assert_eq!(d.gradient, FALLBACK_DIRECTION_WORLD);
        let bs = Primitive::Capsule(cap).bounding_sphere().unwrap();
        assert_eq!(bs, (c, 0.15));
    }

    #[test]
    fn coincident_sphere_centres() {
        let s = Sphere { center: Vec3::new(1.0, 2.0, 3.0), radius: 0.3 };
        let d = distance_sphere_sphere(&s.center, 0.1, &s);
        assert!((d.distance + 0.4).abs() < 1e-15);
        assert_eq!(d.gradient, FALLBACK_DIRECTION_WORLD);
    }

    #[test]
    fn centre_at_box_centre_uses_nearest_face() {
        // Smallest half extent is y: the nearest faces are +-y; ties pick +.
        let b = Box3 { center: Vec3::new(1.0, -1.0, 0.5), half_extents: Vec3::new(0.3, 0.1, 0.2), rot: rot() };
        let d = distance_sphere_box(&b.center, 0.05, &b);
        assert!((d.distance - (-0.1 - 0.05)).abs() < 1e-15);
        assert!((d.gradient - b.rot.column(1)).norm() < 1e-15, "{:?}", d.gradient);
        // A cube: ties between all faces resolve to +x.
        let cube = Box3 { half_extents: Vec3::new(0.2, 0.2, 0.2), ..b };
        let d = distance_sphere_box(&cube.center, 0.05, &cube);
        assert!((d.distance + 0.25).abs() < 1e-15);
        assert!((d.gradient - cube.rot.column(0)).norm() < 1e-15);
        // Just inside the -z face: pushes towards -z.
        let p_box = Vec3::new(0.01, -0.02, -0.19);
        let d = distance_sphere_box(&(b.rot * p_box + b.center), 0.0, &b);
        assert!((d.distance + 0.01).abs() < 1e-12);
        assert!((d.gradient + b.rot.column(2)).norm() < 1e-12);
    }

    #[test]
    fn box_outside_edge_and_corner() {
        let b = Box3 { center: Vec3::zeros(), half_extents: Vec3::new(1.0, 2.0, 3.0), rot: Mat3::identity() };
        let d = distance_sphere_box(&Vec3::new(2.0, 3.0, 0.0), 0.5, &b);
        assert!((d.distance - (2f64.sqrt() - 0.5)).abs() < 1e-15);
        assert!((d.gradient - Vec3::new(1.0, 1.0, 0.0) / 2f64.sqrt()).norm() < 1e-15);
        let d = distance_sphere_box(&Vec3::new(-2.0, -3.0, -4.0), 0.0, &b);
        assert!((d.distance - 3f64.sqrt()).abs() < 1e-15);
        assert!((d.gradient + Vec3::new(1.0, 1.0, 1.0) / 3f64.sqrt()).norm() < 1e-15);
        // On the surface exactly: zero distance, face normal.
        let d = distance_sphere_box(&Vec3::new(0.5, 2.0, 1.0), 0.0, &b);
        assert_eq!(d.distance, 0.0);
        assert_eq!(d.gradient, Vec3::new(0.0, 1.0, 0.0));
    }

    #[test]
    fn centre_on_capsule_axis_gives_stable_perpendicular() {
        let cap = Capsule { a: Vec3::new(0.0, 0.0, 0.0), b: Vec3::new(0.0, 0.0, 1.0), radius: 0.2 };
        let mut first = None;
        for k in 0..=10 {
            let q = Vec3::new(0.0, 0.0, k as f64 * 0.1);
            let d = distance_sphere_capsule(&q, 0.05, &cap);
            assert!((d.distance + 0.25).abs() < 1e-15);
            assert!(unit(&d.gradient));
            assert!(d.gradient.z.abs() < 1e-15, "perpendicular to the axis");
            // The same direction all along the axis (stable).
            let g = *first.get_or_insert(d.gradient);
            assert_eq!(g, d.gradient);
        }
        // Oblique axis: still perpendicular and unit.
        let cap = Capsule { a: Vec3::new(0.1, 0.2, 0.3), b: Vec3::new(0.7, -0.4, 1.0), radius: 0.1 };
        let d = distance_sphere_capsule(&((cap.a + cap.b) * 0.5), 0.0, &cap);
        assert!(unit(&d.gradient));
        assert!(d.gradient.dot(&(cap.b - cap.a)).abs() < 1e-15);
        // On the axis extension beyond b: the axis direction.
        let d = distance_sphere_capsule(&(cap.b + (cap.b - cap.a)), 0.0, &cap);
        assert!((d.gradient - (cap.b - cap.a).normalize()).norm() < 1e-15);
    }

    #[test]
    fn halfspace_distance_and_gradient() {
        let h = HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0), offset: 0.1 };
        let d = distance_sphere_halfspace(&Vec3::new(3.0, -2.0, 0.5), 0.2, &h);
        assert!((d.distance - 0.2).abs() < 1e-15);
        assert_eq!(d.gradient, h.normal);
        let d = distance_sphere_halfspace(&Vec3::new(3.0, -2.0, -5.0), 0.2, &h);
        assert!((d.distance + 5.3).abs() < 1e-15);
        assert_eq!(Primitive::HalfSpace(h).bounding_sphere(), None);
    }

    #[test]
    fn gradients_are_unit_everywhere() {
        let mut x: u64 = 0x1234_5678_9abc_def0;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        for _ in 0..2000 {
            let q = Vec3::new(next(), next(), next());
            for p in all_primitives() {
                let d = p.distance_to_sphere(&q, 0.05);
                assert!(d.distance.is_finite());
                assert!(unit(&d.gradient), "{p:?} {q:?} {d:?}");
            }
        }
    }

    #[test]
    fn nan_input_gives_nan_distance_without_panic() {
        let q = Vec3::new(0.2, 0.1, 0.3);
        for p in all_primitives() {
            for k in 0..3 {
                let mut bad = q;
                bad[k] = f64::NAN;
                assert!(p.distance_to_sphere(&bad, 0.05).distance.is_nan(), "{p:?} centre {k}");
                bad[k] = f64::INFINITY;
                let _ = p.distance_to_sphere(&bad, 0.05);
            }
            assert!(p.distance_to_sphere(&q, f64::NAN).distance.is_nan(), "{p:?} radius");
            let _ = p.bounding_sphere();
            let _ = p.distance_to_sphere(&q, f64::INFINITY);
            let _ = p.distance_to_sphere(&q, -1.0);
        }
        // NaN in every scalar field of every primitive.
        for p in all_primitives() {
            for field in 0..15 {
                let Some(bad) = poisoned(&p, field) else {
                    continue;
                };
                assert!(!bad.is_valid(), "{bad:?}");
                assert!(bad.distance_to_sphere(&q, 0.05).distance.is_nan(), "{bad:?}");
                let _ = bad.bounding_sphere();
            }
        }
    }

    /// `p` with its scalar field number `field` set to NaN (`None` past the last field).
    fn poisoned(p: &Primitive, field: usize) -> Option<Primitive> {
        let mut bad = *p;
        let nan = f64::NAN;
        match &mut bad {
            Primitive::Sphere(s) => match field {
                0..=2 => s.center[field] = nan,
                3 => s.radius = nan,
                _ => return None,
            },
            Primitive::Capsule(c) => match field {
                0..=2 => c.a[field] = nan,
                3..=5 => c.b[field - 3] = nan,
                6 => c.radius = nan,
                _ => return None,
            },
            Primitive::Box(b) => match field {
                0..=2 => b.center[field] = nan,
                3..=5 => b.half_extents[field - 3] = nan,
                6..=14 => b.rot[field - 6] = nan,
                _ => return None,
            },
            Primitive::HalfSpace(h) => match field {
                0..=2 => h.normal[field] = nan,
                3 => h.offset = nan,
                _ => return None,
            },
        }
        Some(bad)
    }

    #[test]
    fn validity() {
        for p in all_primitives() {
            assert!(p.is_valid(), "{p:?}");
        }
        let s = Sphere { center: Vec3::zeros(), radius: 0.0 };
        assert!(!Primitive::from(s).is_valid());
        assert!(!Primitive::from(Sphere { radius: -1.0, ..s }).is_valid());
        assert!(!Primitive::from(Sphere { radius: f64::INFINITY, ..s }).is_valid());
        let c = Capsule { a: Vec3::zeros(), b: Vec3::x(), radius: 0.0 };
        assert!(!Primitive::from(c).is_valid());
        let b = Box3 { center: Vec3::zeros(), half_extents: Vec3::new(0.1, 0.1, 0.1), rot: rot() };
        assert!(!Primitive::from(Box3 { half_extents: Vec3::new(0.1, 0.0, 0.1), ..b }).is_valid());
        assert!(!Primitive::from(Box3 { rot: rot() * 1.001, ..b }).is_valid());
        // Improper (reflection).
        let mut refl = rot();
        refl.set_column(0, &(-rot().column(0)));
        assert!(!Primitive::from(Box3 { rot: refl, ..b }).is_valid());
        // Tolerance: a 1e-8 perturbation passes.
        assert!(Primitive::from(Box3 { rot: rot() * (1.0 + 1e-8), ..b }).is_valid());
        let h = HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0 + 1e-7), offset: 0.0 };
        assert!(Primitive::from(h).is_valid());
        assert!(!Primitive::from(HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0 + 1e-5), ..h }).is_valid());
        assert!(!Primitive::from(HalfSpace { normal: Vec3::zeros(), ..h }).is_valid());
        assert!(!Primitive::from(HalfSpace { offset: f64::INFINITY, ..h }).is_valid());
    }

    #[test]
    fn perpendicular_helper() {
        for v in [Vec3::x(), Vec3::y(), Vec3::z(), Vec3::new(1.0, 1.0, 1.0), Vec3::new(-3.0, 1e-9, 2.0)] {
            let p = any_perpendicular(&v);
            assert!(unit(&p));
            assert!(p.dot(&v).abs() < 1e-15 * v.norm());
        }
    }
}
