//! The sphere-primitive signed distances of `rt_core::geometry`, checked
//! against parry3d-f64 as an independent oracle, and their gradients checked
//! against central finite differences and parry's contact normals.
//!
//! parry's nalgebra may differ from ours, so every value crosses over as a
//! plain array.

use parry3d_f64::na;
use parry3d_f64::query;
use parry3d_f64::shape::{Ball, Capsule as PCapsule, Cuboid, HalfSpace as PHalfSpace, Shape};
use rt_core::geometry::{Box3, Capsule, HalfSpace, Primitive, Sphere, SphereDistance};
use rt_core::math::{rot_from_quaternion, Vec3};

const TOL: f64 = 1e-9;
const CASES: usize = 5000;

/// SplitMix64: small, deterministic, good enough for test sampling.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
    fn vec(&mut self, lo: f64, hi: f64) -> Vec3 {
        Vec3::new(self.range(lo, hi), self.range(lo, hi), self.range(lo, hi))
    }
    /// Uniform direction.
    fn dir(&mut self) -> Vec3 {
        loop {
            let v = self.vec(-1.0, 1.0);
            let n2 = v.norm_squared();
            if n2 > 1e-4 && n2 <= 1.0 {
                return v / n2.sqrt();
            }
        }
    }
    /// Random unit quaternion `[x, y, z, w]`.
    fn quat(&mut self) -> [f64; 4] {
        loop {
            let q = [self.range(-1.0, 1.0), self.range(-1.0, 1.0), self.range(-1.0, 1.0), self.range(-1.0, 1.0)];
            let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
            if n > 0.1 && n <= 1.0 {
                return [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
            }
        }
    }
}

fn pt(v: &Vec3) -> na::Point3<f64> {
    na::Point3::new(v.x, v.y, v.z)
}

fn from_na(v: &na::Vector3<f64>) -> Vec3 {
    Vec3::new(v.x, v.y, v.z)
}

fn translation(v: &Vec3) -> na::Isometry3<f64> {
    na::Isometry3::translation(v.x, v.y, v.z)
}

/// Mutually exclusive regimes of a sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Regime {
    /// Sphere and primitive apart.
    Separated,
    /// Sphere overlaps but its centre is outside the primitive.
    Shallow,
    /// Sphere centre inside the primitive.
    Deep,
}

#[derive(Default, Debug)]
struct Counts {
    separated: usize,
    shallow: usize,
    deep: usize,
    normals_checked: usize,
    fd_checked: usize,
}

impl Counts {
    fn add(&mut self, r: Regime) {
        match r {
            Regime::Separated => self.separated += 1,
            Regime::Shallow => self.shallow += 1,
            Regime::Deep => self.deep += 1,
        }
    }
    fn assert_covered(&self, what: &str) {
        eprintln!("{what}: {self:?}");
        assert!(
            self.separated > CASES / 10 && self.shallow > CASES / 10 && self.deep > CASES / 10,
            "{what}: too few cases in some regime: {self:?}"
        );
        assert!(self.normals_checked > CASES / 2 && self.fd_checked > CASES / 2, "{what}: {self:?}");
    }
}

