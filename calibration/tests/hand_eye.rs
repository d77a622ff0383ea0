//! Hand-eye calibration on synthetic data with known transforms: camera
//! extrinsics (eye-in-hand and eye-to-hand), `ee_T_controller` (known
//! `robot_T_vr` and jointly with it), two-camera consistency; accuracy at
//! 0.5 mm / 0.05 deg noise, outliers rejected, degenerate motions refused.
//!
//! The set-ups: a camera calibration of 30 robot poses with rotations up to
//! 45 deg about random axes (translations within +-15 cm); a controller
//! recording of 200 samples with rotations up to 30 deg. Errors are the
//! rotation angle and the position error of the points that matter: where
//! the camera looks (the target positions) and, for `robot_T_vr`, the
//! workspace; a frame origin far from the data (a world-fixed camera 1.3 m
//! away, the VR origin 1.4 m away) moves by that lever arm times the
//! rotation error in addition.

mod common;

use calibration::camera::{camera_consistency, ConsistencyTolerance};
use calibration::hand_eye::{park_martin, solve_ax_yb, HandEyeOptions};
use calibration::{
    calibrate_camera, ee_t_controller_joint, ee_t_controller_known_vr, CalibError, CameraSample, ControllerSample,
    HandEyeMode, Transform, Vec3,
};
use common::*;
use std::f64::consts::PI;

const DEG: f64 = PI / 180.0;

fn ee_t_camera() -> Transform {
    tf([0.05, -0.03, 0.06], [0.05, -0.1, -1.5])
}
fn world_t_target() -> Transform {
    tf([0.55, 0.05, 0.0], [0.0, 0.0, 0.4])
}
fn world_t_camera() -> Transform {
    tf([1.3, 0.2, 0.7], [1.9, -0.4, 0.3])
}
fn ee_t_target() -> Transform {
    tf([0.0, 0.02, 0.07], [0.0, 0.2, 0.0])
}

/// Camera poses of a calibration: 30 poses, rotations up to 45 deg.
const CAMERA_POSES: usize = 30;
const CAMERA_MAX_ANGLE: f64 = 45.0 * DEG;
/// The stated position tolerance of a camera calibration of that size at
/// 0.5 mm / 0.05 deg noise (worst of 20 trials; the RMS over trials is about
/// 0.5 mm). 40 poses bring the worst case under 1 mm.
const CAMERA_TOL_MM: f64 = 1.5;

/// Largest `|est * q - truth * q|` over the points `q` (in the child frame), mm.
fn points_err_mm(est: &Transform, truth: &Transform, pts: &[Vec3]) -> f64 {
    pts.iter().map(|q| (est.transform_point(q) - truth.transform_point(q)).norm() * 1e3).fold(0.0, f64::max)
}

/// Where the target is in the camera frame, for each sample (noise-free).
fn target_points(truth_camera_t_target: impl Iterator<Item = Transform>) -> Vec<Vec3> {
    truth_camera_t_target.map(|t| t.pos).collect()
}

fn eye_in_hand_samples(rng: &mut Rng, poses: &[Transform]) -> Vec<CameraSample> {
    poses
        .iter()
        .map(|a| {
            let c = a.mul(&ee_t_camera()).inverse().mul(&world_t_target());
            CameraSample { robot_t_ee: *a, camera_t_target: rng.noisy(&c, NOISE_M, NOISE_RAD) }
        })
        .collect()
}

fn eye_to_hand_samples(rng: &mut Rng, poses: &[Transform], world_t_cam: &Transform) -> Vec<CameraSample> {
    poses
        .iter()
        .map(|a| {
            let c = world_t_cam.inverse().mul(a).mul(&ee_t_target());
            CameraSample { robot_t_ee: *a, camera_t_target: rng.noisy(&c, NOISE_M, NOISE_RAD) }
        })
        .collect()
}

