//! MCAP recording of a session, with schemas a Foxglove user can open, and
//! reading a recording back (channels, counts, sequence gaps, replay inputs).
//!
//! Not real-time: the recorder runs on its own thread, fed by the core's
//! telemetry queue; it never blocks the core (the queue counts what it drops).
//!
//! Channels (JSON messages, `jsonschema` schemas):
//!
//! | topic | schema | when |
//! |---|---|---|
//! | `/meta` | `teleop.SessionMeta` | once: robot, start configuration, core configuration |
//! | `/teleop/cycle` | `teleop.CycleRecord` | every cycle: all inputs and outputs, including the batched-IK suggestion seen and the request emitted (replay reads this) |
//! | `/command` | `teleop.JointCommand` | every cycle |
//! | `/robot/state` | `teleop.RobotState` | every cycle with a state |
//! | `/vr/input` | `teleop.OperatorSample` | each new operator sample the core saw |
//! | `/target_pose` | `foxglove.PoseInFrame` | every cycle |
//! | `/tf` | `foxglove.FrameTransform` | every 10th cycle: world -> tcp |
//! | `/obstacles` | `foxglove.SceneUpdate` | each new obstacle buffer |
//! | `/obstacles/raw` | `teleop.Obstacles` | each new obstacle buffer (replay reads this) |
//! | `/robot/spheres` | `foxglove.SceneUpdate` | every 50th cycle |
//! | `/supervisor/state` | `teleop.SupervisorState` | on change and every 100th cycle |
//! | `/supervisor/transition` | `teleop.Transition` | on each transition |
//! | `/timing` | `teleop.CycleTiming` | every cycle |
//!
//! Chunks are zstd-compressed by default (`Compression`). A long session can
//! be split into part files by size and/or recorded time
//! (`RecordingOptions`): `session.mcap`, `session.0001.mcap`, ...
//! (`part_path`), each a complete recording (its own `/meta` with its `part`
//! index, schemas, channels, and the obstacle buffers its cycles use), the
//! cycle records consecutive across them; `replay_files`/`replay_parts`
//! replay all parts through one core.
#![deny(missing_docs)]
#![allow(clippy::needless_range_loop)]

use mcap::records::MessageHeader;
use rt_core::control_core::{CoreConfig, OperatorSample, RobotState};
use rt_core::geometry::Primitive;
use rt_core::kinematics::{forward_kinematics, sphere_centers, Kinematics};
use rt_core::math::Vec3;
use rt_core::model::{JointVector, RobotModel, MAX_SPHERES};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::optimizer::SolveStatus;
use rt_core::reseed::{IkRequest, IkSuggestion, RequestReason, SuggestionSource, SuggestionVerdict};
use rt_core::safe_path::SafePathStatus;
use rt_core::supervisor::{Reason, SupervisorState};
use rt_core::telemetry::CycleRecord;
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use teleop_description::obstacles_file;

fn state_name(s: u8) -> &'static str {
    SupervisorState::from_code(s).map_or("Unknown", SupervisorState::name)
}

fn reason_name(r: u8) -> &'static str {
    Reason::from_code(r).map_or("Unknown", Reason::name)
}

fn status_name(s: Option<SolveStatus>) -> Value {
    match s {
        None => Value::Null,
        Some(SolveStatus::Converged) => json!("Converged"),
        Some(SolveStatus::IterationBudget) => json!("IterationBudget"),
        Some(SolveStatus::TimeBudget) => json!("TimeBudget"),
        Some(SolveStatus::NonFinite) => json!("NonFinite"),
    }
}

fn status_from(v: &Value) -> Option<SolveStatus> {
    match v.as_str()? {
        "Converged" => Some(SolveStatus::Converged),
        "IterationBudget" => Some(SolveStatus::IterationBudget),
        "TimeBudget" => Some(SolveStatus::TimeBudget),
        "NonFinite" => Some(SolveStatus::NonFinite),
        _ => None,
    }
}

fn time_json(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn f(x: f64) -> Value {
    // JSON has no inf/NaN: they are written as null.
    if x.is_finite() {
        json!(x)
    } else {
        Value::Null
    }
}

fn opf(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::INFINITY)
}

const SCHEMA_OBJECT: &str = r#"{"type": "object"}"#;

/// The `jsonschema` text of a schema name of [`CHANNELS`] (the Foxglove
/// ones in full, the project's own as `{"type": "object"}`).
pub fn foxglove_schema(name: &str) -> String {
    let vec3 = r#"{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}}"#;
    let quat = r#"{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}"#;
    let time = r#"{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}}"#;
    let pose = format!(r#"{{"type":"object","properties":{{"position":{vec3},"orientation":{quat}}}}}"#);
    let color = r#"{"type":"object","properties":{"r":{"type":"number"},"g":{"type":"number"},"b":{"type":"number"},"a":{"type":"number"}}}"#;
    match name {
        "foxglove.PoseInFrame" => format!(
            r#"{{"title":"foxglove.PoseInFrame","type":"object","properties":{{"timestamp":{time},"frame_id":{{"type":"string"}},"pose":{pose}}}}}"#
        ),
        "foxglove.FrameTransform" => format!(
            r#"{{"title":"foxglove.FrameTransform","type":"object","properties":{{"timestamp":{time},"parent_frame_id":{{"type":"string"}},"child_frame_id":{{"type":"string"}},"translation":{vec3},"rotation":{quat}}}}}"#
        ),
        "foxglove.SceneUpdate" => {
            let prim = format!(r#"{{"type":"object","properties":{{"pose":{pose},"size":{vec3},"color":{color}}}}}"#);
            let cyl = format!(
                r#"{{"type":"object","properties":{{"pose":{pose},"size":{vec3},"bottom_scale":{{"type":"number"}},"top_scale":{{"type":"number"}},"color":{color}}}}}"#
            );
            format!(
                r#"{{"title":"foxglove.SceneUpdate","type":"object","properties":{{"deletions":{{"type":"array"}},"entities":{{"type":"array","items":{{"type":"object","properties":{{"timestamp":{time},"frame_id":{{"type":"string"}},"id":{{"type":"string"}},"lifetime":{time},"frame_locked":{{"type":"boolean"}},"metadata":{{"type":"array"}},"arrows":{{"type":"array"}},"cubes":{{"type":"array","items":{prim}}},"spheres":{{"type":"array","items":{prim}}},"cylinders":{{"type":"array","items":{cyl}}},"lines":{{"type":"array"}},"triangles":{{"type":"array"}},"texts":{{"type":"array"}},"models":{{"type":"array"}}}}}}}}}}}}"#
            )
        }
        _ => SCHEMA_OBJECT.to_string(),
    }
}

/// Topics and their schema names, in channel-id order.
pub const CHANNELS: [(&str, &str); 14] = [
    ("/meta", "teleop.SessionMeta"),
    ("/teleop/cycle", "teleop.CycleRecord"),
    ("/command", "teleop.JointCommand"),
    ("/robot/state", "teleop.RobotState"),
    ("/vr/input", "teleop.OperatorSample"),
    ("/target_pose", "foxglove.PoseInFrame"),
    ("/tf", "foxglove.FrameTransform"),
    ("/obstacles", "foxglove.SceneUpdate"),
    ("/obstacles/raw", "teleop.Obstacles"),
    ("/robot/spheres", "foxglove.SceneUpdate"),
    ("/supervisor/state", "teleop.SupervisorState"),
    ("/supervisor/transition", "teleop.Transition"),
    ("/timing", "teleop.CycleTiming"),
    ("/robot/fci", "teleop.FciState"),
];

/// Chunk compression of a recording (`none`, `lz4`, `zstd`; default zstd).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Compression {
    /// Uncompressed chunks.
    None,
    /// LZ4 chunks (fast, larger).
    Lz4,
    /// Zstandard chunks (the default).
    #[default]
    Zstd,
}

impl Compression {
    /// Parse `none`, `lz4` or `zstd`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "none" => Some(Self::None),
            "lz4" => Some(Self::Lz4),
            "zstd" => Some(Self::Zstd),
            _ => None,
        }
    }
    /// The name `parse` reads.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Lz4 => "lz4",
            Self::Zstd => "zstd",
        }
    }
    fn mcap(self) -> Option<mcap::Compression> {
        match self {
            Self::None => None,
            Self::Lz4 => Some(mcap::Compression::Lz4),
            Self::Zstd => Some(mcap::Compression::Zstd),
        }
    }
}

