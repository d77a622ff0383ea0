//! One conservative primitive per cluster.
//!
//! Every candidate covers every point given to it grown by `inflate` (the
//! caller passes the voxel half-diagonal, so a primitive covers the whole
//! cube of every voxel of its cluster):
//!
//! * **oriented box**: the extents of the points along the axes of the 3D
//!   principal component analysis, and along the vertical axis with yaw
//!   angles in 5 degree steps plus the 2D principal direction (upright
//!   objects), the smallest kept; half extents grown by `inflate`;
//! * **sphere**: a centre from Badoiu-Clarkson iterations on the extremal
//!   points along 13 directions, the radius the largest distance to *all*
//!   points plus `inflate`;
//! * **capsule**: along the principal axis or the vertical, radius at least
//!   the largest distance from the axis, the segment's ends the tightest that
//!   still reach every point (a few radii tried), plus `inflate`.
//!
//! The candidate of least volume wins (box `8 hx hy hz`, sphere
//! `4/3 pi r^3`, capsule `pi r^2 l + 4/3 pi r^3`).

use rt_core::geometry::{Box3, Capsule, Primitive, Sphere};
use rt_core::math::{Mat3, Vec3};
use std::f64::consts::PI;

/// Added to every inflation so rounding never leaves a point a hair outside.
const EPS: f64 = 1e-5;

/// The candidates of one point set, each with its volume.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Candidates {
    pub items: [(Primitive, f64); 3],
}

impl Candidates {
    /// The candidates sorted by volume, smallest first.
    pub fn by_volume(&self) -> [(Primitive, f64); 3] {
        let mut c = self.items;
        c.sort_by(|a, b| a.1.total_cmp(&b.1));
        c
    }
}

/// Centroid and unit principal axes (columns, decreasing variance, proper
/// rotation) of `points` (non-empty).
pub(crate) fn pca(points: &[Vec3]) -> (Vec3, Mat3) {
    let n = points.len() as f64;
    let c = points.iter().fold(Vec3::zeros(), |a, p| a + p) / n;
    let mut cov = Mat3::zeros();
    for p in points {
        let d = p - c;
        cov += d * d.transpose();
    }
    cov /= n;
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut axes = Mat3::from_columns(&[
        eig.eigenvectors.column(order[0]).into_owned(),
        eig.eigenvectors.column(order[1]).into_owned(),
        eig.eigenvectors.column(order[2]).into_owned(),
    ]);
    if !axes.iter().all(|v| v.is_finite()) {
        axes = Mat3::identity();
    }
    // Re-orthonormalise and make proper (det = +1).
    let a0 = axes.column(0).normalize();
    let a1 = (axes.column(1) - a0 * a0.dot(&axes.column(1))).normalize();
    let a2 = a0.cross(&a1);
    (c, Mat3::from_columns(&[a0, a1, a2]))
}

/// Scratch space for fitting, reused across clusters.
#[derive(Default)]
pub(crate) struct Fitter {
    t: Vec<f64>,
    q: Vec<(f64, f64)>,
}

