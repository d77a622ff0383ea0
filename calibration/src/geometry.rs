//! SO(3)/SE(3) helpers for the estimators: exponential map, projection onto
//! SO(3), rotation and pose averaging (least-squares and robust L1), and the
//! distance between two poses.

use rt_core::math::{rot_from_axis_angle, skew, so3_log, Mat3, Transform, Vec3};

/// The SO(3) exponential of a rotation vector `phi` (`theta * axis`).
pub fn so3_exp(phi: &Vec3) -> Mat3 {
    let theta = phi.norm();
    if theta < 1e-12 {
        Mat3::identity() + skew(phi)
    } else {
        rot_from_axis_angle(&(phi / theta), theta)
    }
}

/// The rotation angle of `r`, radians in `[0, pi]`.
pub fn rotation_angle(r: &Mat3) -> f64 {
    so3_log(r).norm()
}

/// The rotation nearest to `m` in the Frobenius norm (SVD with the
/// determinant forced to +1). `None` when `m` is not finite.
pub fn project_to_so3(m: &Mat3) -> Option<Mat3> {
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = m.svd(true, true);
    let (u, v_t, sv) = (svd.u?, svd.v_t?, svd.singular_values);
    // Flip the direction of the smallest singular value when U V^T is a reflection.
    let smallest = (0..3).min_by(|&a, &b| sv[a].total_cmp(&sv[b])).unwrap_or(2);
    let mut d = Vec3::new(1.0, 1.0, 1.0);
    d[smallest] = (u * v_t).determinant().signum();
    Some(u * Mat3::from_diagonal(&d) * v_t)
}

/// Position distance (metres) and rotation angle (radians) between two poses.
pub fn pose_distance(a: &Transform, b: &Transform) -> (f64, f64) {
    ((a.pos - b.pos).norm(), rotation_angle(&(a.rot.transpose() * b.rot)))
}

/// `t` moved by `d = [dx, dy, dz, wx, wy, wz]`: the position by `(dx, dy, dz)`,
/// the rotation by `exp(w)` on the right (body frame).
pub fn perturb(t: &Transform, d: &[f64]) -> Transform {
    Transform { rot: t.rot * so3_exp(&Vec3::new(d[3], d[4], d[5])), pos: t.pos + Vec3::new(d[0], d[1], d[2]) }
}

/// The least-squares mean of the poses selected by `idx`: chordal L2 mean of
/// the rotations, arithmetic mean of the positions. `idx` must not be empty.
pub fn mean_pose(poses: &[Transform], idx: &[usize]) -> Transform {
    let mut m = Mat3::zeros();
    let mut p = Vec3::zeros();
    for &i in idx {
        m += poses[i].rot;
        p += poses[i].pos;
    }
    let rot = project_to_so3(&m).unwrap_or_else(|| poses[idx[0]].rot);
    Transform { rot, pos: p / idx.len() as f64 }
}

/// A robust centre of the poses: the L1 (Weiszfeld) median of the rotations
/// on SO(3) and the geometric median of the positions, so that a minority of
/// outliers does not move it. `poses` must not be empty.
pub fn median_pose(poses: &[Transform]) -> Transform {
    let all: Vec<usize> = (0..poses.len()).collect();
    let start = mean_pose(poses, &all);
    let mut rot = start.rot;
    for _ in 0..100 {
        let mut num = Vec3::zeros();
        let mut den = 0.0;
        let mut coincident = 0.0;
        for t in poses {
            let v = so3_log(&(rot.transpose() * t.rot));
            let n = v.norm();
            if n > 1e-12 {
                num += v / n;
                den += 1.0 / n;
            } else {
                coincident += 1.0;
            }
        }
        if den == 0.0 {
            break;
        }
        // Vardi-Zhang: at a sample that holds enough weight, stay there.
        let step = num / den * vardi_zhang(num.norm(), coincident);
        rot *= so3_exp(&step);
        if step.norm() < 1e-13 {
            break;
        }
    }
    let mut pos = start.pos;
    for _ in 0..200 {
        let mut num = Vec3::zeros();
        let mut den = 0.0;
        let mut coincident = 0.0;
        for t in poses {
            let d = t.pos - pos;
            let n = d.norm();
            if n > 1e-12 {
                num += d / n;
                den += 1.0 / n;
            } else {
                coincident += 1.0;
            }
        }
        if den == 0.0 {
            break;
        }
        let step = num / den * vardi_zhang(num.norm(), coincident);
        pos += step;
        if step.norm() < 1e-13 {
            break;
        }
    }
    Transform { rot: project_to_so3(&rot).unwrap_or(rot), pos }
}

/// The Vardi-Zhang factor of a Weiszfeld step: `1 - coincident / |pull|`,
/// at least 0 (`pull` is the sum of unit vectors towards the other samples).
fn vardi_zhang(pull: f64, coincident: f64) -> f64 {
    if coincident == 0.0 {
        1.0
    } else {
        (1.0 - coincident / pull).max(0.0)
    }
}

/// Re-orthonormalise a transform's rotation (after long products of floats).
pub fn clean(t: &Transform) -> Transform {
    Transform { rot: project_to_so3(&t.rot).unwrap_or(t.rot), pos: t.pos }
}

/// Root mean square of the values selected by `idx` (0 when `idx` is empty).
pub fn rms(values: &[f64], idx: &[usize]) -> f64 {
    if idx.is_empty() {
        return 0.0;
    }
    (idx.iter().map(|&i| values[i] * values[i]).sum::<f64>() / idx.len() as f64).sqrt()
}

/// The median of `v` (NaN-free input; 0 when empty).
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// A small deterministic generator (SplitMix64) for RANSAC sampling.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator from `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// A uniform index in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * n as f64) as usize % n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_inverts_log() {
        for phi in [Vec3::new(0.0, 0.0, 0.0), Vec3::new(1e-9, 0.0, 2e-9), Vec3::new(0.3, -1.2, 0.7)] {
            assert!((so3_log(&so3_exp(&phi)) - phi).norm() < 1e-12);
        }
    }

    #[test]
    fn median_ignores_a_minority_of_outliers() {
        let base = Transform { rot: so3_exp(&Vec3::new(0.2, 0.1, -0.3)), pos: Vec3::new(0.1, 0.2, 0.3) };
        let mut poses = vec![base; 7];
        poses.push(Transform { rot: so3_exp(&Vec3::new(1.0, 0.0, 0.0)), pos: Vec3::new(1.0, 1.0, 1.0) });
        poses.push(Transform { rot: so3_exp(&Vec3::new(0.0, -1.0, 0.0)), pos: Vec3::new(-1.0, 0.0, 1.0) });
        let m = median_pose(&poses);
        let (dm, dr) = pose_distance(&m, &base);
        assert!(dm < 1e-6 && dr < 1e-6, "{dm} {dr}");
    }

    #[test]
    fn projection_gives_a_proper_rotation() {
        let m = Mat3::new(1.0, 0.1, 0.0, 0.0, 0.9, 0.05, 0.02, 0.0, -1.1);
        let r = project_to_so3(&m).unwrap();
        assert!((r.transpose() * r - Mat3::identity()).norm() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        assert!(project_to_so3(&Mat3::from_element(f64::NAN)).is_none());
    }
}
