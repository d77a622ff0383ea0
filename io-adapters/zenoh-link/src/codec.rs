//! The payloads on the Zenoh keys, each with its schema and version, so a
//! mismatched peer is refused with a clear error. Not real-time.
//!
//! `teleop.obstacles` v1 (perception -> controller, and the controller's
//! `scene` telemetry) is binary, little-endian, so that 64 primitives
//! encode and validate in microseconds (as JSON they took about 0.6 ms,
//! `docs/results.md#8eb4c05`):
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 4 | magic `TOBS` (the schema) |
//! | 4 | 2 | version, u16 = 1 |
//! | 6 | 1 | frame, u8: 0 = world (the only one accepted) |
//! | 7 | 1 | count `N`, u8, at most 64 |
//! | 8 | 8 | `publisher`, u64: one run of the publisher (its `seq` restarts with a new run) |
//! | 16 | 8 | `seq`, u64 |
//! | 24 | 8 | `stamp_unix_ns`, u64: capture time, the publisher's wall clock |
//! | 32 | 1 | robot id length `L`, 1-64 |
//! | 33 | L | robot id, ASCII |
//! | 33 + L | N x 152 | the obstacles |
//!
//! Each obstacle, 152 bytes: `id` u32, `kind` u32 (0 sphere, 1 capsule,
//! 2 box, 3 half-space), 15 f64 parameters, then the velocity (3 f64, m/s,
//! world). Parameters by kind (unused ones 0): sphere `center[3], radius`;
//! capsule `a[3], b[3], radius`; box `center[3], half_extents[3],
//! rot[9]` (row-major rotation, world from box); half-space `normal[3],
//! offset` (the solid `normal . x <= offset`). The payload's length must be
//! exactly `33 + L + 152 N`. Values are checked as the obstacles file's are
//! (`teleop_description::obstacles_file`: positions within 10 m, sizes in
//! (0, 5] m, speeds within 10 m/s, a unit normal, a proper rotation).
//!
//! `teleop.state` v1 (controller -> anyone) is JSON: see [`encode_state`].

use rt_core::geometry::{Box3, Capsule, HalfSpace, Primitive, Sphere};
use rt_core::math::{Mat3, Vec3};
use rt_core::obstacles::{Obstacle, ObstacleBuffer, MAX_OBSTACLES};
use rt_core::supervisor::SupervisorState;
use rt_core::telemetry::CycleRecord;
use serde_json::{json, Value};
use teleop_description::bounds::{check_abs, check_positive, MAX_EXTENT_M, MAX_POSITION_M, MAX_SPEED_M_S};

/// The obstacle message's magic (its schema), bytes 0-3.
pub const OBSTACLES_MAGIC: [u8; 4] = *b"TOBS";
/// The obstacle message's schema name (documentation and errors).
pub const OBSTACLES_SCHEMA: &str = "teleop.obstacles";
/// The state message's schema name.
pub const STATE_SCHEMA: &str = "teleop.state";
/// The version of both schemas this build speaks.
pub const VERSION: u64 = 1;
/// Largest payload accepted, bytes.
pub const MAX_PAYLOAD_BYTES: usize = 256 * 1024;
/// Bytes of one obstacle record.
pub const OBSTACLE_RECORD_BYTES: usize = 152;
/// Bytes of the fixed header (before the robot id).
pub const OBSTACLES_HEADER_BYTES: usize = 33;

/// One obstacle message, decoded and validated.
#[derive(Clone, Debug)]
pub struct ObstacleMessage {
    /// The robot it is for.
    pub robot_id: String,
    /// The publisher's run (a new value when the publisher restarts).
    pub publisher: u64,
    /// The publisher's sequence number (increasing within one run).
    pub seq: u64,
    /// Capture time on the publisher's wall clock, ns since the Unix epoch.
    pub stamp_unix_ns: u64,
    /// The obstacles (world frame, validated; `seq` and `stamp_ns` unset).
    pub buffer: ObstacleBuffer,
}

