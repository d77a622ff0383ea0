//! The `teleop calibrate` contract, checked on the built binary:
//!
//! * `teleop calibrate vr --pairs FILE [--scale]` reads `{"vr": [x,y,z], "robot": [x,y,z]}`
//!   lines and prints exactly `{"robot_T_vr": {"position", "quaternion_xyzw"}, "scale",
//!   "rms_m", "inliers", "residuals_m"}`;
//! * `teleop calibrate controller --samples FILE` prints `{"ee_T_controller", "robot_T_vr",
//!   "rms_m", "rms_rad"}`;
//! * `teleop calibrate camera --samples FILE --mode eye-in-hand|eye-to-hand` prints
//!   `{"mode", "ee_T_camera" | "world_T_camera", "rms_m", "rms_rad", "samples"}`;
//! * `teleop calibrate consistency --a FILE --b FILE` and `teleop calibrate check FILE`;
//! * bad lines (non-number, missing field, bad JSON, bad quaternion) and degenerate data
//!   give exit code 2 and a message naming `FILE:LINE` and the field.

use calibration::geometry::so3_exp;
use calibration::{CalibrationFile, Pose, Transform, Vec3};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

fn teleop(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_teleop")).args(args).output().expect("cannot run teleop")
}

/// Run `teleop calibrate ARGS`, expect success and one JSON object on stdout.
fn calibrate(args: &[&str]) -> Value {
    let mut all = vec!["calibrate"];
    all.extend_from_slice(args);
    let out = teleop(&all);
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(
        out.status.success(),
        "teleop {all:?} failed ({:?}): {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(stdout.lines().count(), 1, "{stdout}");
    let v: Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("not JSON ({e}): {stdout}"));
    assert!(v.is_object());
    v
}

/// Run `teleop calibrate ARGS`, expect exit code `code`, and a stderr that contains every needle.
fn calibrate_fails(args: &[&str], code: i32, needles: &[&str]) -> Output {
    let mut all = vec!["calibrate"];
    all.extend_from_slice(args);
    let out = teleop(&all);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "teleop {all:?}: {stderr}");
    for n in needles {
        assert!(stderr.contains(n), "teleop {all:?}: stderr {stderr:?} does not mention {n:?}");
    }
    out
}

/// A file under the temp dir, removed when dropped.
struct TempFile(PathBuf);

impl std::ops::Deref for TempFile {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        std::fs::remove_file(&self.0).ok();
    }
}