/// Compare one query with parry: distance (separated), contact (all cases),
/// point projection (all cases), contact normal vs gradient, gradient unit
/// length. Returns the regime.
fn check_against_parry(
    ours: SphereDistance,
    center: &Vec3,
    radius: f64,
    (shape_iso, shape): (&na::Isometry3<f64>, &dyn Shape),
    check_normal: bool,
    counts: &mut Counts,
    ctx: &dyn Fn() -> String,
) -> Regime {
    let ball = Ball::new(radius);
    let ball_iso = translation(center);
    assert!((ours.gradient.norm() - 1.0).abs() < 1e-12, "gradient not unit: {:?} {}", ours, ctx());

    // Point projection (solid = false) gives the signed point distance.
    let proj = shape.project_point(shape_iso, &pt(center), false);
    let dp = (from_na(&proj.point.coords) - center).norm();
    let point_sd = if proj.is_inside { -dp } else { dp };
    assert!(
        (ours.distance - (point_sd - radius)).abs() < TOL,
        "projection: ours {:?} parry {} {}",
        ours,
        point_sd - radius,
        ctx()
    );

    let regime = if point_sd < 0.0 {
        Regime::Deep
    } else if ours.distance < 0.0 {
        Regime::Shallow
    } else {
        Regime::Separated
    };

    if regime == Regime::Separated {
        let d = query::distance(&ball_iso, &ball, shape_iso, shape).unwrap();
        assert!((ours.distance - d).abs() < TOL, "distance: ours {:?} parry {d} {}", ours, ctx());
    }

    // Shape first: parry 0.25.3's ball-first half-space contact passes the
    // inverse relative pose (wrong for any offset), so query in this order;
    // `normal1` is then the shape's outward normal, i.e. the push direction.
    let contact = query::contact(shape_iso, shape, &ball_iso, &ball, ours.distance.max(0.0) + 1.0)
        .unwrap()
        .unwrap_or_else(|| panic!("parry found no contact: {:?} {}", ours, ctx()));
    assert!((ours.distance - contact.dist).abs() < TOL, "contact: ours {:?} parry {} {}", ours, contact.dist, ctx());
    if regime != Regime::Separated {
        assert!(contact.dist < 0.0);
    }

    // Only meaningful away from degenerate points.
    if check_normal && point_sd.abs() > 1e-6 {
        let push = from_na(&contact.normal1);
        assert!((push - ours.gradient).norm() < 1e-7, "normal: ours {:?} parry {push:?} {}", ours.gradient, ctx());
        counts.normals_checked += 1;
    }
    counts.add(regime);
    regime
}

/// Central finite differences of our own distance w.r.t. the centre.
fn check_finite_difference(f: &dyn Fn(&Vec3) -> f64, center: &Vec3, gradient: &Vec3, ctx: &dyn Fn() -> String) {
    let h = 1e-6;
    let mut fd = Vec3::zeros();
    for k in 0..3 {
        let mut e = Vec3::zeros();
        e[k] = h;
        fd[k] = (f(&(center + e)) - f(&(center - e))) / (2.0 * h);
    }
    assert!((fd - gradient).norm() < 1e-6, "finite difference {fd:?} vs gradient {gradient:?} {}", ctx());
}

#[test]
fn sphere_sphere_matches_parry() {
    let mut rng = Rng(1);
    let mut counts = Counts::default();
    for case in 0..CASES {
        let obstacle = Sphere { center: rng.vec(-1.0, 1.0), radius: rng.range(0.01, 0.5) };
        let radius = rng.range(0.005, 0.3);
        // Distance of the query centre from the obstacle centre: deep, shallow, or apart.
        let reach = match case % 3 {
            0 => rng.range(0.0, obstacle.radius),
            1 => rng.range(obstacle.radius, obstacle.radius + radius),
            _ => rng.range(obstacle.radius + radius, 3.0),
        };
        let center = obstacle.center + rng.dir() * reach;
        let ours = Primitive::Sphere(obstacle).distance_to_sphere(&center, radius);
        let ctx = || format!("case {case}: {obstacle:?} centre {center:?} r {radius}");
        let shape = Ball::new(obstacle.radius);
        check_against_parry(ours, &center, radius, (&translation(&obstacle.center), &shape), true, &mut counts, &ctx);
        if reach > 1e-3 {
            let f = |c: &Vec3| Primitive::Sphere(obstacle).distance_to_sphere(c, radius).distance;
            check_finite_difference(&f, &center, &ours.gradient, &ctx);
            counts.fd_checked += 1;
        }
    }
    counts.assert_covered("sphere");
}

#[test]
fn sphere_capsule_matches_parry() {
    let mut rng = Rng(2);
    let mut counts = Counts::default();
    for case in 0..CASES {
        let a = rng.vec(-1.0, 1.0);
        let b = a + rng.dir() * rng.range(0.01, 1.0);
        let cap = Capsule { a, b, radius: rng.range(0.01, 0.4) };
        let radius = rng.range(0.005, 0.3);
        // Point on (or past the ends of) the axis, then a perpendicular offset.
        let axis = (b - a).normalize();
        let t = rng.range(-0.4, 1.4);
        let on_axis = a + (b - a) * t;
        let mut perp = rng.dir();
        perp -= axis * axis.dot(&perp);
        let perp = perp.normalize();
        let reach = match case % 3 {
            0 => rng.range(0.0, cap.radius),
            1 => rng.range(cap.radius, cap.radius + radius),
            _ => rng.range(cap.radius + radius, 2.0),
        };
        let center = on_axis + perp * reach;
        let ours = Primitive::Capsule(cap).distance_to_sphere(&center, radius);
        let ctx = || format!("case {case}: {cap:?} centre {center:?} r {radius}");
        let shape = PCapsule::new(pt(&a), pt(&b), cap.radius);
        check_against_parry(ours, &center, radius, (&na::Isometry3::identity(), &shape), true, &mut counts, &ctx);
        // Smooth away from the axis segment.
        let t_closest = ((center - a).dot(&(b - a)) / (b - a).norm_squared()).clamp(0.0, 1.0);
        if (center - (a + (b - a) * t_closest)).norm() > 1e-3 {
            let f = |c: &Vec3| Primitive::Capsule(cap).distance_to_sphere(c, radius).distance;
            check_finite_difference(&f, &center, &ours.gradient, &ctx);
            counts.fd_checked += 1;
        }
    }
    counts.assert_covered("capsule");
}

