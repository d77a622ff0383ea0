//! The Zenoh links (issue: "Beyond one machine"). Perception as its own
//! process, joined to the controller by Zenoh on loopback: `teleop perceive --publish zenoh`
//! renders the simulated cameras with the robot state it receives over
//! Zenoh and publishes obstacles; `teleop demo --perception-link zenoh` runs
//! the controller on them. Then an independent Python peer, the benchmark,
//! and the operator over Zenoh through `teleop serve`. Real processes, real
//! TCP sockets, the recordings read back.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The tests of this file each run a controller and a perception pipeline
/// (several processes, a 1 kHz loop each). Run in parallel on a 2-core CI
/// runner they starve one another's loops; one at a time they do not.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn perceive(port: u16, scenario: &str) -> Child {
    Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["perceive", "--robot", "fr3", "--publish", "zenoh", "--scenario", scenario, "--duration-s", "120"])
        .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("teleop perceive starts")
}

fn demo(port: u16, scenario: &str, duration_s: Option<f64>, out: &std::path::Path) -> Child {
    let mut c = Command::new(env!("CARGO_BIN_EXE_teleop"));
    c.args(["demo", "--scenario", scenario, "--perception-link", "zenoh", "--json"])
        .args(["--zenoh-listen", &format!("tcp/127.0.0.1:{port}")])
        .arg("--out")
        .arg(out);
    if let Some(d) = duration_s {
        c.args(["--duration-s", &d.to_string()]);
    }
    c.stdout(Stdio::piped()).stderr(Stdio::null()).spawn().expect("teleop demo starts")
}

fn result(child: Child) -> serde_json::Value {
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "teleop demo failed: {:?}", out.status);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("demo JSON");
    v["scenarios"][0].clone()
}

fn out_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-zenoh-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn scenario_c_places_with_perception_in_another_process() {
    let _one = one_at_a_time();
    let port = free_port();
    let mut p = perceive(port, "c");
    let r = result(demo(port, "c", None, &out_dir("c")));
    let _ = p.kill();
    let _ = p.wait();
    eprintln!("{r}");
    assert_eq!(r["placement_reached"], true, "placed: {r}");
    assert_eq!(r["collisions"], 0, "{r}");
    let z = &r["zenoh_obstacles"];
    // About 30 Hz over a 30 s run; at least a third of that arrives however
    // loaded the machine (the pipeline alone takes 10-25 ms per update here).
    assert!(z["accepted"].as_u64().unwrap() > 300, "{z}");
    assert_eq!(z["accepted"], z["received"], "every message valid: {z}");
}