/// How a recording is written: chunk compression and when a part is closed
/// and the next one started (rotation). Without a limit the session is one file.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RecordingOptions {
    /// Chunk compression.
    pub compression: Compression,
    /// Start a new part at the first cycle boundary after the part reached this many bytes.
    pub max_file_bytes: Option<u64>,
    /// Start a new part at the first cycle whose recorded time is this far past the part's first cycle.
    pub max_file_ns: Option<u64>,
}

/// The file of part `part` of a recording configured at `path`: part 0 is
/// `path` itself; part `k` inserts `.kkkk` (four digits, more past 9999)
/// before the extension (`session.mcap` -> `session.0001.mcap`,
/// `session.0002.mcap`, ...; a path without extension gets the suffix).
pub fn part_path(path: &Path, part: u32) -> PathBuf {
    if part == 0 {
        return path.to_path_buf();
    }
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let name = match path.extension() {
        Some(ext) => format!("{stem}.{part:04}.{}", ext.to_string_lossy()),
        None => format!("{stem}.{part:04}"),
    };
    path.with_file_name(name)
}

/// The files of the recording whose first part is `first`: `first` and each
/// following part file that exists (`part_path`), in order.
pub fn recording_parts(first: &Path) -> Vec<PathBuf> {
    let mut out = vec![first.to_path_buf()];
    for k in 1.. {
        let p = part_path(first, k);
        if !p.exists() {
            break;
        }
        out.push(p);
    }
    out
}

/// Counts the bytes written (the file's size so far) for the size limit.
struct Counted<W> {
    inner: W,
    pos: u64,
    size: Arc<AtomicU64>,
}

impl<W: Write> Write for Counted<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        self.size.fetch_max(self.pos, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for Counted<W> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(to)?;
        Ok(self.pos)
    }
}

/// Upper bound on an MCAP chunk (uncompressed); smaller for small parts so
/// a part's size is known to within a chunk.
const MAX_CHUNK_BYTES: u64 = 1 << 20;

/// Obstacle buffers kept for the next part while no cycle uses one yet.
const MAX_LIVE_OBSTACLES: usize = 64;

/// One part file being written: its writer, channel ids and per-channel
/// sequence numbers (each part's run from 0).
struct Part {
    w: mcap::Writer<Counted<BufWriter<File>>>,
    path: PathBuf,
    ids: Vec<u16>,
    seq: Vec<u32>,
    /// Bytes written to the file so far (shared with its `Counted` stream).
    size: Arc<AtomicU64>,
    /// Recorded time of the part's first cycle.
    first_ns: Option<u64>,
}

impl Part {
    fn create(path: &Path, opts: &RecordingOptions) -> Result<Self, String> {
        let file = File::create(path).map_err(|e| format!("{}: cannot create: {e}", path.display()))?;
        let size = Arc::new(AtomicU64::new(0));
        let chunk = opts.max_file_bytes.map_or(MAX_CHUNK_BYTES, |b| (b / 4).clamp(4096, MAX_CHUNK_BYTES));
        let mut w = mcap::WriteOptions::new()
            .compression(opts.compression.mcap())
            // On the recorder's thread alone: no compression worker threads beside the core.
            .compression_threads(0)
            .chunk_size(Some(chunk))
            .profile("")
            .create(Counted { inner: BufWriter::with_capacity(1 << 20, file), pos: 0, size: size.clone() })
            .map_err(|e| format!("{}: {e}", path.display()))?;
        let mut schema_ids: HashMap<&str, u16> = HashMap::new();
        let mut ids = Vec::new();
        for (topic, schema) in CHANNELS {
            let sid = match schema_ids.get(schema) {
                Some(id) => *id,
                None => {
                    let text = foxglove_schema(schema);
                    let id = w.add_schema(schema, "jsonschema", text.as_bytes()).map_err(|e| e.to_string())?;
                    schema_ids.insert(schema, id);
                    id
                }
            };
            ids.push(w.add_channel(sid, topic, "json", &BTreeMap::new()).map_err(|e| e.to_string())?);
        }
        Ok(Self { w, path: path.to_path_buf(), ids, seq: vec![0; CHANNELS.len()], size, first_ns: None })
    }

    fn bytes(&self) -> u64 {
        self.size.load(Ordering::Relaxed)
    }

    fn finish(mut self) -> Result<(), String> {
        self.w.finish().map_err(|e| format!("{}: {e}", self.path.display()))?;
        Ok(())
    }
}

/// Writes a session to an MCAP file, or to a series of part files
/// (`RecordingOptions`, `part_path`), each a complete recording with its own
/// `/meta`, schemas and channels. Not real-time.
pub struct Recorder {
    part: Option<Part>,
    path: PathBuf,
    opts: RecordingOptions,
    /// The session's `/meta`, repeated in each part with its `part` index.
    meta: Value,
    part_index: u32,
    gen: CycleMessages,
    messages: u64,
    /// The obstacle buffer the last cycle used and every newer one: what the
    /// cycles still to come can reference, written again at the top of a new part.
    live_obstacles: BTreeMap<u64, ObstacleBuffer>,
    /// Part files written, in order.
    files: Vec<PathBuf>,
}

/// Where a message goes: the channel's index in [`CHANNELS`], its time (ns)
/// and its JSON value.
pub type Emit<'a> = dyn FnMut(usize, u64, &Value) -> Result<(), String> + 'a;

fn put_in(part: &mut Option<Part>, messages: &mut u64, ch: usize, t_ns: u64, v: &Value) -> Result<(), String> {
    let data = serde_json::to_vec(v).map_err(|e| e.to_string())?;
    let p = part.as_mut().ok_or("the recording's part could not be created")?;
    let header = MessageHeader { channel_id: p.ids[ch], sequence: p.seq[ch], log_time: t_ns, publish_time: t_ns };
    p.seq[ch] += 1;
    *messages += 1;
    p.w.write_to_known_channel(&header, &data).map_err(|e| e.to_string())
}

