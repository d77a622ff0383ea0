//! Forward kinematics, geometric Jacobians and collision-sphere positions.
//!
//! Everything here is wait-free, O(dof) (O(spheres) for sphere positions),
//! allocation-free and panic-free for any input, including NaN joint values
//! (which propagate into NaN poses that callers must check).
//!
//! Jacobians are world-aligned with rows `vx vy vz wx wy wz`: the linear
//! velocity of the chosen point and the angular velocity of its link, both in
//! the world (base) frame.

use crate::math::{sincos_array, Transform, Vec3};
use crate::model::{
    ColumnOrder, Joint, JointKind, JointVector, LinkEntry, RobotModel, MAX_FRAMES, MAX_JOINTS, MAX_SPHERES,
};
use core::ops::{Add, Mul, Sub};

/// A 6 x [`MAX_JOINTS`] geometric Jacobian (columns past the chain's DoF are 0).
pub type Jacobian = nalgebra::SMatrix<f64, 6, MAX_JOINTS>;

/// The result of forward kinematics: the pose of every frame and of the tip.
#[derive(Clone, Copy, Debug)]
pub struct Kinematics {
    /// `world_T_frame_i`, `i = 0..=dof` (frame 0 is the base, the identity).
    pub world_t_frame: [Transform; MAX_FRAMES],
    /// `world_T_tip`.
    pub world_t_tip: Transform,
}

impl Default for Kinematics {
    fn default() -> Self {
        Self::new()
    }
}

impl Kinematics {
    /// All frames at the identity.
    pub const fn new() -> Self {
        Self { world_t_frame: [Transform::IDENTITY; MAX_FRAMES], world_t_tip: Transform::IDENTITY }
    }
}

/// Two `f64` lanes, the unit the hot loops below are written in. Each 3-vector
/// is held as an `xy` pair and a `z` lane (lane 0; lane 1 is ignored), so the
/// arithmetic maps one-to-one onto 2-wide SIMD without shuffles; left to
/// itself, the auto-vectoriser pairs `z` of one column with `x` of the next
/// (the layout of `Mat3`) and drowns the chain in shuffles.
///
/// Every operation is an IEEE add, sub or mul per lane (no FMA, no
/// reassociation), so all implementations give bit-identical results.
trait Lanes: Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> {
    /// `[lo, hi]`.
    fn new(lo: f64, hi: f64) -> Self;
    /// `[x, x]`.
    fn splat(x: f64) -> Self;
    /// Lane 0.
    fn lo(self) -> f64;
    /// Lane 1.
    fn hi(self) -> f64;
}

/// SSE2 lanes (part of the x86-64 baseline).
#[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
mod sse2 {
    use core::arch::x86_64::{
        __m128d, _mm_add_pd, _mm_cvtsd_f64, _mm_mul_pd, _mm_set1_pd, _mm_set_pd, _mm_sub_pd, _mm_unpackhi_pd,
    };
    use core::ops::{Add, Mul, Sub};

    /// An SSE2 register of two `f64`.
    #[derive(Clone, Copy)]
    pub(super) struct F2(__m128d);

    // SAFETY (every `unsafe` block in this module): these intrinsics only
    // need SSE2, which this module is compiled for (see its `cfg`); none of
    // them touches memory.
    impl Add for F2 {
        type Output = F2;
        #[inline(always)]
        fn add(self, o: F2) -> F2 {
            F2(unsafe { _mm_add_pd(self.0, o.0) })
        }
    }

    impl Sub for F2 {
        type Output = F2;
        #[inline(always)]
        fn sub(self, o: F2) -> F2 {
            F2(unsafe { _mm_sub_pd(self.0, o.0) })
        }
    }

    impl Mul for F2 {
        type Output = F2;
        #[inline(always)]
        fn mul(self, o: F2) -> F2 {
            F2(unsafe { _mm_mul_pd(self.0, o.0) })
        }
    }

    impl super::Lanes for F2 {
        #[inline(always)]
        fn new(lo: f64, hi: f64) -> F2 {
            F2(unsafe { _mm_set_pd(hi, lo) })
        }
        #[inline(always)]
        fn splat(x: f64) -> F2 {
            F2(unsafe { _mm_set1_pd(x) })
        }
        #[inline(always)]
        fn lo(self) -> f64 {
            unsafe { _mm_cvtsd_f64(self.0) }
        }
        #[inline(always)]
        fn hi(self) -> f64 {
            unsafe { _mm_cvtsd_f64(_mm_unpackhi_pd(self.0, self.0)) }
        }
    }
}

