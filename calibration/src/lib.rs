//! Offline calibration for teleop-rt (not real-time; allocates freely).
//!
//! * [`registration`]: VR-to-robot registration `robot_T_vr` from paired
//!   points (Umeyama/Kabsch, optional scale, RANSAC or residual-threshold
//!   outlier rejection).
//! * [`hand_eye`]: `AX = XB` (Park-Martin) and `AX = YB` (Park-Martin on the
//!   relative motions, then Levenberg-Marquardt on the SE(3) residuals of every
//!   sample), with robust averaging and degeneracy checks.
//! * [`controller`]: the fixed `ee_T_controller`, from a known `robot_T_vr` or
//!   jointly with it.
//! * [`camera`]: camera extrinsics, eye-in-hand (`ee_T_camera`) and
//!   eye-to-hand (`world_T_camera`), and two-camera consistency.
//! * [`file`](mod@file): the one validated TOML file holding every transform and camera.
//!
//! Conventions: `a_T_b` maps points from frame `b` to frame `a`
//! ([`rt_core::math::Transform`]); quaternions are `[x, y, z, w]`; "world" is
//! the robot base frame; metres and radians throughout.
#![deny(missing_docs)]

pub mod camera;
pub mod controller;
pub mod error;
pub mod file;
pub mod geometry;
pub mod hand_eye;
pub mod pose;
pub mod registration;

pub use camera::{
    calibrate_camera, camera_consistency, target_consistency, CameraCalibration, CameraSample, Consistency,
    ConsistencyTolerance, HandEyeMode,
};
pub use controller::{ee_t_controller_joint, ee_t_controller_known_vr, ControllerCalibration, ControllerSample};
pub use error::{CalibError, Problem};
pub use file::{CalibrationFile, Camera, FORMAT_VERSION};
pub use hand_eye::{solve_ax_yb, AxYb, HandEyeOptions};
pub use pose::Pose;
pub use registration::{register_points, OutlierRejection, Registration, RegistrationOptions};
pub use rt_core::math::{Mat3, Transform, Vec3};