impl Fitter {
    /// The box over `points` with axes `rot` (columns), and its volume.
    pub(crate) fn box_with_axes(points: &[Vec3], rot: &Mat3, inflate: f64) -> (Box3, f64) {
        let (a0, a1, a2) = (rot.column(0).into_owned(), rot.column(1).into_owned(), rot.column(2).into_owned());
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            let s = [a0.dot(p), a1.dot(p), a2.dot(p)];
            for k in 0..3 {
                lo[k] = lo[k].min(s[k]);
                hi[k] = hi[k].max(s[k]);
            }
        }
        let g = inflate + EPS;
        let center = a0 * (0.5 * (lo[0] + hi[0])) + a1 * (0.5 * (lo[1] + hi[1])) + a2 * (0.5 * (lo[2] + hi[2]));
        let half = Vec3::new(0.5 * (hi[0] - lo[0]) + g, 0.5 * (hi[1] - lo[1]) + g, 0.5 * (hi[2] - lo[2]) + g);
        (Box3 { center, half_extents: half, rot: *rot }, 8.0 * half.x * half.y * half.z)
    }

    /// The smallest box among the PCA axes and the upright yaw candidates.
    fn best_box(points: &[Vec3], centroid: &Vec3, axes: &Mat3, inflate: f64) -> (Box3, f64) {
        let mut best = Self::box_with_axes(points, axes, inflate);
        // Upright boxes: z vertical, yaw candidates. The xy extents per yaw
        // are computed in 2D (the z extent is the same for all of them).
        let (mut zlo, mut zhi) = (f64::INFINITY, f64::NEG_INFINITY);
        let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
        for p in points {
            zlo = zlo.min(p.z);
            zhi = zhi.max(p.z);
            let (dx, dy) = (p.x - centroid.x, p.y - centroid.y);
            sxx += dx * dx;
            sxy += dx * dy;
            syy += dy * dy;
        }
        let pca_yaw = 0.5 * (2.0 * sxy).atan2(sxx - syy);
        let g = inflate + EPS;
        let hz = 0.5 * (zhi - zlo) + g;
        let mut yaw_best = (f64::INFINITY, 0.0, [0.0; 4]);
        for k in 0..19 {
            let yaw = if k == 18 { pca_yaw } else { k as f64 * 5f64.to_radians() };
            let (s, c) = yaw.sin_cos();
            let (mut l0, mut h0, mut l1, mut h1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
            for p in points {
                let u = c * p.x + s * p.y;
                let v = -s * p.x + c * p.y;
                l0 = l0.min(u);
                h0 = h0.max(u);
                l1 = l1.min(v);
                h1 = h1.max(v);
            }
            let vol = 8.0 * (0.5 * (h0 - l0) + g) * (0.5 * (h1 - l1) + g) * hz;
            if vol < yaw_best.0 {
                yaw_best = (vol, yaw, [l0, h0, l1, h1]);
            }
        }
        if yaw_best.0 < best.1 {
            let (vol, yaw, [l0, h0, l1, h1]) = yaw_best;
            let (s, c) = yaw.sin_cos();
            let rot = Mat3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
            let (m0, m1) = (0.5 * (l0 + h0), 0.5 * (l1 + h1));
            let center = Vec3::new(c * m0 - s * m1, s * m0 + c * m1, 0.5 * (zlo + zhi));
            let half = Vec3::new(0.5 * (h0 - l0) + g, 0.5 * (h1 - l1) + g, hz);
            best = (Box3 { center, half_extents: half, rot }, vol);
        }
        best
    }

    /// A near-minimal bounding sphere.
    fn sphere(points: &[Vec3], axes: &Mat3, start: &Vec3, inflate: f64) -> (Sphere, f64) {
        // Extremal points along 13 directions (in the PCA frame).
        let mut dirs = [Vec3::zeros(); 13];
        for (k, d) in [
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 1.0, 0.0],
            [1.0, -1.0, 0.0],
            [1.0, 0.0, 1.0],
            [1.0, 0.0, -1.0],
            [0.0, 1.0, 1.0],
            [0.0, 1.0, -1.0],
            [1.0, 1.0, 1.0],
            [1.0, -1.0, 1.0],
            [1.0, 1.0, -1.0],
            [1.0, -1.0, -1.0],
        ]
        .iter()
        .enumerate()
        {
            dirs[k] = axes * Vec3::new(d[0], d[1], d[2]);
        }
        let mut ext = [*start; 26];
        let mut lo = [f64::INFINITY; 13];
        let mut hi = [f64::NEG_INFINITY; 13];
        for p in points {
            for (j, d) in dirs.iter().enumerate() {
                let s = d.dot(p);
                if s < lo[j] {
                    lo[j] = s;
                    ext[2 * j] = *p;
                }
                if s > hi[j] {
                    hi[j] = s;
                    ext[2 * j + 1] = *p;
                }
            }
        }
        let mut c = *start;
        for i in 1..=400 {
            let mut far = ext[0];
            let mut fd = -1.0;
            for e in &ext {
                let d = (e - c).norm_squared();
                if d > fd {
                    fd = d;
                    far = *e;
                }
            }
            c += (far - c) / (i as f64 + 1.0);
        }
        let mut r2: f64 = 0.0;
        for p in points {
            r2 = r2.max((p - c).norm_squared());
        }
        let r = r2.sqrt() + inflate + EPS;
        (Sphere { center: c, radius: r }, 4.0 / 3.0 * PI * r * r * r)
    }

    /// The tightest capsule along `axis` (unit).
    fn capsule(&mut self, points: &[Vec3], axis: &Vec3, inflate: f64) -> (Capsule, f64) {
        let e1 = if axis.x.abs() < 0.9 { axis.cross(&Vec3::x()) } else { axis.cross(&Vec3::y()) }.normalize();
        let e2 = axis.cross(&e1);
        self.t.clear();
        self.q.clear();
        let (mut l1, mut h1, mut l2, mut h2) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for p in points {
            let (a, b) = (e1.dot(p), e2.dot(p));
            self.t.push(axis.dot(p));
            self.q.push((a, b));
            l1 = l1.min(a);
            h1 = h1.max(a);
            l2 = l2.min(b);
            h2 = h2.max(b);
        }
        let (m1, m2) = (0.5 * (l1 + h1), 0.5 * (l2 + h2));
        let mut rho2max: f64 = 0.0;
        for q in self.q.iter_mut() {
            let r2 = (q.0 - m1).powi(2) + (q.1 - m2).powi(2);
            q.0 = r2; // reuse: squared radial distance
            rho2max = rho2max.max(r2);
        }
        let rho = rho2max.sqrt();
        let mut best: Option<(f64, f64, f64, f64)> = None; // (volume, r, ta, tb)
        for k in [1.0, 1.1, 1.25, 1.5, 2.0] {
            let r = rho * k;
            let rr = r * r;
            let (mut tb, mut ta) = (f64::NEG_INFINITY, f64::INFINITY);
            for (t, q) in self.t.iter().zip(&self.q) {
                let s = (rr - q.0).max(0.0).sqrt();
                tb = tb.max(t - s);
                ta = ta.min(t + s);
            }
            if ta > tb {
                let m = 0.5 * (ta + tb);
                ta = m;
                tb = m;
            }
            let rg = r + inflate + EPS;
            let vol = PI * rg * rg * (tb - ta) + 4.0 / 3.0 * PI * rg * rg * rg;
            if best.is_none_or(|b| vol < b.0) {
                best = Some((vol, rg, ta, tb));
            }
            if rho == 0.0 {
                break;
            }
        }
        let (vol, r, ta, tb) = best.unwrap_or((0.0, inflate + EPS, 0.0, 0.0));
        let base = e1 * m1 + e2 * m2;
        (Capsule { a: base + axis * ta, b: base + axis * tb, radius: r }, vol)
    }

    /// The three candidates over `points` (non-empty).
    pub fn candidates(&mut self, points: &[Vec3], inflate: f64) -> Candidates {
        let (centroid, axes) = pca(points);
        let (bx, bv) = Self::best_box(points, &centroid, &axes, inflate);
        let (sp, sv) = Self::sphere(points, &axes, &bx.center, inflate);
        let (mut cap, mut cv) = self.capsule(points, &axes.column(0).into_owned(), inflate);
        let (cz, czv) = self.capsule(points, &Vec3::z(), inflate);
        if czv < cv {
            (cap, cv) = (cz, czv);
        }
        Candidates { items: [(bx.into(), bv), (sp.into(), sv), (cap.into(), cv)] }
    }
}