/// Portable lanes: a plain pair. Used where SSE2 is not available, and by
/// the tests (which check it against the SIMD lanes bit for bit).
#[derive(Clone, Copy)]
#[cfg_attr(all(target_arch = "x86_64", target_feature = "sse2", not(test)), allow(dead_code))]
struct Pair([f64; 2]);

impl Add for Pair {
    type Output = Pair;
    #[inline(always)]
    fn add(self, o: Pair) -> Pair {
        Pair([self.0[0] + o.0[0], self.0[1] + o.0[1]])
    }
}

impl Sub for Pair {
    type Output = Pair;
    #[inline(always)]
    fn sub(self, o: Pair) -> Pair {
        Pair([self.0[0] - o.0[0], self.0[1] - o.0[1]])
    }
}

impl Mul for Pair {
    type Output = Pair;
    #[inline(always)]
    fn mul(self, o: Pair) -> Pair {
        Pair([self.0[0] * o.0[0], self.0[1] * o.0[1]])
    }
}

impl Lanes for Pair {
    #[inline(always)]
    fn new(lo: f64, hi: f64) -> Pair {
        Pair([lo, hi])
    }
    #[inline(always)]
    fn splat(x: f64) -> Pair {
        Pair([x, x])
    }
    #[inline(always)]
    fn lo(self) -> f64 {
        self.0[0]
    }
    #[inline(always)]
    fn hi(self) -> f64 {
        self.0[1]
    }
}

/// The lanes the public functions use.
#[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
type Native = sse2::F2;
/// The lanes the public functions use.
#[cfg(not(all(target_arch = "x86_64", target_feature = "sse2")))]
type Native = Pair;

/// A 3-vector as an `xy` pair and a `z` lane (lane 0).
#[derive(Clone, Copy)]
struct V<L> {
    xy: L,
    z: L,
}

impl<L: Lanes> V<L> {
    #[inline(always)]
    fn store(self, a: &mut [f64; 3]) {
        *a = [self.xy.lo(), self.xy.hi(), self.z.lo()];
    }

    #[inline(always)]
    fn scale(self, k: L) -> Self {
        V { xy: self.xy * k, z: self.z * k }
    }

    #[inline(always)]
    fn add(self, o: Self) -> Self {
        V { xy: self.xy + o.xy, z: self.z + o.z }
    }

    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        V { xy: self.xy - o.xy, z: self.z - o.z }
    }
}

/// A rotation as its three columns.
type Cols<L> = [V<L>; 3];

/// `r * v`, summed column by column (as nalgebra does, so bit-identical).
#[inline(always)]
fn mat_vec<L: Lanes>(r: &Cols<L>, v: &[f64; 3]) -> V<L> {
    r[0].scale(L::splat(v[0])).add(r[1].scale(L::splat(v[1]))).add(r[2].scale(L::splat(v[2])))
}

/// The columns of `r` in `order`, chosen by a `match` (register moves, no
/// indexed memory access).
#[inline(always)]
fn pick<L: Lanes>(r: &Cols<L>, order: ColumnOrder) -> Cols<L> {
    let [r0, r1, r2] = *r;
    match order {
        ColumnOrder::XYZ => [r0, r1, r2],
        ColumnOrder::XZY => [r0, r2, r1],
        ColumnOrder::YXZ => [r1, r0, r2],
        ColumnOrder::YZX => [r1, r2, r0],
        ColumnOrder::ZXY => [r2, r0, r1],
        ColumnOrder::ZYX => [r2, r1, r0],
    }
}

#[inline(always)]
fn store_transform<L: Lanes>(r: &Cols<L>, p: V<L>, out: &mut Transform) {
    let rot = &mut out.rot.data.0;
    r[0].store(&mut rot[0]);
    r[1].store(&mut rot[1]);
    r[2].store(&mut rot[2]);
    p.store(&mut out.pos.data.0[0]);
}