#[test]
fn eye_in_hand_within_1_5mm_and_0_1deg() {
    let (mut worst_mm, mut worst_deg, mut worst_pts) = (0.0f64, 0.0f64, 0.0f64);
    for seed in 0..20 {
        let mut rng = Rng::new(seed);
        let poses = robot_poses(&mut rng, CAMERA_POSES, CAMERA_MAX_ANGLE);
        let samples = eye_in_hand_samples(&mut rng, &poses);
        let cal = calibrate_camera(&samples, HandEyeMode::EyeInHand, &HandEyeOptions::default()).unwrap();
        assert_eq!(cal.inliers.len(), CAMERA_POSES, "seed {seed}");
        assert_eq!(cal.mode, HandEyeMode::EyeInHand);
        let (mm, deg) = err_mm_deg(&cal.camera, &ee_t_camera());
        let (tmm, tdeg) = err_mm_deg(&cal.target, &world_t_target());
        let pts = target_points(poses.iter().map(|a| a.mul(&ee_t_camera()).inverse().mul(&world_t_target())));
        worst_pts = worst_pts.max(points_err_mm(&cal.camera, &ee_t_camera(), &pts));
        worst_mm = worst_mm.max(mm).max(tmm);
        worst_deg = worst_deg.max(deg).max(tdeg);
        assert!(cal.rms_m < 3.0 * NOISE_M && cal.rms_rad < 3.0 * NOISE_RAD, "{} {}", cal.rms_m, cal.rms_rad);
    }
    println!(
        "eye-in-hand, {CAMERA_POSES} poses, 20 trials: ee_T_camera and world_T_target worst {worst_mm:.3} mm, \
         {worst_deg:.4} deg; target points {worst_pts:.3} mm"
    );
    assert!(worst_mm < CAMERA_TOL_MM && worst_deg < TOL_DEG && worst_pts < CAMERA_TOL_MM);
}

/// A world-fixed camera 1.3 m from the target: its origin moves by 1.3 m
/// times the rotation error on top of the error where it looks.
const FAR_ORIGIN_TOL_MM: f64 = 2.5;

#[test]
fn eye_to_hand_within_1_5mm_and_0_1deg() {
    let (mut worst_mm, mut worst_deg, mut worst_pts, mut worst_target) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for seed in 0..20 {
        let mut rng = Rng::new(1000 + seed);
        let poses = robot_poses(&mut rng, CAMERA_POSES, CAMERA_MAX_ANGLE);
        let samples = eye_to_hand_samples(&mut rng, &poses, &world_t_camera());
        let cal = calibrate_camera(&samples, HandEyeMode::EyeToHand, &HandEyeOptions::default()).unwrap();
        assert_eq!(cal.inliers.len(), CAMERA_POSES);
        let (mm, deg) = err_mm_deg(&cal.camera, &world_t_camera());
        let (tmm, tdeg) = err_mm_deg(&cal.target, &ee_t_target());
        let pts = target_points(poses.iter().map(|a| world_t_camera().inverse().mul(a).mul(&ee_t_target())));
        worst_pts = worst_pts.max(points_err_mm(&cal.camera, &world_t_camera(), &pts));
        worst_mm = worst_mm.max(mm);
        worst_target = worst_target.max(tmm);
        worst_deg = worst_deg.max(deg).max(tdeg);
    }
    println!(
        "eye-to-hand, {CAMERA_POSES} poses, 20 trials: rotation worst {worst_deg:.4} deg, target points \
         {worst_pts:.3} mm, ee_T_target {worst_target:.3} mm, world_T_camera origin {worst_mm:.3} mm"
    );
    assert!(
        worst_deg < TOL_DEG
            && worst_pts < CAMERA_TOL_MM
            && worst_target < CAMERA_TOL_MM
            && worst_mm < FAR_ORIGIN_TOL_MM
    );
}

