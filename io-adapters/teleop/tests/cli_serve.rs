//! `teleop serve`: configuration errors name their key (exit 2), an
//! unreachable robot is exit 4, and SIGINT stops cleanly with the arm at rest
//! and the recording finished (exit 0).

use std::process::{Command, Stdio};

fn write(name: &str, text: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-serve-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn serve(cfg: &std::path::Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_teleop")).args(["serve", "--config", cfg.to_str().unwrap()]).output().unwrap()
}

/// `teleop serve --check` on a minimal in-process FR3 configuration plus `extra`.
fn check(name: &str, extra: &str) -> std::process::Output {
    let p = write(name, &format!("version = 1\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n{extra}"));
    Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["serve", "--config", p.to_str().unwrap(), "--check"])
        .output()
        .unwrap()
}

#[test]
fn bad_configurations_name_their_key_with_exit_code_2() {
    let base = "version = 1\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n";
    for (extra, want) in [
        ("[core.solver]\ncollision_margin_m = 2.0\n", "core.solver.collision_margin_m"),
        ("[core.supervisor]\nvr_safe_timeout_ns = 1\n", "supervisor.vr_safe_timeout_ns"),
        ("[core.solver]\nbogus = 1\n", "bogus"),
        ("[core.solver]\nmode = \"horizon\"\n[core.solver.horizon]\nknots = 1\n", "core.solver.horizon.knots"),
        (
            "[core.solver]\nmode = \"horizon\"\n[core.solver.horizon]\nknot_dt_s = 0.0\n",
            "core.solver.horizon.knot_dt_s",
        ),
        ("[core.solver]\nmode = \"receding\"\n", "mode"),
        ("[realtime]\npolicy = \"sometimes\"\n", "realtime.policy"),
        ("[realtime]\nperiod_us = 5\n", "realtime.period_us"),
        ("[operator]\nsource = \"telepathy\"\n", "operator.source"),
        ("[perception]\nsource = \"simulated\"\nscenario = \"d\"\n", "perception.scenario"),
        // The period is given once: a second, different one is refused, naming both.
        ("[core.shaping]\ndt_s = 0.002\n", "core.shaping.dt_s: 0.002 s disagrees with realtime.period_us = 1000"),
        ("[realtime]\nperiod_us = 2000\n[core.solver]\ncycle_s = 0.001\n", "core.solver.cycle_s: 0.001 s disagrees"),
        ("[recording]\ncompression = \"gzip\"\n", "recording.compression: 'gzip'"),
        ("[recording]\nmax_file_mb = -5\n", "recording.max_file_mb: -5"),
        ("[recording]\nmax_file_s = 0.1\n", "recording.max_file_s: 0.1"),
        ("[recording]\nmax_file_s = nan\n", "recording.max_file_s"),
        ("[recording]\nmax_file_bytes = 10\n", "max_file_bytes"),
    ] {
        let p = write("bad.toml", &format!("{base}{extra}"));
        let o = serve(&p);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{extra}: {err}");
        assert!(err.contains(want), "{extra}: {err}");
    }
    let cal = write(
        "cal.toml",
        "version = 1\n[robot_T_vr]\nposition = [0.0, 0.0, 0.0]\nquaternion_xyzw = [0.0, 0.0, 0.0, 2.0]\n",
    );
    let p = write("calref.toml", &format!("{base}[calibration]\npath = \"{}\"\n", cal.display()));
    let o = serve(&p);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("calibration.path") && err.contains("quaternion_xyzw"), "{err}");
    let p = write("v.toml", "version = 7\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n");
    assert_eq!(serve(&p).status.code(), Some(2));
    let p = write(
        "remote.toml",
        "version = 1\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"udp\"\naddress = \"10.1.2.3:47000\"\n",
    );
    let o = serve(&p);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("allow_remote"));
}