/// Forward kinematics of every frame and the tip at `q` (chain order; radians
/// or metres). Wait-free, O(dof), no allocation.
///
/// Every joint moves about its own `+z`, so frame `i + 1` is
/// `frame_i * origin * Rz(q)` (or `* Tz(q)`): when `origin.rot` is a signed
/// permutation (the common case), its columns are picked from frame `i`'s
/// instead of multiplied, and the signs are folded into `sin` and `cos`.
#[inline]
pub fn forward_kinematics(model: &RobotModel, q: &JointVector, out: &mut Kinematics) {
    fk_lanes::<Native>(model, q, out);
}

#[inline(always)]
fn fk_lanes<L: Lanes>(model: &RobotModel, q: &JointVector, out: &mut Kinematics) {
    // All sines and cosines up front: independent of the chain, lane-parallel.
    let (sn, cs) = sincos_array(q);
    let zero = L::splat(0.0);
    let mut r: Cols<L> =
        [V { xy: L::new(1.0, 0.0), z: zero }, V { xy: L::new(0.0, 1.0), z: zero }, V { xy: zero, z: L::new(1.0, 0.0) }];
    let mut p = V { xy: zero, z: zero };
    let (base, frames) = out.world_t_frame.split_at_mut(1);
    base[0] = Transform::IDENTITY;
    let joints = model.joints();
    for (((joint, frame), &qi), (&s, &c)) in joints.iter().zip(frames.iter_mut()).zip(q).zip(sn.iter().zip(&cs)) {
        let o = &joint.origin;
        // The joint origin: p + r * origin.pos.
        let mut pn = p.add(mat_vec(&r, &o.pos.data.0[0]));
        match (&joint.origin_perm, joint.kind) {
            (Some(pm), JointKind::Revolute | JointKind::Continuous) => {
                // m_k = sign_k * r[index_k]; new r = [m0 c + m1 s, m1 c - m0 s, m2],
                // with the (exact) signs folded into the coefficients.
                let [a, b, z] = pick(&r, pm.order);
                let (sa, sb) = (pm.sign[0], pm.sign[1]);
                r = [
                    a.scale(L::splat(sa * c)).add(b.scale(L::splat(sb * s))),
                    b.scale(L::splat(sb * c)).sub(a.scale(L::splat(sa * s))),
                    z.scale(L::splat(pm.sign[2])),
                ];
            }
            (perm, kind) => {
                let m = match perm {
                    Some(pm) => {
                        let [a, b, z] = pick(&r, pm.order);
                        [a.scale(L::splat(pm.sign[0])), b.scale(L::splat(pm.sign[1])), z.scale(L::splat(pm.sign[2]))]
                    }
                    None => {
                        let g = &o.rot.data.0;
                        [mat_vec(&r, &g[0]), mat_vec(&r, &g[1]), mat_vec(&r, &g[2])]
                    }
                };
                match kind {
                    JointKind::Prismatic => {
                        pn = pn.add(m[2].scale(L::splat(qi)));
                        r = m;
                    }
                    JointKind::Revolute | JointKind::Continuous => {
                        let (cl, sl) = (L::splat(c), L::splat(s));
                        r = [m[0].scale(cl).add(m[1].scale(sl)), m[1].scale(cl).sub(m[0].scale(sl)), m[2]];
                    }
                }
            }
        }
        p = pn;
        store_transform(&r, p, frame);
    }
    // world_T_tip = world_T_frame[dof] * tip_offset (r, p hold frame dof).
    let tip = model.tip_offset();
    let g = &tip.rot.data.0;
    let tip_rot = [mat_vec(&r, &g[0]), mat_vec(&r, &g[1]), mat_vec(&r, &g[2])];
    let tip_pos = mat_vec(&r, &tip.pos.data.0[0]).add(p);
    store_transform(&tip_rot, tip_pos, &mut out.world_t_tip);
}

/// The Jacobian at `point_world`, a point rigidly attached to `frame`
/// (`0..=dof`). Columns of joints that do not move `frame` are zero.
/// Wait-free, O(dof), no allocation. A `frame` past the chain is clamped.
#[inline]
pub fn jacobian_at_point(model: &RobotModel, kin: &Kinematics, frame: usize, point_world: &Vec3, out: &mut Jacobian) {
    jacobian_lanes::<Native>(model, kin, frame, point_world, out);
}

