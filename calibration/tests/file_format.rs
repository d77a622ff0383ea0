//! The calibration file: the shipped example loads, a round trip is exact,
//! and every validation error names its key.

use calibration::{CalibError, CalibrationFile, Camera, Pose, FORMAT_VERSION};

const EXAMPLE: &str = include_str!("../example.toml");

fn sample() -> CalibrationFile {
    CalibrationFile {
        version: FORMAT_VERSION,
        robot_t_vr: Pose { position: [1.1, -0.6, -0.7], quaternion_xyzw: [0.0, 0.0, 0.912764, 0.408487] },
        ee_t_controller: Pose::from_xyz_rpy([0.0, 0.01, 0.09], [0.1, -0.2, 0.3]),
        vr_scale: 1.0 + 1e-9,
        cameras: vec![
            Camera {
                name: "front \"main\"".into(),
                width: 1280,
                height: 720,
                fx: 912.4,
                fy: 911.8,
                cx: 641.2,
                cy: 363.5,
                depth_scale: 0.001,
                world_t_camera: Pose::from_xyz_rpy([1.3, 0.2, 0.7], [2.0, 0.1, -0.3]),
            },
            Camera {
                name: "wrist".into(),
                width: 640,
                height: 480,
                fx: 600.0,
                fy: 600.0,
                cx: 320.0,
                cy: 240.0,
                depth_scale: 1.0 / 4000.0,
                world_t_camera: Pose::IDENTITY,
            },
        ],
    }
}

#[test]
fn the_example_file_loads() {
    let f: CalibrationFile = EXAMPLE.parse().unwrap();
    assert_eq!(f.version, 1);
    assert_eq!(f.vr_scale, 1.0);
    assert_eq!(f.cameras.len(), 2);
    assert_eq!(f.camera("side").unwrap().width, 848);
    assert_eq!(f.ee_t_controller.position, [0.0, 0.0, 0.09]);
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("example.toml");
    assert_eq!(CalibrationFile::load(&path).unwrap(), f);
}

