//! Hand-eye calibration: `AX = XB` and `AX = YB`.
//!
//! * [`park_martin`] solves `A_k X = X B_k` for relative motions
//!   `(A_k, B_k)` in closed form (Park & Martin 1994): the rotation from the
//!   rotation vectors, `log R_A = R_X log R_B` (a Kabsch fit), then the
//!   translation from `(R_A - I) t_X = R_X t_B - t_A` by least squares.
//! * [`solve_ax_yb`] solves `A_i X = Y B_i` for absolute poses: Park-Martin on
//!   the relative motions `A_j^-1 A_i X = X B_j^-1 B_i` gives `X`, the robust
//!   median of `A_i X B_i^-1` gives `Y`, and Levenberg-Marquardt refines both
//!   on the SE(3) residual of every sample, `B_i` against its prediction
//!   `Y^-1 A_i X` (position and rotation, in `B`'s frame), dropping samples
//!   beyond the outlier thresholds one at a time.
//!
//! Every hand-eye problem of this crate is an `AX = YB`: the controller in the
//! gripper (`robot_T_ee * ee_T_controller = robot_T_vr * vr_T_controller`), an
//! eye-in-hand camera (`ee_T_robot * robot_T_target = ee_T_camera *
//! camera_T_target`) and an eye-to-hand camera (`robot_T_ee * ee_T_target =
//! robot_T_camera * camera_T_target`).
//!
//! Degenerate input is refused: fewer than 3 poses, motions that are (nearly)
//! pure translations, or rotations all about one axis leave `X` undetermined.

use crate::error::CalibError;
use crate::geometry::{clean, median, median_pose, perturb, rms, rotation_angle};
use nalgebra::{SMatrix, SVector};
use rt_core::math::{so3_log, Mat3, Transform, Vec3};

/// Options of the hand-eye solvers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HandEyeOptions {
    /// Position noise of a measurement, metres (weights the position residual).
    pub sigma_m: f64,
    /// Rotation noise of a measurement, radians (weights the rotation residual).
    pub sigma_rad: f64,
    /// A sample whose position residual exceeds this is an outlier, metres.
    pub outlier_m: f64,
    /// A sample whose rotation residual exceeds this is an outlier, radians.
    pub outlier_rad: f64,
    /// Smallest fraction of the samples that must be inliers.
    pub min_inlier_fraction: f64,
    /// Smallest rotation between two poses that counts as a rotation, radians.
    pub min_rotation_rad: f64,
    /// Smallest angle between two motions' rotation axes, radians: with every
    /// axis closer than this to one line the rotation about it is not determined.
    pub min_axis_angle_rad: f64,
    /// Largest number of Levenberg-Marquardt iterations per fit.
    pub max_iterations: usize,
}

impl Default for HandEyeOptions {
    fn default() -> Self {
        Self {
            sigma_m: 1e-3,
            sigma_rad: 1e-3,
            outlier_m: 0.01,
            outlier_rad: 2f64.to_radians(),
            min_inlier_fraction: 0.5,
            min_rotation_rad: 5f64.to_radians(),
            min_axis_angle_rad: 10f64.to_radians(),
            max_iterations: 100,
        }
    }
}

/// The result of [`solve_ax_yb`].
#[derive(Clone, Debug, PartialEq)]
pub struct AxYb {
    /// `X` of `A X = Y B`.
    pub x: Transform,
    /// `Y` of `A X = Y B`.
    pub y: Transform,
    /// Position residual `|t(B_i) - t(Y^-1 A_i X)|` of every sample, metres.
    pub residuals_m: Vec<f64>,
    /// Rotation residual (angle of `R(B_i)^T R(Y^-1 A_i X)`) of every sample, radians.
    pub residuals_rad: Vec<f64>,
    /// Samples kept, ascending.
    pub inliers: Vec<usize>,
    /// RMS position residual over the inliers, metres.
    pub rms_m: f64,
    /// RMS rotation residual over the inliers, radians.
    pub rms_rad: f64,
}

/// Smallest number of poses for `AX = YB` (two independent motions).
pub const MIN_POSES: usize = 3;

/// Poses used for the closed-form initialisation (all pairs among them).
const MAX_INIT_POSES: usize = 40;

pub(crate) fn check_transforms(what: &str, ts: &[Transform]) -> Result<(), CalibError> {
    for (i, t) in ts.iter().enumerate() {
        if !t.is_finite() {
            return Err(CalibError::BadInput(format!("{what} {i} has a non-finite entry")));
        }
        let err = (t.rot.transpose() * t.rot - Mat3::identity()).abs().max();
        if err > 1e-6 || t.rot.determinant() < 0.0 {
            return Err(CalibError::BadInput(format!("{what} {i} has a rotation that is not proper")));
        }
    }
    Ok(())
}