/// A fresh file under the temp dir with `text` in it.
fn temp_file(text: &str) -> TempFile {
    static N: AtomicUsize = AtomicUsize::new(0);
    let p = std::env::temp_dir().join(format!(
        "teleop-cli-calibrate-{}-{}.jsonl",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::write(&p, text).unwrap();
    TempFile(p)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn keys(v: &Value) -> Vec<&str> {
    let mut k: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    k.sort_unstable();
    k
}

fn numbers(v: &Value) -> Vec<f64> {
    v.as_array().unwrap_or_else(|| panic!("not an array: {v}")).iter().map(|x| x.as_f64().unwrap()).collect()
}

fn transform_of(v: &Value) -> Transform {
    assert_eq!(keys(v), ["position", "quaternion_xyzw"], "{v}");
    let p = numbers(&v["position"]);
    let q = numbers(&v["quaternion_xyzw"]);
    Pose { position: [p[0], p[1], p[2]], quaternion_xyzw: [q[0], q[1], q[2], q[3]] }.to_transform()
}

fn pose_value(t: &Transform) -> Value {
    let p = Pose::from_transform(t);
    json!({"position": p.position, "quaternion_xyzw": p.quaternion_xyzw})
}

fn tf(pos: [f64; 3], rotvec: [f64; 3]) -> Transform {
    Transform { rot: so3_exp(&Vec3::from(rotvec)), pos: Vec3::from(pos) }
}

fn close(a: &Transform, b: &Transform, tol_m: f64, tol_rad: f64) -> bool {
    (a.pos - b.pos).norm() < tol_m && calibration::geometry::rotation_angle(&(a.rot.transpose() * b.rot)) < tol_rad
}

fn robot_t_vr() -> Transform {
    tf([1.1, -0.6, -0.7], [0.1, -0.2, 2.3])
}

/// Exact point pairs (TCP positions spread over the workspace); pair `bad`
/// moved 10 cm in VR when given.
fn pairs_text(n: usize, bad: Option<usize>, scale: f64) -> String {
    let t = robot_t_vr();
    let mut out = String::new();
    for i in 0..n {
        let f = i as f64;
        let q = Vec3::new(0.3 + 0.05 * f, 0.25 * (1.3 * f).sin(), 0.3 + 0.15 * (0.7 * f).cos());
        let mut p = t.rot.transpose() * (q - t.pos) / scale;
        if bad == Some(i) {
            p.x += 0.1;
        }
        out += &format!("{}\n", json!({"vr": [p.x, p.y, p.z], "robot": [q.x, q.y, q.z]}));
    }
    out
}

/// Gripper poses with rotations about varied axes.
fn robot_poses(n: usize) -> Vec<Transform> {
    (0..n)
        .map(|i| {
            let f = i as f64;
            let axis = Vec3::new((1.7 * f).sin(), (2.3 * f + 1.0).cos(), (0.9 * f).sin() + 0.3).normalize();
            let home = tf([0.5, 0.0, 0.4], [std::f64::consts::PI, 0.0, 0.0]);
            Transform {
                rot: home.rot * so3_exp(&(axis * 0.6 * (1.1 * f + 0.5).sin())),
                pos: home.pos + Vec3::new(0.1 * (0.8 * f).sin(), 0.1 * (1.9 * f).cos(), 0.08 * (0.5 * f).sin()),
            }
        })
        .collect()
}

#[test]
fn vr_prints_exactly_the_contract_fields() {
    let file = temp_file(&pairs_text(8, Some(5), 1.0));
    let v = calibrate(&["vr", "--pairs", s(&file)]);
    assert_eq!(keys(&v), ["inliers", "residuals_m", "rms_m", "robot_T_vr", "scale"], "{v}");
    assert!(close(&transform_of(&v["robot_T_vr"]), &robot_t_vr(), 1e-9, 1e-9), "{v}");
    assert_eq!(v["scale"].as_f64(), Some(1.0));
    assert!(v["rms_m"].as_f64().unwrap() < 1e-9);
    let inliers: Vec<u64> = v["inliers"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
    assert_eq!(inliers, [0, 1, 2, 3, 4, 6, 7]);
    let res = numbers(&v["residuals_m"]);
    assert_eq!(res.len(), 8);
    assert!((res[5] - 0.1).abs() < 1e-9 && res[0] < 1e-9, "{res:?}");
    // The quaternion is unit with w >= 0.
    let q = numbers(&v["robot_T_vr"]["quaternion_xyzw"]);
    assert!((q.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-12 && q[3] >= 0.0);
    // Threshold rejection finds the same outlier; with no rejection, every pair is an inlier.
    let v = calibrate(&["vr", "--pairs", s(&file), "--outliers", "threshold", "--threshold", "0.005"]);
    assert_eq!(v["inliers"].as_array().unwrap().len(), 7);
    let v = calibrate(&["vr", "--pairs", s(&file), "--outliers", "none"]);
    assert_eq!(v["inliers"].as_array().unwrap().len(), 8);
    assert!(v["rms_m"].as_f64().unwrap() > 0.01);
}

#[test]
fn vr_scale_only_with_the_flag() {
    let file = temp_file(&pairs_text(8, None, 1.05));
    let v = calibrate(&["vr", "--pairs", s(&file), "--scale"]);
    assert!((v["scale"].as_f64().unwrap() - 1.05).abs() < 1e-9, "{v}");
    assert!(close(&transform_of(&v["robot_T_vr"]), &robot_t_vr(), 1e-9, 1e-9));
    let v = calibrate(&["vr", "--pairs", s(&file), "--outliers", "none"]);
    assert_eq!(v["scale"].as_f64(), Some(1.0));
}

#[test]
fn vr_bad_lines_exit_2_and_name_the_line() {
    let good = pairs_text(4, None, 1.0);
    let lines: Vec<&str> = good.lines().collect();
    let with = |k: usize, bad: &str| {
        let mut l = lines.clone();
        l[k] = bad;
        temp_file(&(l.join("\n") + "\n"))
    };
    // Line 3 holds a string where a number belongs.
    let f = with(2, r#"{"vr": [0.1, "abc", 0.2], "robot": [0.3, 0.1, 0.2]}"#);
    let out = calibrate_fails(&["vr", "--pairs", s(&f)], 2, &[&format!("{}:3", s(&f)), "vr[1]", "is not a number"]);
    assert!(out.stdout.is_empty());
    // Line 2 lacks "robot".
    let f = with(1, r#"{"vr": [0.1, 0.0, 0.2]}"#);
    calibrate_fails(&["vr", "--pairs", s(&f)], 2, &[&format!("{}:2", s(&f)), "missing field \"robot\""]);
    // Line 4 lacks "vr".
    let f = with(3, r#"{"robot": [0.1, 0.0, 0.2]}"#);
    calibrate_fails(&["vr", "--pairs", s(&f)], 2, &[&format!("{}:4", s(&f)), "missing field \"vr\""]);
    // Not JSON, a wrong count, not an object, null.
    let f = with(0, r#"{"vr": [0.1, 0.0, 0.2], "robot": [0.3, 0.1"#);
    calibrate_fails(&["vr", "--pairs", s(&f)], 2, &[&format!("{}:1", s(&f)), "not valid JSON"]);
    let f = with(1, r#"{"vr": [0.1, 0.0], "robot": [0.3, 0.1, 0.2]}"#);
    calibrate_fails(&["vr", "--pairs", s(&f)], 2, &[&format!("{}:2", s(&f)), "vr: expected 3 numbers, found 2"]);
    let f = with(1, "[1, 2, 3]");
    calibrate_fails(&["vr", "--pairs", s(&f)], 2, &[&format!("{}:2", s(&f)), "expected a JSON object"]);
    let f = with(2, r#"{"vr": [0.1, null, 0.2], "robot": [0.3, 0.1, 0.2]}"#);
    calibrate_fails(&["vr", "--pairs", s(&f)], 2, &[&format!("{}:3", s(&f)), "vr[1]: null is not a number"]);
    // Blank lines and comments are skipped, and line numbers still count them.
    let f = temp_file(&format!("# header\n\n{}{}", lines[0], "\n{\"vr\": [true, 0, 0], \"robot\": [0, 0, 0]}\n"));
    calibrate_fails(&["vr", "--pairs", s(&f)], 2, &[&format!("{}:4", s(&f)), "vr[0]: true is not a number"]);
}

#[test]
fn vr_degenerate_input_exits_2_with_the_reason() {
    let line = |p: [f64; 3]| format!("{}\n", json!({"vr": p, "robot": p}));
    let collinear: String = (0..6).map(|i| line([0.1 * i as f64, 0.05 * i as f64, 0.3])).collect();
    let f = temp_file(&collinear);
    calibrate_fails(&["vr", "--pairs", s(&f)], 2, &["degenerate input", "collinear"]);
    let f = temp_file(&(line([0.0, 0.0, 0.0]) + &line([0.3, 0.0, 0.0])));
    calibrate_fails(&["vr", "--pairs", s(&f)], 2, &["too few point pairs: got 2, need at least 3"]);
    let f = temp_file("");
    calibrate_fails(&["vr", "--pairs", s(&f)], 2, &["too few point pairs: got 0"]);
    calibrate_fails(&["vr", "--pairs", "/nonexistent/pairs.jsonl"], 2, &["/nonexistent/pairs.jsonl", "cannot read"]);
    let f = temp_file(&pairs_text(5, None, 1.0));
    calibrate_fails(&["vr", "--pairs", s(&f), "--threshold=-1"], 2, &["--threshold: -1 is not a positive number"]);
}

#[test]
fn vr_update_writes_a_valid_calibration_file() {
    let pairs = temp_file(&pairs_text(6, None, 1.0));
    let calib = std::env::temp_dir().join(format!("teleop-cli-calibrate-{}-update.toml", std::process::id()));
    std::fs::remove_file(&calib).ok();
    calibrate(&["vr", "--pairs", s(&pairs), "--update", s(&calib)]);
    let f = CalibrationFile::load(&calib).unwrap();
    assert!(close(&f.robot_t_vr.to_transform(), &robot_t_vr(), 1e-9, 1e-9));
    assert_eq!(f.vr_scale, 1.0);
    let v = calibrate(&["check", s(&calib)]);
    assert_eq!(v["valid"], json!(true));
    std::fs::remove_file(calib).ok();
}

fn controller_truth() -> Transform {
    tf([0.01, -0.02, 0.09], [0.3, 0.2, -0.9])
}

fn controller_text(n: usize) -> String {
    let (x, y) = (controller_truth(), robot_t_vr());
    robot_poses(n)
        .iter()
        .map(|a| {
            let b = y.inverse().mul(a).mul(&x);
            format!("{}\n", json!({"robot_T_ee": pose_value(a), "vr_T_controller": pose_value(&b)}))
        })
        .collect()
}

#[test]
fn controller_prints_the_contract_fields() {
    let f = temp_file(&controller_text(12));
    // Jointly (AX = YB).
    let v = calibrate(&["controller", "--samples", s(&f)]);
    assert_eq!(keys(&v), ["ee_T_controller", "rms_m", "rms_rad", "robot_T_vr"], "{v}");
    assert!(close(&transform_of(&v["ee_T_controller"]), &controller_truth(), 1e-6, 1e-6), "{v}");
    assert!(close(&transform_of(&v["robot_T_vr"]), &robot_t_vr(), 1e-6, 1e-6), "{v}");
    assert!(v["rms_m"].as_f64().unwrap() < 1e-6 && v["rms_rad"].as_f64().unwrap() < 1e-6);
    // With robot_T_vr given.
    let y = Pose::from_transform(&robot_t_vr());
    let arg: Vec<String> = y.position.iter().chain(&y.quaternion_xyzw).map(|x| format!("{x:?}")).collect();
    let v = calibrate(&["controller", "--samples", s(&f), "--robot-t-vr", &arg.join(",")]);
    assert!(close(&transform_of(&v["ee_T_controller"]), &controller_truth(), 1e-9, 1e-9), "{v}");
    assert!(close(&transform_of(&v["robot_T_vr"]), &robot_t_vr(), 1e-9, 1e-9), "{v}");
    calibrate_fails(&["controller", "--samples", s(&f), "--robot-t-vr", "1,2,3"], 2, &["--robot-t-vr", "7 numbers"]);
}

#[test]
fn controller_bad_lines_and_pure_translations() {
    let text = controller_text(6);
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[2] = lines[2].replace("\"vr_T_controller\"", "\"vr_T_ctrl\"");
    let f = temp_file(&(lines.join("\n") + "\n"));
    calibrate_fails(
        &["controller", "--samples", s(&f)],
        2,
        &[&format!("{}:3", s(&f)), "missing field \"vr_T_controller\""],
    );
    let bad_q = json!({"robot_T_ee": {"position": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1.2]},
                       "vr_T_controller": {"position": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]}});
    let f = temp_file(&format!("{}\n{bad_q}\n", text.lines().next().unwrap()));
    calibrate_fails(
        &["controller", "--samples", s(&f)],
        2,
        &[&format!("{}:2", s(&f)), "robot_T_ee.quaternion_xyzw: norm 1.2 is not 1"],
    );
    let no_pos = json!({"robot_T_ee": {"quaternion_xyzw": [0, 0, 0, 1]}, "vr_T_controller": {"position": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]}});
    let f = temp_file(&format!("{no_pos}\n"));
    calibrate_fails(
        &["controller", "--samples", s(&f)],
        2,
        &[&format!("{}:1", s(&f)), "missing field \"robot_T_ee.position\""],
    );
    // The robot only translates: the joint problem is degenerate.
    let (x, y) = (controller_truth(), robot_t_vr());
    let translations: String = (0..8)
        .map(|i| {
            let a = tf([0.4 + 0.02 * i as f64, 0.1 * (i as f64).sin(), 0.4], [std::f64::consts::PI, 0.0, 0.0]);
            let b = y.inverse().mul(&a).mul(&x);
            format!("{}\n", json!({"robot_T_ee": pose_value(&a), "vr_T_controller": pose_value(&b)}))
        })
        .collect();
    let f = temp_file(&translations);
    calibrate_fails(&["controller", "--samples", s(&f)], 2, &["degenerate input", "pure translations"]);
}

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

#[test]
fn camera_eye_in_hand_and_eye_to_hand() {
    let poses = robot_poses(12);
    let in_hand: String = poses
        .iter()
        .map(|a| {
            let c = a.mul(&ee_t_camera()).inverse().mul(&world_t_target());
            format!("{}\n", json!({"robot_T_ee": pose_value(a), "camera_T_target": pose_value(&c)}))
        })
        .collect();
    let f = temp_file(&in_hand);
    let v = calibrate(&["camera", "--samples", s(&f), "--mode", "eye-in-hand"]);
    assert_eq!(keys(&v), ["ee_T_camera", "mode", "rms_m", "rms_rad", "samples"], "{v}");
    assert_eq!(v["mode"], json!("eye-in-hand"));
    assert_eq!(v["samples"], json!(12));
    assert!(close(&transform_of(&v["ee_T_camera"]), &ee_t_camera(), 1e-6, 1e-6), "{v}");
    // eye-in-hand is the default.
    assert_eq!(calibrate(&["camera", "--samples", s(&f)])["mode"], json!("eye-in-hand"));

    let to_hand: String = poses
        .iter()
        .map(|a| {
            let c = world_t_camera().inverse().mul(a).mul(&ee_t_target());
            format!("{}\n", json!({"robot_T_ee": pose_value(a), "camera_T_target": pose_value(&c)}))
        })
        .collect();
    let f = temp_file(&to_hand);
    let v = calibrate(&["camera", "--samples", s(&f), "--mode", "eye-to-hand"]);
    assert_eq!(keys(&v), ["mode", "rms_m", "rms_rad", "samples", "world_T_camera"], "{v}");
    assert_eq!(v["mode"], json!("eye-to-hand"));
    assert!(close(&transform_of(&v["world_T_camera"]), &world_t_camera(), 1e-6, 1e-6), "{v}");

    calibrate_fails(&["camera", "--samples", s(&f), "--mode", "on-the-wall"], 2, &["--mode", "on-the-wall"]);
    let two: String = to_hand.lines().take(2).map(|l| format!("{l}\n")).collect();
    let f = temp_file(&two);
    calibrate_fails(&["camera", "--samples", s(&f)], 2, &["too few poses: got 2, need at least 3"]);
    let f =
        temp_file(r#"{"robot_T_ee": {"position": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]}, "camera_T_target": 5}"#);
    calibrate_fails(
        &["camera", "--samples", s(&f)],
        2,
        &[&format!("{}:1", s(&f)), "camera_T_target: expected an object"],
    );
}

#[test]
fn consistency_and_check() {
    let a: String = robot_poses(5).iter().map(|p| format!("{}\n", json!({"world_T_target": pose_value(p)}))).collect();
    let b_ok: String = robot_poses(5)
        .iter()
        .map(|p| {
            let mut q = *p;
            q.pos.x += 0.001;
            format!("{}\n", pose_value(&q))
        })
        .collect();
    let b_bad: String = robot_poses(5)
        .iter()
        .map(|p| {
            let mut q = *p;
            q.pos.z += 0.02;
            format!("{}\n", json!({"world_T_target": pose_value(&q)}))
        })
        .collect();
    let (fa, fb, fbad) = (temp_file(&a), temp_file(&b_ok), temp_file(&b_bad));
    let v = calibrate(&["consistency", "--a", s(&fa), "--b", s(&fb)]);
    assert_eq!(
        keys(&v),
        ["consistent", "max_m", "max_rad", "rms_m", "rms_rad", "samples", "tolerance_m", "tolerance_rad"],
        "{v}"
    );
    assert_eq!(v["consistent"], json!(true));
    assert!((v["max_m"].as_f64().unwrap() - 0.001).abs() < 1e-9);
    let out = calibrate_fails(&["consistency", "--a", s(&fa), "--b", s(&fbad)], 1, &["disagree", "20.00 mm"]);
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["consistent"], json!(false));
    let short = temp_file(&a.lines().take(3).map(|l| format!("{l}\n")).collect::<String>());
    calibrate_fails(&["consistency", "--a", s(&fa), "--b", s(&short)], 2, &["must pair up"]);

    let example = concat!(env!("CARGO_MANIFEST_DIR"), "/../../calibration/example.toml");
    let v = calibrate(&["check", example]);
    assert_eq!(v["cameras"], json!(["front", "side"]));
    let text = std::fs::read_to_string(example).unwrap();
    let broken = text
        .replacen("quaternion_xyzw = [-0.549098, 0.045758, 0.366065, 0.749929]", "quaternion_xyzw = [0, 0, 0, 1.2]", 1)
        .replacen("fx = 912.4", "fx = -1", 1);
    let f = temp_file(&broken);
    calibrate_fails(
        &["check", s(&f)],
        2,
        &[
            "2 problem(s)",
            "cameras[0].fx: -1 is not positive",
            "cameras[1].world_T_camera.quaternion_xyzw: norm 1.2 is not 1",
        ],
    );
}