#[test]
fn refinement_improves_on_the_closed_form() {
    // Over 20 trials of 15 poses, the RMS error of the refined estimate is below the closed form's.
    let opts = HandEyeOptions::default();
    let (mut closed_sq, mut refined_sq) = ((0.0, 0.0), (0.0, 0.0));
    for seed in 0..20 {
        let mut rng = Rng::new(77 + seed);
        let poses = robot_poses(&mut rng, 15, 30.0 * DEG);
        let samples = eye_in_hand_samples(&mut rng, &poses);
        // Eye-in-hand as A X = Y B: A = ee_T_robot, X = world_T_target, Y = ee_T_camera, B = camera_T_target.
        let a: Vec<Transform> = samples.iter().map(|s| s.robot_t_ee.inverse()).collect();
        let b: Vec<Transform> = samples.iter().map(|s| s.camera_t_target).collect();
        let (mut ra, mut rb) = (Vec::new(), Vec::new());
        for i in 0..a.len() {
            for j in 0..i {
                ra.push(a[j].inverse().mul(&a[i]));
                rb.push(b[j].inverse().mul(&b[i]));
            }
        }
        let closed = park_martin(&ra, &rb, &opts).unwrap();
        let full = solve_ax_yb(&a, &b, &opts).unwrap();
        let (c_mm, c_deg) = err_mm_deg(&closed, &world_t_target());
        let (f_mm, f_deg) = err_mm_deg(&full.x, &world_t_target());
        closed_sq = (closed_sq.0 + c_mm * c_mm, closed_sq.1 + c_deg * c_deg);
        refined_sq = (refined_sq.0 + f_mm * f_mm, refined_sq.1 + f_deg * f_deg);
    }
    let r = |v: f64| (v / 20.0).sqrt();
    println!(
        "world_T_target RMS over 20 trials: Park-Martin {:.3} mm {:.4} deg, refined {:.3} mm {:.4} deg",
        r(closed_sq.0),
        r(closed_sq.1),
        r(refined_sq.0),
        r(refined_sq.1)
    );
    assert!(refined_sq.0 < closed_sq.0 && refined_sq.1 < closed_sq.1);
}

#[test]
fn noise_free_data_is_solved_exactly() {
    let mut rng = Rng::new(78);
    let poses = robot_poses(&mut rng, 6, 30.0 * DEG);
    let a: Vec<Transform> = poses.iter().map(|p| p.inverse()).collect();
    let exact: Vec<Transform> = poses.iter().map(|p| p.mul(&ee_t_camera()).inverse().mul(&world_t_target())).collect();
    let s = solve_ax_yb(&a, &exact, &HandEyeOptions::default()).unwrap();
    let (mm, deg) = err_mm_deg(&s.y, &ee_t_camera());
    assert!(mm < 1e-6 && deg < 1e-6 && s.rms_m < 1e-9, "{mm} {deg}");
}

#[test]
fn camera_outliers_are_rejected() {
    let mut rng = Rng::new(5);
    let poses = robot_poses(&mut rng, CAMERA_POSES, CAMERA_MAX_ANGLE);
    let mut samples = eye_in_hand_samples(&mut rng, &poses);
    // A misdetected board (5 cm off) and a flipped one (10 deg).
    samples[3].camera_t_target.pos += Vec3::new(0.05, 0.0, 0.0);
    samples[11].camera_t_target.rot *= calibration::geometry::so3_exp(&Vec3::new(0.0, 10.0 * DEG, 0.0));
    let cal = calibrate_camera(&samples, HandEyeMode::EyeInHand, &HandEyeOptions::default()).unwrap();
    let want: Vec<usize> = (0..CAMERA_POSES).filter(|&i| i != 3 && i != 11).collect();
    assert_eq!(cal.inliers, want);
    assert!(cal.residuals_m[3] > 0.03 && cal.residuals_rad[11] > 8.0 * DEG);
    let (mm, deg) = err_mm_deg(&cal.camera, &ee_t_camera());
    assert!(mm < CAMERA_TOL_MM && deg < TOL_DEG, "{mm} mm {deg} deg");
}