#[test]
fn killing_perception_gives_sup04a_then_sup04b_and_restarting_it_recovers() {
    let _one = one_at_a_time();
    use rt_core::supervisor::Reason;
    let port = free_port();
    let dir = out_dir("kill");
    let mut p1 = perceive(port, "a");
    let started = Instant::now();
    let d = demo(port, "a", Some(16.0), &dir);
    // Tracking from about 0.5 s; the perception process is killed at 6 s
    // (SIGKILL: no goodbye on the link) and a new one started at 8.5 s.
    std::thread::sleep(Duration::from_secs(6).saturating_sub(started.elapsed()));
    p1.kill().unwrap();
    let _ = p1.wait();
    std::thread::sleep(Duration::from_millis(8500).saturating_sub(started.elapsed()));
    let mut p2 = perceive(port, "a");
    let r = result(d);
    let _ = p2.kill();
    let _ = p2.wait();
    let z = &r["zenoh_obstacles"];
    assert_eq!(z["publisher_changes"], 1, "the restarted publisher is taken: {z}");

    let bytes = std::fs::read(r["recording"].as_str().unwrap()).unwrap();
    let inp = teleop_recording::replay_inputs(&bytes).unwrap();
    let core = &inp.core.supervisor;
    // The kill: the longest gap between obstacle buffers.
    let mut seqs: Vec<u64> = inp.obstacles.keys().copied().collect();
    seqs.sort();
    let (last, next) = seqs
        .windows(2)
        .map(|w| (w[0], w[1]))
        .max_by_key(|(a, b)| inp.obstacles[b].stamp_ns - inp.obstacles[a].stamp_ns)
        .expect("buffers before and after the kill");
    let stamp_last = inp.obstacles[&last].stamp_ns;
    let gap_ns = inp.obstacles[&next].stamp_ns - stamp_last;
    assert!(gap_ns > 1_500_000_000, "the kill shows as a gap of {gap_ns} ns");
    let on_last: Vec<_> = inp.cycles.iter().filter(|c| c.obstacles_seq == last).collect();
    let age = |c: &rt_core::telemetry::CycleRecord| c.now_ns - stamp_last;
    // The first cycle that saw the data older than `timeout_ns`. On time it
    // is within a period of the timeout; on a loaded machine the executor
    // skips missed periods (never bursts), so it may come later, and the
    // rule is that *this* cycle reacts: not one before it, not one after.
    let first_past = |timeout_ns: u64| on_last.iter().find(|c| age(c) > timeout_ns).expect("cycles past the timeout");
    let late_ms = |c: &rt_core::telemetry::CycleRecord, timeout_ns: u64| (age(c) - timeout_ns) as f64 / 1e6;
    // SUP-04a: the speed is scaled from the first cycle past the slow
    // timeout, and not before.
    let slow = on_last.iter().find(|c| c.speed_scale < 1.0).expect("SUP-04a fired");
    let past_slow = first_past(core.obstacle_slow_timeout_ns);
    assert_eq!(
        slow.now_ns,
        past_slow.now_ns,
        "SUP-04a at an age of {} ns, not at the first cycle past the timeout",
        age(slow)
    );
    assert_eq!(slow.speed_scale, core.stale_speed_scale);
    // SUP-04b: Hold from the first cycle past the hold timeout.
    let hold = on_last
        .iter()
        .find(|c| c.transition.is_some_and(|t| t.2 == Reason::PerceptionStale as u8))
        .expect("SUP-04b fired");
    assert_eq!(hold.state, rt_core::supervisor::SupervisorState::Hold as u8);
    let past_hold = first_past(core.obstacle_hold_timeout_ns);
    assert_eq!(
        hold.now_ns,
        past_hold.now_ns,
        "SUP-04b at an age of {} ns, not at the first cycle past the timeout",
        age(hold)
    );
    // How late those cycles ran (0-1 ms on a quiet machine). 50 ms: the CI
    // runner is 2 shared cores running the perception process, the
    // controller and the recorder; a stall that long would show the loop,
    // not the rule, is broken.
    eprintln!(
        "SUP-04a {:.3} ms, SUP-04b {:.3} ms past their timeouts",
        late_ms(slow, core.obstacle_slow_timeout_ns),
        late_ms(hold, core.obstacle_hold_timeout_ns)
    );
    assert!(late_ms(slow, core.obstacle_slow_timeout_ns) < 50.0 && late_ms(hold, core.obstacle_hold_timeout_ns) < 50.0);
    // No cycle tracked at full speed on the stale data after the slow timeout.
    assert!(on_last
        .iter()
        .filter(|c| age(c) > core.obstacle_slow_timeout_ns + 2_000_000)
        .all(|c| c.state != 1 || c.speed_scale <= core.stale_speed_scale));
    // Recovery: after the restart the arm tracks again at full speed.
    let t_next = inp.obstacles[&next].stamp_ns;
    assert!(
        inp.cycles.iter().any(|c| c.now_ns > t_next && c.state == 1 && c.speed_scale == 1.0),
        "tracking at full speed again after the restart"
    );
    assert_eq!(r["collisions"], 0);
}

