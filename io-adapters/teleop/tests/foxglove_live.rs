//! The live session in Foxglove: `teleop demo --live` starts a Foxglove
//! WebSocket server (the Foxglove SDK's); an independent client
//! (scripts/foxglove_client.py: the Python `websockets` library and the
//! Foxglove WebSocket protocol, nothing of the project's) subscribes and
//! checks the advertised schemas against the MCAP recording's and the
//! messages that arrive.

use std::process::{Command, Stdio};

/// Each test runs a controller with its 1 kHz loop, and some a Python
/// client; one at a time, so that on a 2-core CI runner they do not starve
/// one another.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn an_independent_client_receives_the_robot_state_and_obstacles_with_the_recording_schemas() {
    let _one = one_at_a_time();
    let (fport, zport) = (free_port(), free_port());
    let out = std::env::temp_dir().join(format!("teleop-foxglove-{}", std::process::id()));
    let demo = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["demo", "--scenario", "a", "--ground-truth", "--live", "--duration-s", "7", "--json"])
        .args(["--foxglove-port", &fport.to_string(), "--zenoh-listen", &format!("tcp/127.0.0.1:{zport}")])
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/foxglove_client.py");
    let c = Command::new("python3").args([script, &fport.to_string(), "4"]).stderr(Stdio::inherit()).output().unwrap();
    assert!(c.status.success(), "foxglove_client.py failed (scripts/test.sh installs websockets)");
    let s: serde_json::Value = serde_json::from_slice(&c.stdout).unwrap();
    let d = demo.wait_with_output().unwrap();
    assert!(d.status.success());
    eprintln!("{s}");
    assert_eq!(s["errors"], serde_json::json!([]), "{s}");
    assert_eq!(s["server"], "teleop demo");
    // Every channel of the recording is advertised with the recording's schema.
    for (topic, schema) in teleop_recording::CHANNELS {
        assert_eq!(s["advertised"][topic], schema, "{topic}: {s}");
    }
    let n = |t: &str| s["received"][t].as_u64().unwrap_or(0);
    // 4 s of a 1 kHz loop: the state, target and timing at 100 Hz
    // (decimation 10), /tf at 100 Hz, the spheres at 20 Hz, obstacles at 30 Hz;
    // a quarter of each is the bound (a loaded 2-core machine).
    for (t, min) in
        [("/robot/state", 100), ("/target_pose", 100), ("/timing", 100), ("/tf", 100), ("/robot/spheres", 20)]
    {
        assert!(n(t) >= min, "{t}: {} messages: {s}", n(t));
    }
    assert!(n("/obstacles") >= 25, "{s}");
    assert!(n("/obstacles:primitives") >= 1, "the table is drawn: {s}");
    assert!(n("/robot/spheres:primitives") >= 20, "the collision spheres are drawn: {s}");
}

/// The layout in docs/ opens on channels that exist: every topic it names
/// (panels' topics and message paths) is one the server advertises.
#[test]
fn the_foxglove_layout_names_only_advertised_channels() {
    let _one = one_at_a_time();
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/foxglove-layout.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut named = Vec::new();
    for panel in v["configById"].as_object().unwrap().values() {
        if let Some(t) = panel["topics"].as_object() {
            named.extend(t.keys().cloned());
        }
        for p in panel["paths"].as_array().into_iter().flatten() {
            let path = p["value"].as_str().unwrap();
            named.push(path.split('.').next().unwrap().to_string());
        }
    }
    assert!(named.len() >= 8, "{named:?}");
    for t in &named {
        assert!(teleop_recording::CHANNELS.iter().any(|(c, _)| c == t), "{t} is not a channel");
    }
    // Every panel in the tree is configured.
    for id in ["3D!arm", "Plot!latency", "StateTransitions!supervisor", "Plot!command"] {
        let in_tree = text.contains(&format!("\"first\": \"{id}\"")) || text.contains(&format!("\"second\": \"{id}\""));
        assert!(v["configById"][id].is_object() && in_tree, "{id}");
    }
}

/// `teleop serve` with `[foxglove]`: the same server and channels, and a
/// host off loopback without `allow_remote` is a configuration error naming the key.
#[test]
fn serve_streams_to_foxglove_and_refuses_an_open_host() {
    let _one = one_at_a_time();
    let fport = free_port();
    let dir = std::env::temp_dir();
    let cfg = dir.join(format!("teleop-foxglove-serve-{}.toml", std::process::id()));
    let base = "version = 1\nduration_s = 5.0\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n\
                [operator]\nsource = \"scripted\"\n[realtime]\nwatchdog_stall_periods = 1000\n\
                [core.supervisor]\nstate_timeout_ns = 200000000\n";
    std::fs::write(&cfg, format!("{base}[foxglove]\nhost = \"0.0.0.0\"\n")).unwrap();
    let o =
        Command::new(env!("CARGO_BIN_EXE_teleop")).args(["serve", "--check", "--config"]).arg(&cfg).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("foxglove.host"), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::write(&cfg, format!("{base}[foxglove]\nport = {fport}\n")).unwrap();
    let serve = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["serve", "--config"])
        .arg(&cfg)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1000));
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/foxglove_client.py");
    let c = Command::new("python3").args([script, &fport.to_string(), "2.5"]).output().unwrap();
    assert!(c.status.success());
    let s: serde_json::Value = serde_json::from_slice(&c.stdout).unwrap();
    assert!(serve.wait_with_output().unwrap().status.success());
    assert_eq!(s["errors"], serde_json::json!([]), "{s}");
    assert_eq!(s["server"], "teleop serve");
    assert_eq!(s["advertised"]["/obstacles"], "foxglove.SceneUpdate");
    // 2.5 s at 100 Hz (decimation 10); a quarter is the bound.
    assert!(s["received"]["/robot/state"].as_u64().unwrap_or(0) >= 60, "{s}");
    assert!(s["received"]["/tf"].as_u64().unwrap_or(0) >= 60, "{s}");
}