/// The messages of one new obstacle buffer: `/obstacles/raw` (exact, for
/// replay) and `/obstacles` (`foxglove.SceneUpdate`). Not real-time.
pub fn obstacle_messages(buf: &ObstacleBuffer, emit: &mut Emit<'_>) -> Result<(), String> {
    let t = buf.stamp_ns;
    let mut raw = obstacles_file::to_value(buf);
    // The file format's quaternion does not give a box's rotation back
    // bit for bit: replay reads the exact matrix (recording format 2).
    for (i, o) in buf.as_slice().iter().enumerate() {
        if let Primitive::Box(b) = &o.primitive {
            raw["obstacles"][i][ROT_KEY] = json!(rot_row_major(&b.rot));
        }
    }
    raw["seq"] = json!(buf.seq);
    raw["stamp_ns"] = json!(buf.stamp_ns);
    emit(8, t, &raw)?;
    emit(7, t, &obstacles_scene(buf, t))
}

/// The per-cycle messages of [`CHANNELS`] (all but `/meta` and the
/// obstacles), the recording's and a live view's (Foxglove) alike. Not
/// real-time.
pub struct CycleMessages {
    model: RobotModel,
    kin: Kinematics,
    last_op_seq: u64,
    last_state: Option<u8>,
}

impl CycleMessages {
    /// For `model`'s cycles.
    pub fn new(model: &RobotModel) -> Self {
        Self { model: model.clone(), kin: Kinematics::new(), last_op_seq: 0, last_state: None }
    }

    /// Forget what was sent (a new file: the next operator sample and
    /// supervisor state are written again).
    pub fn reset(&mut self) {
        self.last_op_seq = 0;
        self.last_state = None;
    }