/// Refuse rotation sets that leave the hand-eye rotation undetermined:
/// every rotation below `min_rotation_rad` (pure translations), or every
/// axis within `min_axis_angle_rad` of one line.
pub fn check_rotation_diversity(rots: &[Mat3], opts: &HandEyeOptions) -> Result<(), CalibError> {
    let logs: Vec<Vec3> = rots.iter().map(so3_log).collect();
    let largest = logs.iter().map(|v| v.norm()).fold(0.0, f64::max);
    let axes: Vec<Vec3> = logs.iter().filter(|v| v.norm() >= opts.min_rotation_rad).map(|v| v.normalize()).collect();
    if axes.is_empty() {
        return Err(CalibError::Degenerate(format!(
            "the robot motions are (nearly) pure translations: the largest rotation between two poses is {:.3} deg, \
             need rotations of at least {:.1} deg about two non-parallel axes",
            largest.to_degrees(),
            opts.min_rotation_rad.to_degrees()
        )));
    }
    let mut best = 0.0f64;
    for (k, a) in axes.iter().enumerate() {
        for b in &axes[k + 1..] {
            best = best.max(a.cross(b).norm());
        }
    }
    if best < opts.min_axis_angle_rad.sin() {
        return Err(CalibError::Degenerate(format!(
            "every rotation between poses is about one axis (the axes differ by at most {:.2} deg, need {:.1} deg): \
             rotate the gripper about a second axis too",
            best.min(1.0).asin().to_degrees(),
            opts.min_axis_angle_rad.to_degrees()
        )));
    }
    Ok(())
}

/// Solve `A_k X = X B_k` for relative motions (Park-Martin). Errors: fewer
/// than 2 motions, degenerate rotations (see [`check_rotation_diversity`]).
pub fn park_martin(a: &[Transform], b: &[Transform], opts: &HandEyeOptions) -> Result<Transform, CalibError> {
    if a.len() != b.len() {
        return Err(CalibError::BadInput(format!("{} A motions but {} B motions", a.len(), b.len())));
    }
    if a.len() < 2 {
        return Err(CalibError::TooFew { what: "motions", got: a.len(), need: 2 });
    }
    check_transforms("A motion", a)?;
    check_transforms("B motion", b)?;
    let rots: Vec<Mat3> = a.iter().map(|t| t.rot).collect();
    check_rotation_diversity(&rots, opts)?;
    // Kabsch: minimise sum |alpha_k - R beta_k|^2.
    let mut h = Mat3::zeros();
    for (ta, tb) in a.iter().zip(b) {
        h += so3_log(&tb.rot) * so3_log(&ta.rot).transpose();
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(CalibError::Degenerate("the rotation fit did not converge".into()));
    };
    let sv = svd.singular_values;
    let smallest = (0..3).min_by(|&i, &j| sv[i].total_cmp(&sv[j])).unwrap_or(2);
    let mut d = Vec3::new(1.0, 1.0, 1.0);
    d[smallest] = (v_t.transpose() * u.transpose()).determinant().signum();
    let rot = v_t.transpose() * Mat3::from_diagonal(&d) * u.transpose();
    // Translation: (R_A - I) t = R_X t_B - t_A.
    let mut m = Mat3::zeros();
    let mut rhs = Vec3::zeros();
    for (ta, tb) in a.iter().zip(b) {
        let c = ta.rot - Mat3::identity();
        m += c.transpose() * c;
        rhs += c.transpose() * (rot * tb.pos - ta.pos);
    }
    let pos = m
        .try_inverse()
        .map(|mi| mi * rhs)
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .ok_or_else(|| CalibError::Degenerate("the translation is not determined by the motions".into()))?;
    Ok(clean(&Transform { rot, pos }))
}

/// The relative motions `(A_j^-1 A_i, B_j^-1 B_i)` for every pair `j < i` of
/// up to 40 poses spread evenly over `idx`.
fn relative_motions(a: &[Transform], b: &[Transform], idx: &[usize]) -> (Vec<Transform>, Vec<Transform>) {
    let pick: Vec<usize> = if idx.len() <= MAX_INIT_POSES {
        idx.to_vec()
    } else {
        (0..MAX_INIT_POSES).map(|k| idx[k * (idx.len() - 1) / (MAX_INIT_POSES - 1)]).collect()
    };
    let mut ra = Vec::new();
    let mut rb = Vec::new();
    for (k, &i) in pick.iter().enumerate() {
        for &j in &pick[..k] {
            ra.push(a[j].inverse().mul(&a[i]));
            rb.push(b[j].inverse().mul(&b[i]));
        }
    }
    (ra, rb)
}