#[test]
fn round_trip_is_exact() {
    let f = sample();
    let text = f.to_string();
    let back: CalibrationFile = text.parse().unwrap_or_else(|e| panic!("{e}\n{text}"));
    assert_eq!(back, f, "{text}");
    // Through a file too.
    let dir = std::env::temp_dir().join(format!("calibration-roundtrip-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("calib.toml");
    f.save(&path).unwrap();
    assert_eq!(CalibrationFile::load(&path).unwrap(), f);
    std::fs::remove_dir_all(&dir).unwrap();
    // The example, rewritten, reads back the same.
    let ex: CalibrationFile = EXAMPLE.parse().unwrap();
    assert_eq!(ex.to_string().parse::<CalibrationFile>().unwrap(), ex);
}

/// Replace the first occurrence of `from` in the example with `to`, load it,
/// and return every problem as `key: message`.
fn problems_after(from: &str, to: &str) -> Vec<String> {
    assert!(EXAMPLE.contains(from), "{from:?} not in the example");
    let text = EXAMPLE.replacen(from, to, 1);
    match text.parse::<CalibrationFile>() {
        Err(CalibError::Invalid(p)) => p.iter().map(|p| p.to_string()).collect(),
        other => panic!("replacing {from:?} by {to:?}: expected validation problems, got {other:?}"),
    }
}

fn assert_one(from: &str, to: &str, expected: &str) {
    let p = problems_after(from, to);
    assert_eq!(p.len(), 1, "{p:?}");
    assert!(p[0].starts_with(expected), "got {:?}, expected it to start with {expected:?}", p[0]);
}

#[test]
fn each_validation_error_names_its_key() {
    let side_q = "quaternion_xyzw = [-0.549098, 0.045758, 0.366065, 0.749929]";
    assert_one(
        side_q,
        "quaternion_xyzw = [0.0, 0.0, 0.0, 1.2]",
        "cameras[1].world_T_camera.quaternion_xyzw: norm 1.2 is not 1",
    );
    assert_one(
        side_q,
        "quaternion_xyzw = [0.0, 0.0, 0.0, 0.0]",
        "cameras[1].world_T_camera.quaternion_xyzw: norm 0 is not 1",
    );
    assert_one(
        side_q,
        "quaternion_xyzw = [0.0, 0.0, 1.0]",
        "cameras[1].world_T_camera.quaternion_xyzw: expected 4 numbers, found 3",
    );
    assert_one(
        side_q,
        "quaternion_xyzw = [0.0, nan, 0.0, 1.0]",
        "cameras[1].world_T_camera.quaternion_xyzw[1]: NaN is not finite",
    );
    assert_one(
        side_q,
        "quaternion_xyzw = [0.0, \"x\", 0.0, 1.0]",
        "cameras[1].world_T_camera.quaternion_xyzw[1]: expected a number, found string",
    );
    assert_one(side_q, "", "cameras[1].world_T_camera.quaternion_xyzw: missing");
    assert_one(
        "position = [1.1, -0.6, -0.7]",
        "position = [1.1, inf, -0.7]",
        "robot_T_vr.position[1]: inf is not finite",
    );
    assert_one(
        "position = [0.0, 0.0, 0.09]",
        "position = \"here\"",
        "ee_T_controller.position: expected an array of 3 numbers, found string",
    );
    assert_one(
        "quaternion_xyzw = [0.0, 0.0, 0.912764, 0.408487]",
        "quaternion_xyzw = [0.0, 0.0, 0.9, 0.9]",
        "robot_T_vr.quaternion_xyzw: norm 1.272792 is not 1",
    );
    assert_one("version = 1", "version = 2", "version: unsupported version 2 (this reader supports 1)");
    assert_one("version = 1", "version = \"1\"", "version: expected an integer, found string");
    assert_one("version = 1", "", "version: missing");
    assert_one("vr_scale = 1.0", "vr_scale = -1.0", "vr_scale: -1 is not positive");
    assert_one("vr_scale = 1.0", "", "vr_scale: missing");
    assert_one("fx = 421.0", "fx = 0.0", "cameras[1].fx: 0 is not positive");
    assert_one("fy = 911.8", "fy = nan", "cameras[0].fy: NaN is not finite");
    assert_one("cx = 641.2", "cx = 1641.2", "cameras[0].cx: 1641.2 is outside the image (0..=width 1280)");
    assert_one("cy = 240.0", "cy = -1.0", "cameras[1].cy: -1 is outside the image (0..=height 480)");
    assert_one("width = 848", "width = 0", "cameras[1].width: 0 is not a positive pixel count");
    assert_one("height = 720", "height = 720.5", "cameras[0].height: expected an integer, found float");
    assert_one(
        "depth_scale = 0.001\n\n[cameras",
        "depth_scale = -0.001\n\n[cameras",
        "cameras[1].depth_scale: -0.001 is not positive",
    );
    assert_one("name = \"side\"", "name = \"front\"", "cameras[1].name: 'front' is also the name of cameras[0]");
    assert_one("name = \"side\"", "name = \"\"", "cameras[1].name: is empty");
    assert_one("name = \"side\"", "", "cameras[1].name: missing");
    assert_one("name = \"side\"", "name = \"side\"\nfocal = 3.0", "cameras[1].focal: unknown key");
    assert_one("vr_scale = 1.0", "vr_scale = 1.0\nscale = 1.0", "scale: unknown key");
    assert_one("[robot_T_vr]\nposition", "[robot_T_vr]\nrpy = [0, 0, 0]\nposition", "robot_T_vr.rpy: unknown key");
    // Several problems at once: all reported.
    let text = EXAMPLE.replacen("version = 1", "version = 3", 1).replacen("fx = 421.0", "fx = -4", 1);
    let Err(CalibError::Invalid(p)) = text.parse::<CalibrationFile>() else { panic!() };
    let keys: Vec<&str> = p.iter().map(|p| p.key.as_str()).collect();
    assert_eq!(keys, ["version", "cameras[1].fx"]);
    // The error's message lists them.
    let e = CalibError::Invalid(p).to_string();
    assert!(e.contains("version: unsupported") && e.contains("cameras[1].fx: -4 is not positive"), "{e}");
}

#[test]
fn integers_are_numbers_and_cameras_are_optional() {
    let text = "version = 1\nvr_scale = 1\n[robot_T_vr]\nposition = [1, 0, 0]\nquaternion_xyzw = [0, 0, 0, 1]\n\
                [ee_T_controller]\nposition = [0, 0, 0]\nquaternion_xyzw = [0, 0, 0, 1]\n";
    let f: CalibrationFile = text.parse().unwrap();
    assert_eq!(f.robot_t_vr.position, [1.0, 0.0, 0.0]);
    assert!(f.cameras.is_empty());
    let missing = "version = 1\nvr_scale = 1\n";
    let Err(CalibError::Invalid(p)) = missing.parse::<CalibrationFile>() else { panic!() };
    let keys: Vec<&str> = p.iter().map(|p| p.key.as_str()).collect();
    assert_eq!(keys, ["robot_T_vr", "ee_T_controller"]);
}

#[test]
fn syntax_and_io_errors() {
    assert!(matches!("version = ".parse::<CalibrationFile>(), Err(CalibError::Syntax(_))));
    match CalibrationFile::load("/nonexistent/calib.toml") {
        Err(CalibError::Io { path, .. }) => assert_eq!(path, "/nonexistent/calib.toml"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn saving_refuses_an_invalid_calibration() {
    let mut f = sample();
    f.cameras[1].world_t_camera.quaternion_xyzw = [0.0, 0.0, 0.0, 2.0];
    f.vr_scale = f64::NAN;
    let path = std::env::temp_dir().join(format!("calibration-invalid-{}.toml", std::process::id()));
    match f.save(&path) {
        Err(CalibError::Invalid(p)) => {
            let keys: Vec<&str> = p.iter().map(|p| p.key.as_str()).collect();
            assert_eq!(keys, ["vr_scale", "cameras[1].world_T_camera.quaternion_xyzw"]);
        }
        other => panic!("{other:?}"),
    }
    assert!(!path.exists());
}

/// Issue 17 item 13: a translation of 1e308 was accepted. Every translation
/// (robot_T_vr, ee_T_controller, each camera's world_T_camera) is bounded by
/// `MAX_TRANSLATION_M`, and the problem names the key and the value.
#[test]
fn translations_beyond_the_bound_name_their_key_and_value() {
    use calibration::pose::MAX_TRANSLATION_M;
    assert_one(
        "position = [1.1, -0.6, -0.7]",
        "position = [1e308, -0.6, -0.7]",
        "robot_T_vr.position[0]: 1e308 m is outside [-10, 10] m",
    );
    assert_one("position = [0.0, 0.0, 0.09]", "position = [0.0, -10.5, 0.09]", "ee_T_controller.position[1]: -10.5 m");
    assert_one(
        "position = [1.3, 0.2, 0.7]",
        "position = [1.3, 0.2, 12]",
        "cameras[0].world_T_camera.position[2]: 12 m is outside",
    );
    // With a bad quaternion as well, both are reported.
    let p = problems_after(
        "position = [1.1, -0.6, -0.7]\nquaternion_xyzw = [0.0, 0.0, 0.912764, 0.408487]",
        "position = [1.1, -0.6, 1e308]\nquaternion_xyzw = [0.0, 0.0, 0.0, 2.0]",
    );
    assert_eq!(p.len(), 2, "{p:?}");
    // At the bound it loads.
    let text =
        EXAMPLE.replacen("position = [1.1, -0.6, -0.7]", &format!("position = [{MAX_TRANSLATION_M:?}, -0.6, -0.7]"), 1);
    text.parse::<CalibrationFile>().expect("a translation of MAX_TRANSLATION_M loads");
}
