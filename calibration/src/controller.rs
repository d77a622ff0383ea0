//! The fixed `ee_T_controller`: the VR controller held rigidly in the gripper.
//!
//! Every sample pairs the gripper pose `robot_T_ee` (forward kinematics) with
//! the controller pose `vr_T_controller` (VR tracking) at the same instant:
//! `robot_T_ee * ee_T_controller = robot_T_vr * vr_T_controller`.
//!
//! * [`ee_t_controller_known_vr`]: with `robot_T_vr` known (from
//!   [`crate::registration`]), each sample gives
//!   `ee_T_controller = robot_T_ee^-1 * robot_T_vr * vr_T_controller`; these
//!   are averaged robustly (L1 median, then the mean of the samples within
//!   the outlier thresholds of it). One sample suffices; no motion is needed.
//! * [`ee_t_controller_joint`]: both unknown, `AX = YB` by least squares
//!   ([`crate::hand_eye::solve_ax_yb`]); needs rotations about two axes.
//!
//! A VR scale `s` other than 1 (`p_robot = s R p_vr + t`) scales the
//! controller's tracked position, not its frame: `robot_T_controller =
//! robot_T_vr * (R_vc, s t_vc)`.

use crate::error::CalibError;
use crate::geometry::{mean_pose, median_pose, pose_distance, rms};
use crate::hand_eye::{check_transforms, solve_ax_yb, HandEyeOptions};
use rt_core::math::Transform;

/// One sample of the recording.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControllerSample {
    /// Gripper pose in the robot base frame (forward kinematics).
    pub robot_t_ee: Transform,
    /// Controller pose in the VR frame (tracking).
    pub vr_t_controller: Transform,
}

/// The result of the controller calibration.
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerCalibration {
    /// The controller in the gripper frame.
    pub ee_t_controller: Transform,
    /// The VR frame in the robot frame (the one given, or the one estimated).
    pub robot_t_vr: Transform,
    /// Position residual of every sample, metres: the controller position
    /// predicted through the robot against the one tracked.
    pub residuals_m: Vec<f64>,
    /// Rotation residual of every sample, radians.
    pub residuals_rad: Vec<f64>,
    /// Samples kept, ascending.
    pub inliers: Vec<usize>,
    /// RMS position residual over the inliers, metres.
    pub rms_m: f64,
    /// RMS rotation residual over the inliers, radians.
    pub rms_rad: f64,
}

fn scaled(samples: &[ControllerSample], vr_scale: f64) -> Result<(Vec<Transform>, Vec<Transform>), CalibError> {
    if !(vr_scale > 0.0 && vr_scale.is_finite()) {
        return Err(CalibError::BadInput(format!("vr_scale {vr_scale} is not a positive number")));
    }
    let a: Vec<Transform> = samples.iter().map(|s| s.robot_t_ee).collect();
    let b: Vec<Transform> = samples
        .iter()
        .map(|s| Transform { rot: s.vr_t_controller.rot, pos: s.vr_t_controller.pos * vr_scale })
        .collect();
    check_transforms("robot_T_ee of sample", &a)?;
    check_transforms("vr_T_controller of sample", &b)?;
    Ok((a, b))
}

/// `ee_T_controller` with `robot_T_vr` known. Errors: no samples, bad
/// transforms, or fewer than `opts.min_inlier_fraction` of the samples within
/// `opts.outlier_m` / `opts.outlier_rad` of the median.
pub fn ee_t_controller_known_vr(
    samples: &[ControllerSample],
    robot_t_vr: &Transform,
    vr_scale: f64,
    opts: &HandEyeOptions,
) -> Result<ControllerCalibration, CalibError> {
    if samples.is_empty() {
        return Err(CalibError::TooFew { what: "samples", got: 0, need: 1 });
    }
    check_transforms("robot_T_vr", std::slice::from_ref(robot_t_vr))?;
    let (a, b) = scaled(samples, vr_scale)?;
    let each: Vec<Transform> = a.iter().zip(&b).map(|(ta, tb)| ta.inverse().mul(robot_t_vr).mul(tb)).collect();
    let centre = median_pose(&each);
    let within = |c: &Transform| -> Vec<usize> {
        (0..each.len())
            .filter(|&i| {
                let (dm, dr) = pose_distance(&each[i], c);
                dm <= opts.outlier_m && dr <= opts.outlier_rad
            })
            .collect()
    };
    let mut inliers = within(&centre);
    let need = 1usize.max((opts.min_inlier_fraction * each.len() as f64).ceil() as usize);
    if inliers.len() < need {
        return Err(CalibError::TooManyOutliers { inliers: inliers.len(), total: each.len(), need });
    }
    let mut x = mean_pose(&each, &inliers);
    let again = within(&x);
    if again.len() >= need && again != inliers {
        inliers = again;
        x = mean_pose(&each, &inliers);
    }
    // |t(X_i) - t(X)| equals the tracked-vs-predicted controller distance; the angles agree too.
    let (residuals_m, residuals_rad): (Vec<f64>, Vec<f64>) = each.iter().map(|t| pose_distance(t, &x)).unzip();
    Ok(ControllerCalibration {
        ee_t_controller: x,
        robot_t_vr: *robot_t_vr,
        rms_m: rms(&residuals_m, &inliers),
        rms_rad: rms(&residuals_rad, &inliers),
        residuals_m,
        residuals_rad,
        inliers,
    })
}

/// `ee_T_controller` and `robot_T_vr` together (`AX = YB`). Errors: as
/// [`solve_ax_yb`] (fewer than 3 samples, pure translations, one rotation axis).
pub fn ee_t_controller_joint(
    samples: &[ControllerSample],
    vr_scale: f64,
    opts: &HandEyeOptions,
) -> Result<ControllerCalibration, CalibError> {
    let (a, b) = scaled(samples, vr_scale)?;
    let s = solve_ax_yb(&a, &b, opts)?;
    Ok(ControllerCalibration {
        ee_t_controller: s.x,
        robot_t_vr: s.y,
        residuals_m: s.residuals_m,
        residuals_rad: s.residuals_rad,
        inliers: s.inliers,
        rms_m: s.rms_m,
        rms_rad: s.rms_rad,
    })
}