/// Why a payload was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum DecodeError {
    /// Larger than [`MAX_PAYLOAD_BYTES`].
    Oversized(usize),
    /// Not JSON (state), the wrong length, or a field missing or of the wrong type.
    Malformed(String),
    /// Another schema or version.
    Schema(String),
    /// The obstacles failed validation (the message names the field).
    Invalid(String),
}

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DecodeError::Oversized(n) => write!(f, "payload of {n} bytes (at most {MAX_PAYLOAD_BYTES})"),
            DecodeError::Malformed(m) => write!(f, "malformed: {m}"),
            DecodeError::Schema(m) => write!(f, "schema: {m}"),
            DecodeError::Invalid(m) => write!(f, "invalid: {m}"),
        }
    }
}

/// Check `schema` and `version` of a decoded JSON document.
pub fn check_schema(v: &Value, schema: &str) -> Result<(), DecodeError> {
    let got_schema = v.get("schema").and_then(Value::as_str);
    let got_version = v.get("version").and_then(Value::as_u64);
    if got_schema != Some(schema) || got_version != Some(VERSION) {
        return Err(DecodeError::Schema(format!(
            "expected \"{schema}\" version {VERSION}, got {} version {}",
            got_schema.map(|s| format!("\"{s}\"")).unwrap_or_else(|| "none".into()),
            got_version.map(|n| n.to_string()).unwrap_or_else(|| "none".into()),
        )));
    }
    Ok(())
}