    /// The messages of cycle `r`, in channel order, each channel only if
    /// `want(channel)`.
    pub fn cycle(&mut self, r: &CycleRecord, want: &dyn Fn(usize) -> bool, emit: &mut Emit<'_>) -> Result<(), String> {
        let t = r.now_ns;
        if want(1) {
            emit(1, t, &cycle_json(r))?;
        }
        if want(2) {
            emit(2, t, &json!({"cycle": r.cycle, "stamp_ns": t, "q_rad": &r.q_cmd[..self.model.dof()]}))?;
        }
        if let Some(s) = &r.robot {
            if want(3) {
                emit(3, t, &state_json(s))?;
            }
        }
        if let Some(o) = &r.operator {
            if o.seq != self.last_op_seq {
                self.last_op_seq = o.seq;
                if want(4) {
                    emit(4, t, &operator_json(o))?;
                }
            }
        }
        if want(5) {
            let p = Vec3::new(r.target[0], r.target[1], r.target[2]);
            emit(
                5,
                t,
                &json!({"timestamp": time_json(t), "frame_id": "world", "pose": pose_json(&p, [r.target[3], r.target[4], r.target[5], r.target[6]])}),
            )?;
        }
        let tf = r.cycle.is_multiple_of(10) && want(6);
        let spheres = r.cycle.is_multiple_of(50) && !self.model.spheres().is_empty() && want(9);
        if tf || spheres {
            forward_kinematics(&self.model, &r.q_cmd, &mut self.kin);
        }
        if tf {
            let tip = self.kin.world_t_tip;
            let q = tip.quaternion_xyzw();
            emit(
                6,
                t,
                &json!({"timestamp": time_json(t), "parent_frame_id": "world", "child_frame_id": "tcp",
                "translation": {"x": tip.pos.x, "y": tip.pos.y, "z": tip.pos.z}, "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}),
            )?;
        }
        if spheres {
            let mut c = [Vec3::zeros(); MAX_SPHERES];
            sphere_centers(&self.model, &self.kin, &mut c);
            let mut e = entity(t, "robot_spheres");
            for (k, s) in self.model.spheres().iter().enumerate() {
                e["spheres"].as_array_mut().expect("array").push(json!({"pose": pose_json(&c[k], [0.0, 0.0, 0.0, 1.0]),
                    "size": {"x": 2.0 * s.radius, "y": 2.0 * s.radius, "z": 2.0 * s.radius}, "color": {"r": 0.2, "g": 0.6, "b": 1.0, "a": 0.4}}));
            }
            emit(9, t, &json!({"deletions": [], "entities": [e]}))?;
        }
        if self.last_state != Some(r.state) || r.cycle.is_multiple_of(100) {
            self.last_state = Some(r.state);
            if want(10) {
                emit(10, t, &json!({"cycle": r.cycle, "state": state_name(r.state), "speed_scale": r.speed_scale}))?;
            }
        }
        if let Some((a, b, c)) = r.transition {
            if want(11) {
                emit(
                    11,
                    t,
                    &json!({"cycle": r.cycle, "from": state_name(a), "to": state_name(b), "reason": reason_name(c),
                    "requirement": Reason::requirement_of(c)}),
                )?;
            }
        }
        if want(12) {
            emit(
                12,
                t,
                &json!({"cycle": r.cycle, "jitter_ns": r.jitter_ns, "compute_ns": r.compute_ns, "iterations": r.iterations,
                "solver_status": status_name(r.solver_status)}),
            )?;
        }
        // The robot's own state fields (FCI): every cycle, with the errors by name.
        if let (Some(d), Some(s)) = (&r.robot_detail, &r.robot) {
            if want(13) {
                let n = self.model.dof();
                emit(
                    13,
                    t,
                    &json!({"cycle": r.cycle, "robot_time_ms": d.robot_time_ms, "q_rad": &s.q[..n], "dq_rad_s": &s.qd[..n],
                    "q_d_rad": &d.q_d_rad[..n], "tau_j_nm": &d.tau_j_nm[..n],
                    "control_command_success_rate": d.command_success_rate,
                    "robot_mode": teleop_robot_link::fci::robot_mode_name(d.robot_mode),
                    "errors": teleop_robot_link::fci::error_names(d.robot_errors)}),
                )?;
            }
        }
        Ok(())
    }
}

/// Operator sample as JSON.
pub fn operator_json(o: &OperatorSample) -> Value {
    json!({"seq": o.seq, "stamp_ns": o.stamp_ns, "deadman": o.deadman, "clutch": o.clutch, "gripper": o.gripper,
        "position": o.position, "quaternion_xyzw": o.quaternion_xyzw})
}

fn operator_from(v: &Value) -> Option<OperatorSample> {
    let arr = |k: &str, n: usize| -> Option<Vec<f64>> {
        let a = v.get(k)?.as_array()?;
        (a.len() == n).then(|| a.iter().map(opf).collect())
    };
    let p = arr("position", 3)?;
    let q = arr("quaternion_xyzw", 4)?;
    Some(OperatorSample {
        seq: v.get("seq")?.as_u64()?,
        stamp_ns: v.get("stamp_ns")?.as_u64()?,
        deadman: v.get("deadman")?.as_bool()?,
        clutch: v.get("clutch")?.as_bool()?,
        gripper: v.get("gripper")?.as_bool()?,
        position: [p[0], p[1], p[2]],
        quaternion_xyzw: [q[0], q[1], q[2], q[3]],
    })
}

fn jv(v: &Value) -> Option<JointVector> {
    let a = v.as_array()?;
    let mut q = [0.0; rt_core::model::MAX_JOINTS];
    for (i, x) in a.iter().enumerate().take(q.len()) {
        q[i] = x.as_f64()?;
    }
    Some(q)
}

/// Robot state as JSON.
pub fn state_json(s: &RobotState) -> Value {
    let mut v = json!({"stamp_ns": s.stamp_ns, "q_rad": s.q, "qd_rad_s": s.qd, "gripper_width_m": s.gripper_width_m,
        "command_seq": s.command_seq, "fault_code": s.fault_code});
    if let Some(r) = &s.reference {
        v["reference"] = json!({"q_rad": r.q_rad, "qd_rad_s": r.qd_rad_s, "qdd_rad_s2": r.qdd_rad_s2});
    }
    v
}

/// Format 3 added `command_seq` and `fault_code`; older recordings have
/// neither (their states answered the newest command and carried no fault).
/// Format 5 added `reference` (present only on a state after which the
/// robot had extrapolated: [`RobotState::reference`]).
fn state_from(v: &Value) -> Option<RobotState> {
    Some(RobotState {
        stamp_ns: v.get("stamp_ns")?.as_u64()?,
        q: jv(v.get("q_rad")?)?,
        qd: jv(v.get("qd_rad_s")?)?,
        gripper_width_m: v.get("gripper_width_m")?.as_f64()?,
        command_seq: match v.get("command_seq") {
            None => LEGACY_COMMAND_SEQ,
            Some(x) => x.as_u64()?,
        },
        fault_code: match v.get("fault_code") {
            None => 0,
            Some(x) => u32::try_from(x.as_u64()?).ok()?,
        },
        reference: match v.get("reference") {
            None => None,
            Some(r) => Some(rt_core::control_core::CommandReference {
                q_rad: jv(r.get("q_rad")?)?,
                qd_rad_s: jv(r.get("qd_rad_s")?)?,
                qdd_rad_s2: jv(r.get("qdd_rad_s2")?)?,
            }),
        },
    })
}

/// The `command_seq` of a state read from a recording of format 1 or 2
/// (which judged every state against the newest command): replay then
/// judges it that way too.
pub const LEGACY_COMMAND_SEQ: u64 = rt_core::control_core::COMMAND_SEQ_UNKNOWN;

/// A batched-IK request as JSON.
pub fn request_json(r: &IkRequest) -> Value {
    json!({"id": r.id, "reason": r.reason.name(), "position": r.position, "quaternion_xyzw": r.quaternion_xyzw,
        "q_from": r.q_from, "stamp_ns": r.stamp_ns})
}

fn request_from(v: &Value) -> Option<IkRequest> {
    let p = v.get("position")?.as_array()?;
    let q = v.get("quaternion_xyzw")?.as_array()?;
    if p.len() != 3 || q.len() != 4 {
        return None;
    }
    Some(IkRequest {
        id: v.get("id")?.as_u64()?,
        reason: RequestReason::from_name(v.get("reason")?.as_str()?)?,
        position: [p[0].as_f64()?, p[1].as_f64()?, p[2].as_f64()?],
        quaternion_xyzw: [q[0].as_f64()?, q[1].as_f64()?, q[2].as_f64()?, q[3].as_f64()?],
        q_from: jv(v.get("q_from")?)?,
        stamp_ns: v.get("stamp_ns")?.as_u64()?,
    })
}

/// A batched-IK suggestion as JSON (non-finite numbers as `null`, read back as NaN).
pub fn suggestion_json(s: &IkSuggestion) -> Value {
    json!({"request_id": s.request_id, "q": s.q.iter().map(|x| f(*x)).collect::<Vec<_>>(), "source": s.source.name(),
        "position_error_m": f(s.position_error_m), "rotation_error_rad": f(s.rotation_error_rad), "stamp_ns": s.stamp_ns})
}

fn suggestion_from(v: &Value) -> Option<IkSuggestion> {
    let a = v.get("q")?.as_array()?;
    let mut q = [0.0; rt_core::model::MAX_JOINTS];
    for (i, x) in a.iter().enumerate().take(q.len()) {
        q[i] = x.as_f64().unwrap_or(f64::NAN);
    }
    Some(IkSuggestion {
        request_id: v.get("request_id")?.as_u64()?,
        q,
        source: SuggestionSource::from_name(v.get("source")?.as_str()?)?,
        position_error_m: v.get("position_error_m")?.as_f64().unwrap_or(f64::NAN),
        rotation_error_rad: v.get("rotation_error_rad")?.as_f64().unwrap_or(f64::NAN),
        stamp_ns: v.get("stamp_ns")?.as_u64()?,
    })
}

/// A cycle record as JSON (lossless for replay: floats round-trip exactly).
pub fn cycle_json(r: &CycleRecord) -> Value {
    json!({
        "cycle": r.cycle, "now_ns": r.now_ns,
        "operator": r.operator.as_ref().map(operator_json),
        "robot": r.robot.as_ref().map(state_json),
        "obstacles_seq": r.obstacles_seq, "watchdog_fault": r.watchdog_fault, "recording_failed": r.recording_failed,
        "q_cmd": r.q_cmd, "target": r.target,
        "state": state_name(r.state),
        "state_code": r.state,
        "transition": r.transition.map(|(a, b, c)| json!([a, b, c])),
        "solver_status": status_name(r.solver_status), "iterations": r.iterations,
        "min_clearance_m": f(r.min_clearance_m), "position_error_m": f(r.position_error_m),
        "solver_fallback": r.solver_fallback, "operator_rejected": r.operator_rejected,
        "speed_scale": r.speed_scale, "jitter_ns": r.jitter_ns, "compute_ns": r.compute_ns,
        "clock_reads": &r.clock_reads[..r.n_clock_reads as usize],
        "suggestion": r.suggestion.as_ref().map(suggestion_json),
        "suggestion_verdict": r.suggestion_verdict.map(|v| v.name()),
        "ik_request": r.ik_request.as_ref().map(request_json),
        "safe_path": r.safe_path.map(|c| SafePathStatus::from_code(c).map_or("unknown", |s| s.name())),
    })
}

/// Parse a cycle record back.
pub fn cycle_from(v: &Value) -> Option<CycleRecord> {
    let t = v.get("target")?.as_array()?;
    let mut target = [0.0; 7];
    for (i, x) in t.iter().enumerate().take(7) {
        target[i] = x.as_f64()?;
    }
    Some(CycleRecord {
        cycle: v.get("cycle")?.as_u64()?,
        now_ns: v.get("now_ns")?.as_u64()?,
        operator: match v.get("operator")? {
            Value::Null => None,
            o => Some(operator_from(o)?),
        },
        robot: match v.get("robot")? {
            Value::Null => None,
            s => Some(state_from(s)?),
        },
        obstacles_seq: v.get("obstacles_seq")?.as_u64()?,
        watchdog_fault: v.get("watchdog_fault")?.as_bool()?,
        recording_failed: match v.get("recording_failed") {
            None => false,
            Some(x) => x.as_bool()?,
        },
        q_cmd: jv(v.get("q_cmd")?)?,
        target,
        state: v.get("state_code")?.as_u64()? as u8,
        transition: v.get("transition").and_then(|t| t.as_array()).map(|a| {
            (a[0].as_u64().unwrap_or(0) as u8, a[1].as_u64().unwrap_or(0) as u8, a[2].as_u64().unwrap_or(0) as u8)
        }),
        solver_status: status_from(v.get("solver_status")?),
        iterations: v.get("iterations")?.as_u64()? as u32,
        min_clearance_m: opf(v.get("min_clearance_m")?),
        position_error_m: v.get("position_error_m")?.as_f64().unwrap_or(f64::NAN),
        solver_fallback: v.get("solver_fallback")?.as_bool()?,
        operator_rejected: v.get("operator_rejected")?.as_bool()?,
        speed_scale: v.get("speed_scale")?.as_f64()?,
        jitter_ns: v.get("jitter_ns")?.as_u64()?,
        compute_ns: v.get("compute_ns")?.as_u64()?,
        clock_reads: {
            let mut c = [0u64; rt_core::telemetry::MAX_CLOCK_READS];
            for (i, x) in v.get("clock_reads")?.as_array()?.iter().enumerate().take(c.len()) {
                c[i] = x.as_u64()?;
            }
            c
        },
        n_clock_reads: v.get("clock_reads")?.as_array()?.len().min(rt_core::telemetry::MAX_CLOCK_READS) as u8,
        // Absent in recordings made before re-seeding existed: none.
        suggestion: match v.get("suggestion") {
            None | Some(Value::Null) => None,
            Some(s) => Some(suggestion_from(s)?),
        },
        suggestion_verdict: match v.get("suggestion_verdict") {
            None | Some(Value::Null) => None,
            Some(s) => Some(SuggestionVerdict::from_name(s.as_str()?)?),
        },
        ik_request: match v.get("ik_request") {
            None | Some(Value::Null) => None,
            Some(r) => Some(request_from(r)?),
        },
        // Absent in recordings made before the safe path existed: none.
        safe_path: match v.get("safe_path") {
            None | Some(Value::Null) => None,
            Some(s) => Some(SafePathStatus::from_name(s.as_str()?)? as u8),
        },
        // On its own channel (/robot/fci), not an input of the core.
        robot_detail: None,
    })
}

fn pose_json(p: &Vec3, q: [f64; 4]) -> Value {
    json!({"position": {"x": p.x, "y": p.y, "z": p.z}, "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}})
}

fn entity(stamp_ns: u64, id: &str) -> Value {
    json!({"timestamp": time_json(stamp_ns), "frame_id": "world", "id": id, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": false, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
        "lines": [], "triangles": [], "texts": [], "models": []})
}

/// Obstacles as a foxglove.SceneUpdate (a half-space as a large thin box).
pub fn obstacles_scene(buf: &ObstacleBuffer, stamp_ns: u64) -> Value {
    let color = json!({"r": 1.0, "g": 0.4, "b": 0.1, "a": 0.6});
    let mut e = entity(stamp_ns, "obstacles");
    for o in buf.as_slice() {
        match &o.primitive {
            Primitive::Sphere(s) => e["spheres"].as_array_mut().expect("array").push(json!({
                "pose": pose_json(&s.center, [0.0, 0.0, 0.0, 1.0]),
                "size": {"x": 2.0 * s.radius, "y": 2.0 * s.radius, "z": 2.0 * s.radius}, "color": color})),
            Primitive::Capsule(c) => {
                let d = c.b - c.a;
                let len = d.norm();
                let z = Vec3::new(0.0, 0.0, 1.0);
                let rot = if len > 1e-9 {
                    let axis = z.cross(&(d / len));
                    let s = axis.norm();
                    let ang = s.atan2(z.dot(&(d / len)));
                    if s > 1e-12 { rt_core::math::rot_from_axis_angle(&(axis / s), ang) } else { rt_core::math::Mat3::identity() }
                } else {
                    rt_core::math::Mat3::identity()
                };
                let mid = (c.a + c.b) * 0.5;
                e["cylinders"].as_array_mut().expect("array").push(json!({
                    "pose": pose_json(&mid, rt_core::math::quaternion_from_rot(&rot)),
                    "size": {"x": 2.0 * c.radius, "y": 2.0 * c.radius, "z": len}, "bottom_scale": 1.0, "top_scale": 1.0, "color": color}));
                for p in [c.a, c.b] {
                    e["spheres"].as_array_mut().expect("array").push(json!({
                        "pose": pose_json(&p, [0.0, 0.0, 0.0, 1.0]),
                        "size": {"x": 2.0 * c.radius, "y": 2.0 * c.radius, "z": 2.0 * c.radius}, "color": color}));
                }
            }
            Primitive::Box(b) => e["cubes"].as_array_mut().expect("array").push(json!({
                "pose": pose_json(&b.center, rt_core::math::quaternion_from_rot(&b.rot)),
                "size": {"x": 2.0 * b.half_extents.x, "y": 2.0 * b.half_extents.y, "z": 2.0 * b.half_extents.z}, "color": color})),
            Primitive::HalfSpace(h) => {
                let c = h.normal * h.offset - h.normal * 0.005;
                let z = Vec3::new(0.0, 0.0, 1.0);
                let axis = z.cross(&h.normal);
                let s = axis.norm();
                let rot = if s > 1e-12 { rt_core::math::rot_from_axis_angle(&(axis / s), s.atan2(z.dot(&h.normal))) } else { rt_core::math::Mat3::identity() };
                e["cubes"].as_array_mut().expect("array").push(json!({
                    "pose": pose_json(&c, rt_core::math::quaternion_from_rot(&rot)),
                    "size": {"x": 2.0, "y": 2.0, "z": 0.01}, "color": {"r": 0.5, "g": 0.5, "b": 0.5, "a": 0.3}}));
            }
        }
    }
    json!({"deletions": [], "entities": [e]})
}

impl Recorder {
    /// Create `path` and write the schemas, channels and the session meta:
    /// one file, zstd chunks (`RecordingOptions::default()`).
    pub fn create(
        path: &Path,
        model: &RobotModel,
        robot: &str,
        q0: &JointVector,
        core: &CoreConfig,
    ) -> Result<Self, String> {
        Self::create_with(path, model, robot, q0, core, &RecordingOptions::default())
    }

    /// Create the recording's first part at `path` with `opts`. Part files a
    /// previous recording at `path` left (`part_path(path, 1..)`) are
    /// removed: without their part 0, which this overwrites, they cannot be
    /// replayed, and they would be taken for this session's parts.
    pub fn create_with(
        path: &Path,
        model: &RobotModel,
        robot: &str,
        q0: &JointVector,
        core: &CoreConfig,
        opts: &RecordingOptions,
    ) -> Result<Self, String> {
        let part = Part::create(path, opts)?;
        for k in 1.. {
            let stale = part_path(path, k);
            if std::fs::remove_file(&stale).is_err() {
                break;
            }
        }
        let unix_ns =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        let meta = json!({
            "robot": robot,
            "tip": model.tip_link().name.as_str(),
            "joint_names": model.joints().iter().map(|j| j.name.as_str()).collect::<Vec<_>>(),
            "q0": q0,
            "core_config": serde_json::to_value(core).map_err(|e| e.to_string())?,
            "recording_format": RECORDING_FORMAT,
            "session_id": format!("{unix_ns}-{}", std::process::id()),
            "started_unix_ns": unix_ns,
            "part": 0,
        });
        let mut r = Self {
            part: Some(part),
            path: path.to_path_buf(),
            opts: *opts,
            meta,
            part_index: 0,
            gen: CycleMessages::new(model),
            messages: 0,
            live_obstacles: BTreeMap::new(),
            files: vec![path.to_path_buf()],
        };
        let meta = r.meta.clone();
        r.put(0, 0, &meta)?;
        Ok(r)
    }

    fn put(&mut self, ch: usize, t_ns: u64, v: &Value) -> Result<(), String> {
        put_in(&mut self.part, &mut self.messages, ch, t_ns, v)
    }

    /// Close the current part and start the next, before the cycle at
    /// `t_ns`: its `/meta` (with its `part` index) and the obstacle buffers
    /// the cycles to come can reference.
    fn rotate(&mut self, t_ns: u64) -> Result<(), String> {
        if let Some(p) = self.part.take() {
            p.finish()?;
        }
        self.part_index += 1;
        let path = part_path(&self.path, self.part_index);
        self.part = Some(Part::create(&path, &self.opts)?);
        self.files.push(path);
        self.gen.reset();
        self.meta["part"] = json!(self.part_index);
        let meta = self.meta.clone();
        self.put(0, t_ns, &meta)?;
        let live: Vec<ObstacleBuffer> = self.live_obstacles.values().cloned().collect();
        for b in &live {
            self.write_obstacles(b)?;
        }
        Ok(())
    }

    /// Messages written so far (all parts).
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// The part files written so far, in order (the first is the configured path).
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// Record a new obstacle buffer (by its `seq`).
    pub fn obstacles(&mut self, buf: &ObstacleBuffer) -> Result<(), String> {
        self.live_obstacles.insert(buf.seq, *buf);
        self.write_obstacles(buf)
    }

    fn write_obstacles(&mut self, buf: &ObstacleBuffer) -> Result<(), String> {
        let (part, messages) = (&mut self.part, &mut self.messages);
        obstacle_messages(buf, &mut |ch, t, v| put_in(part, messages, ch, t, v))
    }

    /// Record one cycle (first starting a new part when the current one
    /// reached a limit: parts split at cycle boundaries).
    pub fn cycle(&mut self, r: &CycleRecord) -> Result<(), String> {
        let t = r.now_ns;
        let p = self.part.as_mut().ok_or("the recording's part could not be created")?;
        match p.first_ns {
            None => p.first_ns = Some(t),
            Some(first) => {
                let full = self.opts.max_file_bytes.is_some_and(|m| p.bytes() >= m)
                    || self.opts.max_file_ns.is_some_and(|m| t.saturating_sub(first) >= m);
                if full {
                    self.rotate(t)?;
                    self.part.as_mut().expect("created").first_ns = Some(t);
                }
            }
        }
        // Buffers older than this cycle's are never referenced again.
        if r.obstacles_seq != 0 {
            self.live_obstacles.retain(|seq, _| *seq >= r.obstacles_seq);
        }
        // Cycles that use no buffer yet: only the newest ones can be used later.
        while self.live_obstacles.len() > MAX_LIVE_OBSTACLES {
            self.live_obstacles.pop_first();
        }
        let (part, messages) = (&mut self.part, &mut self.messages);
        self.gen.cycle(r, &|_| true, &mut |ch, t, v| put_in(part, messages, ch, t, v))
    }

    /// Finish the file (writes the summary). Returns the message count (all parts).
    pub fn finish(mut self) -> Result<u64, String> {
        if let Some(p) = self.part.take() {
            p.finish()?;
        }
        Ok(self.messages)
    }
}

/// What a recording holds, read back.
#[derive(Debug, Default)]
pub struct RecordingSummary {
    /// Message count per topic.
    pub counts: BTreeMap<String, u64>,
    /// Schema name per topic.
    pub schemas: BTreeMap<String, String>,
    /// Topics whose MCAP sequence numbers have a gap (topic, expected, found).
    pub sequence_gaps: Vec<(String, u32, u32)>,
    /// Gaps in the cycle index of `/teleop/cycle` (across parts too).
    pub cycle_gaps: u64,
    /// Part files read.
    pub parts: u64,
}

/// Read an MCAP file whole. Not real-time.
pub fn read_file(path: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))
}

/// Summarise a recording: channels, counts, sequence gaps.
pub fn summarize(bytes: &[u8]) -> Result<RecordingSummary, String> {
    summarize_parts(&[bytes])
}

/// Summarise a recording split into parts, given in order: counts summed
/// over the parts, each part's sequence numbers checked from 0 (each part is
/// a complete MCAP file), the cycle index checked across the boundaries.
pub fn summarize_parts<B: AsRef<[u8]>>(parts: &[B]) -> Result<RecordingSummary, String> {
    let mut s = RecordingSummary::default();
    let mut last_cycle: Option<u64> = None;
    for (k, bytes) in parts.iter().enumerate() {
        let at = |e: String| if parts.len() > 1 { format!("part {k}: {e}") } else { e };
        let mut next_seq: HashMap<String, u32> = HashMap::new();
        for m in mcap::MessageStream::new(bytes.as_ref()).map_err(|e| at(e.to_string()))? {
            let m = m.map_err(|e| at(format!("corrupt MCAP: {e}")))?;
            let topic = m.channel.topic.clone();
            *s.counts.entry(topic.clone()).or_default() += 1;
            if let Some(sc) = &m.channel.schema {
                s.schemas.insert(topic.clone(), sc.name.clone());
            }
            let want = next_seq.entry(topic.clone()).or_insert(0);
            if m.sequence != *want {
                s.sequence_gaps.push((topic.clone(), *want, m.sequence));
            }
            *want = m.sequence + 1;
            if topic == "/teleop/cycle" {
                let v: Value = serde_json::from_slice(&m.data).map_err(|e| at(e.to_string()))?;
                let c = v["cycle"].as_u64().unwrap_or(0);
                if let Some(l) = last_cycle {
                    if c != l + 1 {
                        s.cycle_gaps += 1;
                    }
                }
                last_cycle = Some(c);
            }
        }
        s.parts += 1;
    }
    Ok(s)
}

/// The inputs of a recorded session, for replay.
pub struct ReplayInputs {
    /// Robot name (`fr3`, `panda`).
    pub robot: String,
    /// Tip link.
    pub tip: String,
    /// Start configuration.
    pub q0: JointVector,
    /// Core configuration.
    pub core: CoreConfig,
    /// Obstacle buffers by sequence number.
    pub obstacles: HashMap<u64, ObstacleBuffer>,
    /// Cycle records in order.
    pub cycles: Vec<CycleRecord>,
    /// The part this file is of a recording split into parts (`/meta` `part`; 0 when absent).
    pub part: u32,
    /// The session the part belongs to (`/meta` `session_id`, format 4; absent before).
    pub session_id: Option<String>,
}

/// The recording's format version in `/meta` (`recording_format`; absent: 1).
/// 2: each box in `/obstacles/raw` also carries its exact rotation matrix
/// (`rot_row_major`), so a rotated box replays bit for bit. 3: each robot
/// state carries `command_seq` (the command it answers, which SUP-06 judges
/// it against) and `fault_code` (the robot's reflex), and each cycle the
/// `recording_failed` flag it saw (SUP-10). 4: a recording may be split into
/// parts (`part_path`), each a complete MCAP file whose `/meta` adds `part`
/// (0, 1, ...), `session_id` (the same in every part of a session) and
/// `started_unix_ns`; chunks may be compressed (zstd by default, lz4). 5: a
/// robot state may carry `reference` (`q_rad`, `qd_rad_s`, `qdd_rad_s2`: the
/// reference the robot extrapolated missed cycles to, which the command
/// continued from).
pub const RECORDING_FORMAT: u32 = 5;

/// The key of a box's exact rotation in `/obstacles/raw` (format 2).
const ROT_KEY: &str = "rot_row_major";

fn rot_row_major(r: &rt_core::math::Mat3) -> [f64; 9] {
    let mut out = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            out[3 * i + j] = r[(i, j)];
        }
    }
    out
}

