//! A run at 1 kHz with the plant in a separate process over UDP on loopback
//! (`teleop plant`), recorded to MCAP, read back (here and by the Python
//! `mcap` package as an independent reader), and replayed bit-identically.
//! Duration: `TELEOP_SESSION_SECONDS` (default 60).

use rt_core::control_core::CoreConfig;
use rt_core::geometry::{HalfSpace, Primitive, Sphere};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::{Transform, Vec3};
use rt_core::model::MAX_JOINTS;
use rt_core::model::READY_Q;
use rt_core::obstacles::{Obstacle, ObstacleBuffer};
use std::process::{Command, Stdio};
use teleop_recording::RecordingSink;
use teleop_recording::{read_file, replay, summarize, CHANNELS};
use teleop_robot_link::PlantLink;
use teleop_runtime::{run_session, OperatorCommand, OperatorSource, SessionConfig};

fn free_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn udp_plant_session_records_every_channel_and_replays_bit_identically() {
    let secs: f64 = std::env::var("TELEOP_SESSION_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(60.0);
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let mut plant = Command::new(env!("CARGO_BIN_EXE_teleop"))
        // This shared VM stalls threads for tens of ms now and then: allow 200 missed periods, not 20.
        .args([
            "plant",
            "--robot",
            "fr3",
            "--listen",
            &addr,
            "--max-missed",
            "200",
            "--duration-s",
            &format!("{}", secs + 15.0),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("teleop plant starts");
    std::thread::sleep(std::time::Duration::from_millis(300));

    let model = teleop::demo::demo_model().unwrap();
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    let mut kin = Kinematics::new();
    forward_kinematics(&model, &q0, &mut kin);
    let start = kin.world_t_tip;
    let mut core = CoreConfig::default();
    // This shared VM stalls threads for tens of ms now and then (CI once saw
    // a 173 ms stall of the loop itself); the real robot's 3 ms state timeout
    // would turn each stall of the plant process into a Fault. That is the
    // only allowance: SUP-06's consistency check keeps its 0.05 rad, since it
    // judges each state against the command it answers (a stalled plant's
    // last state answers an older command, and matches it), up to
    // COMMAND_HISTORY (256 ms) behind.
    core.supervisor.state_timeout_ns = 1_000_000_000;
    let dir = std::env::temp_dir().join(format!("teleop-session-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("session.mcap");
    let robot = PlantLink::Udp(addr.parse().unwrap()).open(&model, &q0).expect("the plant answers");
    let mut cfg =
        SessionConfig { duration_s: secs, watchdog_stall_periods: 1000, ..SessionConfig::new(&model, core, robot) };
    cfg.telemetry.push(Box::new(RecordingSink::new(&file, &model, "fr3", &core)));
    // The operator engages at the arm's pose, circles, releases the deadman for a while, re-engages.
    let operator = Box::new(move |t: f64| {
        // Every 5 s: one full circle in 3 s, back at the start, deadman released 3.0-3.5 s, re-engage.
        let phase = t % 5.0;
        let deadman = !(3.0..3.5).contains(&phase) && t > 0.2;
        let a = (phase / 3.0).min(1.0) * std::f64::consts::TAU;
        let off = Vec3::new(0.04 * (a.cos() - 1.0), 0.04 * a.sin(), 0.0);
        let world_t_target = Transform::new(start.rot, start.pos + off);
        Some(OperatorCommand { world_t_target, deadman, clutch: false, gripper: phase > 2.0 })
    });
    let obstacles = Box::new(move |t: f64, _: &rt_core::control_core::RobotState| {
        let mut b = ObstacleBuffer::new();
        b.push(Obstacle {
            id: 0,
            primitive: Primitive::HalfSpace(HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0), offset: 0.0 }),
            velocity: Vec3::zeros(),
        })
        .unwrap();
        let v = Vec3::new(0.0, 0.2, 0.0);
        let c = Vec3::new(0.55, -0.8 + 0.2 * (t % 8.0), 0.45);
        b.push(Obstacle { id: 1, primitive: Primitive::Sphere(Sphere { center: c, radius: 0.05 }), velocity: v })
            .unwrap();
        Some(b)
    });
    let rep = run_session(cfg, OperatorSource::Script(operator), obstacles).expect("session runs");
    let _ = plant.kill();
    let out = plant.wait_with_output().unwrap();
    let ex = rep.executor.unwrap();
    eprintln!(
        "cycles {} missed {} jitter p50/p99/max {}/{}/{} us compute p50/p99/max {}/{}/{} us dropped {} records {} messages {} states {:?} link {:?} plant rx {} missed {} reflex {} stderr {}",
        ex.cycles,
        ex.missed_periods,
        ex.jitter.p50_ns / 1000,
        ex.jitter.p99_ns / 1000,
        ex.jitter.max_ns / 1000,
        ex.compute.p50_ns / 1000,
        ex.compute.p99_ns / 1000,
        ex.compute.max_ns / 1000,
        rep.telemetry_dropped,
        rep.records_written,
        rep.mcap_messages,
        rep.cycles_per_state,
        rep.robot.link,
        rep.robot.received,
        rep.robot.missed,
        rep.robot.reflex,
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(rep.recorder_error.is_none(), "{:?}", rep.recorder_error);
    assert_eq!(rep.telemetry_dropped, 0, "the recorder kept up");
    assert_eq!(rep.records_written, ex.cycles, "one record per cycle");
    assert!(ex.cycles as f64 >= secs * 1000.0 * 0.9, "ran at 1 kHz: {} cycles", ex.cycles);
    assert_eq!(rep.robot.reflex, 0, "the plant saw no limit violation");
    assert!(rep.cycles_per_state[1] > 0 && rep.cycles_per_state[2] > 0, "tracked and held: {:?}", rep.cycles_per_state);
    let faults: Vec<_> = rep.transitions.iter().filter(|t| t.to == 4).collect();
    assert_eq!(rep.cycles_per_state[4], 0, "no fault: (cycle, from, to, reason) {faults:?}");

    // Read back.
    let bytes = read_file(&file).unwrap();
    let s = summarize(&bytes).unwrap();
    for (topic, schema) in CHANNELS {
        // The FCI state's own channel: only a robot over FCI writes it.
        if topic == "/robot/fci" {
            assert_eq!(s.counts.get(topic).copied().unwrap_or(0), 0);
            continue;
        }
        assert!(s.counts.get(topic).copied().unwrap_or(0) > 0, "channel {topic} has messages");
        assert_eq!(s.schemas.get(topic).map(String::as_str), Some(schema));
    }
    assert_eq!(s.counts["/teleop/cycle"], ex.cycles);
    assert!(s.sequence_gaps.is_empty(), "{:?}", &s.sequence_gaps[..s.sequence_gaps.len().min(5)]);
    assert_eq!(s.cycle_gaps, 0);

    // Replay.
    let r = replay(&bytes).unwrap();
    assert_eq!(r.first_divergence, None, "replay diverged");
    assert_eq!(r.cycles, ex.cycles);
    let cli = Command::new(env!("CARGO_BIN_EXE_teleop")).args(["replay", file.to_str().unwrap()]).output().unwrap();
    assert!(cli.status.success(), "{}", String::from_utf8_lossy(&cli.stderr));
    let v: serde_json::Value = serde_json::from_slice(&cli.stdout).unwrap();
    assert_eq!(v["identical"], true);

    // The independent reader.
    let py = Command::new("python3")
        .args([concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/read_mcap.py"), file.to_str().unwrap()])
        .output();
    match py {
        Ok(o) if o.status.success() => {
            let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            eprintln!("python mcap: {} messages", v["messages"]);
            for (topic, n) in &s.counts {
                assert_eq!(v["channels"][topic]["messages"].as_u64(), Some(*n), "python count for {topic}");
            }
            assert_eq!(v["sequence_gaps"], 0);
            assert_eq!(v["json_errors"], 0);
        }
        other => {
            assert!(std::env::var("CI").is_err(), "CI must install the Python mcap package: {other:?}");
            eprintln!("skipped the Python reader: {other:?}");
        }
    }
    let _ = std::fs::remove_file(&file);
}

#[test]
fn replay_reports_the_first_divergence_of_a_tampered_recording() {
    // A short in-process session, then one recorded command changed.
    let model = teleop::demo::demo_model().unwrap();
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    let mut kin = Kinematics::new();
    forward_kinematics(&model, &q0, &mut kin);
    let start = kin.world_t_tip;
    let dir = std::env::temp_dir().join(format!("teleop-tamper-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("s.mcap");
    let mut core = CoreConfig::default();
    core.supervisor.perception_required = false;
    core.supervisor.state_timeout_ns = 200_000_000;
    let robot = PlantLink::InProcess(Default::default()).open(&model, &q0).unwrap();
    let mut cfg =
        SessionConfig { duration_s: 1.0, watchdog_stall_periods: 1000, ..SessionConfig::new(&model, core, robot) };
    cfg.telemetry.push(Box::new(RecordingSink::new(&file, &model, "fr3", &core)));
    let operator = Box::new(move |t: f64| {
        let p = Transform::new(start.rot, start.pos + Vec3::new(0.0, 0.03 * (t * 3.0).sin(), 0.0));
        Some(OperatorCommand { world_t_target: p, deadman: t > 0.05, clutch: false, gripper: false })
    });
    let rep = run_session(cfg, OperatorSource::Script(operator), Box::new(|_, _| None)).unwrap();
    assert_eq!(rep.robot.reflex, 0);
    let bytes = read_file(&file).unwrap();
    assert_eq!(replay(&bytes).unwrap().first_divergence, None);
    // Rewrite the file with one command altered: the replay names that cycle.
    let inputs = teleop_recording::replay_inputs(&bytes).unwrap();
    let target = inputs.cycles.len() as u64 / 2;
    let mut out =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(dir.join("t.mcap")).unwrap())).unwrap();
    let mut ids = std::collections::HashMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let id = *ids.entry(m.channel.id).or_insert_with(|| {
            let sid =
                m.channel.schema.as_ref().map(|s| out.add_schema(&s.name, &s.encoding, &s.data).unwrap()).unwrap_or(0);
            out.add_channel(sid, &m.channel.topic, &m.channel.message_encoding, &m.channel.metadata).unwrap()
        });
        let mut data = m.data.to_vec();
        if m.channel.topic == "/teleop/cycle" {
            let mut v: serde_json::Value = serde_json::from_slice(&data).unwrap();
            if v["cycle"].as_u64() == Some(target) {
                let q = v["q_cmd"][2].as_f64().unwrap();
                v["q_cmd"][2] = serde_json::json!(q + 1e-12);
                data = serde_json::to_vec(&v).unwrap();
            }
        }
        out.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: id,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            },
            &data,
        )
        .unwrap();
    }
    out.finish().unwrap();
    drop(out);
    let tampered = read_file(&dir.join("t.mcap")).unwrap();
    let d = replay(&tampered).unwrap().first_divergence.expect("divergence found");
    assert_eq!((d.cycle, d.joint), (target, 2));
    let cli = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["replay", dir.join("t.mcap").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(cli.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&cli.stderr).contains(&format!("cycle {target}")));
}