#[inline(always)]
fn jacobian_lanes<L: Lanes>(
    model: &RobotModel,
    kin: &Kinematics,
    frame: usize,
    point_world: &Vec3,
    out: &mut Jacobian,
) {
    let joints = model.joints();
    let frame = frame.min(joints.len());
    let pw = &point_world.data.0[0];
    let (px, py, pz) = (L::splat(pw[0]), L::splat(pw[1]), L::splat(pw[2]));
    // Two columns per step, one per lane (joint j in lane 0, j + 1 in lane
    // 1): the cross product is then purely lane-wise. Frames past the chain
    // are computed on too (they exist, whatever they hold) and dropped.
    const _: () = assert!(MAX_JOINTS & 1 == 0 && MAX_FRAMES == MAX_JOINTS + 1);
    let frames = &kin.world_t_frame;
    for (pair, cols) in out.data.0.chunks_exact_mut(2).enumerate() {
        let j = 2 * pair;
        let (fa, fb) = (&frames[j + 1], &frames[j + 2]);
        let (za, zb) = (&fa.rot.data.0[2], &fb.rot.data.0[2]);
        let (oa, ob) = (&fa.pos.data.0[0], &fb.pos.data.0[0]);
        let (zx, zy, zz) = (L::new(za[0], zb[0]), L::new(za[1], zb[1]), L::new(za[2], zb[2]));
        // z x (p - o), as nalgebra's `cross` evaluates it.
        let (dx, dy, dz) = (px - L::new(oa[0], ob[0]), py - L::new(oa[1], ob[1]), pz - L::new(oa[2], ob[2]));
        let lx = zy * dz - zz * dy;
        let ly = zz * dx - zx * dz;
        let lz = zx * dy - zy * dx;
        // The revolute column, then the (rare) other cases over it.
        cols[0] = [lx.lo(), ly.lo(), lz.lo(), za[0], za[1], za[2]];
        cols[1] = [lx.hi(), ly.hi(), lz.hi(), zb[0], zb[1], zb[2]];
        fix_column(joints, frame, j, &mut cols[0]);
        fix_column(joints, frame, j + 1, &mut cols[1]);
    }
}

/// Turn column `j`, written as a revolute joint's, into a prismatic joint's
/// or into zeros (past `frame`).
#[inline(always)]
fn fix_column(joints: &[Joint], frame: usize, j: usize, col: &mut [f64; 6]) {
    match joints.get(j) {
        Some(joint) if j < frame => {
            if joint.kind == JointKind::Prismatic {
                *col = [col[3], col[4], col[5], 0.0, 0.0, 0.0];
            }
        }
        _ => *col = [0.0; 6],
    }
}

/// The Jacobian at the tip link's origin. Wait-free, O(dof), no allocation.
#[inline]
pub fn tip_jacobian(model: &RobotModel, kin: &Kinematics, out: &mut Jacobian) {
    let p = kin.world_t_tip.pos;
    jacobian_at_point(model, kin, model.dof(), &p, out);
}

/// `g^T J_v(p)`: how the distance along world direction `g` of point
/// `point_world` on `frame` changes with each joint. This is the linear part
/// of [`jacobian_at_point`] projected on `g`, computed without forming it.
/// Wait-free, O(dof), no allocation.
#[inline]
pub fn directional_point_jacobian(
    model: &RobotModel,
    kin: &Kinematics,
    frame: usize,
    point_world: &Vec3,
    g_world: &Vec3,
    out: &mut JointVector,
) {
    *out = [0.0; MAX_JOINTS];
    let frame = frame.min(model.dof());
    for (j, joint) in model.joints().iter().enumerate().take(frame) {
        let f = &kin.world_t_frame[j + 1];
        let z = f.rot.column(2).into_owned();
        out[j] = match joint.kind {
            // g . (z x (p - o)) = (p - o) . (g x z)
            JointKind::Revolute | JointKind::Continuous => (point_world - f.pos).dot(&g_world.cross(&z)),
            JointKind::Prismatic => g_world.dot(&z),
        };
    }
}

