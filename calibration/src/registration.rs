//! VR-to-robot registration from paired points.
//!
//! The operator holds the controller at the robot's TCP at several robot
//! poses (or touches known points): each pair is the same physical point
//! measured in the VR frame and in the robot base frame. The fit is the
//! similarity (or rigid, `scale = 1`) transform of Umeyama (1991),
//! `p_robot = scale * R * p_vr + t`, with outlier rejection by RANSAC over
//! minimal 3-point samples or by iteratively dropping the worst pair above a
//! residual threshold.

use crate::error::CalibError;
use crate::geometry::{project_to_so3, SplitMix64};
use nalgebra::SymmetricEigen;
use rt_core::math::{Mat3, Transform, Vec3};

/// How pairs that do not fit are found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum OutlierRejection {
    /// Keep every pair.
    None,
    /// Fit all pairs, then repeatedly drop the pair with the largest residual
    /// while it exceeds `max_residual_m` (and re-admit pairs the final fit
    /// places within it).
    Threshold {
        /// Largest residual of an inlier, metres.
        max_residual_m: f64,
    },
    /// RANSAC: fit minimal samples of 3 pairs (every triple when there are at
    /// most `max_iterations` of them, otherwise `max_iterations` random ones
    /// from `seed`), keep the largest consensus set (residual at most
    /// `threshold_m`), refit on it until it is stable.
    Ransac {
        /// Largest residual of an inlier, metres.
        threshold_m: f64,
        /// Largest number of minimal samples tried.
        max_iterations: usize,
        /// Seed of the sampler (results are deterministic).
        seed: u64,
    },
}

/// Options of [`register_points`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RegistrationOptions {
    /// Estimate a scale (otherwise `scale = 1`, a rigid fit).
    pub allow_scale: bool,
    /// Outlier rejection.
    pub outliers: OutlierRejection,
    /// Smallest RMS distance of the (inlier) points from their best-fit line,
    /// metres, in both frames: below it the rotation about that line is not
    /// determined and the input is refused as degenerate.
    pub min_spread_m: f64,
    /// Smallest fraction of the pairs that must be inliers.
    pub min_inlier_fraction: f64,
}

impl Default for RegistrationOptions {
    fn default() -> Self {
        Self {
            allow_scale: false,
            outliers: OutlierRejection::Ransac { threshold_m: 0.01, max_iterations: 2000, seed: 1 },
            min_spread_m: 0.01,
            min_inlier_fraction: 0.5,
        }
    }
}

/// The result of [`register_points`].
#[derive(Clone, Debug, PartialEq)]
pub struct Registration {
    /// The rigid part: `p_robot = scale * rot * p_vr + pos`.
    pub robot_t_vr: Transform,
    /// The scale (1 unless [`RegistrationOptions::allow_scale`]).
    pub scale: f64,
    /// RMS residual over the inliers, metres.
    pub rms_m: f64,
    /// Indices of the pairs kept, ascending.
    pub inliers: Vec<usize>,
    /// Residual `|p_robot - map(p_vr)|` of every pair (inliers and outliers), metres.
    pub residuals_m: Vec<f64>,
}

impl Registration {
    /// A VR point in the robot frame.
    pub fn map(&self, p_vr: &Vec3) -> Vec3 {
        self.robot_t_vr.rot * p_vr * self.scale + self.robot_t_vr.pos
    }
}

/// Smallest number of pairs.
pub const MIN_PAIRS: usize = 3;

/// The Umeyama fit of every pair, `robot ≈ s R vr + t`, returning `(robot_T_vr, s)`.
/// Errors: fewer than 3 pairs, lengths differ, non-finite values, or all VR
/// points coincident or collinear to rounding (see [`register_points`] for
/// the tolerance-based check).
pub fn umeyama(vr: &[Vec3], robot: &[Vec3], allow_scale: bool) -> Result<(Transform, f64), CalibError> {
    check_input(vr, robot)?;
    let idx: Vec<usize> = (0..vr.len()).collect();
    fit(vr, robot, &idx, allow_scale).ok_or_else(|| CalibError::Degenerate("the VR points are collinear".into()))
}

