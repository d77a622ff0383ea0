//! The payloads on the Zenoh keys: JSON documents with a `schema` and a
//! `version`, so a mismatched peer is refused with a clear error. Not
//! real-time.
//!
//! `teleop.obstacles` v1 (perception -> controller, and the controller's
//! `scene` telemetry):
//!
//! ```json
//! {"schema": "teleop.obstacles", "version": 1, "robot_id": "fr3-1",
//!  "publisher": 1234567, "seq": 42, "stamp_unix_ns": 1766660000000000000,
//!  "frame": "world", "obstacles": [{"kind": "box", ..., "id": 3, "velocity": [0.2, 0, 0]}]}
//! ```
//!
//! `obstacles` is the shared obstacles format (`teleop_description::obstacles_file`);
//! `publisher` tells one run of a publisher from the next (its `seq`
//! restarts); `stamp_unix_ns` is when the frames were captured, on the
//! publisher's wall clock (CLOCK_REALTIME).
//!
//! `teleop.state` v1 (controller -> anyone): see [`encode_state`].

use rt_core::obstacles::ObstacleBuffer;
use rt_core::supervisor::SupervisorState;
use rt_core::telemetry::CycleRecord;
use serde_json::{json, Value};
use teleop_description::obstacles_file;

/// The obstacle message's schema name.
pub const OBSTACLES_SCHEMA: &str = "teleop.obstacles";
/// The state message's schema name.
pub const STATE_SCHEMA: &str = "teleop.state";
/// The version of both schemas this build speaks.
pub const VERSION: u64 = 1;
/// Largest payload accepted, bytes (64 primitives take about 12 KB).
pub const MAX_PAYLOAD_BYTES: usize = 256 * 1024;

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
    /// Not JSON, or a field missing or of the wrong type.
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

/// Check `schema` and `version` of a decoded document.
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

/// Encode an obstacle message.
pub fn encode_obstacles(robot_id: &str, publisher: u64, seq: u64, stamp_unix_ns: u64, buf: &ObstacleBuffer) -> Vec<u8> {
    let mut v = obstacles_file::to_value(buf);
    let o = v.as_object_mut().expect("an object");
    o.insert("schema".into(), json!(OBSTACLES_SCHEMA));
    o.insert("version".into(), json!(VERSION));
    o.insert("robot_id".into(), json!(robot_id));
    o.insert("publisher".into(), json!(publisher));
    o.insert("seq".into(), json!(seq));
    o.insert("stamp_unix_ns".into(), json!(stamp_unix_ns));
    serde_json::to_vec(&v).expect("JSON values serialize")
}

fn field_u64(v: &Value, key: &str) -> Result<u64, DecodeError> {
    v.get(key).and_then(Value::as_u64).ok_or_else(|| DecodeError::Malformed(format!("{key}: missing or not a u64")))
}

/// Decode and validate an obstacle message.
pub fn decode_obstacles(bytes: &[u8]) -> Result<ObstacleMessage, DecodeError> {
    if bytes.len() > MAX_PAYLOAD_BYTES {
        return Err(DecodeError::Oversized(bytes.len()));
    }
    let v: Value = serde_json::from_slice(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if !v.is_object() {
        return Err(DecodeError::Malformed("top level: expected an object".into()));
    }
    check_schema(&v, OBSTACLES_SCHEMA)?;
    let robot_id = v
        .get("robot_id")
        .and_then(Value::as_str)
        .ok_or_else(|| DecodeError::Malformed("robot_id: missing or not a string".into()))?
        .to_string();
    let publisher = field_u64(&v, "publisher")?;
    let seq = field_u64(&v, "seq")?;
    let stamp_unix_ns = field_u64(&v, "stamp_unix_ns")?;
    let buffer = obstacles_file::from_value(&v).map_err(DecodeError::Invalid)?;
    Ok(ObstacleMessage { robot_id, publisher, seq, stamp_unix_ns, buffer })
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
    use rt_core::geometry::{Primitive, Sphere};
    use rt_core::math::Vec3;
    use rt_core::obstacles::Obstacle;

    fn buffer() -> ObstacleBuffer {
        let mut b = ObstacleBuffer::new();
        let s = Primitive::Sphere(Sphere { center: Vec3::new(0.4, 0.1, 0.3), radius: 0.05 });
        b.push(Obstacle { id: 9, primitive: s, velocity: Vec3::new(0.2, 0.0, 0.0) }).unwrap();
        b
    }

    #[test]
    fn obstacles_round_trip_and_mismatched_peers_are_refused_by_name() {
        let bytes = encode_obstacles("fr3-1", 77, 5, 1_700_000_000_000_000_000, &buffer());
        let m = decode_obstacles(&bytes).unwrap();
        assert_eq!((m.robot_id.as_str(), m.publisher, m.seq), ("fr3-1", 77, 5));
        assert_eq!(m.stamp_unix_ns, 1_700_000_000_000_000_000);
        assert_eq!(m.buffer.as_slice(), buffer().as_slice());
        let mut v: Value = serde_json::from_slice(&bytes).unwrap();
        v["version"] = json!(2);
        let e = decode_obstacles(&serde_json::to_vec(&v).unwrap()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "schema: expected \"teleop.obstacles\" version 1, got \"teleop.obstacles\" version 2"
        );
        v["version"] = json!(1);
        v["obstacles"][0]["radius"] = json!(-1.0);
        let e = decode_obstacles(&serde_json::to_vec(&v).unwrap()).unwrap_err();
        assert!(matches!(&e, DecodeError::Invalid(m) if m.contains("obstacles[0]")), "{e}");
        v["obstacles"][0]["radius"] = json!(0.05);
        v["frame"] = json!("camera");
        assert!(matches!(decode_obstacles(&serde_json::to_vec(&v).unwrap()), Err(DecodeError::Invalid(_))));
        assert!(matches!(decode_obstacles(b"\xff\x00garbage"), Err(DecodeError::Malformed(_))));
        assert!(matches!(decode_obstacles(&vec![b' '; MAX_PAYLOAD_BYTES + 1]), Err(DecodeError::Oversized(_))));
        let state = br#"{"schema":"teleop.state","version":1,"robot_id":"x","cycle":1,"t_s":0.5}"#;
        assert!(matches!(decode_obstacles(state), Err(DecodeError::Schema(_))));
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
