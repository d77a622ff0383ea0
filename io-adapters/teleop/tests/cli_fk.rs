//! The `teleop fk` contract, checked on the built binary:
//! `teleop fk (--robot fr3|panda | --urdf PATH) [--base LINK] --tip LINK --q Q1,Q2,...`
//! prints one JSON object `{"tip", "joint_names", "position_m", "quaternion_xyzw"}`
//! (plus `"jacobian"`, 6 rows `vx vy vz wx wy wz` of one value per joint, with
//! `--jacobian`); `--q-file FILE` prints one object per line of the file; bad
//! input is a clear error with exit code 2.

use serde_json::Value;
use std::f64::consts::PI;
use std::path::PathBuf;
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The FR3 "ready" pose.
const READY: [f64; 7] = [0.0, -PI / 4.0, 0.0, -3.0 * PI / 4.0, 0.0, PI / 2.0, PI / 4.0];

fn teleop(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_teleop")).args(args).output().expect("cannot run teleop")
}

/// Run `teleop fk ARGS`, expect success, and parse each stdout line as a JSON object.
fn fk(args: &[&str]) -> Vec<Value> {
    let mut all = vec!["fk"];
    all.extend_from_slice(args);
    let out = teleop(&all);
    let stdout = String::from_utf8(out.stdout).unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "teleop {all:?} failed ({:?}): {stderr}", out.status.code());
    assert!(stdout.ends_with('\n'), "{stdout:?}");
    stdout
        .lines()
        .map(|l| {
            let v: Value = serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}"));
            assert!(v.is_object(), "{l}");
            v
        })
        .collect()
}

/// Run `teleop fk ARGS`, expect exit code 2, nothing on stdout, and a message
/// on stderr that contains every one of `needles`.
fn fk_fails(args: &[&str], needles: &[&str]) {
    let mut all = vec!["fk"];
    all.extend_from_slice(args);
    let out = teleop(&all);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "teleop {all:?}: {stderr}");
    assert!(out.stdout.is_empty(), "teleop {all:?} printed {:?}", String::from_utf8_lossy(&out.stdout));
    for n in needles {
        assert!(stderr.contains(n), "teleop {all:?}: stderr {stderr:?} does not mention {n:?}");
    }
}

fn q_arg(q: &[f64]) -> String {
    q.iter().map(|v| format!("{v:?}")).collect::<Vec<_>>().join(",")
}

fn numbers(v: &Value, key: &str) -> Vec<f64> {
    let a = v[key].as_array().unwrap_or_else(|| panic!("{key} is not an array: {v}"));
    a.iter().map(|x| x.as_f64().unwrap_or_else(|| panic!("{key} holds a non-number: {v}"))).collect()
}

fn position(v: &Value) -> [f64; 3] {
    let p = numbers(v, "position_m");
    assert_eq!(p.len(), 3, "{v}");
    [p[0], p[1], p[2]]
}

fn quaternion(v: &Value) -> [f64; 4] {
    let q = numbers(v, "quaternion_xyzw");
    assert_eq!(q.len(), 4, "{v}");
    [q[0], q[1], q[2], q[3]]
}

