//! The frames directory of `teleop perceive --frames DIR`: `DIR/frames.json`
//! plus one 16-bit single-channel PNG depth image per frame.
//!
//! ```json
//! {"cameras": [{"name": "cam0", "width": 640, "height": 480, "fx": 600, "fy": 600, "cx": 319.5, "cy": 239.5,
//!               "depth_scale": 1000.0,
//!               "world_T_camera": {"position": [x, y, z], "quaternion_xyzw": [x, y, z, w]}}],
//!  "frames":  [{"camera": "cam0", "depth": "cam0_0000.png", "stamp_ns": 0, "joint_positions": [q1, ...]}]}
//! ```
//!
//! World is the robot's base frame; camera frames are optical (`+x` right,
//! `+y` down, `+z` forward); depth is planar `z` in units of
//! `1 / depth_scale` metres (1000: millimetres), 0 = no reading. `NaN` and
//! `Infinity` (as Python's `json` writes them) are read as non-finite numbers
//! so the error can say which field has one.

use super::camera::{pose_from_position_quaternion, CameraModel};
use serde_json::{json, Map, Value};
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

/// One depth frame of a frames directory, loaded.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameRecord {
    /// Index into the cameras.
    pub camera: usize,
    /// Capture time, nanoseconds.
    pub stamp_ns: u64,
    /// Planar depth, metres, row-major (0 = no reading).
    pub depth_m: Vec<f32>,
    /// The robot's joint positions at `stamp_ns`, chain order.
    pub joint_positions: Vec<f64>,
}

/// One entry of `frames.json`'s `frames`, before its image is read.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameEntry {
    /// Index into the cameras.
    pub camera: usize,
    /// The depth image, relative to the directory.
    pub depth: String,
    /// Capture time, nanoseconds.
    pub stamp_ns: u64,
    /// Joint positions, chain order.
    pub joint_positions: Vec<f64>,
}

/// `frames.json`, parsed and validated (images not read yet).
#[derive(Clone, Debug, PartialEq)]
pub struct FramesIndex {
    /// The directory.
    pub dir: PathBuf,
    /// The cameras.
    pub cameras: Vec<CameraModel>,
    /// The frames, in file order.
    pub frames: Vec<FrameEntry>,
}

/// A frames directory, loaded.
#[derive(Clone, Debug, PartialEq)]
pub struct FramesDir {
    /// The cameras.
    pub cameras: Vec<CameraModel>,
    /// The frames, in file order.
    pub frames: Vec<FrameRecord>,
}

/// Replace the bare tokens `NaN`, `Infinity` and `-Infinity` outside strings
/// by strings, so that a file written by Python's `json` still parses and
/// the field can be named in the error.
pub fn lenient_json(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len() + 16);
    let mut i = 0;
    let mut in_str = false;
    let mut last = 0;
    while i < b.len() {
        let c = b[i];
        if in_str {
            if c == b'\\' {
                i += 2;
                continue;
            }
            if c == b'"' {
                in_str = false;
            }
            i += 1;
            continue;
        }
        if c == b'"' {
            in_str = true;
            i += 1;
            continue;
        }
        let tok = ["-Infinity", "Infinity", "NaN"].into_iter().find(|t| b[i..].starts_with(t.as_bytes()));
        match tok {
            Some(tok) => {
                out.push_str(&text[last..i]);
                out.push('"');
                out.push_str(tok);
                out.push('"');
                i += tok.len();
                last = i;
            }
            None => i += 1,
        }
    }
    out.push_str(&text[last..]);
    out
}

fn number(o: &Map<String, Value>, key: &str) -> Result<f64, String> {
    match o.get(key) {
        None => Err(format!("{key}: missing")),
        Some(Value::String(s)) if ["NaN", "Infinity", "-Infinity"].contains(&s.as_str()) => {
            Err(format!("{key} = {s} is not a finite number"))
        }
        Some(v) => v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| format!("{key} = {v} is not a finite number")),
    }
}