/// Format 2: each box's exact rotation (`rot_row_major`, nine finite numbers
/// whose matrix the quaternion also names) replaces the one rebuilt from its
/// quaternion. Format 1 recordings have none and keep the quaternion's.
fn exact_rotations(b: &mut ObstacleBuffer, v: &Value) -> Result<(), String> {
    for (i, o) in b.as_mut_slice().iter_mut().enumerate() {
        let (Primitive::Box(bx), Some(m)) = (&mut o.primitive, v["obstacles"][i].get(ROT_KEY)) else { continue };
        let m = m
            .as_array()
            .filter(|a| a.len() == 9)
            .and_then(|a| a.iter().map(|x| x.as_f64().filter(|x| x.is_finite())).collect::<Option<Vec<f64>>>())
            .ok_or_else(|| format!("obstacles[{i}].{ROT_KEY}: expected 9 finite numbers"))?;
        let exact = rt_core::math::Mat3::from_row_slice(&m);
        if (exact - bx.rot).abs().max() > 1e-6 {
            return Err(format!("obstacles[{i}].{ROT_KEY}: disagrees with the quaternion"));
        }
        bx.rot = exact;
    }
    Ok(())
}

/// Load replay inputs from a recording.
pub fn replay_inputs(bytes: &[u8]) -> Result<ReplayInputs, String> {
    let mut meta = None;
    let mut obstacles = HashMap::new();
    let mut cycles = Vec::new();
    for m in mcap::MessageStream::new(bytes).map_err(|e| e.to_string())? {
        let m = m.map_err(|e| format!("corrupt MCAP: {e}"))?;
        match m.channel.topic.as_str() {
            "/meta" => meta = Some(serde_json::from_slice::<Value>(&m.data).map_err(|e| e.to_string())?),
            "/obstacles/raw" => {
                let v: Value = serde_json::from_slice(&m.data).map_err(|e| e.to_string())?;
                let mut b = obstacles_file::from_value(&v).map_err(|e| format!("/obstacles/raw: {e}"))?;
                exact_rotations(&mut b, &v).map_err(|e| format!("/obstacles/raw seq {}: {e}", v["seq"]))?;
                b.seq = v["seq"].as_u64().unwrap_or(0);
                b.stamp_ns = v["stamp_ns"].as_u64().unwrap_or(0);
                obstacles.insert(b.seq, b);
            }
            "/teleop/cycle" => {
                let v: Value = serde_json::from_slice(&m.data).map_err(|e| e.to_string())?;
                cycles.push(cycle_from(&v).ok_or_else(|| format!("/teleop/cycle: malformed record {}", m.sequence))?);
            }
            _ => {}
        }
    }
    let meta = meta.ok_or("no /meta message: not a teleop recording")?;
    let core: CoreConfig =
        serde_json::from_value(meta["core_config"].clone()).map_err(|e| format!("/meta core_config: {e}"))?;
    Ok(ReplayInputs {
        robot: meta["robot"].as_str().unwrap_or("fr3").to_string(),
        tip: meta["tip"].as_str().unwrap_or("").to_string(),
        q0: jv(&meta["q0"]).ok_or("/meta q0 missing")?,
        core,
        obstacles,
        cycles,
        part: match meta.get("part") {
            None => 0,
            Some(p) => p.as_u64().and_then(|p| u32::try_from(p).ok()).ok_or("/meta part: not a part index")?,
        },
        session_id: meta.get("session_id").and_then(Value::as_str).map(str::to_string),
    })
}