fn check_input(vr: &[Vec3], robot: &[Vec3]) -> Result<(), CalibError> {
    if vr.len() != robot.len() {
        return Err(CalibError::BadInput(format!("{} VR points but {} robot points", vr.len(), robot.len())));
    }
    if vr.len() < MIN_PAIRS {
        return Err(CalibError::TooFew { what: "point pairs", got: vr.len(), need: MIN_PAIRS });
    }
    for (i, (a, b)) in vr.iter().zip(robot).enumerate() {
        if !a.iter().chain(b.iter()).all(|v| v.is_finite()) {
            return Err(CalibError::BadInput(format!("pair {i} has a non-finite coordinate")));
        }
    }
    Ok(())
}

/// Umeyama on the pairs `idx`; `None` when the rotation is not determined.
fn fit(vr: &[Vec3], robot: &[Vec3], idx: &[usize], allow_scale: bool) -> Option<(Transform, f64)> {
    let n = idx.len() as f64;
    let mp = idx.iter().map(|&i| vr[i]).sum::<Vec3>() / n;
    let mq = idx.iter().map(|&i| robot[i]).sum::<Vec3>() / n;
    let mut cov = Mat3::zeros();
    let mut var_p = 0.0;
    for &i in idx {
        let (p, q) = (vr[i] - mp, robot[i] - mq);
        cov += q * p.transpose();
        var_p += p.norm_squared();
    }
    let svd = cov.svd(true, true);
    let (u, v_t, d) = (svd.u?, svd.v_t?, svd.singular_values);
    // Rank at least 2 (to rounding) for a unique rotation.
    let mut sv = [d[0], d[1], d[2]];
    sv.sort_by(|a, b| b.total_cmp(a));
    if sv[0].is_nan() || sv[0] <= 0.0 || sv[1] <= 1e-12 * sv[0] || var_p <= 0.0 {
        return None;
    }
    // S = diag(1, 1, det(U V^T)), the sign on the smallest singular value
    // (found explicitly: no reliance on the SVD's ordering).
    let smallest = (0..3).min_by(|&a, &b| d[a].total_cmp(&d[b])).unwrap_or(2);
    let mut s_diag = Vec3::new(1.0, 1.0, 1.0);
    s_diag[smallest] = (u * v_t).determinant().signum();
    let rot = project_to_so3(&(u * Mat3::from_diagonal(&s_diag) * v_t))?;
    let scale = if allow_scale { (d[0] * s_diag[0] + d[1] * s_diag[1] + d[2] * s_diag[2]) / var_p } else { 1.0 };
    if scale.is_nan() || scale <= 0.0 || !scale.is_finite() {
        return None;
    }
    let pos = mq - rot * mp * scale;
    Some((Transform { rot, pos }, scale))
}

fn residuals(vr: &[Vec3], robot: &[Vec3], t: &Transform, s: f64) -> Vec<f64> {
    vr.iter().zip(robot).map(|(p, q)| (q - (t.rot * p * s + t.pos)).norm()).collect()
}

/// RMS distance of the points `idx` from their best-fit line, metres.
pub fn line_spread(points: &[Vec3], idx: &[usize]) -> f64 {
    let n = idx.len() as f64;
    let m = idx.iter().map(|&i| points[i]).sum::<Vec3>() / n;
    let mut scatter = Mat3::zeros();
    for &i in idx {
        let d = points[i] - m;
        scatter += d * d.transpose();
    }
    let mut ev: Vec<f64> = SymmetricEigen::new(scatter).eigenvalues.iter().copied().collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    ((ev[1] + ev[2]).max(0.0) / n).sqrt()
}

fn check_spread(vr: &[Vec3], robot: &[Vec3], idx: &[usize], min_spread_m: f64) -> Result<(), CalibError> {
    for (name, pts) in [("VR", vr), ("robot", robot)] {
        let s = line_spread(pts, idx);
        if s.is_nan() || s < min_spread_m {
            return Err(CalibError::Degenerate(format!(
                "the {} {name} points are (nearly) collinear: RMS distance from their best-fit line {:.2} mm, \
                 need at least {:.2} mm (spread the poses out of a line)",
                idx.len(),
                s * 1e3,
                min_spread_m * 1e3
            )));
        }
    }
    Ok(())
}

