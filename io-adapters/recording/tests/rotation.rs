//! Long recordings: compressed chunks, and a session split into part files
//! by size or time. A short synthetic session (the real core against a
//! plant that follows the command exactly, a moving operator, obstacle
//! buffers that change and arrive ahead of the cycles that use them) is
//! recorded through `RecordingSink` several ways; every way reads back
//! (here and with the Python `mcap` package) and replays bit-identically
//! across the part boundaries.

use rt_core::clock::NoClock;
use rt_core::control_core::{ControlCore, CoreConfig, CycleInput, OperatorSample, RobotState};
use rt_core::geometry::{HalfSpace, Primitive, Sphere};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::Vec3;
use rt_core::model::{JointVector, RobotModel, MAX_JOINTS, READY_Q};
use rt_core::obstacles::{Obstacle, ObstacleBuffer};
use rt_core::telemetry::CycleRecord;
use std::path::{Path, PathBuf};
use teleop_description::robot_description::{load_builtin, BuiltinRobot, CollisionSource, LoadOptions};
use teleop_recording::{
    part_path, read_file, recording_parts, replay, replay_files, replay_inputs, replay_parts, summarize,
    summarize_parts, Compression, RecordingOptions, RecordingSink,
};
use teleop_runtime::TelemetrySink;

const CYCLES: u64 = 3000;
const PERIOD_NS: u64 = 1_000_000;

/// What the sink sees, in order: obstacle buffers and cycle records.
enum Event {
    Obstacles(Box<ObstacleBuffer>),
    Cycle(Box<CycleRecord>),
}

/// The model replay loads for `fr3` (so the recorded commands are the ones it computes).
fn model() -> RobotModel {
    let robot = BuiltinRobot::Fr3;
    let opts = LoadOptions {
        base: None,
        tip: robot.default_tip(),
        collision: CollisionSource::Urdf { tolerance_m: teleop_description::DEFAULT_SPHERE_TOLERANCE_M },
        dynamic_limits: None,
    };
    load_builtin(robot, &opts).unwrap().model
}

fn q0() -> JointVector {
    let mut q = [0.0; MAX_JOINTS];
    q[..7].copy_from_slice(&READY_Q);
    q
}

fn obstacles_at(k: u64, seq: u64) -> ObstacleBuffer {
    let mut b = ObstacleBuffer::new();
    b.push(Obstacle {
        id: 0,
        primitive: Primitive::HalfSpace(HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0), offset: 0.0 }),
        velocity: Vec3::zeros(),
    })
    .unwrap();
    let c = Vec3::new(0.55, -0.8 + 0.0002 * k as f64, 0.9);
    b.push(Obstacle {
        id: 1,
        primitive: Primitive::Sphere(Sphere { center: c, radius: 0.05 }),
        velocity: Vec3::zeros(),
    })
    .unwrap();
    b.seq = seq;
    b.stamp_ns = k * PERIOD_NS;
    b
}

/// The session: `CYCLES` cycles of the core; a new obstacle buffer every
/// 100 cycles, handed to the sink 3 cycles before the core uses it (as the
/// runtime's queue can); the operator circles with the deadman held.
fn session(model: &RobotModel, core_cfg: CoreConfig) -> Vec<Event> {
    let q0 = q0();
    let mut core = ControlCore::new(model, core_cfg, &q0).unwrap();
    let mut kin = Kinematics::new();
    forward_kinematics(model, &q0, &mut kin);
    let start = kin.world_t_tip;
    let q = start.quaternion_xyzw();
    let mut robot = Some(RobotState::at_rest(0, q0));
    let mut current = ObstacleBuffer::new();
    let mut events = Vec::new();
    let mut op: Option<OperatorSample> = None;
    for k in 0..CYCLES {
        let now = k * PERIOD_NS;
        if k == 0 {
            events.push(Event::Obstacles(Box::new(obstacles_at(0, 1))));
        }
        if (k + 3).is_multiple_of(100) {
            events.push(Event::Obstacles(Box::new(obstacles_at(k + 3, (k + 3) / 100 + 1))));
        }
        if k.is_multiple_of(100) {
            current = obstacles_at(k, k / 100 + 1);
        }
        if k.is_multiple_of(11) {
            let a = now as f64 * 1e-9 * 2.0;
            op = Some(OperatorSample {
                seq: k / 11 + 1,
                stamp_ns: now,
                deadman: k >= 20,
                clutch: false,
                gripper: false,
                position: [start.pos.x + 0.03 * (a.cos() - 1.0), start.pos.y + 0.03 * a.sin(), start.pos.z],
                quaternion_xyzw: q,
            });
        }
        let input = CycleInput {
            now_ns: now,
            operator: op.as_ref(),
            robot: robot.as_ref(),
            obstacles: &current,
            watchdog_fault: false,
            recording_failed: false,
            suggestion: None,
        };
        let out = core.cycle(&input, &NoClock);
        let r = CycleRecord::new(k, now, op.as_ref(), robot.as_ref(), current.seq, false, &out);
        events.push(Event::Cycle(Box::new(r)));
        robot = Some(RobotState::at_rest(now + PERIOD_NS, out.q_cmd).answering(out.command_seq));
    }
    // The arm followed the operator: the commands replay compares change.
    let q_end = robot.unwrap().q;
    assert!((0..7).any(|j| (q_end[j] - q0[j]).abs() > 1e-3), "the arm moved: {q_end:?}");
    events
}