/// Encode an obstacle message (binary `teleop.obstacles` v1). `robot_id`
/// must pass [`crate::check_robot_id`].
pub fn encode_obstacles(robot_id: &str, publisher: u64, seq: u64, stamp_unix_ns: u64, buf: &ObstacleBuffer) -> Vec<u8> {
    let id = robot_id.as_bytes();
    let n = buf.len();
    let mut out = Vec::with_capacity(OBSTACLES_HEADER_BYTES + id.len() + n * OBSTACLE_RECORD_BYTES);
    out.extend_from_slice(&OBSTACLES_MAGIC);
    out.extend_from_slice(&(VERSION as u16).to_le_bytes());
    out.push(buf.frame.as_u8());
    out.push(n as u8);
    out.extend_from_slice(&publisher.to_le_bytes());
    out.extend_from_slice(&seq.to_le_bytes());
    out.extend_from_slice(&stamp_unix_ns.to_le_bytes());
    out.push(id.len() as u8);
    out.extend_from_slice(id);
    for o in buf.as_slice() {
        let mut p = [0.0f64; 15];
        let kind: u32 = match &o.primitive {
            Primitive::Sphere(s) => {
                p[..3].copy_from_slice(&[s.center.x, s.center.y, s.center.z]);
                p[3] = s.radius;
                0
            }
            Primitive::Capsule(c) => {
                p[..7].copy_from_slice(&[c.a.x, c.a.y, c.a.z, c.b.x, c.b.y, c.b.z, c.radius]);
                1
            }
            Primitive::Box(b) => {
                p[..3].copy_from_slice(&[b.center.x, b.center.y, b.center.z]);
                p[3..6].copy_from_slice(&[b.half_extents.x, b.half_extents.y, b.half_extents.z]);
                for r in 0..3 {
                    for c in 0..3 {
                        p[6 + 3 * r + c] = b.rot[(r, c)];
                    }
                }
                2
            }
            Primitive::HalfSpace(h) => {
                p[..4].copy_from_slice(&[h.normal.x, h.normal.y, h.normal.z, h.offset]);
                3
            }
        };
        out.extend_from_slice(&o.id.to_le_bytes());
        out.extend_from_slice(&kind.to_le_bytes());
        for x in p.iter().chain(&[o.velocity.x, o.velocity.y, o.velocity.z]) {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
    out
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

fn f64_at(b: &[u8], at: usize) -> f64 {
    f64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

/// A position (every component within +-[`MAX_POSITION_M`]).
fn position(v: Vec3, at: usize, key: &str) -> Result<Vec3, DecodeError> {
    for i in 0..3 {
        if let Some(m) = check_abs(v[i], MAX_POSITION_M, " m") {
            return Err(DecodeError::Invalid(format!("obstacles[{at}].{key}[{i}]: {m}")));
        }
    }
    Ok(v)
}

/// A size in (0, [`MAX_EXTENT_M`]].
fn size(v: f64, at: usize, key: &str) -> Result<f64, DecodeError> {
    match check_positive(v, MAX_EXTENT_M, " m") {
        None => Ok(v),
        Some(m) => Err(DecodeError::Invalid(format!("obstacles[{at}].{key}: {m}"))),
    }
}

/// Decode and validate a binary obstacle message.
pub fn decode_obstacles(bytes: &[u8]) -> Result<ObstacleMessage, DecodeError> {
    if bytes.len() > MAX_PAYLOAD_BYTES {
        return Err(DecodeError::Oversized(bytes.len()));
    }
    if bytes.len() < OBSTACLES_HEADER_BYTES {
        if bytes.first() == Some(&b'{') {
            return Err(DecodeError::Schema("expected binary \"teleop.obstacles\" (magic TOBS), got JSON".into()));
        }
        return Err(DecodeError::Malformed(format!(
            "{} bytes, shorter than the {OBSTACLES_HEADER_BYTES}-byte header",
            bytes.len()
        )));
    }
    if bytes[..4] != OBSTACLES_MAGIC {
        let what = if bytes[0] == b'{' { "JSON".to_string() } else { format!("magic {:02x?}", &bytes[..4]) };
        return Err(DecodeError::Schema(format!("expected binary \"teleop.obstacles\" (magic TOBS), got {what}")));
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version as u64 != VERSION {
        return Err(DecodeError::Schema(format!(
            "expected \"teleop.obstacles\" version {VERSION}, got \"teleop.obstacles\" version {version}"
        )));
    }
    let frame = rt_core::obstacles::FrameId::from_u8(bytes[6])
        .ok_or_else(|| DecodeError::Invalid(format!("frame: {} (only 0, world, is accepted)", bytes[6])))?;
    let n = bytes[7] as usize;
    if n > MAX_OBSTACLES {
        return Err(DecodeError::Invalid(format!("count: {n} obstacles, at most {MAX_OBSTACLES} fit")));
    }
    let (publisher, seq, stamp_unix_ns) = (u64_at(bytes, 8), u64_at(bytes, 16), u64_at(bytes, 24));
    let id_len = bytes[32] as usize;
    let expected = OBSTACLES_HEADER_BYTES + id_len + n * OBSTACLE_RECORD_BYTES;
    if bytes.len() != expected {
        return Err(DecodeError::Malformed(format!(
            "{} bytes; a robot id of {id_len} bytes and {n} obstacles take {expected}",
            bytes.len()
        )));
    }
    let robot_id = std::str::from_utf8(&bytes[33..33 + id_len])
        .ok()
        .filter(|s| crate::check_robot_id(s).is_ok())
        .ok_or_else(|| DecodeError::Malformed("robot id: not 1-64 of [A-Za-z0-9_-]".into()))?
        .to_string();
    let mut buffer = ObstacleBuffer::new();
    buffer.frame = frame;
    for i in 0..n {
        let at = i; // the error's obstacles[i], formatted only on an error
        let r = OBSTACLES_HEADER_BYTES + id_len + i * OBSTACLE_RECORD_BYTES;
        let id = u32::from_le_bytes(bytes[r..r + 4].try_into().expect("4 bytes"));
        let kind = u32::from_le_bytes(bytes[r + 4..r + 8].try_into().expect("4 bytes"));
        let f = |k: usize| f64_at(bytes, r + 8 + 8 * k);
        let v3 = |k: usize| Vec3::new(f(k), f(k + 1), f(k + 2));
        for k in 0..18 {
            if !f(k).is_finite() {
                return Err(DecodeError::Invalid(format!("obstacles[{at}]: value {k} is not finite")));
            }
        }
        let primitive = match kind {
            0 => {
                Primitive::Sphere(Sphere { center: position(v3(0), at, "center")?, radius: size(f(3), at, "radius")? })
            }
            1 => Primitive::Capsule(Capsule {
                a: position(v3(0), at, "a")?,
                b: position(v3(3), at, "b")?,
                radius: size(f(6), at, "radius")?,
            }),
            2 => {
                let he = Vec3::new(
                    size(f(3), at, "half_extents[0]")?,
                    size(f(4), at, "half_extents[1]")?,
                    size(f(5), at, "half_extents[2]")?,
                );
                let rot = Mat3::new(f(6), f(7), f(8), f(9), f(10), f(11), f(12), f(13), f(14));
                Primitive::Box(Box3 { center: position(v3(0), at, "center")?, half_extents: he, rot })
            }
            3 => {
                let offset = f(3);
                if let Some(m) = check_abs(offset, MAX_POSITION_M, " m") {
                    return Err(DecodeError::Invalid(format!("obstacles[{at}].offset: {m}")));
                }
                Primitive::HalfSpace(HalfSpace { normal: v3(0), offset })
            }
            k => {
                return Err(DecodeError::Invalid(format!(
                    "obstacles[{at}].kind: {k} (0 sphere, 1 capsule, 2 box, 3 half-space)"
                )))
            }
        };
        let velocity = v3(15);
        for k in 0..3 {
            if let Some(m) = check_abs(velocity[k], MAX_SPEED_M_S, " m/s") {
                return Err(DecodeError::Invalid(format!("obstacles[{at}].velocity[{k}]: {m}")));
            }
        }
        // `push` checks the rest: a unit normal, a proper rotation.
        buffer
            .push(Obstacle { id, primitive, velocity })
            .map_err(|e| DecodeError::Invalid(format!("obstacles[{at}]: {e}")))?;
    }
    Ok(ObstacleMessage { robot_id, publisher, seq, stamp_unix_ns, buffer })
}

fn field_u64(v: &Value, key: &str) -> Result<u64, DecodeError> {
    v.get(key).and_then(Value::as_u64).ok_or_else(|| DecodeError::Malformed(format!("{key}: missing or not a u64")))
}

/// Encode one cycle as a `teleop.state` v1 message:
///
/// ```json
/// {"schema": "teleop.state", "version": 1, "robot_id": "fr3-1", "cycle": 1234,
///  "t_s": 1.234, "stamp_unix_ns": 1766660000000000000,
///  "q_rad": [7], "qd_rad_s": [7], "q_cmd_rad": [7],
///  "target": {"position_m": [3], "quaternion_xyzw": [4]},
///  "supervisor": "Tracking", "speed_scale": 1.0, "min_clearance_m": 0.12,
///  "position_error_m": 0.001, "obstacles_seq": 17, "compute_us": 45.1,
///  "deadman": true, "gripper_closed": false}
/// ```
///
/// `t_s`: seconds since the session's first cycle (the simulated scene's
/// clock); `q_rad`/`qd_rad_s`: the measured state (`null` before the first
/// state); `min_clearance_m`: `null` when no obstacle is near.
pub fn encode_state(robot_id: &str, dof: usize, t_s: f64, stamp_unix_ns: u64, r: &CycleRecord) -> Vec<u8> {
    let q = r.robot.map(|s| s.q[..dof].to_vec());
    let qd = r.robot.map(|s| s.qd[..dof].to_vec());
    let finite = |x: f64| if x.is_finite() { json!(x) } else { Value::Null };
    let v = json!({
        "schema": STATE_SCHEMA,
        "version": VERSION,
        "robot_id": robot_id,
        "cycle": r.cycle,
        "t_s": t_s,
        "stamp_unix_ns": stamp_unix_ns,
        "q_rad": q,
        "qd_rad_s": qd,
        "q_cmd_rad": r.q_cmd[..dof].to_vec(),
        "target": {"position_m": &r.target[..3], "quaternion_xyzw": &r.target[3..7]},
        "supervisor": SupervisorState::from_code(r.state).map(|s| s.name()).unwrap_or("unknown"),
        "speed_scale": finite(r.speed_scale),
        "min_clearance_m": finite(r.min_clearance_m),
        "position_error_m": finite(r.position_error_m),
        "obstacles_seq": r.obstacles_seq,
        "compute_us": r.compute_ns as f64 / 1e3,
        "deadman": r.operator.map(|o| o.deadman).unwrap_or(false),
        "gripper_closed": r.operator.map(|o| o.gripper).unwrap_or(false),
    });
    serde_json::to_vec(&v).expect("JSON values serialize")
}

/// The fields of a `teleop.state` message a perception process needs.
#[derive(Clone, Debug, PartialEq)]
pub struct StateMessage {
    /// The robot.
    pub robot_id: String,
    /// The controller's cycle.
    pub cycle: u64,
    /// Seconds since the session's first cycle.
    pub t_s: f64,
    /// The measured joint positions (`None` before the first state).
    pub q_rad: Option<Vec<f64>>,
}

/// Decode a `teleop.state` message (the fields of [`StateMessage`]).
pub fn decode_state(bytes: &[u8]) -> Result<StateMessage, DecodeError> {
    if bytes.len() > MAX_PAYLOAD_BYTES {
        return Err(DecodeError::Oversized(bytes.len()));
    }
    let v: Value = serde_json::from_slice(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    check_schema(&v, STATE_SCHEMA)?;
    let robot_id = v
        .get("robot_id")
        .and_then(Value::as_str)
        .ok_or_else(|| DecodeError::Malformed("robot_id: missing".into()))?
        .to_string();
    let cycle = field_u64(&v, "cycle")?;
    let t_s = v
        .get("t_s")
        .and_then(Value::as_f64)
        .filter(|t| t.is_finite() && *t >= 0.0)
        .ok_or_else(|| DecodeError::Malformed("t_s: missing or not a finite number >= 0".into()))?;
    let q_rad = match v.get("q_rad") {
        None | Some(Value::Null) => None,
        Some(Value::Array(a)) => Some(
            a.iter()
                .enumerate()
                .map(|(i, x)| {
                    x.as_f64()
                        .filter(|f| f.is_finite())
                        .ok_or_else(|| DecodeError::Malformed(format!("q_rad[{i}]: not a finite number")))
                })
                .collect::<Result<Vec<_>, _>>()?,
        ),
        Some(_) => return Err(DecodeError::Malformed("q_rad: not an array".into())),
    };
    Ok(StateMessage { robot_id, cycle, t_s, q_rad })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn buffer() -> ObstacleBuffer {
        let mut b = ObstacleBuffer::new();
        let s = Primitive::Sphere(Sphere { center: Vec3::new(0.4, 0.1, 0.3), radius: 0.05 });
        b.push(Obstacle { id: 9, primitive: s, velocity: Vec3::new(0.2, 0.0, 0.0) }).unwrap();
        b
    }

    #[test]
    fn obstacles_round_trip_bit_for_bit_and_mismatched_peers_are_refused_by_name() {
        let mut b = buffer();
        let rot = rt_core::math::rot_from_quaternion([0.1, 0.2, 0.3, 0.927_361_849_549_570_3]);
        let bx = Box3 { center: Vec3::new(0.5, 0.0, 0.2), half_extents: Vec3::new(0.1, 0.2, 0.05), rot };
        b.push(Obstacle { id: 3, primitive: Primitive::Box(bx), velocity: Vec3::zeros() }).unwrap();
        let c = Capsule { a: Vec3::new(0.1, 0.2, 0.3), b: Vec3::new(0.3, 0.2, 0.1), radius: 0.02 };
        b.push(Obstacle { id: 4, primitive: Primitive::Capsule(c), velocity: Vec3::zeros() }).unwrap();
        let h = HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0), offset: 0.01 };
        b.push(Obstacle { id: 5, primitive: Primitive::HalfSpace(h), velocity: Vec3::zeros() }).unwrap();
        let bytes = encode_obstacles("fr3-1", 77, 5, 1_700_000_000_000_000_000, &b);
        assert_eq!(bytes.len(), OBSTACLES_HEADER_BYTES + 5 + 4 * OBSTACLE_RECORD_BYTES);
        let m = decode_obstacles(&bytes).unwrap();
        assert_eq!((m.robot_id.as_str(), m.publisher, m.seq), ("fr3-1", 77, 5));
        assert_eq!(m.stamp_unix_ns, 1_700_000_000_000_000_000);
        assert_eq!(m.buffer.as_slice(), b.as_slice(), "every value to the bit");
        let mut v2 = bytes.clone();
        v2[4] = 2;
        assert_eq!(
            decode_obstacles(&v2).unwrap_err().to_string(),
            "schema: expected \"teleop.obstacles\" version 1, got \"teleop.obstacles\" version 2"
        );
        let json = br#"{"schema":"teleop.obstacles","version":1,"frame":"world","obstacles":[]}"#;
        assert!(matches!(decode_obstacles(json), Err(DecodeError::Schema(m)) if m.ends_with("got JSON")));
        let r0 = OBSTACLES_HEADER_BYTES + 5;
        let mut bad = bytes.clone();
        bad[r0 + 8 + 3 * 8..r0 + 8 + 4 * 8].copy_from_slice(&(-1.0f64).to_le_bytes());
        let e = decode_obstacles(&bad).unwrap_err();
        assert_eq!(e.to_string(), "invalid: obstacles[0].radius: -1 is outside (0, 5] m");
        let mut nan = bytes.clone();
        nan[r0 + 8..r0 + 16].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(matches!(decode_obstacles(&nan), Err(DecodeError::Invalid(m)) if m.contains("not finite")));
        let mut skew = bytes.clone(); // the box's rotation scaled: not a rotation
        let rb = r0 + OBSTACLE_RECORD_BYTES + 8 + 6 * 8;
        skew[rb..rb + 8].copy_from_slice(&(2.0 * f64_at(&bytes, rb)).to_le_bytes());
        assert!(matches!(decode_obstacles(&skew), Err(DecodeError::Invalid(m)) if m.starts_with("obstacles[1]")));
        let mut frame = bytes.clone();
        frame[6] = 1;
        assert!(matches!(decode_obstacles(&frame), Err(DecodeError::Invalid(m)) if m.starts_with("frame")));
        let e = decode_obstacles(&bytes[..bytes.len() - 1]).unwrap_err();
        assert!(matches!(&e, DecodeError::Malformed(m) if m.contains("take")), "truncated: {e}");
        assert!(matches!(decode_obstacles(b"\xff\x00garbage"), Err(DecodeError::Malformed(_))));
        assert!(matches!(decode_obstacles(&vec![0u8; MAX_PAYLOAD_BYTES + 1]), Err(DecodeError::Oversized(_))));
        let mut far = bytes.clone();
        far[r0 + 8..r0 + 16].copy_from_slice(&1e6f64.to_le_bytes());
        assert!(
            matches!(decode_obstacles(&far), Err(DecodeError::Invalid(m)) if m.starts_with("obstacles[0].center[0]"))
        );
    }

    #[test]
    fn state_carries_what_perception_needs() {
        let q = [0.1, 0.2, 0.3, -1.0, 0.0, 1.5, 0.7, 0.0];
        let r = CycleRecord {
            cycle: 12,
            robot: Some(rt_core::control_core::RobotState::at_rest(5, q)),
            min_clearance_m: f64::INFINITY,
            ..CycleRecord::EMPTY
        };
        let bytes = encode_state("fr3-1", 7, 0.25, 1, &r);
        let v: Value = serde_json::from_slice(&bytes).unwrap();
        assert_eq!(v["min_clearance_m"], Value::Null);
        assert_eq!(v["supervisor"], "Idle");
        let m = decode_state(&bytes).unwrap();
        assert_eq!(m.cycle, 12);
        assert_eq!(m.t_s, 0.25);
        assert_eq!(m.q_rad.unwrap(), vec![0.1, 0.2, 0.3, -1.0, 0.0, 1.5, 0.7]);
    }
}