/// Register VR points onto robot points (pair `i` is `vr[i]` and `robot[i]`).
///
/// Errors: fewer than 3 pairs ([`CalibError::TooFew`]), collinear or
/// coincident points ([`CalibError::Degenerate`], also when the points kept
/// after outlier rejection are), or fewer than
/// [`RegistrationOptions::min_inlier_fraction`] of the pairs (and at least 3)
/// agreeing with the fit ([`CalibError::TooManyOutliers`]).
pub fn register_points(vr: &[Vec3], robot: &[Vec3], opts: &RegistrationOptions) -> Result<Registration, CalibError> {
    check_input(vr, robot)?;
    let n = vr.len();
    let all: Vec<usize> = (0..n).collect();
    let degenerate = || CalibError::Degenerate("the rotation is not determined by the points kept".into());
    let (mut inliers, mut t, mut s) = match opts.outliers {
        OutlierRejection::None => {
            check_spread(vr, robot, &all, opts.min_spread_m)?;
            let (t, s) = fit(vr, robot, &all, opts.allow_scale).ok_or_else(degenerate)?;
            (all, t, s)
        }
        OutlierRejection::Threshold { max_residual_m } => {
            check_spread(vr, robot, &all, opts.min_spread_m)?;
            let mut keep = all.clone();
            let (mut t, mut s) = fit(vr, robot, &keep, opts.allow_scale).ok_or_else(degenerate)?;
            loop {
                let r = residuals(vr, robot, &t, s);
                let (worst_pos, worst) =
                    keep.iter().enumerate().map(|(k, &i)| (k, r[i])).max_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
                if worst <= max_residual_m || keep.len() <= MIN_PAIRS {
                    break;
                }
                keep.remove(worst_pos);
                if check_spread(vr, robot, &keep, opts.min_spread_m).is_err() {
                    break;
                }
                (t, s) = fit(vr, robot, &keep, opts.allow_scale).ok_or_else(degenerate)?;
            }
            settle(vr, robot, &t, s, max_residual_m, opts)?
        }
        OutlierRejection::Ransac { threshold_m, max_iterations, seed } => {
            ransac(vr, robot, threshold_m, max_iterations, seed, opts)?
        }
    };
    if let OutlierRejection::None = opts.outliers {
    } else {
        let need = MIN_PAIRS.max((opts.min_inlier_fraction * n as f64).ceil() as usize);
        if inliers.len() < need {
            return Err(CalibError::TooManyOutliers { inliers: inliers.len(), total: n, need });
        }
        check_spread(vr, robot, &inliers, opts.min_spread_m)?;
        let (t2, s2) = fit(vr, robot, &inliers, opts.allow_scale).ok_or_else(degenerate)?;
        (t, s) = (t2, s2);
    }
    inliers.sort_unstable();
    let residuals_m = residuals(vr, robot, &t, s);
    let rms_m = crate::geometry::rms(&residuals_m, &inliers);
    Ok(Registration { robot_t_vr: t, scale: s, rms_m, inliers, residuals_m })
}

/// From a fit, alternate "inliers = residual within threshold" and refit
/// until the set is stable. Returns the set and its fit.
fn settle(
    vr: &[Vec3],
    robot: &[Vec3],
    t0: &Transform,
    s0: f64,
    threshold_m: f64,
    opts: &RegistrationOptions,
) -> Result<(Vec<usize>, Transform, f64), CalibError> {
    let (mut t, mut s) = (*t0, s0);
    let mut set: Vec<usize> = Vec::new();
    for _ in 0..20 {
        let r = residuals(vr, robot, &t, s);
        let next: Vec<usize> = (0..vr.len()).filter(|&i| r[i] <= threshold_m).collect();
        if next == set {
            break;
        }
        set = next;
        if set.len() < MIN_PAIRS || check_spread(vr, robot, &set, opts.min_spread_m).is_err() {
            break;
        }
        match fit(vr, robot, &set, opts.allow_scale) {
            Some((t2, s2)) => (t, s) = (t2, s2),
            None => break,
        }
    }
    Ok((set, t, s))
}