fn numbers(v: Option<&Value>, key: &str, len: Option<usize>) -> Result<Vec<f64>, String> {
    let arr = v.and_then(|v| v.as_array()).ok_or_else(|| format!("{key}: missing or not an array"))?;
    if let Some(n) = len {
        if arr.len() != n {
            return Err(format!("{key}: expected {n} numbers, got {}", arr.len()));
        }
    }
    arr.iter()
        .enumerate()
        .map(|(i, x)| {
            x.as_f64().filter(|f| f.is_finite()).ok_or_else(|| format!("{key}[{i}] = {x} is not a finite number"))
        })
        .collect()
}

fn size(o: &Map<String, Value>, key: &str) -> Result<usize, String> {
    o.get(key)
        .and_then(|v| v.as_u64())
        .filter(|v| *v > 0 && *v <= 16384)
        .map(|v| v as usize)
        .ok_or_else(|| format!("{key}: missing or not an integer in 1..=16384"))
}

/// One camera object of `frames.json` (also used by `--cameras` files).
pub fn parse_camera(v: &Value) -> Result<CameraModel, String> {
    let o = v.as_object().ok_or("expected an object")?;
    let name = o.get("name").and_then(|n| n.as_str()).ok_or("name: missing or not a string")?;
    let width = size(o, "width")?;
    let height = size(o, "height")?;
    let (fx, fy, cx, cy) = (number(o, "fx")?, number(o, "fy")?, number(o, "cx")?, number(o, "cy")?);
    let depth_scale = if o.contains_key("depth_scale") { number(o, "depth_scale")? } else { 1000.0 };
    let pose = o.get("world_T_camera").and_then(|p| p.as_object()).ok_or("world_T_camera: missing or not an object")?;
    let p = numbers(pose.get("position"), "world_T_camera.position", Some(3))?;
    let q = numbers(pose.get("quaternion_xyzw"), "world_T_camera.quaternion_xyzw", Some(4))?;
    let world_t_camera = pose_from_position_quaternion([p[0], p[1], p[2]], [q[0], q[1], q[2], q[3]])
        .map_err(|e| format!("world_T_camera: {e}"))?;
    let cam = CameraModel { name: name.to_string(), width, height, fx, fy, cx, cy, depth_scale, world_t_camera };
    cam.validate()?;
    Ok(cam)
}

/// A camera as a `frames.json` object.
pub fn camera_json(c: &CameraModel) -> Value {
    let p = c.world_t_camera.pos;
    json!({"name": c.name, "width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
        "depth_scale": c.depth_scale,
        "world_T_camera": {"position": [p.x, p.y, p.z], "quaternion_xyzw": c.world_t_camera.quaternion_xyzw()}})
}

/// A camera's name and the camera, or why it is invalid.
pub type NamedCamera = (String, Result<CameraModel, String>);

/// The cameras of a parsed `frames.json`-style document, each parsed on its
/// own: an error stays with its camera until a frame uses it.
pub fn parse_cameras(top: &Value) -> Result<Vec<NamedCamera>, String> {
    let list = top.get("cameras").and_then(|c| c.as_array()).ok_or("cameras: missing or not an array")?;
    if list.is_empty() {
        return Err("cameras: empty".into());
    }
    let mut out: Vec<NamedCamera> = Vec::new();
    for (i, c) in list.iter().enumerate() {
        let name = c.get("name").and_then(|n| n.as_str()).unwrap_or("").to_string();
        if !name.is_empty() && out.iter().any(|(n, _)| *n == name) {
            return Err(format!("cameras[{i}]: duplicate name \"{name}\""));
        }
        let parsed = parse_camera(c).map_err(|e| format!("camera \"{name}\" (cameras[{i}]): {e}"));
        out.push((name, parsed));
    }
    Ok(out)
}

/// Read and parse a JSON file leniently (see [`lenient_json`]).
pub fn read_json(path: &Path) -> Result<Value, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    serde_json::from_str(&lenient_json(&text)).map_err(|e| format!("{}: not JSON: {e}", path.display()))
}

