//! Small fixed-size math for the hot path: 3-vectors, rotation matrices,
//! rigid transforms, a deterministic `sincos`, and SO(3) logarithm.
//!
//! Every function here is wait-free, O(1) and allocation-free. Rotations are
//! kept as matrices (not quaternions) on the hot path; quaternions appear
//! only at the boundaries (`quaternion_xyzw`, scalar last).

#![allow(clippy::excessive_precision)]
use nalgebra::{Matrix3, Vector3};

/// A 3-vector of `f64` (metres, or radians for rotation vectors).
pub type Vec3 = Vector3<f64>;
/// A 3x3 matrix of `f64`; as a rotation, columns are the child axes in the parent frame.
pub type Mat3 = Matrix3<f64>;

/// Square root (wraps `libm::sqrt`, which compiles to the hardware instruction).
#[inline(always)]
pub fn sqrt(x: f64) -> f64 {
    libm::sqrt(x)
}

/// `atan2(y, x)` (wraps `libm::atan2`).
#[inline(always)]
pub fn atan2(y: f64, x: f64) -> f64 {
    libm::atan2(y, x)
}

// Cody-Waite split of pi/2 (fdlibm's constants): PIO2_1 has 33 significant bits,
// so `k * PIO2_1` is exact for |k| < 2^20.
const PIO2_1: f64 = 1.570_796_326_734_125_614_17e+00;
const PIO2_2: f64 = 6.077_100_506_303_965_976_60e-11;
const PIO2_3: f64 = 2.022_266_248_711_166_455_80e-21;
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52
const SIGN: u64 = 1 << 63;

// fdlibm minimax kernels on [-pi/4, pi/4].
const S1: f64 = -1.666_666_666_666_663_243_48e-01;
const S2: f64 = 8.333_333_333_322_489_461_24e-03;
const S3: f64 = -1.984_126_982_985_794_931_34e-04;
const S4: f64 = 2.755_731_370_707_006_767_89e-06;
const S5: f64 = -2.505_076_025_340_686_341_95e-08;
const S6: f64 = 1.589_690_995_211_550_102_21e-10;
const C1: f64 = 4.166_666_666_666_660_190_37e-02;
const C2: f64 = -1.388_888_888_887_410_957_49e-03;
const C3: f64 = 2.480_158_728_947_672_941_78e-05;
const C4: f64 = -2.755_731_435_139_066_330_35e-07;
const C5: f64 = 2.087_572_321_298_174_827_90e-09;
const C6: f64 = -1.135_964_755_778_819_482_65e-11;

/// `(sin x, cos x)` in one call, deterministic across platforms (pure
/// arithmetic, no libm tables), accurate to about 1 ulp for |x| < 1e5.
///
/// Wait-free, O(1), no allocation. A non-finite `x` gives NaNs, never a panic.
#[inline(always)]
pub fn sincos(x: f64) -> (f64, f64) {
    // `t = x * 2/pi` rounded to an integer `k` (|k| < 2^51), held in the low
    // mantissa bits of `t` in two's complement: `t.to_bits() & 3 == k mod 4`.
    let t = x * core::f64::consts::FRAC_2_PI + ROUND_MAGIC;
    let kf = t - ROUND_MAGIC;
    let k = t.to_bits();
    let r = ((x - kf * PIO2_1) - kf * PIO2_2) - kf * PIO2_3;
    let z = r * r;
    let w = z * z;
    let sr = S2 + z * (S3 + z * S4) + z * w * (S5 + z * S6);
    let s = r + z * r * (S1 + z * sr);
    let cr = z * (C1 + z * (C2 + z * C3)) + w * w * (C4 + z * (C5 + z * C6));
    let hz = 0.5 * z;
    let one_minus_hz = 1.0 - hz;
    let c = one_minus_hz + (((1.0 - one_minus_hz) - hz) + z * cr);
    // Branchless quadrant selection (vectorises when called in a loop):
    // k = 0: (s, c), 1: (c, -s), 2: (-s, -c), 3: (-c, s).
    // An odd k swaps the pair; bit 1 of k flips the sign of sin, bit 1 of
    // k + 1 (= bit 1 ^ bit 0 of k) the sign of cos. Sign flips are exact, so
    // this is bit-identical to a `match` on k. A NaN (or infinite) x makes
    // r, s and c NaN, which every selection keeps NaN.
    let (sb, cb) = (s.to_bits(), c.to_bits());
    let swap = ((sb ^ cb) & (k & 1).wrapping_neg()) ^ (k << 62 & SIGN);
    let sin = f64::from_bits(sb ^ swap);
    let cos = f64::from_bits(cb ^ swap ^ (k << 63));
    (sin, cos)
}