#[test]
fn one_period_drives_the_shaper_and_the_solver() {
    // A 2 ms period alone: the shaper and the solver follow it (the default
    // 1 ms dt_s and cycle_s would disagree with it and be refused).
    for extra in ["[realtime]\nperiod_us = 2000\n", "[realtime]\nperiod_us = 2000\n[core.shaping]\ndt_s = 0.002\n"] {
        let o = check("period.toml", extra);
        assert_eq!(o.status.code(), Some(0), "{extra}: {}", String::from_utf8_lossy(&o.stderr));
    }
}

#[test]
fn recording_limits_and_compression_pass_the_check() {
    for extra in [
        "[recording]\npath = \"/tmp/x.mcap\"\nmax_file_mb = 64\nmax_file_s = 3600\ncompression = \"lz4\"\n",
        "[recording]\nmax_file_mb = 0\ncompression = \"none\"\n",
    ] {
        let o = check("recording.toml", extra);
        assert_eq!(o.status.code(), Some(0), "{extra}: {}", String::from_utf8_lossy(&o.stderr));
    }
}

#[test]
fn horizon_mode_configuration_passes_the_check() {
    let o = check(
        "horizon.toml",
        "[core.solver]\nmode = \"horizon\"\n[core.solver.horizon]\nknots = 8\nknot_dt_s = 0.04\n",
    );
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn unreachable_robot_is_exit_code_4() {
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let p = write(
        "udp.toml",
        &format!("version = 1\nduration_s = 1\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"udp\"\naddress = \"127.0.0.1:{port}\"\n"),
    );
    let o = serve(&p);
    assert_eq!(o.status.code(), Some(4), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn sigint_stops_cleanly_with_the_arm_at_rest() {
    // The recording splits into a part per second (zstd): the parts replay as one session.
    let rec = std::env::temp_dir().join(format!("teleop-serve-{}.mcap", std::process::id()));
    let p = write(
        "run.toml",
        &format!(
            // The watchdog bound: this shared VM stalls whole processes for tens of
            // ms (173 ms seen in CI); the PREEMPT_RT default of 10 periods would
            // call that a stall (SUP-08 judges elapsed time).
            "version = 1\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n[operator]\nsource = \"scripted\"\n[recording]\npath = \"{}\"\nmax_file_s = 1\n[realtime]\nwatchdog_stall_periods = 1000\n[core.supervisor]\nstate_timeout_ns = 200000000\n",
            rec.display()
        ),
    );
    let child = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["serve", "--config", p.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Let it engage and start moving (the script approaches the pick point from 1 s on).
    std::thread::sleep(std::time::Duration::from_millis(2500));
    // SAFETY: sending a signal to our own child process.
    unsafe { libc_kill(child.id() as i32, 2) };
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).unwrap();
    assert_eq!(summary["plant_reflex"], 0);
    assert_eq!(summary["telemetry_dropped"], 0);
    // The recording is complete and ends with the arm at rest, held.
    let parts = teleop_recording::recording_parts(&rec);
    assert!(parts.len() >= 2, "a part per second: {parts:?}");
    let mut cycles = Vec::new();
    for p in &parts {
        cycles.extend(teleop_recording::replay_inputs(&std::fs::read(p).unwrap()).unwrap().cycles);
    }
    let n = cycles.len();
    assert!(n > 2000);
    assert!(cycles.iter().enumerate().all(|(k, c)| c.cycle == k as u64), "consecutive across the parts");
    let (a, b) = (&cycles[n - 1], &cycles[n - 50]);
    // At rest: under 1 urad per cycle, as the runtime judges it.
    assert!((0..7).all(|j| (a.q_cmd[j] - b.q_cmd[j]).abs() < 50e-6), "at rest at the end");
    assert_eq!(a.state, 2, "held (Hold) at the end");
    let cli = Command::new(env!("CARGO_BIN_EXE_teleop")).args(["replay", rec.to_str().unwrap()]).output().unwrap();
    assert!(cli.status.success(), "{}", String::from_utf8_lossy(&cli.stderr));
    let v: serde_json::Value = serde_json::from_slice(&cli.stdout).unwrap();
    assert_eq!(
        (v["identical"].as_bool(), v["cycles"].as_u64(), v["parts"].as_u64()),
        (Some(true), Some(n as u64), Some(parts.len() as u64))
    );
    for p in parts {
        let _ = std::fs::remove_file(p);
    }
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

#[test]
fn live_operator_settings_are_checked_and_name_their_key() {
    let base = "version = 1\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n[operator]\nsource = \"live\"\n";
    for (extra, want) in [
        ("zmq = \"tcp://0.0.0.0:5555\"\n", "operator.zmq"),
        ("http = \"0.0.0.0:8787\"\nallow_remote = true\n", "pairing token"),
        ("zmq = \"udp://x\"\n", "operator.zmq"),
        ("http = \"localhost\"\n", "operator.http"),
        ("mapping = \"sideways\"\n", "operator.mapping"),
        ("mapping = \"absolute\"\n", "calibration"),
        ("motion_scale = -1.0\n", "operator.motion_scale"),
        ("token = \"short\"\nallow_remote = true\n", "operator.token"),
        ("workspace_min_m = [0.5, 0.0, 0.0]\nworkspace_max_m = [0.1, 1.0, 1.0]\n", "operator.workspace"),
        ("web_root = \"/nonexistent\"\n", "operator.web_root"),
        ("hand = \"third\"\n", "operator.hand"),
        // The operator over a Zenoh session that reaches off loopback, without the token.
        (
            "zmq = \"\"\nhttp = \"\"\nzenoh = true\n[zenoh]\nlisten = [\"tcp/0.0.0.0:7447\"]\n",
            "operator.token is required",
        ),
        ("bogus = 1\n", "bogus"),
    ] {
        let p = write("live-bad.toml", &format!("{base}{extra}"));
        let o = Command::new(env!("CARGO_BIN_EXE_teleop"))
            .args(["serve", "--check", "--config", p.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{extra}: {err}");
        assert!(err.contains(want), "{extra}: {err}");
    }
}

/// `teleop serve` with the live link: the pyzmq publisher drives the arm.
#[test]
fn serve_follows_a_live_zmq_operator() {
    let free = || std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let (zport, hport) = (free(), free());
    let cal = concat!(env!("CARGO_MANIFEST_DIR"), "/../../calibration/example.toml");
    let p = write(
        "live.toml",
        &format!(
            "version = 1\nduration_s = 6.0\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n\
             [realtime]\npolicy = \"warn\"\nfifo_priority = 80\nwatchdog_stall_periods = 1000\n\
             [operator]\nsource = \"live\"\nzmq = \"tcp://127.0.0.1:{zport}\"\nhttp = \"127.0.0.1:{hport}\"\n\
             [calibration]\npath = \"{cal}\"\n\
             [core.supervisor]\nstate_timeout_ns = 200000000\nvr_hold_timeout_ns = 300000000\n"
        ),
    );
    let child = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["serve", "--config", p.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(500));
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/vr_publisher.py");
    let pubr = Command::new("python3")
        .args([script, "--endpoint", &format!("tcp://127.0.0.1:{zport}"), "--messages", "350", "--rate-hz", "90"])
        .output()
        .unwrap();
    assert!(pubr.status.success(), "{}", String::from_utf8_lossy(&pubr.stderr));
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    let summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    let op = &summary["operator"];
    assert!(op["accepted"].as_u64().unwrap() > 250, "{summary}");
    assert_eq!(op["control_granted"], 1, "{summary}");
    // The arm tracked the operator (cycles in Tracking) and never faulted.
    assert!(summary["cycles_per_state"][1].as_u64().unwrap() > 1000, "{summary}");
    assert_eq!(summary["cycles_per_state"][4], 0, "{summary}");
}