#[test]
fn pure_translations_are_degenerate() {
    let mut rng = Rng::new(6);
    let poses = robot_poses(&mut rng, 10, 0.0);
    let samples = eye_in_hand_samples(&mut rng, &poses);
    match calibrate_camera(&samples, HandEyeMode::EyeInHand, &HandEyeOptions::default()) {
        Err(CalibError::Degenerate(m)) => assert!(m.contains("pure translations"), "{m}"),
        other => panic!("expected a degenerate-input error, got {other:?}"),
    }
    // Rotations of 2 deg only: still refused (below the 5 deg minimum).
    let mut rng = Rng::new(6);
    let poses = robot_poses(&mut rng, 10, 2.0 * DEG);
    let samples = eye_to_hand_samples(&mut rng, &poses, &world_t_camera());
    assert!(matches!(
        calibrate_camera(&samples, HandEyeMode::EyeToHand, &HandEyeOptions::default()),
        Err(CalibError::Degenerate(_))
    ));
}

#[test]
fn rotations_about_one_axis_are_degenerate() {
    let mut rng = Rng::new(8);
    let home = tf([0.5, 0.0, 0.4], [PI, 0.0, 0.0]);
    // Only the last joint turns (rotation about the flange z axis) while the arm translates.
    let poses: Vec<Transform> = (0..10)
        .map(|i| Transform {
            rot: home.rot * calibration::geometry::so3_exp(&Vec3::new(0.0, 0.0, (i as f64 - 5.0) * 12.0 * DEG)),
            pos: home.pos + rng.box3(Vec3::new(0.1, 0.1, 0.1)),
        })
        .collect();
    let samples = eye_in_hand_samples(&mut rng, &poses);
    match calibrate_camera(&samples, HandEyeMode::EyeInHand, &HandEyeOptions::default()) {
        Err(CalibError::Degenerate(m)) => assert!(m.contains("one axis"), "{m}"),
        other => panic!("expected a degenerate-input error, got {other:?}"),
    }
}

#[test]
fn too_few_poses_is_an_error() {
    let mut rng = Rng::new(9);
    let poses = robot_poses(&mut rng, 2, 30.0 * DEG);
    let samples = eye_in_hand_samples(&mut rng, &poses);
    assert_eq!(
        calibrate_camera(&samples, HandEyeMode::EyeInHand, &HandEyeOptions::default()),
        Err(CalibError::TooFew { what: "poses", got: 2, need: 3 })
    );
}

#[test]
fn mispaired_samples_are_inconsistent() {
    let mut rng = Rng::new(10);
    let poses = robot_poses(&mut rng, 12, 30.0 * DEG);
    let mut samples = eye_in_hand_samples(&mut rng, &poses);
    // The camera stream shifted against the robot stream by 5 samples.
    let cams: Vec<Transform> = samples.iter().map(|s| s.camera_t_target).collect();
    for (i, s) in samples.iter_mut().enumerate() {
        s.camera_t_target = cams[(i + 5) % cams.len()];
    }
    let e = calibrate_camera(&samples, HandEyeMode::EyeInHand, &HandEyeOptions::default()).unwrap_err();
    assert!(matches!(e, CalibError::Inconsistent(_) | CalibError::TooManyOutliers { .. }), "{e:?}");
}

fn controller_truth() -> (Transform, Transform) {
    // ee_T_controller: the controller 9 cm past the flange, tilted; robot_T_vr as in the registration tests.
    (tf([0.01, -0.02, 0.09], [0.3, 0.2, -0.9]), tf([1.1, -0.6, -0.7], [0.1, -0.2, 2.3]))
}

fn controller_samples(rng: &mut Rng, n: usize, max_angle: f64) -> Vec<ControllerSample> {
    let (x, y) = controller_truth();
    robot_poses(rng, n, max_angle)
        .into_iter()
        .map(|a| {
            let b = y.inverse().mul(&a).mul(&x);
            ControllerSample { robot_t_ee: a, vr_t_controller: rng.noisy(&b, NOISE_M, NOISE_RAD) }
        })
        .collect()
}