/// [`sincos`] of every entry of `x`: `(sin, cos)` arrays, bit-identical to
/// calling [`sincos`] per entry, computed lane-parallel (SIMD where the
/// target has it). Wait-free, O(N), no allocation.
#[inline(always)]
pub fn sincos_array<const N: usize>(x: &[f64; N]) -> ([f64; N], [f64; N]) {
    let mut s = [0.0; N];
    let mut c = [0.0; N];
    for i in 0..N {
        (s[i], c[i]) = sincos(x[i]);
    }
    (s, c)
}

/// A rigid transform `parent_T_child`: `p_parent = rot * p_child + pos`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transform {
    /// Rotation (columns: child axes expressed in the parent frame).
    pub rot: Mat3,
    /// Translation of the child origin in the parent frame, metres.
    pub pos: Vec3,
}

impl Default for Transform {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Transform {
    /// The identity transform.
    pub const IDENTITY: Transform =
        Transform { rot: Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), pos: Vector3::new(0.0, 0.0, 0.0) };

    /// Build from a rotation and a translation.
    pub const fn new(rot: Mat3, pos: Vec3) -> Self {
        Self { rot, pos }
    }

    /// URDF `<origin xyz rpy>`: `R = Rz(yaw) * Ry(pitch) * Rx(roll)`.
    pub fn from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Self {
        Self { rot: rot_from_rpy(rpy[0], rpy[1], rpy[2]), pos: Vec3::new(xyz[0], xyz[1], xyz[2]) }
    }

    /// `self * other` (`a_T_b * b_T_c = a_T_c`).
    #[inline(always)]
    pub fn mul(&self, other: &Transform) -> Transform {
        Transform { rot: self.rot * other.rot, pos: self.rot * other.pos + self.pos }
    }

    /// The inverse (`b_T_a` from `a_T_b`).
    #[inline(always)]
    pub fn inverse(&self) -> Transform {
        let rt = self.rot.transpose();
        Transform { rot: rt, pos: -(rt * self.pos) }
    }

    /// Map a point from the child frame into the parent frame.
    #[inline(always)]
    pub fn transform_point(&self, p_child: &Vec3) -> Vec3 {
        self.rot * p_child + self.pos
    }

    /// True when every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.rot.iter().all(|v| v.is_finite()) && self.pos.iter().all(|v| v.is_finite())
    }

    /// Build from a position and a unit quaternion `[x, y, z, w]`. The
    /// quaternion is normalised; callers validate unit norm beforehand.
    pub fn from_position_quaternion(position: [f64; 3], q_xyzw: [f64; 4]) -> Self {
        Self { rot: rot_from_quaternion(q_xyzw), pos: Vec3::new(position[0], position[1], position[2]) }
    }

    /// The rotation as a unit quaternion `[x, y, z, w]` with `w >= 0`.
    pub fn quaternion_xyzw(&self) -> [f64; 4] {
        quaternion_from_rot(&self.rot)
    }
}

/// `Rz(yaw) * Ry(pitch) * Rx(roll)` (URDF / ROS fixed-axis roll-pitch-yaw).
pub fn rot_from_rpy(roll: f64, pitch: f64, yaw: f64) -> Mat3 {
    let (sr, cr) = sincos(roll);
    let (sp, cp) = sincos(pitch);
    let (sy, cy) = sincos(yaw);
    Mat3::new(
        cy * cp,
        cy * sp * sr - sy * cr,
        cy * sp * cr + sy * sr,
        sy * cp,
        sy * sp * sr + cy * cr,
        sy * sp * cr - cy * sr,
        -sp,
        cp * sr,
        cp * cr,
    )
}

/// Rotation about `axis` (unit) by `angle` (Rodrigues).
pub fn rot_from_axis_angle(axis: &Vec3, angle: f64) -> Mat3 {
    let (s, c) = sincos(angle);
    let k = skew(axis);
    Mat3::identity() + k * s + (k * k) * (1.0 - c)
}

