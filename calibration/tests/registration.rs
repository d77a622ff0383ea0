//! VR-to-robot registration on synthetic point pairs with known transforms:
//! accuracy at 0.5 mm noise, outlier rejection (RANSAC and threshold),
//! scale, and degenerate input refused with a clear error.

mod common;

use calibration::registration::{register_points, OutlierRejection, RegistrationOptions};
use calibration::{CalibError, Transform, Vec3};
use common::*;

/// The true robot_T_vr: the VR origin about 1.4 m from the robot base, turned.
fn truth() -> Transform {
    tf([1.1, -0.6, -0.7], [0.1, -0.2, 2.3])
}

/// `n` TCP positions in the robot's workspace (a 0.6 x 0.6 x 0.4 m box) and
/// the same points in VR coordinates with Gaussian noise `sigma` per axis.
fn pairs(rng: &mut Rng, n: usize, t: &Transform, scale: f64, sigma: f64) -> (Vec<Vec3>, Vec<Vec3>) {
    let robot: Vec<Vec3> = (0..n).map(|_| Vec3::new(0.5, 0.0, 0.35) + rng.box3(Vec3::new(0.3, 0.3, 0.2))).collect();
    let vr: Vec<Vec3> = robot.iter().map(|q| t.rot.transpose() * (q - t.pos) / scale + rng.gauss3(sigma)).collect();
    (vr, robot)
}

/// Largest mapping error over the workspace corners and centre, mm.
fn workspace_error_mm(reg: &calibration::Registration, t: &Transform, scale: f64) -> f64 {
    let mut worst: f64 = 0.0;
    for c in 0..9 {
        let q = if c == 8 {
            Vec3::new(0.5, 0.0, 0.35)
        } else {
            Vec3::new(0.5, 0.0, 0.35)
                + Vec3::new(
                    if c & 1 == 0 { -0.3 } else { 0.3 },
                    if c & 2 == 0 { -0.3 } else { 0.3 },
                    if c & 4 == 0 { -0.2 } else { 0.2 },
                )
        };
        let p_vr = t.rot.transpose() * (q - t.pos) / scale;
        worst = worst.max((reg.map(&p_vr) - q).norm() * 1e3);
    }
    worst
}

/// The origin of the VR frame is 1.4 m from the workspace, so an angular
/// error `e` moves `robot_T_vr.position` by up to 1.4 m * e on top of the
/// workspace error: its bound is that lever arm at the 0.1 deg tolerance.
const ORIGIN_TOL_MM: f64 = 3.0;

#[test]
fn recovers_the_transform_within_1mm_and_0_1deg_at_0_5mm_noise() {
    let t = truth();
    let (mut worst_mm, mut worst_deg, mut worst_ws) = (0.0f64, 0.0f64, 0.0f64);
    let (mut sum_deg, mut sum_ws) = (0.0, 0.0);
    for seed in 0..50 {
        let mut rng = Rng::new(seed);
        let (vr, robot) = pairs(&mut rng, 20, &t, 1.0, NOISE_M);
        let reg = register_points(&vr, &robot, &RegistrationOptions::default()).unwrap();
        assert_eq!(reg.scale, 1.0);
        assert_eq!(reg.inliers, (0..20).collect::<Vec<_>>(), "seed {seed}: no pair is an outlier");
        assert_eq!(reg.residuals_m.len(), 20);
        // RMS residual of a rigid fit of 20 pairs: about sqrt(3 (n - 2) / n) sigma.
        assert!(reg.rms_m > 0.5 * NOISE_M && reg.rms_m < 2.5 * NOISE_M, "seed {seed}: rms {}", reg.rms_m);
        let (mm, deg) = err_mm_deg(&reg.robot_t_vr, &t);
        worst_mm = worst_mm.max(mm);
        worst_deg = worst_deg.max(deg);
        let ws = workspace_error_mm(&reg, &t, 1.0);
        worst_ws = worst_ws.max(ws);
        sum_deg += deg;
        sum_ws += ws;
    }
    println!(
        "registration, 20 pairs, 0.5 mm noise, 50 trials: rotation worst {worst_deg:.4} deg (mean {:.4}), \
         workspace points worst {worst_ws:.3} mm (mean {:.3}), robot_T_vr.position worst {worst_mm:.3} mm",
        sum_deg / 50.0,
        sum_ws / 50.0
    );
    assert!(worst_deg < TOL_DEG && worst_ws < TOL_MM && worst_mm < ORIGIN_TOL_MM);
}