/// Position (metres) and rotation (radians) residual of every sample:
/// `B_i` against `Y^-1 A_i X`.
pub fn ax_yb_residuals(a: &[Transform], b: &[Transform], x: &Transform, y: &Transform) -> (Vec<f64>, Vec<f64>) {
    let yi = y.inverse();
    a.iter()
        .zip(b)
        .map(|(ta, tb)| {
            let pred = yi.mul(ta).mul(x);
            ((pred.pos - tb.pos).norm(), rotation_angle(&(tb.rot.transpose() * pred.rot)))
        })
        .unzip()
}

fn weighted_residual(a: &Transform, b: &Transform, x: &Transform, yi: &Transform, opts: &HandEyeOptions) -> [f64; 6] {
    let pred = yi.mul(a).mul(x);
    let dp = (pred.pos - b.pos) / opts.sigma_m;
    let dr = so3_log(&(b.rot.transpose() * pred.rot)) / opts.sigma_rad;
    [dp.x, dp.y, dp.z, dr.x, dr.y, dr.z]
}

fn cost(a: &[Transform], b: &[Transform], idx: &[usize], x: &Transform, y: &Transform, o: &HandEyeOptions) -> f64 {
    let yi = y.inverse();
    idx.iter().map(|&i| weighted_residual(&a[i], &b[i], x, &yi, o).iter().map(|r| r * r).sum::<f64>()).sum()
}

/// Levenberg-Marquardt on `sum_i |W r_i(X, Y)|^2` over the samples `idx`,
/// from `(x, y)`: `r_i` is the position and rotation-vector difference of
/// `B_i` and `Y^-1 A_i X`, `W` weights them by `1/sigma_m` and `1/sigma_rad`.
/// Both unknowns move by `(dp, dw)`: `t += dp`, `R <- R exp(dw)`.
pub fn refine_ax_yb(
    a: &[Transform],
    b: &[Transform],
    idx: &[usize],
    x0: &Transform,
    y0: &Transform,
    opts: &HandEyeOptions,
) -> (Transform, Transform) {
    const H: f64 = 1e-6;
    let (mut x, mut y) = (*x0, *y0);
    let mut c = cost(a, b, idx, &x, &y, opts);
    let mut lambda = 1e-4;
    for _ in 0..opts.max_iterations {
        let mut hess = SMatrix::<f64, 12, 12>::zeros();
        let mut grad = SVector::<f64, 12>::zeros();
        for &i in idx {
            let r0 = weighted_residual(&a[i], &b[i], &x, &y.inverse(), opts);
            let mut jac = SMatrix::<f64, 6, 12>::zeros();
            for k in 0..12 {
                let mut d = [0.0; 6];
                d[k % 6] = H;
                let m: Vec<f64> = d.iter().map(|v| -v).collect();
                let (xp, xm, yp, ym) = if k < 6 {
                    (perturb(&x, &d), perturb(&x, &m), y, y)
                } else {
                    (x, x, perturb(&y, &d), perturb(&y, &m))
                };
                let rp = weighted_residual(&a[i], &b[i], &xp, &yp.inverse(), opts);
                let rm = weighted_residual(&a[i], &b[i], &xm, &ym.inverse(), opts);
                for row in 0..6 {
                    jac[(row, k)] = (rp[row] - rm[row]) / (2.0 * H);
                }
            }
            let r = SVector::<f64, 6>::from_column_slice(&r0);
            hess += jac.transpose() * jac;
            grad += jac.transpose() * r;
        }
        let mut accepted = None;
        while lambda < 1e12 {
            let mut damped = hess;
            for k in 0..12 {
                damped[(k, k)] += lambda * hess[(k, k)].max(1e-9);
            }
            if let Some(ch) = damped.cholesky() {
                let step = ch.solve(&(-grad));
                let nx = perturb(&x, &step.as_slice()[..6]);
                let ny = perturb(&y, &step.as_slice()[6..]);
                let nc = cost(a, b, idx, &nx, &ny, opts);
                if nc.is_finite() && nc <= c {
                    accepted = Some((nx, ny, nc, step.norm()));
                    lambda = (lambda / 4.0).max(1e-12);
                    break;
                }
            }
            lambda *= 8.0;
        }
        let Some((nx, ny, nc, step)) = accepted else { break };
        let gain = c - nc;
        (x, y, c) = (clean(&nx), clean(&ny), nc);
        if step < 1e-12 || gain <= 1e-14 * c.max(1e-300) {
            break;
        }
    }
    (x, y)
}