#[test]
fn sphere_box_matches_parry() {
    let mut rng = Rng(3);
    let mut counts = Counts::default();
    for case in 0..CASES {
        let q = rng.quat();
        let rot = rot_from_quaternion(q);
        let bx = Box3 { center: rng.vec(-1.0, 1.0), half_extents: rng.vec(0.02, 0.6), rot };
        let radius = rng.range(0.005, 0.3);
        let h = bx.half_extents;
        let p_box = match case % 4 {
            // Deep: anywhere inside.
            0 => Vec3::new(rng.range(-h.x, h.x), rng.range(-h.y, h.y), rng.range(-h.z, h.z)),
            // Near the surface: a surface point pushed in or out by up to the radius.
            1 => {
                let mut s = Vec3::new(rng.range(-h.x, h.x), rng.range(-h.y, h.y), rng.range(-h.z, h.z));
                let k = (rng.unit() * 3.0) as usize % 3;
                let side = if rng.unit() < 0.5 { -1.0 } else { 1.0 };
                s[k] = side * (h[k] + rng.range(-radius, radius).max(-0.999 * h[k]));
                s
            }
            // Around the box, including edge and vertex regions.
            2 => Vec3::new(
                rng.range(-1.0, 1.0) * (h.x + radius * 1.5),
                rng.range(-1.0, 1.0) * (h.y + radius * 1.5),
                rng.range(-1.0, 1.0) * (h.z + radius * 1.5),
            ),
            // Far.
            _ => rng.vec(-3.0, 3.0),
        };
        let center = bx.rot * p_box + bx.center;
        let ours = Primitive::Box(bx).distance_to_sphere(&center, radius);
        let ctx = || format!("case {case}: {bx:?} centre {center:?} (box frame {p_box:?}) r {radius}");

        let iso = na::Isometry3::from_parts(
            na::Translation3::new(bx.center.x, bx.center.y, bx.center.z),
            na::UnitQuaternion::from_quaternion(na::Quaternion::new(q[3], q[0], q[1], q[2])),
        );
        // Same rotation on both sides.
        let prot = iso.rotation.to_rotation_matrix();
        for i in 0..3 {
            for j in 0..3 {
                assert!((prot[(i, j)] - rot[(i, j)]).abs() < 1e-14);
            }
        }
        let shape = Cuboid::new(na::Vector3::new(h.x, h.y, h.z));

        // Box-frame face slack: inside, the gap between the two nearest faces.
        let qv = Vec3::new(p_box.x.abs() - h.x, p_box.y.abs() - h.y, p_box.z.abs() - h.z);
        let inside = qv.max() < 0.0;
        let mut sorted = [qv.x, qv.y, qv.z];
        sorted.sort_by(|a, b| b.partial_cmp(a).unwrap());
        // Distance to the medial surface: two faces of different axes nearly
        // equidistant, or the mid-plane between the two faces of the nearest axis.
        let k = qv.imax();
        let ridge_gap = if inside { (sorted[0] - sorted[1]).min(p_box[k].abs()) } else { f64::INFINITY };
        check_against_parry(ours, &center, radius, (&iso, &shape), ridge_gap > 1e-9, &mut counts, &ctx);
        if ridge_gap > 1e-4 && qv.max().abs() > 1e-3 {
            let f = |c: &Vec3| Primitive::Box(bx).distance_to_sphere(c, radius).distance;
            check_finite_difference(&f, &center, &ours.gradient, &ctx);
            counts.fd_checked += 1;
        }
    }
    counts.assert_covered("box");
}