#[test]
fn exact_data_is_fit_exactly() {
    let t = truth();
    let mut rng = Rng::new(7);
    let (vr, robot) = pairs(&mut rng, 6, &t, 1.0, 0.0);
    let reg = register_points(&vr, &robot, &RegistrationOptions::default()).unwrap();
    let (mm, deg) = err_mm_deg(&reg.robot_t_vr, &t);
    assert!(mm < 1e-9 && deg < 1e-9 && reg.rms_m < 1e-12);
}

#[test]
fn outliers_are_rejected_by_ransac_and_by_threshold() {
    let t = truth();
    for seed in 0..10 {
        let mut rng = Rng::new(100 + seed);
        let (mut vr, robot) = pairs(&mut rng, 20, &t, 1.0, NOISE_M);
        // Three gross errors: the controller was not at the TCP (3, 8, 20 cm off).
        let bad = [2usize, 9, 15];
        for (k, &i) in bad.iter().enumerate() {
            vr[i] += rng.axis() * [0.03, 0.08, 0.2][k];
        }
        let good: Vec<usize> = (0..20).filter(|i| !bad.contains(i)).collect();
        for outliers in [
            OutlierRejection::Ransac { threshold_m: 0.005, max_iterations: 2000, seed: 3 },
            OutlierRejection::Threshold { max_residual_m: 0.005 },
        ] {
            let opts = RegistrationOptions { outliers, ..Default::default() };
            let reg = register_points(&vr, &robot, &opts).unwrap();
            assert_eq!(reg.inliers, good, "seed {seed}, {outliers:?}");
            for &i in &bad {
                assert!(reg.residuals_m[i] > 0.02, "outlier {i} has residual {}", reg.residuals_m[i]);
            }
            let (_, deg) = err_mm_deg(&reg.robot_t_vr, &t);
            let ws = workspace_error_mm(&reg, &t, 1.0);
            assert!(ws < TOL_MM && deg < TOL_DEG, "seed {seed}, {outliers:?}: {ws} mm {deg} deg");
        }
        // Without rejection the same data gives a wrong answer, which the residuals show.
        let none = RegistrationOptions { outliers: OutlierRejection::None, ..Default::default() };
        let reg = register_points(&vr, &robot, &none).unwrap();
        assert_eq!(reg.inliers.len(), 20);
        assert!(reg.rms_m > 0.01, "rms {}", reg.rms_m);
    }
}

#[test]
fn ransac_with_random_sampling_on_many_pairs() {
    let t = truth();
    let mut rng = Rng::new(5);
    let (mut vr, robot) = pairs(&mut rng, 200, &t, 1.0, NOISE_M);
    for i in (0..200).step_by(5) {
        vr[i] += rng.axis() * 0.1; // 20 % outliers
    }
    let reg = register_points(&vr, &robot, &RegistrationOptions::default()).unwrap();
    assert_eq!(reg.inliers.len(), 160);
    assert!(reg.inliers.iter().all(|i| i % 5 != 0));
    let (mm, deg) = err_mm_deg(&reg.robot_t_vr, &t);
    assert!(mm < TOL_MM && deg < TOL_DEG && workspace_error_mm(&reg, &t, 1.0) < TOL_MM, "{mm} mm {deg} deg");
}