/// A peer the project did not write: eclipse-zenoh's Python API, coded from
/// docs/message-formats.md alone (scripts/zenoh_peer.py), subscribes to the
/// telemetry and checks every documented field, and publishes obstacles,
/// every tenth from a clock 2 s ahead, which the controller must refuse.
#[test]
fn an_independent_python_zenoh_peer_decodes_the_telemetry_and_feeds_obstacles() {
    let _one = one_at_a_time();
    let port = free_port();
    let dir = out_dir("python");
    let d = demo(port, "a", Some(7.0), &dir);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/zenoh_peer.py");
    let peer = Command::new("python3")
        .args([script, &format!("tcp/127.0.0.1:{port}"), "fr3", "5"])
        .stderr(Stdio::inherit())
        .output()
        .expect("python3 runs (scripts/test.sh installs eclipse-zenoh)");
    assert!(peer.status.success(), "zenoh_peer.py failed (is eclipse-zenoh 1.10.2 installed?)");
    let s: serde_json::Value = serde_json::from_slice(&peer.stdout).unwrap();
    let r = result(d);
    eprintln!("peer: {s}\ncontroller: {}", r["zenoh_obstacles"]);
    assert_eq!(s["errors"], serde_json::json!([]), "every message as documented");
    // 100 Hz for 5 s; a fifth of that on a loaded 2-core machine.
    assert!(s["states"].as_u64().unwrap() >= 100, "{s}");
    assert!(s["supervisor"]["Tracking"].as_u64().unwrap_or(0) > 0, "the arm tracked on the peer's obstacles: {s}");
    assert_eq!(s["t_s_decreased"], 0);
    assert!(s["scenes"].as_u64().unwrap() >= 10 && s["max_scene_obstacles"] == 2, "{s}");
    let z = &r["zenoh_obstacles"];
    assert!(z["accepted"].as_u64().unwrap() >= 10, "{z}");
    let ahead = z["future_stamp"].as_u64().unwrap();
    assert!(ahead >= 1 && ahead <= s["published_ahead"].as_u64().unwrap(), "the clock 2 s ahead is refused: {z}");
    assert_eq!((z["malformed"].as_u64(), z["schema"].as_u64(), z["invalid"].as_u64()), (Some(0), Some(0), Some(0)));
    assert_eq!(r["collisions"], 0);
}

/// `teleop bench zenoh --realtime --lowlatency`: every message arrives
/// through the controller's own subscriber, the figures are ordered, the loop
/// ran in both phases, on its own CPU.
#[test]
fn bench_zenoh_reports_both_paths_and_both_loop_phases() {
    let _one = one_at_a_time();
    let out = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["bench", "zenoh", "--messages", "60", "--rate-hz", "50", "--realtime", "--lowlatency", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["zenoh"]["received"], 60, "{v}");
    assert_eq!(v["in_process"]["received"], 60);
    assert_eq!(v["refused"], 0);
    assert!(v["payload_bytes"].as_u64().unwrap() > 5000, "64 primitives: {v}");
    for path in ["zenoh", "in_process"] {
        let f = &v[path];
        assert!(f["p50_us"].as_f64().unwrap() > 0.0 && f["p50_us"].as_f64() <= f["p99_us"].as_f64(), "{f}");
    }
    for phase in ["with_traffic", "without_traffic"] {
        assert!(v["loop"][phase]["cycles"].as_u64().unwrap() > 100, "{v}");
    }
    // As deployed: the loop on the last CPU, everything else off it (SCHED_FIFO
    // where allowed; a refusal is a warning, not a failure).
    assert_eq!(v["lowlatency"], true);
    let rt = &v["loop"]["realtime"];
    let n = std::thread::available_parallelism().unwrap().get().min(16);
    assert_eq!(rt["loop_cpu"], n - 1, "{rt}");
    if n > 1 {
        assert!(rt["other_cpus"].as_array().unwrap().iter().all(|c| c.as_u64() != Some(n as u64 - 1)), "{rt}");
    }
    assert!(rt["fifo_priority"] == 80 || !rt["warnings"].as_array().unwrap().is_empty(), "{rt}");
}