#[test]
fn ee_t_controller_with_known_robot_t_vr() {
    let (x, y) = controller_truth();
    let mut rng = Rng::new(21);
    let mut samples = controller_samples(&mut rng, 30, 30.0 * DEG);
    // Two tracking glitches.
    samples[4].vr_t_controller.pos += Vec3::new(0.0, 0.04, 0.0);
    samples[20].vr_t_controller.rot *= calibration::geometry::so3_exp(&Vec3::new(0.2, 0.0, 0.0));
    let cal = ee_t_controller_known_vr(&samples, &y, 1.0, &HandEyeOptions::default()).unwrap();
    assert_eq!(cal.inliers, (0..30).filter(|&i| i != 4 && i != 20).collect::<Vec<_>>());
    let (mm, deg) = err_mm_deg(&cal.ee_t_controller, &x);
    println!("ee_T_controller, known robot_T_vr, 30 samples (2 outliers): {mm:.3} mm, {deg:.4} deg");
    assert!(mm < TOL_MM && deg < TOL_DEG, "{mm} mm {deg} deg");
    assert!(cal.rms_m < 3.0 * NOISE_M && cal.rms_rad < 3.0 * NOISE_RAD);
    assert_eq!(cal.robot_t_vr, y);
    // One sample is enough when robot_T_vr is known (no motion needed).
    let one = ee_t_controller_known_vr(&samples[..1], &y, 1.0, &HandEyeOptions::default()).unwrap();
    assert!(err_mm_deg(&one.ee_t_controller, &x).0 < 5.0);
    assert!(matches!(
        ee_t_controller_known_vr(&[], &y, 1.0, &HandEyeOptions::default()),
        Err(CalibError::TooFew { .. })
    ));
}

/// Workspace points (robot frame) at which `robot_T_vr` is judged.
fn workspace() -> Vec<Vec3> {
    let mut pts = Vec::new();
    for c in 0..8 {
        let sx = if c & 1 == 0 { -0.3 } else { 0.3 };
        let sy = if c & 2 == 0 { -0.3 } else { 0.3 };
        let sz = if c & 4 == 0 { -0.2 } else { 0.2 };
        pts.push(Vec3::new(0.5 + sx, sy, 0.35 + sz));
    }
    pts
}

/// `|est^-1 * p - truth^-1 * p|` over workspace points: where a robot-frame
/// point lands in the VR frame, mm.
fn workspace_err_mm(est: &Transform, truth: &Transform) -> f64 {
    points_err_mm(&est.inverse(), &truth.inverse(), &workspace())
}

#[test]
fn ee_t_controller_and_robot_t_vr_jointly() {
    let (x, y) = controller_truth();
    let (mut wx, mut wy, mut wws, mut worigin) = ((0.0f64, 0.0f64), 0.0f64, 0.0f64, 0.0f64);
    for seed in 0..10 {
        let mut rng = Rng::new(300 + seed);
        let samples = controller_samples(&mut rng, 200, 30.0 * DEG);
        let cal = ee_t_controller_joint(&samples, 1.0, &HandEyeOptions::default()).unwrap();
        assert_eq!(cal.inliers.len(), 200);
        let ex = err_mm_deg(&cal.ee_t_controller, &x);
        let ey = err_mm_deg(&cal.robot_t_vr, &y);
        wx = (wx.0.max(ex.0), wx.1.max(ex.1));
        wy = wy.max(ey.1);
        worigin = worigin.max(ey.0);
        wws = wws.max(workspace_err_mm(&cal.robot_t_vr, &y));
    }
    println!(
        "AX=YB, 200 samples, 10 trials: ee_T_controller worst {:.3} mm {:.4} deg; robot_T_vr worst {wy:.4} deg, \
         workspace {wws:.3} mm, VR origin {worigin:.3} mm",
        wx.0, wx.1
    );
    assert!(wx.0 < TOL_MM && wx.1 < TOL_DEG && wy < TOL_DEG && wws < TOL_MM && worigin < 2.0 * TOL_MM);
    // A recording with pure translations cannot give both.
    let mut rng = Rng::new(1);
    let samples = controller_samples(&mut rng, 20, 0.0);
    assert!(matches!(ee_t_controller_joint(&samples, 1.0, &HandEyeOptions::default()), Err(CalibError::Degenerate(_))));
}

