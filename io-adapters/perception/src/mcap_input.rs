//! Depth frames from MCAP recordings: `foxglove.RawImage` messages in the
//! JSON message encoding, one topic per camera.
//!
//! A message is `{"timestamp": {"sec", "nsec"}, "frame_id", "width",
//! "height", "encoding", "step", "data"}` with `data` base64 (the JSON
//! encoding of bytes), rows of `step` bytes, little-endian samples;
//! `encoding` is `"16UC1"` (millimetres, 0 = no reading) or `"32FC1"`
//! (metres, 0 or NaN = no reading). The stamp is `timestamp` (the message's
//! log time when absent).
//!
//! The cameras come from a `frames.json`-style file (`"cameras"`, the
//! `"frames"` list is not needed); camera `NAME` reads topic
//! `"/NAME/depth"` unless the camera object has a `"topic"`. Robot states
//! are read from `/robot/state` (`{"stamp_ns", "q_rad": [...]}`, as
//! `teleop`'s recorder writes them; `"joint_positions"` is accepted too).

use super::camera::CameraModel;
use super::frames_dir::{camera_json, parse_cameras, read_json, FrameRecord};
use mcap::records::MessageHeader;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;

/// The topic robot states are read from.
pub const ROBOT_STATE_TOPIC: &str = "/robot/state";

/// How depth is stored in a `foxglove.RawImage`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthEncoding {
    /// `16UC1`: unsigned 16-bit millimetres.
    Mono16Mm,
    /// `32FC1`: 32-bit float metres.
    Float32M,
}

impl DepthEncoding {
    /// The `encoding` string.
    pub fn name(self) -> &'static str {
        match self {
            DepthEncoding::Mono16Mm => "16UC1",
            DepthEncoding::Float32M => "32FC1",
        }
    }
}

/// The cameras of a `--cameras` file and the topic of each.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraSet {
    /// The cameras.
    pub cameras: Vec<CameraModel>,
    /// `topics[i]` is camera `i`'s topic.
    pub topics: Vec<String>,
}

/// Read a `--cameras` file (the `cameras` of a `frames.json`).
pub fn read_cameras_file(path: &Path) -> Result<CameraSet, String> {
    let top = read_json(path)?;
    let at = path.display().to_string();
    let cams = parse_cameras(&top).map_err(|e| format!("{at}: {e}"))?;
    let list = top["cameras"].as_array().cloned().unwrap_or_default();
    let mut out = CameraSet { cameras: Vec::new(), topics: Vec::new() };
    for (i, (name, c)) in cams.into_iter().enumerate() {
        out.cameras.push(c.map_err(|e| format!("{at}: {e}"))?);
        let topic = match list[i].get("topic") {
            None => format!("/{name}/depth"),
            Some(t) => t.as_str().ok_or_else(|| format!("{at}: cameras[{i}].topic: not a string"))?.to_string(),
        };
        out.topics.push(topic);
    }
    Ok(out)
}

const B64: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

/// Standard base64 with padding.
pub fn base64_encode(data: &[u8]) -> String {
    let mut s = String::with_capacity(data.len().div_ceil(3) * 4);
    for c in data.chunks(3) {
        let n = (c[0] as u32) << 16 | (*c.get(1).unwrap_or(&0) as u32) << 8 | *c.get(2).unwrap_or(&0) as u32;
        s.push(B64[(n >> 18) as usize & 63] as char);
        s.push(B64[(n >> 12) as usize & 63] as char);
        s.push(if c.len() > 1 { B64[(n >> 6) as usize & 63] as char } else { '=' });
        s.push(if c.len() > 2 { B64[n as usize & 63] as char } else { '=' });
    }
    s
}

/// Decode standard base64 (padding optional, no whitespace) into `out`.
pub fn base64_decode(text: &str, out: &mut Vec<u8>) -> Result<(), String> {
    let mut rev = [255u8; 256];
    for (i, &c) in B64.iter().enumerate() {
        rev[c as usize] = i as u8;
    }
    let t = text.trim_end_matches('=').as_bytes();
    out.clear();
    out.reserve(t.len() * 3 / 4);
    for chunk in t.chunks(4) {
        let mut n = 0u32;
        for (k, &c) in chunk.iter().enumerate() {
            let v = rev[c as usize];
            if v == 255 {
                return Err(format!("invalid base64 character {:?}", c as char));
            }
            n |= (v as u32) << (18 - 6 * k);
        }
        match chunk.len() {
            4 => out.extend_from_slice(&[(n >> 16) as u8, (n >> 8) as u8, n as u8]),
            3 => out.extend_from_slice(&[(n >> 16) as u8, (n >> 8) as u8]),
            2 => out.push((n >> 16) as u8),
            _ => return Err("truncated base64".into()),
        }
    }
    Ok(())
}