/// The skew-symmetric matrix `[v]x` with `[v]x w = v x w`.
#[inline(always)]
pub fn skew(v: &Vec3) -> Mat3 {
    Mat3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Rotation matrix of a quaternion `[x, y, z, w]` (normalised first).
pub fn rot_from_quaternion(q: [f64; 4]) -> Mat3 {
    let n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    let (x, y, z, w) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    Mat3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - z * w),
        2.0 * (x * z + y * w),
        2.0 * (x * y + z * w),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - x * w),
        2.0 * (x * z - y * w),
        2.0 * (y * z + x * w),
        1.0 - 2.0 * (x * x + y * y),
    )
}

/// Unit quaternion `[x, y, z, w]` (with `w >= 0`) of a rotation matrix (Shepperd's method).
pub fn quaternion_from_rot(r: &Mat3) -> [f64; 4] {
    let tr = r[(0, 0)] + r[(1, 1)] + r[(2, 2)];
    let q = if tr > 0.0 {
        let s = sqrt(tr + 1.0) * 2.0;
        [(r[(2, 1)] - r[(1, 2)]) / s, (r[(0, 2)] - r[(2, 0)]) / s, (r[(1, 0)] - r[(0, 1)]) / s, 0.25 * s]
    } else if r[(0, 0)] > r[(1, 1)] && r[(0, 0)] > r[(2, 2)] {
        let s = sqrt(1.0 + r[(0, 0)] - r[(1, 1)] - r[(2, 2)]) * 2.0;
        [0.25 * s, (r[(0, 1)] + r[(1, 0)]) / s, (r[(0, 2)] + r[(2, 0)]) / s, (r[(2, 1)] - r[(1, 2)]) / s]
    } else if r[(1, 1)] > r[(2, 2)] {
        let s = sqrt(1.0 + r[(1, 1)] - r[(0, 0)] - r[(2, 2)]) * 2.0;
        [(r[(0, 1)] + r[(1, 0)]) / s, 0.25 * s, (r[(1, 2)] + r[(2, 1)]) / s, (r[(0, 2)] - r[(2, 0)]) / s]
    } else {
        let s = sqrt(1.0 + r[(2, 2)] - r[(0, 0)] - r[(1, 1)]) * 2.0;
        [(r[(0, 2)] + r[(2, 0)]) / s, (r[(1, 2)] + r[(2, 1)]) / s, 0.25 * s, (r[(1, 0)] - r[(0, 1)]) / s]
    };
    let n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    let sign = if q[3] < 0.0 { -1.0 } else { 1.0 };
    [sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n]
}

/// SO(3) logarithm: the rotation vector `theta * axis` of `r`, with
/// `|theta| <= pi`. Stable near 0 and near pi. Wait-free, O(1).
pub fn so3_log(r: &Mat3) -> Vec3 {
    let tr = r[(0, 0)] + r[(1, 1)] + r[(2, 2)];
    let cos_t = ((tr - 1.0) * 0.5).clamp(-1.0, 1.0);
    let v = Vec3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]);
    let sin_t = 0.5 * sqrt(v.x * v.x + v.y * v.y + v.z * v.z);
    let theta = atan2(sin_t, cos_t);
    if cos_t > -0.99 {
        // theta / (2 sin theta), with its series near 0.
        let f = if sin_t < 1e-8 { 0.5 + theta * theta / 12.0 } else { 0.5 * theta / sin_t };
        v * f
    } else {
        // Near pi: axis from the symmetric part, sign from the skew part.
        let q = quaternion_from_rot(r);
        let qv = Vec3::new(q[0], q[1], q[2]);
        let n = sqrt(qv.x * qv.x + qv.y * qv.y + qv.z * qv.z);
        if n < 1e-300 {
            return Vec3::zeros();
        }
        let angle = 2.0 * atan2(n, q[3]);
        qv * (angle / n)
    }
}

/// The inverse of the right Jacobian-like map used by the pose cost: for a
/// rotation error `e = log(R)`, `d e = J_l^{-1}(e) * omega` where `omega` is a
/// world-frame angular velocity applied on the left (`R <- exp(omega) R`).
pub fn so3_left_jacobian_inverse(e: &Vec3) -> Mat3 {
    let t2 = e.x * e.x + e.y * e.y + e.z * e.z;
    let k = skew(e);
    let coef = if t2 < 1e-8 {
        1.0 / 12.0 + t2 / 720.0
    } else {
        let t = sqrt(t2);
        let (s, c) = sincos(t);
        (1.0 - t * s / (2.0 * (1.0 - c))) / t2
    };
    Mat3::identity() - k * 0.5 + (k * k) * coef
}