#[test]
fn vr_scale_scales_tracked_positions() {
    let (x, y) = controller_truth();
    let mut rng = Rng::new(2);
    let s = 1.05;
    let samples: Vec<ControllerSample> = robot_poses(&mut rng, 20, 30.0 * DEG)
        .into_iter()
        .map(|a| {
            // robot_T_controller = robot_T_vr * (R, s t): the tracker reports t.
            let b = y.inverse().mul(&a).mul(&x);
            ControllerSample { robot_t_ee: a, vr_t_controller: Transform { rot: b.rot, pos: b.pos / s } }
        })
        .collect();
    let cal = ee_t_controller_known_vr(&samples, &y, s, &HandEyeOptions::default()).unwrap();
    assert!(err_mm_deg(&cal.ee_t_controller, &x).0 < 1e-6);
    assert!(matches!(
        ee_t_controller_known_vr(&samples, &y, 0.0, &HandEyeOptions::default()),
        Err(CalibError::BadInput(_))
    ));
}

#[test]
fn two_cameras_agree_within_tolerance_and_a_bad_one_does_not() {
    let cam_b_truth = tf([0.2, -1.1, 0.9], [-1.2, 0.1, 0.8]);
    let mut rng = Rng::new(40);
    let poses = robot_poses(&mut rng, CAMERA_POSES, CAMERA_MAX_ANGLE);
    let opts = HandEyeOptions::default();
    let samples_a = eye_to_hand_samples(&mut rng, &poses, &world_t_camera());
    let samples_b = eye_to_hand_samples(&mut rng, &poses, &cam_b_truth);
    let cal_a = calibrate_camera(&samples_a, HandEyeMode::EyeToHand, &opts).unwrap();
    let cal_b = calibrate_camera(&samples_b, HandEyeMode::EyeToHand, &opts).unwrap();
    // New observations of the target by both cameras at once.
    let check = robot_poses(&mut rng, 10, 30.0 * DEG);
    let seen = |rng: &mut Rng, cam: &Transform| -> Vec<Transform> {
        eye_to_hand_samples(rng, &check, cam).iter().map(|s| s.camera_t_target).collect()
    };
    let seen_a = seen(&mut rng, &world_t_camera());
    let seen_b = seen(&mut rng, &cam_b_truth);
    // The default tolerance, 5 mm and 1 deg: each camera's new observation carries its own noise too.
    let tol = ConsistencyTolerance::default();
    let c = camera_consistency(&cal_a.camera, &seen_a, &cal_b.camera, &seen_b, tol).unwrap();
    println!(
        "two cameras: max {:.3} mm, {:.4} deg (tolerance {} mm, {} deg)",
        c.max_m * 1e3,
        c.max_rad.to_degrees(),
        tol.max_m * 1e3,
        tol.max_rad.to_degrees()
    );
    assert!(c.consistent, "{c:?}");
    assert_eq!(c.residuals_m.len(), 10);
    assert!(c.max_m < 0.004 && c.max_rad < 0.5 * DEG);
    // Camera b's extrinsics off by 1 cm, or turned by 2 deg: caught.
    let mut bad = cal_b.camera;
    bad.pos += Vec3::new(0.0, 0.01, 0.0);
    let c = camera_consistency(&cal_a.camera, &seen_a, &bad, &seen_b, tol).unwrap();
    assert!(!c.consistent && c.max_m > 0.008, "{c:?}");
    let mut turned = cal_b.camera;
    turned.rot = calibration::geometry::so3_exp(&Vec3::new(0.0, 0.0, 2.0 * DEG)) * turned.rot;
    let c = camera_consistency(&cal_a.camera, &seen_a, &turned, &seen_b, tol).unwrap();
    assert!(!c.consistent && c.max_rad > 1.5 * DEG, "{c:?}");
    assert!(matches!(
        camera_consistency(&cal_a.camera, &seen_a, &bad, &seen_b[..3], tol),
        Err(CalibError::BadInput(_))
    ));
}