/// Depth frames and robot states read from a recording.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct McapDepth {
    /// The frames in file order (`joint_positions` empty: see `robot_states`).
    pub frames: Vec<FrameRecord>,
    /// `(stamp_ns, q)` from [`ROBOT_STATE_TOPIC`].
    pub robot_states: Vec<(u64, Vec<f64>)>,
}

fn image_to_depth(v: &Value, cam: &CameraModel, bytes: &mut Vec<u8>, out: &mut Vec<f32>) -> Result<(), String> {
    let get = |k: &str| v.get(k).and_then(|x| x.as_u64()).ok_or_else(|| format!("{k}: missing or not an integer"));
    let (w, h, step) = (get("width")? as usize, get("height")? as usize, get("step")? as usize);
    if (w, h) != (cam.width, cam.height) {
        return Err(format!("image is {w}x{h}, camera \"{}\" is {}x{}", cam.name, cam.width, cam.height));
    }
    let enc = v.get("encoding").and_then(|e| e.as_str()).ok_or("encoding: missing")?;
    let bpp = match enc {
        "16UC1" | "mono16" => 2,
        "32FC1" => 4,
        other => return Err(format!("encoding \"{other}\" is not a depth encoding (16UC1 or 32FC1)")),
    };
    if step < w * bpp {
        return Err(format!("step {step} < width * {bpp}"));
    }
    let data = v.get("data").and_then(|d| d.as_str()).ok_or("data: missing or not a base64 string")?;
    base64_decode(data, bytes).map_err(|e| format!("data: {e}"))?;
    if bytes.len() < step * (h - 1) + w * bpp {
        return Err(format!("data: {} bytes, {h} rows of step {step} need {}", bytes.len(), step * h));
    }
    out.clear();
    for r in 0..h {
        let row = &bytes[r * step..r * step + w * bpp];
        if bpp == 2 {
            out.extend(row.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]]) as f32 * 1e-3));
        } else {
            out.extend(row.chunks_exact(4).map(|b| {
                let d = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                if d.is_finite() && d > 0.0 {
                    d
                } else {
                    0.0
                }
            }));
        }
    }
    Ok(())
}

/// Read the depth images of `set`'s topics and the robot states from an MCAP
/// file's bytes. Errors name the topic and the message.
pub fn read_mcap_depth(bytes: &[u8], set: &CameraSet) -> Result<McapDepth, String> {
    let mut out = McapDepth::default();
    let mut counts = vec![0usize; set.topics.len()];
    let mut raw = Vec::new();
    let stream = mcap::MessageStream::new(bytes).map_err(|e| format!("not an MCAP file: {e}"))?;
    for m in stream {
        let m = m.map_err(|e| format!("corrupt MCAP: {e}"))?;
        let topic = m.channel.topic.as_str();
        if topic == ROBOT_STATE_TOPIC {
            let v: Value = serde_json::from_slice(&m.data).map_err(|e| format!("{topic}: not JSON: {e}"))?;
            let stamp = v.get("stamp_ns").and_then(|s| s.as_u64()).unwrap_or(m.log_time);
            let q = v.get("q_rad").or_else(|| v.get("joint_positions")).and_then(|q| q.as_array());
            let q: Option<Vec<f64>> = q.map(|a| a.iter().filter_map(|x| x.as_f64()).collect());
            match q {
                Some(q) if q.iter().all(|x| x.is_finite()) => out.robot_states.push((stamp, q)),
                _ => return Err(format!("{topic} at log time {}: no finite q_rad", m.log_time)),
            }
            continue;
        }
        let Some(ci) = set.topics.iter().position(|t| t == topic) else {
            continue;
        };
        let k = counts[ci];
        counts[ci] += 1;
        let cam = &set.cameras[ci];
        let at = |e: String| format!("{topic} message {k} (camera \"{}\", log time {}): {e}", cam.name, m.log_time);
        if m.channel.message_encoding != "json" {
            return Err(at(format!("message encoding \"{}\" (only json is read)", m.channel.message_encoding)));
        }
        let v: Value = serde_json::from_slice(&m.data).map_err(|e| at(format!("not JSON: {e}")))?;
        let stamp = match v.get("timestamp") {
            Some(t) => {
                let sec = t.get("sec").and_then(|s| s.as_u64()).ok_or_else(|| at("timestamp.sec missing".into()))?;
                let nsec = t.get("nsec").and_then(|s| s.as_u64()).unwrap_or(0);
                sec * 1_000_000_000 + nsec
            }
            None => m.log_time,
        };
        let mut depth = Vec::new();
        image_to_depth(&v, cam, &mut raw, &mut depth).map_err(at)?;
        out.frames.push(FrameRecord { camera: ci, stamp_ns: stamp, depth_m: depth, joint_positions: Vec::new() });
    }
    out.robot_states.sort_by_key(|s| s.0);
    Ok(out)
}