fn record(path: &Path, model: &RobotModel, core: &CoreConfig, events: &[Event], opts: RecordingOptions) -> u64 {
    let mut sink: Box<dyn TelemetrySink> = Box::new(RecordingSink::new(path, model, "fr3", core).with_options(opts));
    sink.start(&q0()).unwrap();
    for e in events {
        match e {
            Event::Obstacles(b) => sink.obstacles(b).unwrap(),
            Event::Cycle(r) => sink.cycle(r).unwrap(),
        }
    }
    sink.finish().unwrap()
}

fn core_cfg() -> CoreConfig {
    let mut c = CoreConfig::default();
    c.supervisor.perception_required = false;
    c
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-rotation-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The Python `mcap` package reads `file`: its message count and sequence
/// check. `None` when Python or the package is missing (outside CI).
fn python_reads(file: &Path) -> Option<serde_json::Value> {
    let py = std::process::Command::new("python3")
        .args([concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/read_mcap.py"), file.to_str().unwrap()])
        .output();
    match py {
        Ok(o) if o.status.success() => Some(serde_json::from_slice(&o.stdout).unwrap()),
        other => {
            assert!(
                std::env::var("CI").is_err(),
                "CI must install the Python mcap package (and zstandard, lz4): {other:?}"
            );
            eprintln!("skipped the Python reader: {other:?}");
            None
        }
    }
}

fn cycle_range(bytes: &[u8]) -> (u64, u64) {
    let c = replay_inputs(bytes).unwrap().cycles;
    (c.first().unwrap().cycle, c.last().unwrap().cycle)
}

#[test]
fn a_session_split_by_size_reads_back_and_replays_across_the_parts_bit_identically() {
    let model = model();
    let core = core_cfg();
    let events = session(&model, core);
    let d = dir("size");
    let path = d.join("session.mcap");
    let max = 120_000;
    let opts = RecordingOptions { max_file_bytes: Some(max), ..Default::default() };
    let messages = record(&path, &model, &core, &events, opts);
    let parts = recording_parts(&path);
    assert_eq!(parts[1], d.join("session.0001.mcap"));
    assert!(parts.len() >= 3, "rotated into several parts: {parts:?}");
    let bytes: Vec<Vec<u8>> = parts.iter().map(|p| read_file(p).unwrap()).collect();
    let sizes: Vec<usize> = bytes.iter().map(Vec::len).collect();
    eprintln!("{} parts, sizes {sizes:?} (max_file_bytes {max})", parts.len());
    // A part closes at the first cycle boundary past the limit: over it by
    // at most a chunk (max/4 uncompressed) and the summary.
    for s in &sizes[..sizes.len() - 1] {
        assert!((*s as u64) >= max && (*s as u64) < 2 * max, "part size {s}");
    }
    let mut next = 0;
    let mut python_total = 0;
    for (k, b) in bytes.iter().enumerate() {
        // Each part is a complete recording: its own /meta (with its index), sequences from 0.
        let s = summarize(b).unwrap();
        assert_eq!(s.counts["/meta"], 1);
        assert!(s.sequence_gaps.is_empty(), "part {k}: {:?}", s.sequence_gaps);
        assert_eq!(s.cycle_gaps, 0);
        assert_eq!(replay_inputs(b).unwrap().part, k as u32);
        // Cycle records consecutive across the parts.
        let (first, last) = cycle_range(b);
        assert_eq!(first, next, "part {k} continues the cycle index");
        next = last + 1;
        if let Some(v) = python_reads(&parts[k]) {
            assert_eq!(v["sequence_gaps"], 0);
            assert_eq!(v["json_errors"], 0);
            assert_eq!(v["channels"]["/teleop/cycle"]["messages"].as_u64(), Some(s.counts["/teleop/cycle"]));
            python_total += v["messages"].as_u64().unwrap();
        }
    }
    assert_eq!(next, CYCLES);
    let all = summarize_parts(&bytes).unwrap();
    assert_eq!((all.parts, all.cycle_gaps, all.counts["/teleop/cycle"]), (parts.len() as u64, 0, CYCLES));
    assert_eq!(all.counts.values().sum::<u64>(), messages);
    if python_total > 0 {
        assert_eq!(python_total, messages, "the Python reader saw every message of every part");
    }
    // One core through all parts: bit-identical, given the first part or every part.
    let r = replay_files(std::slice::from_ref(&path)).unwrap();
    assert_eq!((r.cycles, r.first_divergence), (CYCLES, None));
    assert_eq!(replay_files(&parts).unwrap(), r);
    assert_eq!(replay_parts(bytes.iter().map(Ok::<_, String>)).unwrap(), r);
    // A later part alone, or parts out of order, are refused by name.
    let e = replay(&bytes[1]).unwrap_err();
    assert!(e.contains("part 1") && e.contains("part 0"), "{e}");
    let e = replay_files(&[parts[0].clone(), parts[2].clone()]).unwrap_err();
    assert!(e.contains("session.0002.mcap") && e.contains("expected part 1"), "{e}");
    // A new recording at the same path takes the old parts away.
    record(&path, &model, &core, &events[..500], RecordingOptions::default());
    assert_eq!(recording_parts(&path), vec![path.clone()]);
    let n = events[..500].iter().filter(|e| matches!(e, Event::Cycle(_))).count() as u64;
    assert_eq!(replay_files(&[path]).unwrap().cycles, n);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn compressed_recordings_are_smaller_and_a_session_split_by_time_replays() {
    let model = model();
    let core = core_cfg();
    let events = session(&model, core);
    let d = dir("compression");
    let mut sizes = Vec::new();
    for c in [Compression::None, Compression::Lz4, Compression::Zstd] {
        let path = d.join(format!("{}.mcap", c.name()));
        record(&path, &model, &core, &events, RecordingOptions { compression: c, ..Default::default() });
        let bytes = read_file(&path).unwrap();
        assert_eq!(summarize(&bytes).unwrap().counts["/teleop/cycle"], CYCLES);
        if let Some(v) = python_reads(&path) {
            assert_eq!(v["json_errors"], 0);
            assert_eq!(v["channels"]["/teleop/cycle"]["messages"].as_u64(), Some(CYCLES));
        }
        sizes.push(bytes.len() as f64);
    }
    eprintln!(
        "{CYCLES} cycles: none {} B, lz4 {} B ({:.1}x), zstd {} B ({:.1}x)",
        sizes[0],
        sizes[1],
        sizes[0] / sizes[1],
        sizes[2],
        sizes[0] / sizes[2]
    );
    assert!(sizes[1] < sizes[0] / 2.0 && sizes[2] < sizes[1], "{sizes:?}");
    let zstd = read_file(&d.join("zstd.mcap")).unwrap();
    assert_eq!(replay(&zstd).unwrap().first_divergence, None);
    // By time, lz4: a part per recorded second, split at cycles 1000 and 2000.
    let path = d.join("timed.mcap");
    let opts =
        RecordingOptions { compression: Compression::Lz4, max_file_ns: Some(1_000_000_000), ..Default::default() };
    record(&path, &model, &core, &events, opts);
    let parts = recording_parts(&path);
    assert_eq!(parts, vec![path.clone(), part_path(&path, 1), part_path(&path, 2)]);
    let ranges: Vec<(u64, u64)> = parts.iter().map(|p| cycle_range(&read_file(p).unwrap())).collect();
    assert_eq!(ranges, vec![(0, 999), (1000, 1999), (2000, 2999)]);
    for p in &parts {
        if let Some(v) = python_reads(p) {
            assert_eq!((v["sequence_gaps"].as_u64(), v["json_errors"].as_u64()), (Some(0), Some(0)));
        }
    }
    let r = replay_files(&[path]).unwrap();
    assert_eq!((r.cycles, r.first_divergence), (CYCLES, None));
    let _ = std::fs::remove_dir_all(&d);
}