fn jacobian(v: &Value) -> Vec<Vec<f64>> {
    let rows = v["jacobian"].as_array().unwrap_or_else(|| panic!("no jacobian: {v}"));
    rows.iter()
        .map(|r| {
            r.as_array()
                .unwrap_or_else(|| panic!("a jacobian row is not an array: {v}"))
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect()
}

/// `a * conj(b)` for `[x, y, z, w]` quaternions.
fn q_mul_conj(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let (bx, by, bz, bw) = (-b[0], -b[1], -b[2], b[3]);
    [
        a[3] * bx + a[0] * bw + a[1] * bz - a[2] * by,
        a[3] * by - a[0] * bz + a[1] * bw + a[2] * bx,
        a[3] * bz + a[0] * by - a[1] * bx + a[2] * bw,
        a[3] * bw - a[0] * bx - a[1] * by - a[2] * bz,
    ]
}

fn robots_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../robots")
}

/// A fresh file under the temp dir with `text` in it.
fn temp_file(text: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let p = std::env::temp_dir().join(format!(
        "teleop-cli-fk-{}-{}.txt",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn ready_pose_prints_the_documented_tcp_and_the_contract_fields() {
    let q = q_arg(&READY);
    let out = fk(&["--robot", "fr3", "--tip", "fr3_hand_tcp", "--q", &q]);
    assert_eq!(out.len(), 1);
    let v = &out[0];
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    assert_eq!(keys, ["tip", "joint_names", "position_m", "quaternion_xyzw"]);
    assert_eq!(v["tip"], "fr3_hand_tcp");
    let names: Vec<&str> = v["joint_names"].as_array().unwrap().iter().map(|n| n.as_str().unwrap()).collect();
    assert_eq!(names, (1..=7).map(|i| format!("fr3_joint{i}")).collect::<Vec<_>>());
    // Franka documents the ready-pose TCP at (0.3069, 0, 0.4869), gripper pointing down.
    let p = position(v);
    for (got, want) in p.iter().zip([0.3069, 0.0, 0.4869]) {
        assert!((got - want).abs() < 2e-4, "position {p:?}");
    }
    let quat = quaternion(v);
    let norm = quat.iter().map(|x| x * x).sum::<f64>().sqrt();
    assert!((norm - 1.0).abs() < 1e-12 && quat[3] >= 0.0, "{quat:?}");
    // Tool z = -world z and tool x = world x: a half turn about world x.
    assert!((quat[0].abs() - 1.0).abs() < 1e-9, "{quat:?}");

    // --tip defaults to the hand TCP for a built-in robot; the output is the same.
    assert_eq!(fk(&["--robot", "fr3", "--q", &q]), out);
}

#[test]
fn jacobian_is_six_world_aligned_rows_that_match_finite_differences() {
    let q0 = [0.3, -0.5, 0.2, -2.1, 0.4, 1.7, -0.6];
    let v = &fk(&["--robot", "fr3", "--tip", "fr3_hand_tcp", "--jacobian", "--q", &q_arg(&q0)])[0];
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    assert_eq!(keys, ["tip", "joint_names", "position_m", "quaternion_xyzw", "jacobian"]);
    let j = jacobian(v);
    assert_eq!(j.len(), 6);
    assert!(j.iter().all(|r| r.len() == 7), "{j:?}");
    // Joint 1 turns about world z: its angular column is (0, 0, 1) in the world frame.
    assert_eq!([j[3][0], j[4][0], j[5][0]], [0.0, 0.0, 1.0]);

    // Central differences of the printed poses, all in one --q-file run.
    let h = 1e-6;
    let mut lines = Vec::new();
    for c in 0..7 {
        for s in [h, -h] {
            let mut q = q0;
            q[c] += s;
            lines.push(q_arg(&q));
        }
    }
    let file = temp_file(&(lines.join("\n") + "\n"));
    let poses = fk(&["--robot", "fr3", "--q-file", file.to_str().unwrap()]);
    std::fs::remove_file(&file).ok();
    assert_eq!(poses.len(), 14);
    for c in 0..7 {
        let (plus, minus) = (&poses[2 * c], &poses[2 * c + 1]);
        let (pp, pm) = (position(plus), position(minus));
        // World angular velocity: q+ * conj(q-) is a small rotation 2 h omega.
        let mut d = q_mul_conj(quaternion(plus), quaternion(minus));
        if d[3] < 0.0 {
            d = d.map(|x| -x);
        }
        for r in 0..3 {
            let lin = (pp[r] - pm[r]) / (2.0 * h);
            let ang = d[r] / h;
            assert!((j[r][c] - lin).abs() < 1e-6, "row {r} col {c}: {} vs {lin}", j[r][c]);
            assert!((j[r + 3][c] - ang).abs() < 1e-6, "row {} col {c}: {} vs {ang}", r + 3, j[r + 3][c]);
        }
    }
}

#[test]
fn base_link_changes_the_frame() {
    // At q1 = 0, fr3_link1 is the base frame lifted by 0.333 m.
    let q = [0.0, -0.4, 0.3, -2.0, 0.2, 1.4, 0.6];
    let world = &fk(&["--robot", "fr3", "--tip", "fr3_hand_tcp", "--q", &q_arg(&q)])[0];
    let from_link1 =
        &fk(&["--robot", "fr3", "--base", "fr3_link1", "--tip", "fr3_hand_tcp", "--q", &q_arg(&q[1..])])[0];
    let names: Vec<&str> = from_link1["joint_names"].as_array().unwrap().iter().map(|n| n.as_str().unwrap()).collect();
    assert_eq!(names, (2..=7).map(|i| format!("fr3_joint{i}")).collect::<Vec<_>>());
    let (pw, p1) = (position(world), position(from_link1));
    assert!((pw[0] - p1[0]).abs() < 1e-12 && (pw[1] - p1[1]).abs() < 1e-12, "{pw:?} {p1:?}");
    assert!((pw[2] - p1[2] - 0.333).abs() < 1e-12, "{pw:?} {p1:?}");
    let (qw, q1) = (quaternion(world), quaternion(from_link1));
    assert!(qw.iter().zip(q1).all(|(a, b)| (a - b).abs() < 1e-12), "{qw:?} {q1:?}");

    // The same through --urdf.
    let urdf = robots_dir().join("fr3.urdf");
    let via_urdf = &fk(&[
        "--urdf",
        urdf.to_str().unwrap(),
        "--base",
        "fr3_link1",
        "--tip",
        "fr3_hand_tcp",
        "--q",
        &q_arg(&q[1..]),
    ])[0];
    assert_eq!(via_urdf, from_link1);
}

#[test]
fn urdf_file_gives_the_same_answer_as_the_built_in_robot() {
    let urdf = robots_dir().join("panda.urdf");
    let q = q_arg(&[0.1, -0.7, 0.2, -2.3, 0.1, 1.6, 0.8]);
    let built_in = fk(&["--robot", "panda", "--tip", "panda_hand_tcp", "--jacobian", "--q", &q]);
    let from_file = fk(&["--urdf", urdf.to_str().unwrap(), "--tip", "panda_hand_tcp", "--jacobian", "--q", &q]);
    assert_eq!(built_in.len(), 1);
    assert_eq!(built_in[0]["tip"], "panda_hand_tcp");
    assert_eq!(from_file, built_in);
}

#[test]
fn q_file_prints_one_object_per_line() {
    let configs = [READY, [0.0; 7], [0.5, -0.3, 0.2, -1.9, -0.4, 2.0, 0.1]];
    let text = configs.iter().map(|q| q_arg(q)).collect::<Vec<_>>().join("\n") + "\n";
    let file = temp_file(&text);
    let out = fk(&["--robot", "fr3", "--tip", "fr3_hand_tcp", "--jacobian", "--q-file", file.to_str().unwrap()]);
    std::fs::remove_file(&file).ok();
    assert_eq!(out.len(), 3);
    for (v, q) in out.iter().zip(&configs) {
        let single = fk(&["--robot", "fr3", "--tip", "fr3_hand_tcp", "--jacobian", "--q", &q_arg(q)]);
        assert_eq!(single, std::slice::from_ref(v));
    }
    assert_ne!(out[0], out[1]);
}

#[test]
fn bad_input_is_a_clear_error_with_exit_code_2() {
    fn with<'a>(extra: &[&'a str]) -> Vec<&'a str> {
        [&["--robot", "fr3", "--tip", "fr3_hand_tcp"][..], extra].concat()
    }
    // A wrong count names both counts and the chain's joints.
    fk_fails(&with(&["--q", "0,0,0,0,0,0"]), &["6 joint values", "7 joints", "fr3_joint7"]);
    fk_fails(&with(&["--q", "0,0,0,0,0,0,0,0"]), &["8 joint values", "7 joints"]);
    fk_fails(&["--robot", "fr3", "--base", "fr3_link1", "--q", &q_arg(&READY)], &["7 joint values", "6 joints"]);
    // A non-number names the value and its position.
    fk_fails(&with(&["--q", "0,0,abc,0,0,0,0"]), &["'abc'", "value 3", "not a finite number"]);
    fk_fails(&with(&["--q", "0,0,0,nan,0,0,0"]), &["'nan'", "not a finite number"]);
    fk_fails(&with(&["--q", "0,0,0,0,0,0,"]), &["value 7", "not a finite number"]);
    // A missing --q-file names the file.
    let missing = std::env::temp_dir().join(format!("teleop-cli-fk-{}-missing.txt", std::process::id()));
    let missing = missing.to_str().unwrap();
    fk_fails(&with(&["--q-file", missing]), &[missing, "cannot read"]);
    // A bad line in a --q-file names the file and the line.
    let file = temp_file(&format!("{}\n0,0,0,0,0,0\n", q_arg(&READY)));
    let name = file.to_str().unwrap().to_string();
    fk_fails(&with(&["--q-file", &name]), &[&format!("{name}:2"), "6 joint values"]);
    std::fs::remove_file(&file).ok();
    // Unknown links and robots are named.
    fk_fails(&["--robot", "fr3", "--tip", "fr3_no_such_link", "--q", &q_arg(&READY)], &["fr3_no_such_link"]);
    fk_fails(&["--robot", "fr3", "--base", "nowhere", "--q", &q_arg(&READY)], &["nowhere"]);
    fk_fails(&["--robot", "ur5", "--q", &q_arg(&READY)], &["ur5"]);
    let urdf = robots_dir().join("panda.urdf");
    fk_fails(&["--urdf", urdf.to_str().unwrap(), "--tip", "fr3_hand_tcp", "--q", &q_arg(&READY)], &["fr3_hand_tcp"]);
    fk_fails(&["--urdf", urdf.to_str().unwrap(), "--q", &q_arg(&READY)], &["--tip"]);
}