/// Parse `DIR/frames.json` and validate it (cameras, names, joint counts
/// when `dof` is given). Errors name the frame (`frames[i] "FILE"`) or the
/// camera. The images are not opened.
pub fn read_frames_index(dir: &Path, dof: Option<usize>) -> Result<FramesIndex, String> {
    let path = dir.join("frames.json");
    let top = read_json(&path)?;
    let at = path.display().to_string();
    let cams = parse_cameras(&top).map_err(|e| format!("{at}: {e}"))?;
    let list =
        top.get("frames").and_then(|f| f.as_array()).ok_or_else(|| format!("{at}: frames: missing or not an array"))?;
    let mut frames = Vec::with_capacity(list.len());
    for (i, f) in list.iter().enumerate() {
        let file = f.get("depth").and_then(|d| d.as_str()).unwrap_or("?");
        let fr = |e: String| format!("{at}: frames[{i}] \"{file}\": {e}");
        let o = f.as_object().ok_or_else(|| fr("expected an object".into()))?;
        let depth =
            o.get("depth").and_then(|d| d.as_str()).ok_or_else(|| fr("depth: missing or not a string".into()))?;
        let cname =
            o.get("camera").and_then(|c| c.as_str()).ok_or_else(|| fr("camera: missing or not a string".into()))?;
        let ci = cams
            .iter()
            .position(|(n, _)| n == cname)
            .ok_or_else(|| fr(format!("camera \"{cname}\" is not in cameras")))?;
        if let Err(e) = &cams[ci].1 {
            return Err(fr(e.clone()));
        }
        let stamp_ns =
            o.get("stamp_ns").and_then(|s| s.as_u64()).ok_or_else(|| fr("stamp_ns: missing or not a u64".into()))?;
        let joint_positions = numbers(o.get("joint_positions"), "joint_positions", dof).map_err(fr)?;
        frames.push(FrameEntry { camera: ci, depth: depth.to_string(), stamp_ns, joint_positions });
    }
    // A bad camera no frame uses is still an error (named by the camera).
    let mut cameras = Vec::with_capacity(cams.len());
    for (_, c) in cams {
        cameras.push(c.map_err(|e| format!("{at}: {e}"))?);
    }
    Ok(FramesIndex { dir: dir.to_path_buf(), cameras, frames })
}

/// Read a 16-bit single-channel PNG of exactly `width x height` and convert
/// it to metres (`value / depth_scale`, 0 stays 0) into `out`.
pub fn read_depth_png(path: &Path, cam: &CameraModel, out: &mut Vec<f32>) -> Result<(), String> {
    let file = std::fs::File::open(path).map_err(|e| format!("{}: cannot open: {e}", path.display()))?;
    let mut dec = png::Decoder::new(BufReader::new(file));
    dec.set_transformations(png::Transformations::IDENTITY);
    let mut reader = dec.read_info().map_err(|e| format!("{}: not a PNG: {e}", path.display()))?;
    let info = reader.info();
    let (w, h) = (info.width as usize, info.height as usize);
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        return Err(format!(
            "{}: {}-bit {:?} PNG, expected 16-bit single-channel (grayscale) depth",
            path.display(),
            info.bit_depth as u8,
            info.color_type
        ));
    }
    if (w, h) != (cam.width, cam.height) {
        return Err(format!(
            "{}: image is {w}x{h}, camera \"{}\" is {}x{}",
            path.display(),
            cam.name,
            cam.width,
            cam.height
        ));
    }
    let mut buf = vec![0u8; reader.output_buffer_size().ok_or("image too large")?];
    reader.next_frame(&mut buf).map_err(|e| format!("{}: corrupt PNG: {e}", path.display()))?;
    let scale = 1.0 / cam.depth_scale as f32;
    out.clear();
    out.extend(buf.chunks_exact(2).take(w * h).map(|b| u16::from_be_bytes([b[0], b[1]]) as f32 * scale));
    Ok(())
}

/// Write `depth_m` as a 16-bit single-channel PNG in units of
/// `1 / depth_scale` m (rounded; 0 where there is no reading or the value
/// does not fit 16 bits).
pub fn write_depth_png(
    path: &Path,
    width: usize,
    height: usize,
    depth_m: &[f32],
    depth_scale: f64,
) -> Result<(), String> {
    if depth_m.len() != width * height {
        return Err(format!("{}: {} depth values for {width}x{height}", path.display(), depth_m.len()));
    }
    let mut bytes = Vec::with_capacity(2 * depth_m.len());
    for &d in depth_m {
        let v = (d as f64 * depth_scale).round();
        let v = if d > 0.0 && v.is_finite() && v <= u16::MAX as f64 { v as u16 } else { 0 };
        bytes.extend_from_slice(&v.to_be_bytes());
    }
    write_png(path, width, height, png::ColorType::Grayscale, png::BitDepth::Sixteen, &bytes)
}

