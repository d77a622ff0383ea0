//! Camera extrinsics by hand-eye calibration, and two-camera consistency.
//!
//! Each sample pairs the gripper pose `robot_T_ee` with the pose
//! `camera_T_target` of a calibration target (a checkerboard or ArUco board)
//! that the camera measured at that pose.
//!
//! * **Eye-in-hand** (camera on the gripper, target fixed in the world): the
//!   unknowns are `ee_T_camera` and `world_T_target`, with
//!   `ee_T_robot * world_T_target = ee_T_camera * camera_T_target`.
//! * **Eye-to-hand** (camera fixed in the world, target on the gripper): the
//!   unknowns are `world_T_camera` and `ee_T_target`, with
//!   `robot_T_ee * ee_T_target = world_T_camera * camera_T_target`.
//!
//! Both are `A X = Y B` ([`crate::hand_eye::solve_ax_yb`]: Park-Martin, then
//! Levenberg-Marquardt on the residuals of `camera_T_target` in the camera
//! frame). "World" is the robot base frame.

use crate::error::CalibError;
use crate::geometry::{pose_distance, rms};
use crate::hand_eye::{check_transforms, solve_ax_yb, HandEyeOptions};
use rt_core::math::Transform;

/// Where the camera is mounted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HandEyeMode {
    /// On the gripper: the result is `ee_T_camera`.
    EyeInHand,
    /// Fixed in the world: the result is `world_T_camera`.
    EyeToHand,
}

impl HandEyeMode {
    /// `"eye-in-hand"` or `"eye-to-hand"`.
    pub fn as_str(&self) -> &'static str {
        match self {
            HandEyeMode::EyeInHand => "eye-in-hand",
            HandEyeMode::EyeToHand => "eye-to-hand",
        }
    }
    /// The key of the camera transform: `"ee_T_camera"` or `"world_T_camera"`.
    pub fn camera_key(&self) -> &'static str {
        match self {
            HandEyeMode::EyeInHand => "ee_T_camera",
            HandEyeMode::EyeToHand => "world_T_camera",
        }
    }
}

/// One sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraSample {
    /// Gripper pose in the robot base frame (forward kinematics).
    pub robot_t_ee: Transform,
    /// Target pose measured by the camera.
    pub camera_t_target: Transform,
}

/// The result of [`calibrate_camera`].
#[derive(Clone, Debug, PartialEq)]
pub struct CameraCalibration {
    /// The mounting.
    pub mode: HandEyeMode,
    /// `ee_T_camera` (eye-in-hand) or `world_T_camera` (eye-to-hand).
    pub camera: Transform,
    /// The other unknown: `world_T_target` (eye-in-hand) or `ee_T_target` (eye-to-hand).
    pub target: Transform,
    /// Position residual of every sample (measured against predicted
    /// `camera_T_target`, in the camera frame), metres.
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

/// Hand-eye calibration of one camera. Errors: fewer than 3 samples, pure
/// translations or rotations about one axis only ([`CalibError::Degenerate`]),
/// bad transforms, too many outliers.
pub fn calibrate_camera(
    samples: &[CameraSample],
    mode: HandEyeMode,
    opts: &HandEyeOptions,
) -> Result<CameraCalibration, CalibError> {
    let a: Vec<Transform> = match mode {
        HandEyeMode::EyeInHand => samples.iter().map(|s| s.robot_t_ee.inverse()).collect(),
        HandEyeMode::EyeToHand => samples.iter().map(|s| s.robot_t_ee).collect(),
    };
    let b: Vec<Transform> = samples.iter().map(|s| s.camera_t_target).collect();
    check_transforms("robot_T_ee of sample", &a)?;
    check_transforms("camera_T_target of sample", &b)?;
    let s = solve_ax_yb(&a, &b, opts)?;
    Ok(CameraCalibration {
        mode,
        camera: s.y,
        target: s.x,
        residuals_m: s.residuals_m,
        residuals_rad: s.residuals_rad,
        inliers: s.inliers,
        rms_m: s.rms_m,
        rms_rad: s.rms_rad,
    })
}

/// The agreement required of two cameras' estimates of the same target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConsistencyTolerance {
    /// Largest position disagreement, metres.
    pub max_m: f64,
    /// Largest rotation disagreement, radians.
    pub max_rad: f64,
}

impl Default for ConsistencyTolerance {
    /// 5 mm and 1 degree.
    fn default() -> Self {
        Self { max_m: 0.005, max_rad: 1f64.to_radians() }
    }
}

/// How well two cameras agree on where the target is.
#[derive(Clone, Debug, PartialEq)]
pub struct Consistency {
    /// Position disagreement of each simultaneous observation, metres.
    pub residuals_m: Vec<f64>,
    /// Rotation disagreement of each observation, radians.
    pub residuals_rad: Vec<f64>,
    /// RMS position disagreement, metres.
    pub rms_m: f64,
    /// Largest position disagreement, metres.
    pub max_m: f64,
    /// RMS rotation disagreement, radians.
    pub rms_rad: f64,
    /// Largest rotation disagreement, radians.
    pub max_rad: f64,
    /// The tolerance checked.
    pub tolerance: ConsistencyTolerance,
    /// Every observation within the tolerance.
    pub consistent: bool,
}

/// Compare two cameras' `world_T_target` estimates of the same target at the
/// same instants (`a[i]` and `b[i]`). Errors: no pairs, lengths differ, bad transforms.
pub fn target_consistency(
    a: &[Transform],
    b: &[Transform],
    tolerance: ConsistencyTolerance,
) -> Result<Consistency, CalibError> {
    if a.len() != b.len() {
        return Err(CalibError::BadInput(format!("{} poses from camera a but {} from camera b", a.len(), b.len())));
    }
    if a.is_empty() {
        return Err(CalibError::TooFew { what: "target observations", got: 0, need: 1 });
    }
    check_transforms("world_T_target of camera a, observation", a)?;
    check_transforms("world_T_target of camera b, observation", b)?;
    let (residuals_m, residuals_rad): (Vec<f64>, Vec<f64>) = a.iter().zip(b).map(|(p, q)| pose_distance(p, q)).unzip();
    let all: Vec<usize> = (0..a.len()).collect();
    let max_m = residuals_m.iter().copied().fold(0.0, f64::max);
    let max_rad = residuals_rad.iter().copied().fold(0.0, f64::max);
    Ok(Consistency {
        rms_m: rms(&residuals_m, &all),
        rms_rad: rms(&residuals_rad, &all),
        residuals_m,
        residuals_rad,
        max_m,
        max_rad,
        consistent: max_m <= tolerance.max_m && max_rad <= tolerance.max_rad,
        tolerance,
    })
}

/// [`target_consistency`] from two calibrated world-fixed cameras and what
/// each measured: `world_T_camera_x * camera_x_T_target` for each.
pub fn camera_consistency(
    world_t_camera_a: &Transform,
    a_camera_t_target: &[Transform],
    world_t_camera_b: &Transform,
    b_camera_t_target: &[Transform],
    tolerance: ConsistencyTolerance,
) -> Result<Consistency, CalibError> {
    let wa: Vec<Transform> = a_camera_t_target.iter().map(|t| world_t_camera_a.mul(t)).collect();
    let wb: Vec<Transform> = b_camera_t_target.iter().map(|t| world_t_camera_b.mul(t)).collect();
    target_consistency(&wa, &wb, tolerance)
}