/// The operator over Zenoh, the third input: `teleop serve` with only
/// `operator.zenoh` (no ZMQ, no HTTP) follows a Zenoh publisher; a second
/// one is refused while the first holds control (the single-operator rule),
/// and garbage is counted, never followed.
#[test]
fn serve_follows_an_operator_over_zenoh_and_refuses_a_second_one() {
    let _one = one_at_a_time();
    use teleop_operator::message::{to_json, Buttons};
    use zenoh::Wait;
    let port = free_port();
    let cfg = std::env::temp_dir().join(format!("teleop-zenoh-operator-{}.toml", std::process::id()));
    std::fs::write(
        &cfg,
        format!(
            "version = 1\nduration_s = 6.0\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n\
             [realtime]\nwatchdog_stall_periods = 1000\n\
             [operator]\nsource = \"live\"\nzmq = \"\"\nhttp = \"\"\nzenoh = true\n\
             [zenoh]\nrobot_id = \"arm-7\"\nlisten = [\"tcp/127.0.0.1:{port}\"]\ntelemetry = false\n\
             [core.supervisor]\nstate_timeout_ns = 200000000\nvr_hold_timeout_ns = 300000000\n"
        ),
    )
    .unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["serve", "--config", cfg.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let zc = teleop_zenoh::ZenohConfig {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..teleop_zenoh::ZenohConfig::loopback("arm-7")
    };
    let session = zc.open().unwrap();
    let publisher = session.declare_publisher(zc.key("operator")).wait().unwrap();
    std::thread::sleep(Duration::from_millis(700));
    let t0 = Instant::now();
    let (mut sent, mut intruder) = (0u64, 0u64);
    for i in 1..=350u64 {
        let t = t0.elapsed().as_secs_f64();
        let w = 2.0 * std::f64::consts::PI * t / 4.0;
        let p = [0.4 + 0.05 * w.cos(), 0.05 * w.sin(), 0.4];
        let held = Buttons { deadman: t >= 0.25, clutch: false, gripper: false };
        let stamp = rt_core::executor::monotonic_ns();
        publisher.put(to_json(i, stamp, p, [0.0, 0.0, 0.0, 1.0], held)).wait().unwrap();
        sent += 1;
        if i % 35 == 0 {
            // Another operator, while the first holds control.
            let mut m: serde_json::Value =
                serde_json::from_str(&to_json(i, stamp, p, [0.0, 0.0, 0.0, 1.0], held)).unwrap();
            m["operator"] = serde_json::json!("intruder");
            publisher.put(m.to_string()).wait().unwrap();
            intruder += 1;
            publisher.put(&b"\x00garbage{"[..]).wait().unwrap();
        }
        std::thread::sleep(Duration::from_secs_f64(1.0 / 90.0));
    }
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    let summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    let op = &summary["operator"];
    eprintln!("sent {sent} (+{intruder} intruder): {op}");
    assert!(op["accepted"].as_u64().unwrap() > 250, "{summary}");
    assert_eq!(op["control_granted"], 1, "one operator held control: {summary}");
    assert_eq!(op["refused_operator"], intruder, "the second operator is refused: {summary}");
    assert_eq!(op["malformed"], intruder, "{summary}");
    assert!(summary["cycles_per_state"][1].as_u64().unwrap() > 1000, "the arm tracked: {summary}");
    assert_eq!(summary["cycles_per_state"][4], 0, "{summary}");
}

/// Two robots on one Zenoh network: two `teleop serve` instances (robot ids
/// `arm-1`, `arm-2`, each listening on its own port), one perception process
/// feeding both, an operator for `arm-1` only. No cross-talk: `arm-1`
/// tracks, `arm-2` never sees an operator message, and each gets its own
/// obstacles (none refused as another robot's). The controllers and the
/// perception process use Zenoh's low-latency transport, the test's operator
/// session the default one.
#[test]
fn two_controllers_one_perception_process_no_cross_talk() {
    let _one = one_at_a_time();
    use teleop_operator::message::{to_json, Buttons};
    use zenoh::Wait;
    let ports = [free_port(), free_port()];
    let serve = |id: &str, port: u16| {
        let cfg = std::env::temp_dir().join(format!("teleop-zenoh-{id}-{}.toml", std::process::id()));
        std::fs::write(
            &cfg,
            format!(
                "version = 1\nduration_s = 7.0\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n\
                 [realtime]\nwatchdog_stall_periods = 1000\n\
                 [operator]\nsource = \"live\"\nzmq = \"\"\nhttp = \"\"\nzenoh = true\n\
                 [perception]\nsource = \"zenoh\"\n\
                 [zenoh]\nrobot_id = \"{id}\"\nlisten = [\"tcp/127.0.0.1:{port}\"]\nlowlatency = true\n\
                 [core.supervisor]\nstate_timeout_ns = 200000000\nvr_hold_timeout_ns = 300000000\n"
            ),
        )
        .unwrap();
        Command::new(env!("CARGO_BIN_EXE_teleop"))
            .args(["serve", "--config", cfg.to_str().unwrap()])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    };
    let (s1, s2) = (serve("arm-1", ports[0]), serve("arm-2", ports[1]));
    let mut p = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["perceive", "--robot", "fr3", "--publish", "zenoh", "--scenario", "a", "--duration-s", "30"])
        .args(["--robot-id", "arm-1", "--robot-id", "arm-2", "--zenoh-lowlatency"])
        .args(["--connect", &format!("tcp/127.0.0.1:{}", ports[0])])
        .args(["--connect", &format!("tcp/127.0.0.1:{}", ports[1])])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    // The operator publishes for arm-1 only, connected to both controllers.
    let zc = teleop_zenoh::ZenohConfig {
        connect: ports.iter().map(|p| format!("tcp/127.0.0.1:{p}")).collect(),
        ..teleop_zenoh::ZenohConfig::loopback("arm-1")
    };
    let session = zc.open().unwrap();
    let publisher = session.declare_publisher(zc.key("operator")).wait().unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let t0 = Instant::now();
    for i in 1..=400u64 {
        let t = t0.elapsed().as_secs_f64();
        let w = 2.0 * std::f64::consts::PI * t / 4.0;
        let held = Buttons { deadman: t >= 0.25, clutch: false, gripper: false };
        let p = [0.4 + 0.05 * w.cos(), 0.05 * w.sin(), 0.4];
        publisher.put(to_json(i, rt_core::executor::monotonic_ns(), p, [0.0, 0.0, 0.0, 1.0], held)).wait().unwrap();
        std::thread::sleep(Duration::from_secs_f64(1.0 / 90.0));
    }
    let summary = |c: Child| -> serde_json::Value {
        let out = c.wait_with_output().unwrap();
        assert_eq!(out.status.code(), Some(0));
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap()
    };
    let (r1, r2) = (summary(s1), summary(s2));
    let _ = p.kill();
    let _ = p.wait();
    eprintln!("arm-1: {r1}\narm-2: {r2}");
    assert!(r1["operator"]["accepted"].as_u64().unwrap() > 300, "{r1}");
    assert!(r1["cycles_per_state"][1].as_u64().unwrap() > 1000, "arm-1 tracked: {r1}");
    assert_eq!(r2["operator"]["accepted"], 0, "arm-2 took none of arm-1's operator messages: {r2}");
    assert_eq!(r2["cycles_per_state"][1], 0, "{r2}");
    for r in [&r1, &r2] {
        let z = &r["zenoh_obstacles"];
        // One process runs both robots' pipelines on 2 cores beside two
        // controllers: measured 47-48 per robot in 7 s with a CI build and a
        // release build also running, so the bound is 20, still proof that
        // each controller was fed.
        assert!(z["accepted"].as_u64().unwrap() > 20, "{z}");
        assert_eq!(z["accepted"], z["received"], "none refused, none another robot's: {z}");
    }
}