fn ransac(
    vr: &[Vec3],
    robot: &[Vec3],
    threshold_m: f64,
    max_iterations: usize,
    seed: u64,
    opts: &RegistrationOptions,
) -> Result<(Vec<usize>, Transform, f64), CalibError> {
    let n = vr.len();
    let triples_total = (n as u128) * (n as u128 - 1) * (n as u128 - 2) / 6;
    let mut triples: Vec<[usize; 3]> = Vec::new();
    if triples_total <= max_iterations as u128 {
        for a in 0..n {
            for b in a + 1..n {
                for c in b + 1..n {
                    triples.push([a, b, c]);
                }
            }
        }
    } else {
        let mut rng = SplitMix64::new(seed);
        while triples.len() < max_iterations {
            let (a, b, c) = (rng.below(n), rng.below(n), rng.below(n));
            if a != b && b != c && a != c {
                triples.push([a, b, c]);
            }
        }
    }
    // Best: most inliers, then smallest truncated squared error (MSAC).
    let mut best: Option<(usize, f64, Transform, f64)> = None;
    let thr2 = threshold_m * threshold_m;
    for tri in &triples {
        if line_spread(vr, tri) < opts.min_spread_m || line_spread(robot, tri) < opts.min_spread_m {
            continue;
        }
        let Some((t, s)) = fit(vr, robot, tri, opts.allow_scale) else { continue };
        let r = residuals(vr, robot, &t, s);
        let count = r.iter().filter(|&&e| e <= threshold_m).count();
        let cost: f64 = r.iter().map(|e| (e * e).min(thr2)).sum();
        let better = match &best {
            None => true,
            Some((bc, bcost, _, _)) => count > *bc || (count == *bc && cost < *bcost),
        };
        if better {
            best = Some((count, cost, t, s));
        }
    }
    let Some((_, _, t, s)) = best else {
        check_spread(vr, robot, &(0..n).collect::<Vec<_>>(), opts.min_spread_m)?;
        return Err(CalibError::Degenerate(format!(
            "no 3 of the {n} pairs span more than {:.2} mm off a line",
            opts.min_spread_m * 1e3
        )));
    };
    settle(vr, robot, &t, s, threshold_m, opts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_fit_with_scale() {
        let rot = crate::geometry::so3_exp(&Vec3::new(0.3, -0.4, 1.1));
        let t = Transform { rot, pos: Vec3::new(0.5, -1.0, 0.2) };
        let vr: Vec<Vec3> =
            (0..6).map(|i| Vec3::new(i as f64 * 0.1, (i * i) as f64 * 0.03, (i % 2) as f64 * 0.2)).collect();
        let robot: Vec<Vec3> = vr.iter().map(|p| t.rot * p * 1.3 + t.pos).collect();
        let (fit, s) = umeyama(&vr, &robot, true).unwrap();
        assert!((s - 1.3).abs() < 1e-12);
        assert!((fit.rot - rot).norm() < 1e-12 && (fit.pos - t.pos).norm() < 1e-12);
        // A rigid fit of scaled data cannot be exact, but is still a rotation.
        let (fit, s) = umeyama(&vr, &robot, false).unwrap();
        assert_eq!(s, 1.0);
        assert!((fit.rot.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn coplanar_points_are_fine_collinear_are_not() {
        let rot = crate::geometry::so3_exp(&Vec3::new(0.0, 2.0, 0.5));
        let vr =
            [Vec3::new(0.0, 0.0, 0.0), Vec3::new(0.3, 0.0, 0.0), Vec3::new(0.0, 0.3, 0.0), Vec3::new(0.3, 0.3, 0.0)];
        let robot: Vec<Vec3> = vr.iter().map(|p| rot * p).collect();
        let (fit, _) = umeyama(&vr, &robot, false).unwrap();
        assert!((fit.rot - rot).norm() < 1e-12);
        let line: Vec<Vec3> = (0..5).map(|i| Vec3::new(i as f64, 2.0 * i as f64, 0.0)).collect();
        assert!(matches!(umeyama(&line, &line, false), Err(CalibError::Degenerate(_))));
    }
}
