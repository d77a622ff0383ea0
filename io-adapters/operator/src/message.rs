//! The VR controller message (docs/message-formats.md, schema in
//! `docs/schemas/vr-message.schema.json`), parsed and validated.
//!
//! Not real-time: runs on the operator adapter's threads. Allocates only
//! inside `serde_json` while parsing a message of at most
//! [`MAX_MESSAGE_BYTES`].

use rt_core::math::Transform;
use rt_core::target::{validate_pose, PoseError};
use serde::Deserialize;

/// Largest message accepted, bytes; a longer one is dropped unparsed.
pub const MAX_MESSAGE_BYTES: usize = 2048;

/// Which hand's controller.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Hand {
    /// `"right"`.
    Right,
    /// `"left"`.
    Left,
}

/// The buttons of one message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Buttons {
    /// Held: the operator allows motion.
    pub deadman: bool,
    /// Held: the operator is re-gripping; the arm holds (SUP-01).
    pub clutch: bool,
    /// Held: the gripper button is pressed (each press toggles the gripper).
    pub gripper: bool,
}

/// One validated VR message.
#[derive(Clone, Debug, PartialEq)]
pub struct VrMessage {
    /// Sender's sequence number (strictly increasing per operator).
    pub seq: u64,
    /// Sender's clock, nanoseconds (used for speed checks between messages).
    pub stamp_ns: u64,
    /// Which controller.
    pub controller: Hand,
    /// The controller's pose in the VR tracking frame (quaternion renormalised).
    pub vr_t_controller: Transform,
    /// Buttons.
    pub buttons: Buttons,
    /// Pairing token (optional field; required on non-loopback ZMQ endpoints).
    pub token: Option<String>,
    /// Operator name (optional field; tells ZMQ publishers apart).
    pub operator: Option<String>,
}

/// Why a message was rejected. Each variant has its own counter.
#[derive(Clone, Debug, PartialEq)]
pub enum MessageError {
    /// Longer than [`MAX_MESSAGE_BYTES`].
    Oversized {
        /// Its length, bytes.
        bytes: usize,
    },
    /// Not UTF-8 JSON of the schema: the parser's message (names the field,
    /// line and column).
    Malformed(String),
    /// A number is NaN or infinite (`NaN`, `Infinity` or out of range).
    NonFinite,
    /// The quaternion's norm is not 1 (within `rt_core::target::QUATERNION_NORM_TOLERANCE`).
    NonUnitQuaternion {
        /// The norm found.
        norm: f64,
    },
    /// `controller` is neither `"right"` nor `"left"`.
    UnknownController(String),
}

impl std::fmt::Display for MessageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MessageError::Oversized { bytes } => write!(f, "message of {bytes} bytes exceeds {MAX_MESSAGE_BYTES}"),
            MessageError::Malformed(m) => write!(f, "malformed message: {m}"),
            MessageError::NonFinite => write!(f, "pose: a number is NaN or infinite"),
            MessageError::NonUnitQuaternion { norm } => {
                write!(f, "pose.quaternion_xyzw: norm {norm:.6}, not 1")
            }
            MessageError::UnknownController(c) => write!(f, "controller: '{c}' (expected \"right\" or \"left\")"),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPose {
    position: [f64; 3],
    quaternion_xyzw: [f64; 4],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMessage {
    seq: u64,
    stamp_ns: u64,
    controller: String,
    pose: RawPose,
    buttons: Buttons,
    #[serde(default)]
    token: Option<String>,
    #[serde(default)]
    operator: Option<String>,
}

/// True when the text holds a bare `NaN` / `Infinity` token outside strings
/// (what Python's `json.dumps` writes for non-finite floats).
fn has_non_finite_token(text: &str) -> bool {
    let mut in_str = false;
    let mut escaped = false;
    let b = text.as_bytes();
    for (i, &c) in b.iter().enumerate() {
        if in_str {
            if escaped {
                escaped = false;
            } else if c == b'\\' {
                escaped = true;
            } else if c == b'"' {
                in_str = false;
            }
            continue;
        }
        if c == b'"' {
            in_str = true;
        } else if b[i..].starts_with(b"NaN") || b[i..].starts_with(b"Infinity") {
            return true;
        }
    }
    false
}

/// Parse and validate one message. Not real-time (allocates while parsing).
pub fn parse(bytes: &[u8]) -> Result<VrMessage, MessageError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(MessageError::Oversized { bytes: bytes.len() });
    }
    let text = std::str::from_utf8(bytes).map_err(|e| MessageError::Malformed(format!("not UTF-8: {e}")))?;
    let raw: RawMessage = match serde_json::from_str(text) {
        Ok(r) => r,
        Err(e) => {
            let msg = e.to_string();
            if has_non_finite_token(text) || msg.contains("number out of range") {
                return Err(MessageError::NonFinite);
            }
            return Err(MessageError::Malformed(msg));
        }
    };
    let controller = match raw.controller.as_str() {
        "right" => Hand::Right,
        "left" => Hand::Left,
        other => return Err(MessageError::UnknownController(other.chars().take(32).collect())),
    };
    let vr_t_controller = validate_pose(raw.pose.position, raw.pose.quaternion_xyzw).map_err(|e| match e {
        PoseError::NonFinite => MessageError::NonFinite,
        PoseError::NonUnitQuaternion { norm } => MessageError::NonUnitQuaternion { norm },
    })?;
    Ok(VrMessage {
        seq: raw.seq,
        stamp_ns: raw.stamp_ns,
        controller,
        vr_t_controller,
        buttons: raw.buttons,
        token: raw.token,
        operator: raw.operator,
    })
}