/// The position error (metres) and rotation error (radians, the angle of
/// `R_tip R_target^T`) of a tip pose against a target, for reports and the
/// supervisor's re-engage test. Wait-free, O(1), no allocation.
pub fn pose_error(world_t_tip: &Transform, target: &Transform) -> (f64, f64) {
    let e_p = world_t_tip.pos - target.pos;
    let e_r = so3_log(&(world_t_tip.rot * target.rot.transpose()));
    (sqrt(e_p.norm_squared()), sqrt(e_r.norm_squared()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sincos_matches_std() {
        let mut x = -40.0;
        while x < 40.0 {
            let (s, c) = sincos(x);
            assert!((s - x.sin()).abs() < 2e-16 * 4.0, "sin({x})");
            assert!((c - x.cos()).abs() < 2e-16 * 4.0, "cos({x})");
            x += 0.000_731;
        }
        let (s, c) = sincos(f64::NAN);
        assert!(s.is_nan() && c.is_nan());
        for x in [f64::INFINITY, f64::NEG_INFINITY] {
            let (s, c) = sincos(x);
            assert!(s.is_nan() && c.is_nan());
        }
    }

    #[test]
    fn sincos_quadrants_are_exact_at_multiples_of_half_pi() {
        // Every quadrant, both signs: the selected pair and its signs.
        for k in -12i32..=12 {
            let x = k as f64 * core::f64::consts::FRAC_PI_2;
            let (s, c) = sincos(x);
            let (ws, wc) = match k.rem_euclid(4) {
                0 => (0.0, 1.0),
                1 => (1.0, 0.0),
                2 => (0.0, -1.0),
                _ => (-1.0, 0.0),
            };
            assert!((s - ws).abs() < 1e-14 && (c - wc).abs() < 1e-14, "k = {k}: ({s}, {c})");
        }
    }

    #[test]
    fn sincos_array_matches_scalar_bit_for_bit() {
        let mut x = [0.0; 8];
        for t in 0..2000 {
            for (i, v) in x.iter_mut().enumerate() {
                *v = (t as f64 * 0.0137 + i as f64 * 0.91).sin() * 7.0 + (i as f64 - 4.0) * (t as f64 * 1e-3);
            }
            x[t % 8] = [f64::NAN, -0.0, 0.0, 1e5, -1e5, f64::INFINITY, 3.0, -3.0][t % 8];
            let (s, c) = sincos_array(&x);
            for i in 0..8 {
                let (ws, wc) = sincos(x[i]);
                if ws.is_nan() {
                    assert!(s[i].is_nan() && c[i].is_nan() && wc.is_nan(), "sincos({})", x[i]);
                } else {
                    assert_eq!(s[i].to_bits(), ws.to_bits(), "sin({})", x[i]);
                    assert_eq!(c[i].to_bits(), wc.to_bits(), "cos({})", x[i]);
                }
            }
        }
    }

    #[test]
    fn quaternion_round_trip() {
        for i in 0..200 {
            let t = i as f64 * 0.137;
            let r = rot_from_rpy(t.sin() * 3.0, (t * 0.7).cos() * 1.5, t * 1.3 - 2.0);
            let q = quaternion_from_rot(&r);
            let r2 = rot_from_quaternion(q);
            assert!((r - r2).abs().max() < 1e-12);
        }
    }

    #[test]
    fn log_inverts_axis_angle_near_zero_and_pi() {
        let axis = Vec3::new(0.3, -0.5, 0.8).normalize();
        for &a in &[0.0, 1e-9, 1e-4, 0.5, 2.0, 3.0, 3.1, core::f64::consts::PI - 1e-7] {
            let r = rot_from_axis_angle(&axis, a);
            let e = so3_log(&r);
            assert!((e - axis * a).norm() < 1e-7, "angle {a}: {e:?}");
        }
    }

    #[test]
    fn left_jacobian_inverse_matches_finite_difference() {
        let e = Vec3::new(0.4, -0.9, 0.3);
        let r = rot_from_axis_angle(&e.normalize(), e.norm());
        let jinv = so3_left_jacobian_inverse(&e);
        let h = 1e-6;
        for k in 0..3 {
            let mut w = Vec3::zeros();
            w[k] = h;
            let rp = rot_from_axis_angle(&w.normalize(), h) * r;
            let d = (so3_log(&rp) - e) / h;
            assert!((d - jinv.column(k)).norm() < 1e-5, "column {k}");
        }
    }
}