const RAW_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.RawImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"width":{"type":"integer"},"height":{"type":"integer"},"encoding":{"type":"string"},"step":{"type":"integer"},"data":{"type":"string","contentEncoding":"base64"}}}"#;

/// Write frames as an MCAP recording (one `foxglove.RawImage` topic per
/// camera, `topics[i]` for camera `i`), with each frame's
/// `joint_positions` (when not empty) as a [`ROBOT_STATE_TOPIC`] message.
pub fn write_mcap_depth(
    path: &Path,
    set: &CameraSet,
    frames: &[FrameRecord],
    encoding: DepthEncoding,
) -> Result<(), String> {
    let file = std::fs::File::create(path).map_err(|e| format!("{}: cannot create: {e}", path.display()))?;
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .profile("")
        .create(std::io::BufWriter::new(file))
        .map_err(|e| e.to_string())?;
    let sid =
        w.add_schema("foxglove.RawImage", "jsonschema", RAW_IMAGE_SCHEMA.as_bytes()).map_err(|e| e.to_string())?;
    let mut chans = Vec::new();
    for t in &set.topics {
        chans.push(w.add_channel(sid, t, "json", &BTreeMap::new()).map_err(|e| e.to_string())?);
    }
    let state_ch = w.add_channel(0, ROBOT_STATE_TOPIC, "json", &BTreeMap::new()).map_err(|e| e.to_string())?;
    let mut seq = vec![0u32; chans.len() + 1];
    for f in frames {
        let cam = set.cameras.get(f.camera).ok_or("frame camera index out of range")?;
        let mut bytes = Vec::new();
        let step = match encoding {
            DepthEncoding::Mono16Mm => {
                for &d in &f.depth_m {
                    let v = (d as f64 * 1000.0).round();
                    let v = if d > 0.0 && v <= u16::MAX as f64 { v as u16 } else { 0 };
                    bytes.extend_from_slice(&v.to_le_bytes());
                }
                2 * cam.width
            }
            DepthEncoding::Float32M => {
                for &d in &f.depth_m {
                    bytes.extend_from_slice(&d.to_le_bytes());
                }
                4 * cam.width
            }
        };
        let msg = json!({"timestamp": {"sec": f.stamp_ns / 1_000_000_000, "nsec": f.stamp_ns % 1_000_000_000},
            "frame_id": cam.name, "width": cam.width, "height": cam.height, "encoding": encoding.name(), "step": step,
            "data": base64_encode(&bytes)});
        let data = serde_json::to_vec(&msg).map_err(|e| e.to_string())?;
        let header = MessageHeader {
            channel_id: chans[f.camera],
            sequence: seq[f.camera],
            log_time: f.stamp_ns,
            publish_time: f.stamp_ns,
        };
        seq[f.camera] += 1;
        w.write_to_known_channel(&header, &data).map_err(|e| e.to_string())?;
        if !f.joint_positions.is_empty() {
            let s = json!({"stamp_ns": f.stamp_ns, "q_rad": f.joint_positions});
            let data = serde_json::to_vec(&s).map_err(|e| e.to_string())?;
            let n = chans.len();
            let header = MessageHeader {
                channel_id: state_ch,
                sequence: seq[n],
                log_time: f.stamp_ns,
                publish_time: f.stamp_ns,
            };
            seq[n] += 1;
            w.write_to_known_channel(&header, &data).map_err(|e| e.to_string())?;
        }
    }
    w.finish().map_err(|e| e.to_string())?;
    Ok(())
}

/// A `--cameras` document for `set` (with each camera's topic).
pub fn cameras_json(set: &CameraSet) -> Value {
    let cams: Vec<Value> = set
        .cameras
        .iter()
        .zip(&set.topics)
        .map(|(c, t)| {
            let mut v = camera_json(c);
            v["topic"] = json!(t);
            v
        })
        .collect();
    json!({"cameras": cams})
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_round_trip() {
        for n in 0..20 {
            let data: Vec<u8> = (0..n).map(|i| (i * 37 + 11) as u8).collect();
            let s = base64_encode(&data);
            let mut back = Vec::new();
            base64_decode(&s, &mut back).unwrap();
            assert_eq!(back, data);
        }
        assert_eq!(base64_encode(b"Man"), "TWFu");
        assert_eq!(base64_encode(b"Ma"), "TWE=");
        let mut v = Vec::new();
        assert!(base64_decode("TW!u", &mut v).is_err());
    }
}