/// Split `points` in two halves at the median along their principal axis.
pub(crate) fn split_in_half(points: &mut [Vec3]) -> (&mut [Vec3], &mut [Vec3]) {
    let (_, axes) = pca(points);
    let a = axes.column(0).into_owned();
    let mid = points.len() / 2;
    points.select_nth_unstable_by(mid, |p, q| a.dot(p).total_cmp(&a.dot(q)));
    points.split_at_mut(mid)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn covers(p: &Primitive, x: &Vec3, margin: f64) -> bool {
        p.distance_to_sphere(x, 0.0).distance <= -margin
    }

    #[test]
    fn every_candidate_covers_the_points_grown_by_inflate() {
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let mut f = Fitter::default();
        for shape in 0..4 {
            let pts: Vec<Vec3> = (0..500)
                .map(|_| match shape {
                    0 => Vec3::new(rnd() * 0.4, rnd() * 0.1, rnd() * 0.05),
                    1 => Vec3::new(rnd(), rnd(), rnd()).normalize() * 0.1,
                    2 => Vec3::new(rnd() * 0.02, rnd() * 0.02, rnd() * 0.5),
                    _ => Vec3::new(0.3, 0.2, 0.1),
                })
                .collect();
            let c = f.candidates(&pts, 0.01);
            for (prim, vol) in c.items {
                assert!(prim.is_valid(), "{prim:?}");
                assert!(vol > 0.0);
                for p in &pts {
                    // A point grown by 0.01 - 1e-9 is inside: its distance is <= -(0.01 - 1e-9).
                    assert!(covers(&prim, p, 0.01 - 1e-9), "shape {shape} {prim:?} {p:?}");
                }
            }
        }
        // The shapes pick the expected kind.
        let line: Vec<Vec3> = (0..50).map(|i| Vec3::new(0.0, 0.0, i as f64 * 0.01)).collect();
        let best = f.candidates(&line, 0.005).by_volume()[0].0;
        assert!(matches!(best, Primitive::Capsule(_)), "{best:?}");
        let slab: Vec<Vec3> =
            (0..400).map(|i| Vec3::new((i % 20) as f64 * 0.01, (i / 20) as f64 * 0.01, 0.0)).collect();
        let best = f.candidates(&slab, 0.005).by_volume()[0].0;
        assert!(matches!(best, Primitive::Box(_)), "{best:?}");
    }

    #[test]
    fn split_halves() {
        let mut pts: Vec<Vec3> = (0..11).map(|i| Vec3::new(i as f64, 0.0, 0.0)).collect();
        let (a, b) = split_in_half(&mut pts);
        assert_eq!(a.len(), 5);
        assert_eq!(b.len(), 6);
        let amax = a.iter().map(|p| p.x).fold(f64::MIN, f64::max);
        let bmin = b.iter().map(|p| p.x).fold(f64::MAX, f64::min);
        assert!(amax <= bmin);
    }
}