/// The first command that came out differently on replay.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Divergence {
    /// Cycle index.
    pub cycle: u64,
    /// Joint.
    pub joint: usize,
    /// Recorded value.
    pub recorded: f64,
    /// Replayed value.
    pub replayed: f64,
}

/// Outcome of a replay.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayResult {
    /// Cycles replayed.
    pub cycles: u64,
    /// The first divergence, if any.
    pub first_divergence: Option<Divergence>,
}

/// Feed a recording's inputs back through a fresh core with the recorded
/// clock and compare the commands bit for bit. Not real-time. A part past
/// the first of a recording split into parts is refused (its core state
/// comes from the parts before it): see `replay_parts`.
pub fn replay(bytes: &[u8]) -> Result<ReplayResult, String> {
    replay_parts([Ok::<&[u8], String>(bytes)])
}

/// Replay a recording split into parts (`part_path`), given in order from
/// part 0: one core runs the cycles of all parts in sequence, so its state
/// carries over the boundaries. Each part must be the next of the same
/// session (`/meta` `part` and `session_id`) and continue the cycle index.
/// One part is read at a time. Not real-time.
pub fn replay_parts<B: AsRef<[u8]>>(
    parts: impl IntoIterator<Item = Result<B, String>>,
) -> Result<ReplayResult, String> {
    let mut rp: Option<Replayer> = None;
    for (n, bytes) in (0u32..).zip(parts) {
        let at = |e: String| if n > 0 { format!("part {n}: {e}") } else { e };
        let inp = replay_inputs(bytes?.as_ref()).map_err(at)?;
        if let Some(d) = Replayer::step(&mut rp, n, &inp).map_err(at)? {
            return Ok(ReplayResult { cycles: d.cycle + 1, first_divergence: Some(d) });
        }
    }
    Ok(ReplayResult { cycles: rp.ok_or("no recording given")?.cycles, first_divergence: None })
}

