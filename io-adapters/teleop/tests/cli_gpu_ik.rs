//! The `teleop ik --batch` / `--backend` and `teleop bench gpu-ik` contracts,
//! through the real binary. The GPU runs need a wgpu adapter (lavapipe in
//! CI); `TELEOP_GPU_TESTS=skip` skips them, otherwise a missing adapter fails.

use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::pose_error;
use serde_json::Value;
use std::process::Command;

fn teleop_env(args: &[&str], env: &[(&str, &str)]) -> (i32, String, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_teleop"));
    cmd.args(args).env_remove("TELEOP_GPU_IK_BACKEND");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("teleop runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn teleop(args: &[&str]) -> (i32, String, String) {
    teleop_env(args, &[])
}

fn gpu_tests_skipped() -> bool {
    std::env::var("TELEOP_GPU_TESTS").as_deref() == Ok("skip")
}

fn tmp(name: &str, text: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-cli-gpu-ik-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

const BATCH: &str = r#"# reachable, reachable (fk's format), reachable (--target text), unreachable
{"target": [0.45, 0.1, 0.35, 1, 0, 0, 0], "id": "a"}
{"position_m": [0.4, -0.2, 0.3], "quaternion_xyzw": [1, 0, 0, 0]}
{"target": "0.5,0.0,0.5,0,1,0,0", "id": 7}
{"target": [2.0, 0.0, 0.5, 1, 0, 0, 0], "id": "far"}
"#;

fn check_batch_output(out: &str, backend: &str) {
    let model = teleop::demo::demo_model().unwrap();
    let lines: Vec<Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 4, "{out}");
    let targets = [
        [0.45, 0.1, 0.35, 1.0, 0.0, 0.0, 0.0],
        [0.4, -0.2, 0.3, 1.0, 0.0, 0.0, 0.0],
        [0.5, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0],
    ];
    for (i, v) in lines.iter().enumerate() {
        for key in [
            "index",
            "q",
            "success",
            "position_error_m",
            "rotation_error_rad",
            "iterations",
            "solve_time_us",
            "seed_index",
            "converged_seeds",
            "backend",
            "adapter",
        ] {
            assert!(v.get(key).is_some(), "missing {key}: {v}");
        }
        assert_eq!(v["backend"], backend);
        assert_eq!(v["index"], i);
        assert!(v["seed_index"].as_u64().unwrap() < 16);
        if i < 3 {
            assert_eq!(v["success"], true, "{v}");
            // Independent check of the answer with rt-core's f64 FK.
            let mut q = [0.0; 8];
            for (j, x) in v["q"].as_array().unwrap().iter().enumerate() {
                q[j] = x.as_f64().unwrap();
            }
            let mut kin = Kinematics::new();
            forward_kinematics(&model, &q, &mut kin);
            let t = &targets[i];
            let target = rt_core::target::validate_pose([t[0], t[1], t[2]], [t[3], t[4], t[5], t[6]]).unwrap();
            let (ep, er) = pose_error(&kin.world_t_tip, &target);
            assert!(ep <= 1e-3 && er <= 0.01, "line {i}: FK of the answer is {ep} m, {er} rad off");
            assert!((ep - v["position_error_m"].as_f64().unwrap()).abs() < 1e-9);
        }
    }
    assert_eq!(lines[0]["id"], "a");
    assert!(lines[1].get("id").is_none());
    assert_eq!(lines[2]["id"], 7);
    assert_eq!(lines[3]["id"], "far");
    assert_eq!(lines[3]["success"], false);
    assert_eq!(lines[3]["converged_seeds"], 0);
}

#[test]
fn batch_file_on_the_cpu_fallback_and_through_the_env_variable() {
    let f = tmp("batch.jsonl", BATCH);
    let (code, out, err) = teleop(&["ik", "--robot", "fr3", "--batch", f.to_str().unwrap(), "--backend", "cpu"]);
    assert_eq!(code, 0, "{err}");
    check_batch_output(&out, "cpu");
    assert!(err.contains("batched solver on cpu"), "{err}");
    let (code, out2, err) =
        teleop_env(&["ik", "--robot", "fr3", "--batch", f.to_str().unwrap()], &[("TELEOP_GPU_IK_BACKEND", "cpu")]);
    assert_eq!(code, 0, "{err}");
    let q = |s: &str| s.lines().map(|l| serde_json::from_str::<Value>(l).unwrap()["q"].clone()).collect::<Vec<_>>();
    assert_eq!(q(&out), q(&out2), "the CPU fallback is deterministic");
    let (code, _, err) =
        teleop_env(&["ik", "--robot", "fr3", "--batch", f.to_str().unwrap()], &[("TELEOP_GPU_IK_BACKEND", "fast")]);
    assert_eq!(code, 2);
    assert!(err.contains("TELEOP_GPU_IK_BACKEND='fast'"), "{err}");
}

#[test]
fn batch_file_on_the_gpu_agrees_with_the_cpu() {
    if gpu_tests_skipped() {
        return;
    }
    let f = tmp("batch-gpu.jsonl", BATCH);
    let (code, out, err) = teleop(&["ik", "--robot", "fr3", "--batch", f.to_str().unwrap(), "--backend", "gpu"]);
    assert_eq!(code, 0, "no wgpu adapter? install mesa-vulkan-drivers or set TELEOP_GPU_TESTS=skip: {err}");
    check_batch_output(&out, "gpu");
    let (_, cpu_out, _) = teleop(&["ik", "--robot", "fr3", "--batch", f.to_str().unwrap(), "--backend", "cpu"]);
    for (g, c) in out.lines().zip(cpu_out.lines()) {
        let (g, c): (Value, Value) = (serde_json::from_str(g).unwrap(), serde_json::from_str(c).unwrap());
        if g["seed_index"] == c["seed_index"] {
            for (a, b) in g["q"].as_array().unwrap().iter().zip(c["q"].as_array().unwrap()) {
                let d = (a.as_f64().unwrap() - b.as_f64().unwrap()).abs();
                assert!(d <= teleop_gpu_ik::AGREEMENT_TOLERANCE_RAD, "{g} vs {c}");
            }
        }
    }
}

#[test]
fn auto_falls_back_to_the_cpu_with_a_log_line_and_gpu_fails_clearly() {
    let f = tmp("batch-auto.jsonl", "{\"target\": [0.45, 0.1, 0.35, 1, 0, 0, 0]}\n");
    // No backend wgpu can use (Metal is not built on Linux): no adapter.
    let no_gpu = [("WGPU_BACKEND", "metal")];
    let (code, out, err) = teleop_env(&["ik", "--robot", "fr3", "--batch", f.to_str().unwrap()], &no_gpu);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("no usable GPU adapter") && err.contains("using the CPU fallback"), "{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["backend"], "cpu");
    assert_eq!(v["success"], true);
    let (code, out, err) =
        teleop_env(&["ik", "--robot", "fr3", "--batch", f.to_str().unwrap(), "--backend", "gpu"], &no_gpu);
    assert_eq!(code, 1, "{out}");
    assert!(err.contains("no usable GPU adapter"), "{err}");
}

#[test]
fn backend_flag_batches_plain_targets_and_bad_input_is_named() {
    let (code, out, err) =
        teleop(&["ik", "--robot", "fr3", "--target", "0.45,0.1,0.35,1,0,0,0", "--backend", "cpu", "--starts", "4"]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["success"], true);
    assert_eq!(v["seeds"], 4);
    let bad =
        tmp("bad.jsonl", "{\"target\": [0.45, 0.1, 0.35, 1, 0, 0, 0]}\n{\"target\": [0.4, 0.1, 0.3, 1, 0, 0, 1]}\n");
    let (code, _, err) = teleop(&["ik", "--robot", "fr3", "--batch", bad.to_str().unwrap(), "--backend", "cpu"]);
    assert_eq!(code, 2);
    assert!(err.contains("bad.jsonl:2") && err.contains("norm"), "{err}");
    let nan = tmp("nan.jsonl", "\n{\"target\": [NaN, 0.1, 0.35, 1, 0, 0, 0]}\n");
    let (code, _, err) = teleop(&["ik", "--robot", "fr3", "--batch", nan.to_str().unwrap(), "--backend", "cpu"]);
    assert_eq!(code, 2);
    assert!(err.contains("nan.jsonl:2: malformed JSON") && err.contains("finite"), "{err}");
    let (code, _, err) =
        teleop(&["ik", "--robot", "fr3", "--batch", bad.to_str().unwrap(), "--obstacles", "/nope.json"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("/nope.json"), "{err}");
    let (code, _, err) = teleop(&["ik", "--robot", "fr3", "--batch", "/nonexistent/b.jsonl", "--backend", "cpu"]);
    assert_eq!(code, 2);
    assert!(err.contains("/nonexistent/b.jsonl: cannot read"), "{err}");
}

#[test]
fn bench_gpu_ik_prints_the_contract_figures() {
    let args = ["bench", "gpu-ik", "--problems", "8", "--seeds", "4", "--repeats", "2", "--json"];
    let env: &[(&str, &str)] = if gpu_tests_skipped() { &[("WGPU_BACKEND", "metal")] } else { &[] };
    let (code, out, err) = teleop_env(&args, env);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    for key in [
        "problems",
        "seeds",
        "backend",
        "adapter",
        "gpu_ms_p50",
        "gpu_ms_p99",
        "cpu_ms_p50",
        "cpu_ms_p99",
        "speedup",
        "success_rate_gpu",
        "success_rate_cpu",
        "agreement",
    ] {
        assert!(v.get(key).is_some(), "missing {key}: {v}");
    }
    assert_eq!((v["problems"].as_u64(), v["seeds"].as_u64()), (Some(8), Some(4)));
    let cpu_p50 = v["cpu_ms_p50"].as_f64().unwrap();
    assert!(cpu_p50 > 0.0 && v["cpu_ms_p99"].as_f64().unwrap() >= cpu_p50);
    assert!(v["success_rate_cpu"].as_f64().unwrap() >= 0.75, "{v}");
    if gpu_tests_skipped() {
        assert_eq!(v["backend"], "cpu");
        assert!(v["gpu_ms_p50"].is_null());
        return;
    }
    assert_eq!(v["backend"], "gpu", "{v}");
    let g50 = v["gpu_ms_p50"].as_f64().unwrap();
    assert!(g50 > 0.0 && v["gpu_ms_p99"].as_f64().unwrap() >= g50);
    assert!((v["speedup"].as_f64().unwrap() - cpu_p50 / g50).abs() < 1e-9);
    assert!(v["success_rate_gpu"].as_f64().unwrap() >= 0.75, "{v}");
    assert!(v["agreement"].as_f64().unwrap() >= 0.75, "{v}");
    assert_eq!(v["gpu_repeatable"], true);
}

#[test]
fn batch_with_obstacles_keeps_the_margin_and_reports_the_clearance() {
    // A ball 20 cm beside the target: the answer keeps the margin from it.
    let obs = tmp(
        "obs_batch.json",
        r#"{"frame": "world", "obstacles": [{"id": 1, "kind": "sphere", "center": [0.45, 0.35, 0.35], "radius": 0.05}]}"#,
    );
    let f = tmp("obs_batch.jsonl", "{\"target\": [0.45, 0.1, 0.35, 1, 0, 0, 0]}\n");
    let (code, out, err) = teleop(&[
        "ik",
        "--robot",
        "fr3",
        "--batch",
        f.to_str().unwrap(),
        "--backend",
        "cpu",
        "--obstacles",
        obs.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["success"], true, "{v}");
    let c = v["min_clearance_m"].as_f64().expect("min_clearance_m is a number with obstacles");
    assert!((0.03..0.5).contains(&c), "{v}");
    let (code, out, _) = teleop(&["ik", "--robot", "fr3", "--batch", f.to_str().unwrap(), "--backend", "cpu"]);
    assert_eq!(code, 0);
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert!(v["min_clearance_m"].is_null(), "{v}");
}