/// Two network namespaces joined by a veth pair, created for one test and
/// deleted when it ends: the controller in one, perception in the other,
/// each with only its own loopback and the pair's link (10.77.0.1 and
/// 10.77.0.2). Needs root and iproute2.
struct NetnsPair {
    perception: String,
    controller: String,
}

impl NetnsPair {
    const PERCEPTION_IP: &'static str = "10.77.0.1";
    const CONTROLLER_IP: &'static str = "10.77.0.2";

    fn create() -> Result<Self, String> {
        let id = std::process::id();
        let ip = |args: &[&str]| -> Result<(), String> {
            let o = Command::new("ip").args(args).output().map_err(|e| format!("ip: {e}"))?;
            if o.status.success() {
                Ok(())
            } else {
                Err(format!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&o.stderr).trim()))
            }
        };
        let pair = NetnsPair { perception: format!("teleop-zp-{id}"), controller: format!("teleop-zc-{id}") };
        let (p, c) = (pair.perception.as_str(), pair.controller.as_str());
        // Interface names are at most 15 bytes: "tzp" + a pid of up to 7 digits.
        let (vp, vc) = (format!("tzp{id}"), format!("tzc{id}"));
        ip(&["netns", "add", p])?;
        ip(&["netns", "add", c])?;
        ip(&["link", "add", &vp, "type", "veth", "peer", "name", &vc])?;
        ip(&["link", "set", &vp, "netns", p])?;
        ip(&["link", "set", &vc, "netns", c])?;
        for (ns, dev, addr) in [(p, &vp, Self::PERCEPTION_IP), (c, &vc, Self::CONTROLLER_IP)] {
            ip(&["-n", ns, "addr", "add", &format!("{addr}/24"), "dev", dev])?;
            ip(&["-n", ns, "link", "set", dev, "up"])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
        }
        Ok(pair)
    }

    fn exec(ns: &str) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns, env!("CARGO_BIN_EXE_teleop")]);
        c
    }
}