/// Replay the recording at `paths`: one path is the first part (the parts
/// after it, `recording_parts`, are found next to it); several are the
/// parts, in order. Errors name the file. Not real-time.
pub fn replay_files(paths: &[PathBuf]) -> Result<ReplayResult, String> {
    let files = match paths {
        [one] => recording_parts(one),
        many => many.to_vec(),
    };
    let mut rp: Option<Replayer> = None;
    for (n, p) in (0u32..).zip(&files) {
        let bytes = read_file(p)?;
        let at = |e: String| format!("{}: {e}", p.display());
        let inp = replay_inputs(&bytes).map_err(at)?;
        if let Some(d) = Replayer::step(&mut rp, n, &inp).map_err(at)? {
            return Ok(ReplayResult { cycles: d.cycle + 1, first_divergence: Some(d) });
        }
    }
    Ok(ReplayResult { cycles: rp.ok_or("no recording given")?.cycles, first_divergence: None })
}

/// One core replaying the cycles of a session's parts in sequence.
struct Replayer {
    model: RobotModel,
    /// Boxed: the core is 140 KB, and a test thread has a 2 MiB stack.
    core: Box<rt_core::control_core::ControlCore>,
    session_id: Option<String>,
    last_cycle: Option<u64>,
    cycles: u64,
}

impl Replayer {
    /// Replay part `n` (`inp`): the first starts the core, each next one
    /// must be the next part of the same session.
    fn step(rp: &mut Option<Self>, n: u32, inp: &ReplayInputs) -> Result<Option<Divergence>, String> {
        if inp.part != n {
            return Err(if n == 0 {
                format!(
                    "this is part {} of a recording split into parts: replay it from part 0 (give the first part, or every part in order)",
                    inp.part
                )
            } else {
                format!("the file is part {} (/meta part), expected part {n}: give the parts in order", inp.part)
            });
        }
        let r = match rp {
            None => rp.insert(Self::new(inp)?),
            Some(r) => {
                if inp.session_id.is_none() || inp.session_id != r.session_id {
                    return Err(format!(
                        "session {:?} is not the first part's session {:?}: a part of another recording",
                        inp.session_id, r.session_id
                    ));
                }
                r
            }
        };
        r.feed(inp)
    }

