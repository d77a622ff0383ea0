//! `teleop certify` writes a Markdown and a JSON report with every
//! requirement passing.

/// `teleop certify ARGS`, run to its end.
fn certify(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_teleop")).arg("certify").args(args).output().unwrap()
}

#[test]
fn certification_report_lists_every_requirement_and_all_pass() {
    // Single-step mode here; the default (horizon mode) below.
    let dir = std::env::temp_dir().join(format!("teleop-cert-{}", std::process::id()));
    let out = certify(&["--single-step", "--trials", "4", "--out", dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("certification.json")).unwrap()).unwrap();
    assert_eq!(v["all_pass"], true);
    let reqs = v["requirements"].as_array().unwrap();
    for id in ["SUP-01", "SUP-02", "SUP-03", "SUP-04a", "SUP-04b", "SUP-05", "SUP-06", "SUP-07", "SUP-08", "SUP-09"] {
        let r = reqs.iter().find(|r| r["id"] == id).unwrap_or_else(|| panic!("{id} missing"));
        for key in ["stimulus", "bound_cycles", "worst_cycles", "trials", "pass"] {
            assert!(r.get(key).is_some(), "{id}.{key}");
        }
        assert!(r["worst_cycles"].as_f64().unwrap() <= r["bound_cycles"].as_f64().unwrap(), "{id}: {r}");
        assert_eq!(r["limit_violations"], 0);
    }
    let md = std::fs::read_to_string(dir.join("certification.md")).unwrap();
    assert!(md.contains("| SUP-08 |") && md.contains("All requirements pass."));
    assert!(md.contains("Solver: single-step mode."), "{md}");
    assert_eq!(v["horizon"], 0);
    let sup05 = reqs.iter().find(|r| r["id"] == "SUP-05").unwrap();
    assert_eq!(sup05["stimulus"], "solver past its 200 us budget");
}

#[test]
fn certification_runs_in_horizon_mode_by_default_and_names_it() {
    let dir = std::env::temp_dir().join(format!("teleop-cert-h-{}", std::process::id()));
    let out = certify(&["--trials", "2", "--out", dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("certification.json")).unwrap()).unwrap();
    assert_eq!(v["all_pass"], true);
    assert_eq!(v["horizon"], 8);
    let reqs = v["requirements"].as_array().unwrap();
    let sup05 = reqs.iter().find(|r| r["id"] == "SUP-05").unwrap();
    // The horizon's own budget is the one exceeded.
    assert_eq!(sup05["stimulus"], "solver past its 400 us budget");
    for r in reqs {
        assert_eq!(r["limit_violations"], 0, "{r}");
    }
    let md = std::fs::read_to_string(dir.join("certification.md")).unwrap();
    assert!(md.contains("Solver: horizon mode, H = 8."), "{md}");
    // Both flags at once is a usage error.
    let both = certify(&["--horizon", "4", "--single-step", "--trials", "1", "--out", dir.to_str().unwrap()]);
    assert_eq!(both.status.code(), Some(2), "{}", String::from_utf8_lossy(&both.stderr));
    // A horizon the solver does not take is a usage error naming the flag.
    let bad = certify(&["--horizon", "1", "--trials", "1", "--out", dir.to_str().unwrap()]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--horizon"), "{}", String::from_utf8_lossy(&bad.stderr));
}