#[test]
fn sphere_halfspace_matches_parry() {
    let mut rng = Rng(4);
    let mut counts = Counts::default();
    for case in 0..CASES {
        let normal = rng.dir();
        let hs = HalfSpace { normal, offset: rng.range(-1.0, 1.0) };
        let radius = rng.range(0.005, 0.3);
        let sd = match case % 3 {
            0 => rng.range(-2.0, 0.0),
            1 => rng.range(0.0, radius),
            _ => rng.range(radius, 2.0),
        };
        // A point on the plane plus an offset along the normal.
        let mut tangent = rng.vec(-2.0, 2.0);
        tangent -= normal * normal.dot(&tangent);
        let center = normal * hs.offset + tangent + normal * sd;
        let ours = Primitive::HalfSpace(hs).distance_to_sphere(&center, radius);
        let ctx = || format!("case {case}: {hs:?} centre {center:?} r {radius}");
        let shape = PHalfSpace::new(na::Unit::new_normalize(na::Vector3::new(normal.x, normal.y, normal.z)));
        let iso = translation(&(normal * hs.offset));
        check_against_parry(ours, &center, radius, (&iso, &shape), true, &mut counts, &ctx);
        let f = |c: &Vec3| Primitive::HalfSpace(hs).distance_to_sphere(c, radius).distance;
        check_finite_difference(&f, &center, &ours.gradient, &ctx);
        counts.fd_checked += 1;
    }
    counts.assert_covered("half-space");
}

/// Exact degenerate placements still agree with parry's distance.
#[test]
fn degenerate_placements_match_parry_distance() {
    let rot = rot_from_quaternion([0.2, -0.1, 0.4, 0.9]);
    let bx = Box3 { center: Vec3::new(0.3, 0.2, -0.1), half_extents: Vec3::new(0.2, 0.1, 0.3), rot };
    let q = rt_core::math::quaternion_from_rot(&rot);
    let iso = na::Isometry3::from_parts(
        na::Translation3::new(bx.center.x, bx.center.y, bx.center.z),
        na::UnitQuaternion::from_quaternion(na::Quaternion::new(q[3], q[0], q[1], q[2])),
    );
    let cuboid = Cuboid::new(na::Vector3::new(0.2, 0.1, 0.3));
    let ball = Ball::new(0.05);
    // Centre exactly at the box centre: depth = smallest half extent + radius.
    let ours = Primitive::Box(bx).distance_to_sphere(&bx.center, 0.05);
    let c = query::contact(&translation(&bx.center), &ball, &iso, &cuboid, 0.0).unwrap().unwrap();
    assert!((ours.distance - c.dist).abs() < TOL);
    assert!((ours.distance + 0.15).abs() < 1e-12);
    // Either +y or -y face of the box is nearest; ours picks +y.
    assert!((ours.gradient - rot.column(1)).norm() < 1e-12);
    assert!((ours.gradient.dot(&from_na(&c.normal1)).abs() - 1.0).abs() < 1e-9);

    // Centre on the capsule axis.
    let cap = Capsule { a: Vec3::new(0.0, 0.0, 0.0), b: Vec3::new(0.3, 0.4, 0.0), radius: 0.1 };
    let pcap = PCapsule::new(pt(&cap.a), pt(&cap.b), cap.radius);
    let center = (cap.a + cap.b) * 0.5;
    let ours = Primitive::Capsule(cap).distance_to_sphere(&center, 0.05);
    let c = query::contact(&translation(&center), &ball, &na::Isometry3::identity(), &pcap, 0.0).unwrap().unwrap();
    assert!((ours.distance - c.dist).abs() < TOL);
    assert!(ours.gradient.dot(&(cap.b - cap.a)).abs() < 1e-15);

    // Point capsule (a == b) is a ball.
    let pc = Capsule { a: cap.a, b: cap.a, radius: 0.1 };
    let pcap = PCapsule::new(pt(&pc.a), pt(&pc.b), pc.radius);
    for center in [Vec3::new(0.5, 0.0, 0.0), Vec3::new(0.05, 0.02, 0.0), Vec3::new(0.0, 0.3, -0.2)] {
        let ours = Primitive::Capsule(pc).distance_to_sphere(&center, 0.05);
        let c = query::contact(&translation(&center), &ball, &na::Isometry3::identity(), &pcap, 1.0).unwrap().unwrap();
        assert!((ours.distance - c.dist).abs() < TOL, "{ours:?} {}", c.dist);
    }
}