impl Drop for NetnsPair {
    fn drop(&mut self) {
        // Deleting a namespace deletes its end of the veth pair, and so the pair.
        for ns in [&self.perception, &self.controller] {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
    }
}

/// Perception and the controller on two "hosts": network namespaces that
/// share no interface but a veth link, so every obstacle and every state
/// message crosses a real (virtual) network, not loopback. Scenario A
/// places with no collision, fed only from the other namespace.
#[test]
fn across_two_network_namespaces_scenario_a_places() {
    let _one = one_at_a_time();
    let ns = match NetnsPair::create() {
        Ok(ns) => ns,
        Err(e) => {
            // Not root, or no iproute2: the loopback tests above still ran.
            eprintln!("SKIPPED: cannot create network namespaces here ({e})");
            return;
        }
    };
    let endpoint = format!("tcp/{}:7447", NetnsPair::CONTROLLER_IP);
    let out = out_dir("netns");
    let demo = NetnsPair::exec(&ns.controller)
        .args(["demo", "--scenario", "a", "--perception-link", "zenoh", "--json"])
        .args(["--zenoh-listen", &endpoint])
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut p = NetnsPair::exec(&ns.perception)
        .args(["perceive", "--robot", "fr3", "--publish", "zenoh", "--scenario", "a", "--duration-s", "120"])
        .args(["--connect", &endpoint])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    // The controller's namespace cannot reach the perception side's
    // loopback: the one way in is the veth link.
    let probe = Command::new("ip")
        .args(["netns", "exec", &ns.perception, "python3", "-c"])
        .arg(format!(
            "import socket,sys\ntry:\n socket.create_connection(('127.0.0.1',{}),timeout=1)\n sys.exit(1)\nexcept OSError:\n sys.exit(0)",
            7447
        ))
        .status()
        .unwrap();
    assert!(probe.success(), "the perception namespace has no controller on its own loopback");
    let r = result(demo);
    let _ = p.kill();
    let _ = p.wait();
    eprintln!("{r}");
    assert_eq!(r["placement_reached"], true, "placed: {r}");
    assert_eq!(r["collisions"], 0, "{r}");
    let z = &r["zenoh_obstacles"];
    assert!(z["accepted"].as_u64().unwrap() > 100, "fed across the namespaces: {z}");
    assert_eq!(z["accepted"], z["received"], "every message valid: {z}");
}

/// Through a Zenoh router (eclipse-zenoh's, scripts/zenoh_router.py) that is
/// killed and restarted: `teleop serve` in client mode and the perception
/// process both reach each other only through it. While it is down no
/// obstacle arrives; once it is back on the same port, both sessions
/// reconnect by themselves and the obstacles flow again, from the same
/// publisher run (no restart of either process).
#[test]
fn the_link_survives_a_router_restart() {
    use std::io::BufRead;
    let _one = one_at_a_time();
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/zenoh_router.py");
    let router = || {
        let mut r = Command::new("python3")
            .args([script, &endpoint])
            .stdout(Stdio::piped())
            .spawn()
            .expect("python3 runs (scripts/test.sh installs eclipse-zenoh)");
        let mut line = String::new();
        std::io::BufReader::new(r.stdout.take().unwrap()).read_line(&mut line).unwrap();
        assert_eq!(line.trim(), "ready", "the router listens");
        r
    };
    let mut r1 = router();
    let dir = out_dir("router");
    std::fs::create_dir_all(&dir).unwrap();
    let recording = dir.join("serve.mcap");
    let cfg = dir.join("serve.toml");
    std::fs::write(
        &cfg,
        format!(
            "version = 1\nduration_s = 13.0\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n\
             [realtime]\nwatchdog_stall_periods = 1000\n\
             [operator]\nsource = \"live\"\nzmq = \"\"\nhttp = \"\"\nzenoh = true\n\
             [perception]\nsource = \"zenoh\"\n\
             [zenoh]\nrobot_id = \"arm-r\"\nmode = \"client\"\nconnect = [\"{endpoint}\"]\n\
             [recording]\npath = \"{}\"\n",
            recording.display()
        ),
    )
    .unwrap();
    let started = Instant::now();
    let serve = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["serve", "--config", cfg.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut p = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["perceive", "--robot", "fr3", "--publish", "zenoh", "--scenario", "a", "--duration-s", "60"])
        .args(["--robot-id", "arm-r", "--connect", &endpoint])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Down from 5 s to 7.5 s.
    std::thread::sleep(Duration::from_secs(5).saturating_sub(started.elapsed()));
    r1.kill().unwrap();
    let _ = r1.wait();
    std::thread::sleep(Duration::from_millis(7500).saturating_sub(started.elapsed()));
    let mut r2 = router();
    let out = serve.wait_with_output().unwrap();
    let _ = (p.kill(), r2.kill());
    let _ = (p.wait(), r2.wait());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    let summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    let z = &summary["zenoh_obstacles"];
    eprintln!("{z}");
    assert_eq!(z["publisher_changes"], 0, "the same perception process throughout: {z}");
    assert_eq!(z["accepted"], z["received"], "{z}");
    // The recording: buffers before the kill, a gap while the router was
    // down, and buffers again after it came back.
    let inp = teleop_recording::replay_inputs(&std::fs::read(&recording).unwrap()).unwrap();
    let mut stamps: Vec<u64> = inp.obstacles.values().map(|b| b.stamp_ns).collect();
    stamps.sort();
    let gap = stamps.windows(2).map(|w| w[1] - w[0]).max().unwrap();
    let at = stamps.windows(2).position(|w| w[1] - w[0] == gap).unwrap();
    let (before, after) = (at + 1, stamps.len() - at - 1);
    eprintln!("{before} buffers before the gap of {:.2} s, {after} after", gap as f64 / 1e9);
    // Down 2.5 s; reconnecting takes Zenoh up to about a second more here.
    assert!(gap > 1_500_000_000 && gap < 6_000_000_000, "gap {gap} ns");
    assert!(before > 30 && after > 30, "{before} before, {after} after the restart");
}