/// Solve `A_i X = Y B_i` (pair `i` is `a[i]`, `b[i]`) with outlier rejection.
///
/// Errors: fewer than 3 poses, non-finite or improper transforms, degenerate
/// motions ([`check_rotation_diversity`] on `A_j^-1 A_i`), motions of `A` and
/// `B` whose rotation angles disagree for most pairs ([`CalibError::Inconsistent`]:
/// mis-paired samples), or too many outliers.
pub fn solve_ax_yb(a: &[Transform], b: &[Transform], opts: &HandEyeOptions) -> Result<AxYb, CalibError> {
    if a.len() != b.len() {
        return Err(CalibError::BadInput(format!("{} A poses but {} B poses", a.len(), b.len())));
    }
    let n = a.len();
    if n < MIN_POSES {
        return Err(CalibError::TooFew { what: "poses", got: n, need: MIN_POSES });
    }
    check_transforms("A pose", a)?;
    check_transforms("B pose", b)?;
    let all: Vec<usize> = (0..n).collect();
    let (ra, rb) = relative_motions(a, b, &all);
    check_rotation_diversity(&ra.iter().map(|t| t.rot).collect::<Vec<_>>(), opts)?;
    // Conjugate rotations have equal angles: a pair whose angles differ is mis-paired or an outlier.
    let tol = (2.0 * opts.outlier_rad).max(0.05);
    let agree = ra.iter().zip(&rb).filter(|(p, q)| (rotation_angle(&p.rot) - rotation_angle(&q.rot)).abs() <= tol);
    let agree = agree.count() as f64 / ra.len() as f64;
    if agree < 0.2 {
        let diffs: Vec<f64> =
            ra.iter().zip(&rb).map(|(p, q)| (rotation_angle(&p.rot) - rotation_angle(&q.rot)).abs()).collect();
        return Err(CalibError::Inconsistent(format!(
            "the rotations between poses differ between the two sides by a median of {:.2} deg \
             (equal for a rigid set-up): are the samples paired in time and the frames right?",
            median(&diffs).to_degrees()
        )));
    }
    let x0 = park_martin(&ra, &rb, opts)?;
    let ys: Vec<Transform> = a.iter().zip(b).map(|(ta, tb)| ta.mul(&x0).mul(&tb.inverse())).collect();
    let y0 = median_pose(&ys);

    let (mut x, mut y) = refine_ax_yb(a, b, &all, &x0, &y0, opts);
    let mut keep = all.clone();
    let badness = |rm: f64, rr: f64| (rm / opts.outlier_m).max(rr / opts.outlier_rad);
    // Drop the worst sample while it is beyond the thresholds.
    while keep.len() > MIN_POSES {
        let (rm, rr) = ax_yb_residuals(a, b, &x, &y);
        let (k, worst) = keep
            .iter()
            .enumerate()
            .map(|(k, &i)| (k, badness(rm[i], rr[i])))
            .max_by(|p, q| p.1.total_cmp(&q.1))
            .unwrap_or((0, 0.0));
        if worst <= 1.0 {
            break;
        }
        keep.remove(k);
        (x, y) = refine_ax_yb(a, b, &keep, &x, &y, opts);
    }
    // Settle: the inliers of the final fit (re-admitting samples it explains).
    for _ in 0..10 {
        let (rm, rr) = ax_yb_residuals(a, b, &x, &y);
        let next: Vec<usize> = all.iter().copied().filter(|&i| badness(rm[i], rr[i]) <= 1.0).collect();
        if next == keep || next.len() < MIN_POSES {
            break;
        }
        keep = next;
        (x, y) = refine_ax_yb(a, b, &keep, &x, &y, opts);
    }
    let (rm, rr) = ax_yb_residuals(a, b, &x, &y);
    let inliers: Vec<usize> = all.iter().copied().filter(|&i| badness(rm[i], rr[i]) <= 1.0).collect();
    let need = MIN_POSES.max((opts.min_inlier_fraction * n as f64).ceil() as usize);
    if inliers.len() < need {
        return Err(CalibError::TooManyOutliers { inliers: inliers.len(), total: n, need });
    }
    let (ia, _) = relative_motions(a, b, &inliers);
    check_rotation_diversity(&ia.iter().map(|t| t.rot).collect::<Vec<_>>(), opts)?;
    Ok(AxYb {
        x,
        y,
        rms_m: rms(&rm, &inliers),
        rms_rad: rms(&rr, &inliers),
        residuals_m: rm,
        residuals_rad: rr,
        inliers,
    })
}