    /// A fresh core from the first part's `/meta`.
    fn new(inp: &ReplayInputs) -> Result<Self, String> {
        use teleop_description::robot_description::{load_builtin, BuiltinRobot, CollisionSource, LoadOptions};
        let robot =
            BuiltinRobot::parse(&inp.robot).ok_or_else(|| format!("/meta robot '{}' is not built in", inp.robot))?;
        let tip = if inp.tip.is_empty() { robot.default_tip() } else { inp.tip.clone() };
        let opts = LoadOptions {
            base: None,
            tip,
            collision: CollisionSource::Urdf { tolerance_m: teleop_description::DEFAULT_SPHERE_TOLERANCE_M },
            dynamic_limits: None,
        };
        let model = load_builtin(robot, &opts).map_err(|e| e.to_string())?.model;
        let core =
            Box::new(rt_core::control_core::ControlCore::new(&model, inp.core, &inp.q0).map_err(|e| e.to_string())?);
        Ok(Self { model, core, session_id: inp.session_id.clone(), last_cycle: None, cycles: 0 })
    }

    /// Run one part's cycles; the first divergence, if any.
    fn feed(&mut self, inp: &ReplayInputs) -> Result<Option<Divergence>, String> {
        use rt_core::control_core::CycleInput;
        use rt_core::telemetry::ReplayClock;
        if let (Some(last), Some(first)) = (self.last_cycle, inp.cycles.first()) {
            if first.cycle != last + 1 {
                return Err(format!(
                    "starts at cycle {}, the part before ended at cycle {last}: a part is missing or out of order",
                    first.cycle
                ));
            }
        }
        let empty = ObstacleBuffer::new();
        for r in &inp.cycles {
            let obstacles = if r.obstacles_seq == 0 {
                &empty
            } else {
                inp.obstacles
                    .get(&r.obstacles_seq)
                    .ok_or_else(|| format!("cycle {}: obstacle buffer {} not recorded", r.cycle, r.obstacles_seq))?
            };
            let input = CycleInput {
                now_ns: r.now_ns,
                operator: r.operator.as_ref(),
                robot: r.robot.as_ref(),
                obstacles,
                watchdog_fault: r.watchdog_fault,
                recording_failed: r.recording_failed,
                // The recorded suggestion: replay needs no GPU.
                suggestion: r.suggestion.as_ref(),
            };
            let clock = ReplayClock::new(r.clock_reads, r.n_clock_reads);
            let out = self.core.cycle(&input, &clock);
            for j in 0..self.model.dof() {
                if out.q_cmd[j].to_bits() != r.q_cmd[j].to_bits() {
                    return Ok(Some(Divergence {
                        cycle: r.cycle,
                        joint: j,
                        recorded: r.q_cmd[j],
                        replayed: out.q_cmd[j],
                    }));
                }
            }
            self.cycles += 1;
            self.last_cycle = Some(r.cycle);
        }
        Ok(None)
    }
}

/// The session's recording as a telemetry sink: the MCAP file is created
/// when the session starts (with the start configuration it reports), then
/// every obstacle buffer and cycle record goes in. Not real-time.
pub struct RecordingSink {
    path: std::path::PathBuf,
    model: RobotModel,
    robot: String,
    core: CoreConfig,
    opts: RecordingOptions,
    recorder: Option<Recorder>,
}

impl RecordingSink {
    /// A recording of `robot` (`fr3`, `panda`) with `model` and `core`, to
    /// `path`: one file, zstd chunks.
    pub fn new(path: &Path, model: &RobotModel, robot: &str, core: &CoreConfig) -> Self {
        Self {
            path: path.to_path_buf(),
            model: model.clone(),
            robot: robot.into(),
            core: *core,
            opts: RecordingOptions::default(),
            recorder: None,
        }
    }

    /// The same with `opts`: compression, and parts split by size and/or time.
    pub fn with_options(mut self, opts: RecordingOptions) -> Self {
        self.opts = opts;
        self
    }
}

impl teleop_runtime::TelemetrySink for RecordingSink {
    fn start(&mut self, q_start: &JointVector) -> Result<(), String> {
        self.recorder =
            Some(Recorder::create_with(&self.path, &self.model, &self.robot, q_start, &self.core, &self.opts)?);
        Ok(())
    }
    fn obstacles(&mut self, buffer: &ObstacleBuffer) -> Result<(), String> {
        self.recorder.as_mut().map_or(Ok(()), |r| r.obstacles(buffer))
    }
    fn cycle(&mut self, record: &CycleRecord) -> Result<(), String> {
        self.recorder.as_mut().map_or(Ok(()), |r| r.cycle(record))
    }
    fn finish(self: Box<Self>) -> Result<u64, String> {
        self.recorder.map_or(Ok(0), Recorder::finish)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt_core::geometry::Box3;
    use rt_core::math::{quaternion_from_rot, rot_from_axis_angle, rot_from_quaternion};
    use rt_core::obstacles::Obstacle;
    use teleop_description::robot_description::{load_builtin, BuiltinRobot, CollisionSource, LoadOptions};

    #[test]
    fn a_rotated_box_replays_with_its_exact_rotation() {
        // A box rotation whose quaternion does not give the matrix back bit
        // for bit (most do not; the first of these angles that does not).
        let axis = Vec3::new(0.3, 0.5, 0.8).normalize();
        let rot = (1..200)
            .map(|k| rot_from_axis_angle(&axis, 0.01 * k as f64))
            .find(|r| rot_from_quaternion(quaternion_from_rot(r)) != *r)
            .expect("a rotation the quaternion loses");
        let opts = LoadOptions {
            base: None,
            tip: "fr3_hand_tcp".into(),
            collision: CollisionSource::None,
            dynamic_limits: None,
        };
        let model = load_builtin(BuiltinRobot::Fr3, &opts).unwrap().model;
        let path = std::env::temp_dir().join(format!("teleop-rec-rot-{}.mcap", std::process::id()));
        let mut rec = Recorder::create(&path, &model, "fr3", &[0.0; 8], &CoreConfig::default()).unwrap();
        let mut b = ObstacleBuffer::new();
        let bx = Box3 { center: Vec3::new(0.5, 0.1, 0.2), half_extents: Vec3::new(0.05, 0.04, 0.03), rot };
        b.push(Obstacle { id: 3, primitive: Primitive::Box(bx), velocity: Vec3::new(0.2, 0.0, 0.0) }).unwrap();
        b.seq = 1;
        b.stamp_ns = 5;
        rec.obstacles(&b).unwrap();
        rec.finish().unwrap();
        let inp = replay_inputs(&std::fs::read(&path).unwrap()).unwrap();
        let _ = std::fs::remove_file(&path);
        let Primitive::Box(got) = inp.obstacles[&1].as_slice()[0].primitive else { panic!("not a box") };
        let bits = |m: &rt_core::math::Mat3| m.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got.rot), bits(&rot));
    }
}