/// Write `data` (rows of `colour` pixels at `depth`, big-endian samples) as
/// a PNG with fast compression; errors name the file.
fn write_png(
    path: &Path,
    width: usize,
    height: usize,
    colour: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<(), String> {
    let file = std::fs::File::create(path).map_err(|e| format!("{}: cannot create: {e}", path.display()))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width as u32, height as u32);
    enc.set_color(colour);
    enc.set_depth(depth);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().map_err(|e| format!("{}: {e}", path.display()))?;
    w.write_image_data(data).map_err(|e| format!("{}: {e}", path.display()))?;
    w.finish().map_err(|e| format!("{}: {e}", path.display()))
}

/// Write a frames directory: `DIR/frames.json` and one PNG per frame named
/// `CAMERA_NNNN.png` (NNNN counting that camera's frames). Creates `dir`.
pub fn write_frames_dir(dir: &Path, cameras: &[CameraModel], frames: &[FrameRecord]) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: cannot create: {e}", dir.display()))?;
    let mut count = vec![0usize; cameras.len()];
    let mut entries = Vec::with_capacity(frames.len());
    for (i, f) in frames.iter().enumerate() {
        let cam =
            cameras.get(f.camera).ok_or_else(|| format!("frames[{i}]: camera index {} out of range", f.camera))?;
        let name = format!("{}_{:04}.png", cam.name, count[f.camera]);
        count[f.camera] += 1;
        write_depth_png(&dir.join(&name), cam.width, cam.height, &f.depth_m, cam.depth_scale)
            .map_err(|e| format!("frames[{i}]: {e}"))?;
        entries.push(
            json!({"camera": cam.name, "depth": name, "stamp_ns": f.stamp_ns, "joint_positions": f.joint_positions}),
        );
    }
    let doc = json!({"cameras": cameras.iter().map(camera_json).collect::<Vec<_>>(), "frames": entries});
    let text = serde_json::to_string_pretty(&doc).map_err(|e| e.to_string())?;
    std::fs::write(dir.join("frames.json"), text + "\n").map_err(|e| format!("{}: cannot write: {e}", dir.display()))
}

/// Write an 8-bit RGB PNG (`rgb`: `3 * width * height` bytes, row-major,
/// R G B), the colour image of a simulated camera. Not real-time.
pub fn write_rgb_png(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<(), String> {
    if rgb.len() != 3 * width * height {
        return Err(format!("{}: {} bytes of RGB for {width}x{height}", path.display(), rgb.len()));
    }
    write_png(path, width, height, png::ColorType::Rgb, png::BitDepth::Eight, rgb)
}

/// Read a whole frames directory (every image), validating as
/// [`read_frames_index`] and [`read_depth_png`] do; errors name the frame.
pub fn read_frames_dir(dir: &Path, dof: Option<usize>) -> Result<FramesDir, String> {
    let index = read_frames_index(dir, dof)?;
    let mut frames = Vec::with_capacity(index.frames.len());
    for (i, f) in index.frames.iter().enumerate() {
        let mut depth = Vec::new();
        read_depth_png(&dir.join(&f.depth), &index.cameras[f.camera], &mut depth)
            .map_err(|e| format!("frames[{i}] \"{}\": {e}", f.depth))?;
        frames.push(FrameRecord {
            camera: f.camera,
            stamp_ns: f.stamp_ns,
            depth_m: depth,
            joint_positions: f.joint_positions.clone(),
        });
    }
    Ok(FramesDir { cameras: index.cameras, frames })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lenient_json_names_non_finite_fields() {
        let t = r#"{"a": NaN, "b": [Infinity, -Infinity], "s": "NaN Infinity", "c": 1}"#;
        let v: Value = serde_json::from_str(&lenient_json(t)).unwrap();
        assert_eq!(v["a"], "NaN");
        assert_eq!(v["b"][1], "-Infinity");
        assert_eq!(v["s"], "NaN Infinity");
        assert_eq!(v["c"], 1);
        assert!(number(v.as_object().unwrap(), "a").unwrap_err().contains("a = NaN"));
    }
}