#[test]
fn scale_is_estimated_only_when_allowed() {
    let t = truth();
    let mut rng = Rng::new(11);
    let (vr, robot) = pairs(&mut rng, 20, &t, 1.02, NOISE_M);
    let opts = RegistrationOptions { allow_scale: true, ..Default::default() };
    let reg = register_points(&vr, &robot, &opts).unwrap();
    assert!((reg.scale - 1.02).abs() < 2e-3, "scale {}", reg.scale);
    let (mm, deg) = err_mm_deg(&reg.robot_t_vr, &t);
    assert!(mm < ORIGIN_TOL_MM && deg < TOL_DEG, "{mm} mm {deg} deg");
    assert!(workspace_error_mm(&reg, &t, 1.02) < TOL_MM);
    // A rigid fit of the same data: scale 1 and residuals that show the mismatch.
    let rigid = RegistrationOptions { outliers: OutlierRejection::None, ..Default::default() };
    let reg = register_points(&vr, &robot, &rigid).unwrap();
    assert_eq!(reg.scale, 1.0);
    assert!(reg.rms_m > 2e-3, "rms {}", reg.rms_m);
}

#[test]
fn too_few_pairs_is_an_error() {
    let v = vec![Vec3::new(0.0, 0.0, 0.0), Vec3::new(0.1, 0.0, 0.0)];
    let e = register_points(&v, &v, &RegistrationOptions::default()).unwrap_err();
    assert_eq!(e, CalibError::TooFew { what: "point pairs", got: 2, need: 3 });
    assert!(e.to_string().contains("got 2, need at least 3"), "{e}");
}

#[test]
fn collinear_points_are_an_error_not_a_guess() {
    let t = truth();
    let mut rng = Rng::new(3);
    // Ten TCP positions along one line (noise 0.5 mm).
    let robot: Vec<Vec3> = (0..10).map(|i| Vec3::new(0.3 + 0.05 * i as f64, 0.1, 0.3 + 0.02 * i as f64)).collect();
    let vr: Vec<Vec3> = robot.iter().map(|q| t.rot.transpose() * (q - t.pos) + rng.gauss3(NOISE_M)).collect();
    for outliers in [
        OutlierRejection::None,
        OutlierRejection::Threshold { max_residual_m: 0.01 },
        OutlierRejection::Ransac { threshold_m: 0.01, max_iterations: 500, seed: 1 },
    ] {
        let opts = RegistrationOptions { outliers, ..Default::default() };
        match register_points(&vr, &robot, &opts) {
            Err(CalibError::Degenerate(m)) => assert!(m.contains("collinear"), "{m}"),
            other => panic!("{outliers:?}: expected a degenerate-input error, got {other:?}"),
        }
    }
    // All points at one place.
    let same = vec![Vec3::new(0.1, 0.2, 0.3); 5];
    assert!(matches!(register_points(&same, &same, &RegistrationOptions::default()), Err(CalibError::Degenerate(_))));
}

#[test]
fn mostly_outliers_is_an_error() {
    let t = truth();
    let mut rng = Rng::new(9);
    let (mut vr, robot) = pairs(&mut rng, 10, &t, 1.0, NOISE_M);
    for p in vr.iter_mut().skip(4) {
        *p += rng.axis() * 0.2;
    }
    match register_points(&vr, &robot, &RegistrationOptions::default()) {
        Err(CalibError::TooManyOutliers { total: 10, need: 5, .. }) => {}
        other => panic!("expected too many outliers, got {other:?}"),
    }
}

#[test]
fn non_finite_and_mismatched_input_are_errors() {
    let mut v = vec![Vec3::new(0.0, 0.0, 0.0), Vec3::new(0.1, 0.0, 0.0), Vec3::new(0.0, 0.1, 0.0)];
    assert!(matches!(register_points(&v, &v[..2], &RegistrationOptions::default()), Err(CalibError::BadInput(_))));
    let w = v.clone();
    v[1].y = f64::NAN;
    match register_points(&v, &w, &RegistrationOptions::default()) {
        Err(CalibError::BadInput(m)) => assert!(m.contains("pair 1"), "{m}"),
        other => panic!("{other:?}"),
    }
}