/// Serialise a message in the wire format (test clients, the benchmark).
pub fn to_json(seq: u64, stamp_ns: u64, position: [f64; 3], quaternion_xyzw: [f64; 4], buttons: Buttons) -> String {
    serde_json::json!({
        "seq": seq,
        "stamp_ns": stamp_ns,
        "controller": "right",
        "pose": {"position": position, "quaternion_xyzw": quaternion_xyzw},
        "buttons": {"deadman": buttons.deadman, "clutch": buttons.clutch, "gripper": buttons.gripper},
    })
    .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"{"seq": 3, "stamp_ns": 1000, "controller": "right",
        "pose": {"position": [0.1, 0.2, 0.3], "quaternion_xyzw": [0, 0, 0, 1]},
        "buttons": {"deadman": true, "clutch": false, "gripper": false}}"#;

    #[test]
    fn parses_the_documented_message() {
        let m = parse(GOOD.as_bytes()).unwrap();
        assert_eq!(m.seq, 3);
        assert_eq!(m.controller, Hand::Right);
        assert!(m.buttons.deadman && !m.buttons.clutch);
        assert_eq!(m.vr_t_controller.pos.y, 0.2);
        let again = parse(to_json(3, 1000, [0.1, 0.2, 0.3], [0.0, 0.0, 0.0, 1.0], m.buttons).as_bytes()).unwrap();
        assert_eq!(again, m);
    }

    #[test]
    fn rejects_each_kind_of_bad_message() {
        let big = vec![b' '; MAX_MESSAGE_BYTES + 1];
        assert!(matches!(parse(&big), Err(MessageError::Oversized { .. })));
        assert!(matches!(parse(b"\xff\xfe"), Err(MessageError::Malformed(_))));
        assert!(matches!(parse(b"{\"seq\": 1}"), Err(MessageError::Malformed(m)) if m.contains("stamp_ns")));
        let nan = GOOD.replace("0.1,", "NaN,");
        assert_eq!(parse(nan.as_bytes()), Err(MessageError::NonFinite));
        let huge = GOOD.replace("0.1,", "1e999,");
        assert_eq!(parse(huge.as_bytes()), Err(MessageError::NonFinite));
        let q = GOOD.replace("[0, 0, 0, 1]", "[0, 0, 0, 2]");
        assert!(matches!(parse(q.as_bytes()), Err(MessageError::NonUnitQuaternion { norm }) if norm == 2.0));
        let c = GOOD.replace("\"right\"", "\"third\"");
        assert!(matches!(parse(c.as_bytes()), Err(MessageError::UnknownController(_))));
        let extra = GOOD.replace("\"seq\": 3,", "\"seq\": 3, \"extra\": 1,");
        assert!(matches!(parse(extra.as_bytes()), Err(MessageError::Malformed(m)) if m.contains("extra")));
        let neg = GOOD.replace("\"seq\": 3", "\"seq\": -3");
        assert!(matches!(parse(neg.as_bytes()), Err(MessageError::Malformed(_))));
        // "NaN" inside a string is not a number.
        let named = GOOD.replace("\"seq\": 3,", "\"seq\": 3, \"operator\": \"NaN\",");
        assert!(parse(named.as_bytes()).is_ok());
    }
}