/// World positions of all collision spheres (same order as
/// [`RobotModel::spheres`]). Wait-free, O(spheres), no allocation.
#[inline]
pub fn sphere_centers(model: &RobotModel, kin: &Kinematics, out: &mut [Vec3; MAX_SPHERES]) {
    for (k, s) in model.spheres().iter().enumerate() {
        out[k] = kin.world_t_frame[s.frame as usize].transform_point(&s.center_frame);
    }
}

/// `world_T_link` of a link known to the model. Wait-free, O(1).
#[inline]
pub fn link_pose(kin: &Kinematics, link: &LinkEntry) -> Transform {
    kin.world_t_frame[link.frame as usize].mul(&link.frame_t_link)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{rot_from_axis_angle, Mat3};
    use crate::model::{JointLimits, RobotModelBuilder};
    use core::f64::consts::{FRAC_PI_2, FRAC_PI_4};

    /// Joints of every kind and origin shape: FR3's chain (signed-permutation
    /// origins about `z`), then general origins and odd axes, prismatic
    /// joints on both paths, and a tip offset that is not a permutation.
    fn model(n: usize) -> RobotModel {
        type J = ([f64; 3], [f64; 3], [f64; 3], JointKind);
        const R: JointKind = JointKind::Revolute;
        const JOINTS: [J; 8] = [
            ([0.0, 0.0, 0.333], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], R),
            ([0.0, 0.0, 0.0], [-FRAC_PI_2, 0.0, 0.0], [0.0, 0.0, 1.0], R),
            ([0.0, -0.316, 0.0], [FRAC_PI_2, 0.0, 0.0], [0.0, 0.0, 1.0], JointKind::Continuous),
            ([0.0825, 0.0, 0.0], [FRAC_PI_2, 0.0, 0.0], [0.0, -1.0, 0.0], R),
            ([0.1, 0.2, 0.3], [0.3, -0.2, 0.9], [0.0, 1.0, 0.0], R),
            ([0.0, 0.1, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, -1.0], JointKind::Prismatic),
            ([0.05, 0.0, 0.0], [FRAC_PI_2, 0.0, FRAC_PI_2], [1.0, 0.0, 0.0], JointKind::Prismatic),
            ([0.02, 0.03, 0.04], [0.1, 0.2, 0.3], [0.2, -0.3, 0.9], R),
        ];
        const NAMES: [(&str, &str); 8] = [
            ("j1", "l1"),
            ("j2", "l2"),
            ("j3", "l3"),
            ("j4", "l4"),
            ("j5", "l5"),
            ("j6", "l6"),
            ("j7", "l7"),
            ("j8", "l8"),
        ];
        let limits = JointLimits { q_min: -3.0, q_max: 3.0, qd_max: 1.0, qdd_max: 1.0, jerk_max: 1.0 };
        let mut b = RobotModelBuilder::new("base").unwrap();
        for ((xyz, rpy, axis, kind), (jn, ln)) in JOINTS.iter().zip(NAMES).take(n) {
            let axis = Vec3::new(axis[0], axis[1], axis[2]);
            b.add_joint(jn, *kind, Transform::from_xyz_rpy(*xyz, *rpy), axis, limits, ln).unwrap();
        }
        b.add_fixed("tcp_joint", Transform::from_xyz_rpy([0.0, 0.0, 0.1034], [0.0, 0.0, -FRAC_PI_4]), "tcp").unwrap();
        b.build().unwrap()
    }

    /// The straightforward evaluation: `T = T * origin * motion(q)` with nalgebra.
    fn naive_fk(m: &RobotModel, q: &JointVector) -> Kinematics {
        let mut k = Kinematics::new();
        let mut t = Transform::IDENTITY;
        for (i, j) in m.joints().iter().enumerate() {
            let motion = match j.kind {
                JointKind::Prismatic => Transform::new(Mat3::identity(), Vec3::new(0.0, 0.0, q[i])),
                _ => Transform::new(rot_from_axis_angle(&Vec3::z(), q[i]), Vec3::zeros()),
            };
            t = t.mul(&j.origin).mul(&motion);
            k.world_t_frame[i + 1] = t;
        }
        k.world_t_tip = t.mul(m.tip_offset());
        k
    }

    fn naive_jacobian(m: &RobotModel, k: &Kinematics, frame: usize, p: &Vec3) -> Jacobian {
        let mut jac = Jacobian::zeros();
        for (j, joint) in m.joints().iter().enumerate().take(frame) {
            let f = &k.world_t_frame[j + 1];
            let z: Vec3 = f.rot.column(2).into_owned();
            let lin = if joint.kind == JointKind::Prismatic { z } else { z.cross(&(p - f.pos)) };
            for r in 0..3 {
                jac[(r, j)] = lin[r];
                jac[(r + 3, j)] = if joint.kind == JointKind::Prismatic { 0.0 } else { z[r] };
            }
        }
        jac
    }

    fn max_diff(a: &Transform, b: &Transform) -> f64 {
        (a.rot - b.rot).abs().max().max((a.pos - b.pos).abs().max())
    }

    fn bits(t: &Transform) -> [u64; 12] {
        core::array::from_fn(|i| if i < 9 { t.rot[i].to_bits() } else { t.pos[i - 9].to_bits() })
    }

    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    #[test]
    fn fk_and_jacobians_match_the_naive_evaluation_and_both_lane_kinds_agree_bit_for_bit() {
        let mut rng = Lcg(5);
        for n in 1..=MAX_JOINTS {
            let m = model(n);
            for _ in 0..300 {
                let mut q = [0.0; MAX_JOINTS];
                for v in q.iter_mut().take(n) {
                    *v = (rng.next() - 0.5) * 8.0;
                }
                let mut k = Kinematics::new();
                let mut k_pair = Kinematics::new();
                forward_kinematics(&m, &q, &mut k);
                fk_lanes::<Pair>(&m, &q, &mut k_pair);
                let want = naive_fk(&m, &q);
                for f in 0..=n {
                    assert!(max_diff(&k.world_t_frame[f], &want.world_t_frame[f]) < 1e-12, "n {n} frame {f}");
                    assert_eq!(bits(&k.world_t_frame[f]), bits(&k_pair.world_t_frame[f]), "n {n} frame {f}");
                }
                assert!(max_diff(&k.world_t_tip, &want.world_t_tip) < 1e-12, "n {n} tip");
                assert_eq!(bits(&k.world_t_tip), bits(&k_pair.world_t_tip));

                // Every frame (and past the chain), at the tip and elsewhere;
                // the output starts dirty to check every entry is written.
                let p = Vec3::new(rng.next(), rng.next() - 0.5, rng.next() + 0.2);
                for (frame, point) in [(n, k.world_t_tip.pos), ((rng.next() * (n + 3) as f64) as usize, p), (n + 1, p)]
                {
                    let mut j = Jacobian::repeat(f64::NAN);
                    let mut j_pair = Jacobian::repeat(7.0);
                    jacobian_at_point(&m, &k, frame, &point, &mut j);
                    jacobian_lanes::<Pair>(&m, &k, frame, &point, &mut j_pair);
                    let want = naive_jacobian(&m, &k, frame.min(n), &point);
                    assert!((j - want).abs().max() < 1e-15, "n {n} frame {frame}:\n{j}\n{want}");
                    assert!(j.iter().zip(j_pair.iter()).all(|(a, b)| a.to_bits() == b.to_bits()));
                }
                let mut j = Jacobian::repeat(f64::NAN);
                tip_jacobian(&m, &k, &mut j);
                assert!((j - naive_jacobian(&m, &k, n, &k.world_t_tip.pos)).abs().max() < 1e-15);
            }
        }
    }

    #[test]
    fn a_nan_joint_value_makes_every_later_pose_nan() {
        let m = model(MAX_JOINTS);
        for bad in 0..MAX_JOINTS {
            let mut q = [0.3; MAX_JOINTS];
            q[bad] = f64::NAN;
            let mut k = Kinematics::new();
            forward_kinematics(&m, &q, &mut k);
            for f in 0..=bad {
                assert!(k.world_t_frame[f].is_finite(), "joint {bad}, frame {f}");
            }
            for f in bad + 1..=MAX_JOINTS {
                assert!(!k.world_t_frame[f].is_finite(), "joint {bad}, frame {f}");
            }
            assert!(!k.world_t_tip.is_finite() && k.world_t_tip.pos.iter().any(|v| v.is_nan()), "joint {bad}");
            let mut j = Jacobian::zeros();
            tip_jacobian(&m, &k, &mut j);
            assert!(j.iter().any(|v| v.is_nan()));
        }
    }
}
