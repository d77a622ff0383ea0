//! The `teleop ik` and `teleop bench` contracts, through the real binary.

use serde_json::Value;
use std::process::Command;

fn teleop(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_teleop")).args(args).output().expect("teleop runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn tmp(name: &str, text: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-cli-ik-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn ik_solves_a_reachable_target_and_fk_confirms_it() {
    let (code, out, err) = teleop(&["ik", "--robot", "fr3", "--target", "0.45,0.1,0.35,1,0,0,0"]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    for key in ["q", "success", "position_error_m", "rotation_error_rad", "iterations", "solve_time_us"] {
        assert!(v.get(key).is_some(), "missing {key}: {v}");
    }
    assert_eq!(v["success"], true);
    let q: Vec<String> = v["q"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap().to_string()).collect();
    assert_eq!(q.len(), 7);
    let (code, fk, _) = teleop(&["fk", "--robot", "fr3", "--tip", "fr3_hand_tcp", "--q", &q.join(",")]);
    assert_eq!(code, 0);
    let f: Value = serde_json::from_str(fk.trim()).unwrap();
    let p: Vec<f64> = f["position_m"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    let d = ((p[0] - 0.45).powi(2) + (p[1] - 0.1).powi(2) + (p[2] - 0.35).powi(2)).sqrt();
    assert!(d < 1e-3, "FK of the IK answer is {d} m from the target");
}

#[test]
fn ik_with_obstacles_keeps_clear_and_targets_file_gives_one_line_each() {
    let obs = tmp(
        "obs.json",
        r#"{"frame": "world", "obstacles": [{"kind": "halfspace", "normal": [0, 0, 1], "offset": 0.0},
        {"kind": "sphere", "center": [0.3, 0.3, 0.6], "radius": 0.05}]}"#,
    );
    let targets = tmp("targets.txt", "0.45,0.1,0.35,1,0,0,0\n# comment\n0.4,-0.2,0.3,1,0,0,0\n");
    let (code, out, err) = teleop(&[
        "ik",
        "--robot",
        "fr3",
        "--targets-file",
        targets.to_str().unwrap(),
        "--obstacles",
        obs.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let lines: Vec<Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 2);
    assert!(lines.iter().all(|v| v["success"] == true), "{out}");
}

#[test]
fn bad_targets_and_files_are_clear_errors_with_exit_code_2() {
    for (args, want) in [
        (vec!["ik", "--robot", "fr3", "--target", "0.4,0.1,0.3,1,0,0,NaN"], "not a finite number"),
        (vec!["ik", "--robot", "fr3", "--target", "0.4,0.1,0.3,1,0,0,1"], "norm"),
        (vec!["ik", "--robot", "fr3", "--target", "0.4,0.1,0.3"], "expected 7 numbers"),
        (vec!["ik", "--robot", "fr3", "--target", "0.4,0.1,0.3,1,0,0,0", "--seed", "0,0"], "--seed"),
        (vec!["ik", "--robot", "fr4", "--target", "0.4,0.1,0.3,1,0,0,0"], "unknown robot"),
    ] {
        let (code, _, err) = teleop(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
    let bad =
        tmp("bad.json", r#"{"frame": "world", "obstacles": [{"kind": "sphere", "center": [0, 0, 0], "radius": -1}]}"#);
    let (code, _, err) =
        teleop(&["ik", "--robot", "fr3", "--target", "0.4,0.1,0.3,1,0,0,0", "--obstacles", bad.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("obstacles[0].radius") && err.contains("bad.json"), "{err}");
}

#[test]
fn bench_solve_and_ik_print_their_json_contracts() {
    let (code, out, err) = teleop(&["bench", "solve", "--obstacles", "8", "--cycles", "300", "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["obstacles"], 8);
    assert_eq!(v["cycles"], 300);
    let (p50, p99, p999, max) = (
        v["p50_us"].as_f64().unwrap(),
        v["p99_us"].as_f64().unwrap(),
        v["p999_us"].as_f64().unwrap(),
        v["max_us"].as_f64().unwrap(),
    );
    assert!(p50 > 0.0 && p50 <= p99 && p99 <= p999 && p999 <= max, "{v}");
    // Generous gate only: a cycle far beyond the 1 ms period would be a bug, not noise.
    assert!(p50 < 1000.0, "{v}");
    assert!(v["min_clearance_m"].as_f64().unwrap() >= 0.03 - 1e-3, "{v}");
    assert_eq!(v["horizon"], 0, "single-step by default");
    // Horizon mode: the same fields plus "horizon".
    let (code, out, err) =
        teleop(&["bench", "solve", "--horizon", "4", "--obstacles", "8", "--cycles", "300", "--json"]);
    assert_eq!(code, 0, "{err}");
    let h: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(h["horizon"], 4);
    for key in v.as_object().unwrap().keys() {
        assert!(h.get(key).is_some(), "horizon output lacks {key}: {h}");
    }
    assert!(h["p50_us"].as_f64().unwrap() < 1000.0, "{h}");
    assert!(h["min_clearance_m"].as_f64().unwrap() >= 0.03 - 1e-3, "{h}");
    let (code, _, err) = teleop(&["bench", "solve", "--horizon", "1", "--cycles", "10", "--json"]);
    assert_ne!(code, 0);
    assert!(err.contains("horizon.knots"), "{err}");
    let (code, out, err) = teleop(&["bench", "ik", "--targets", "50", "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["targets"], 50);
    assert!(v["success_rate"].as_f64().unwrap() >= 0.9, "{v}");
}
