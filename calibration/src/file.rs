//! The calibration file: one TOML file holding every transform of the set-up
//! and every camera's intrinsics and extrinsics, validated on load.
//!
//! ```toml
//! version = 1
//! vr_scale = 1.0
//!
//! [robot_T_vr]
//! position = [1.2, 0.0, -0.8]
//! quaternion_xyzw = [0.0, 0.0, 0.7071068, 0.7071068]
//!
//! [ee_T_controller]
//! position = [0.0, 0.0, 0.05]
//! quaternion_xyzw = [0.0, 0.0, 0.0, 1.0]
//!
//! [[cameras]]
//! name = "front"
//! width = 1280
//! height = 720
//! fx = 910.0
//! fy = 910.0
//! cx = 640.0
//! cy = 360.0
//! depth_scale = 0.001
//! world_T_camera = { position = [1.0, 0.0, 0.6], quaternion_xyzw = [0.0, 0.0, 0.0, 1.0] }
//! ```
//!
//! Loading reports every problem at once, each named by its key
//! (`cameras[1].world_T_camera.quaternion_xyzw: norm 1.2 is not 1 ...`):
//! missing keys, unknown keys, wrong types, non-finite numbers, translations beyond +-10 m
//! (`pose::MAX_TRANSLATION_M`), quaternions
//! whose norm is not 1 (a unit quaternion always gives a proper rotation),
//! an unsupported `version`, non-positive `vr_scale`, focal lengths, image
//! size or depth scale, a principal point outside the image, and duplicate
//! or empty camera names. See `docs/calibration.md`.

use crate::error::{CalibError, Problem};
use crate::pose::{short, Pose};
use core::fmt;
use core::str::FromStr;
use std::path::Path;
use toml::{Table, Value};

/// The format version this crate reads and writes.
pub const FORMAT_VERSION: u32 = 1;

/// One camera: pinhole intrinsics (pixels), depth scale and extrinsics.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// Unique name (`"front"`, `"wrist"`).
    pub name: String,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (within `0..=width`).
    pub cx: f64,
    /// Principal point y, pixels (within `0..=height`).
    pub cy: f64,
    /// Metres per unit of the depth image (0.001 for millimetre depth).
    pub depth_scale: f64,
    /// The camera in the world (robot base) frame.
    pub world_t_camera: Pose,
}

/// The whole calibration. Keys in the file: `version`, `robot_T_vr`,
/// `ee_T_controller`, `vr_scale`, `cameras`.
#[derive(Clone, Debug, PartialEq)]
pub struct CalibrationFile {
    /// Format version ([`FORMAT_VERSION`]).
    pub version: u32,
    /// The VR tracking frame in the robot base frame.
    pub robot_t_vr: Pose,
    /// The VR controller in the gripper (end-effector) frame.
    pub ee_t_controller: Pose,
    /// Scale of VR positions: `p_robot = vr_scale * R * p_vr + t` (1 for a rigid registration).
    pub vr_scale: f64,
    /// The cameras (may be empty).
    pub cameras: Vec<Camera>,
}

impl Default for CalibrationFile {
    fn default() -> Self {
        Self {
            version: FORMAT_VERSION,
            robot_t_vr: Pose::IDENTITY,
            ee_t_controller: Pose::IDENTITY,
            vr_scale: 1.0,
            cameras: Vec::new(),
        }
    }
}

const TOP_KEYS: &[&str] = &["version", "robot_T_vr", "ee_T_controller", "vr_scale", "cameras"];
const POSE_KEYS: &[&str] = &["position", "quaternion_xyzw"];
const CAMERA_KEYS: &[&str] = &["name", "width", "height", "fx", "fy", "cx", "cy", "depth_scale", "world_T_camera"];

impl CalibrationFile {
    /// Read and validate a file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, CalibError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .map_err(|e| CalibError::Io { path: path.display().to_string(), message: e.to_string() })?;
        text.parse()
    }

    /// Validate, then write the file (through a temporary file renamed over it).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), CalibError> {
        self.validate()?;
        let path = path.as_ref();
        let io = |e: std::io::Error| CalibError::Io { path: path.display().to_string(), message: e.to_string() };
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".tmp");
        std::fs::write(&tmp, self.to_string()).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Every problem of a calibration built in code (the checks of loading).
    pub fn validate(&self) -> Result<(), CalibError> {
        // The same checks as loading, by writing and reading back.
        self.to_string().parse::<CalibrationFile>().map(|_| ())
    }

    /// The camera called `name`.
    pub fn camera(&self, name: &str) -> Option<&Camera> {
        self.cameras.iter().find(|c| c.name == name)
    }
}

impl FromStr for CalibrationFile {
    type Err = CalibError;

    /// Parse and validate TOML text.
    fn from_str(text: &str) -> Result<Self, CalibError> {
        let table: Table = text.parse().map_err(|e: toml::de::Error| CalibError::Syntax(e.to_string()))?;
        let mut r = Reader::default();
        r.unknown_keys(&table, "", TOP_KEYS);
        let version = match table.get("version") {
            None => {
                r.problem("version", format!("missing (this reader supports version = {FORMAT_VERSION})"));
                0
            }
            Some(Value::Integer(v)) if *v == FORMAT_VERSION as i64 => FORMAT_VERSION,
            Some(Value::Integer(v)) => {
                r.problem("version", format!("unsupported version {v} (this reader supports {FORMAT_VERSION})"));
                0
            }
            Some(other) => {
                r.problem("version", format!("expected an integer, found {}", other.type_str()));
                0
            }
        };
        let robot_t_vr = r.pose(&table, "robot_T_vr", "robot_T_vr");
        let ee_t_controller = r.pose(&table, "ee_T_controller", "ee_T_controller");
        let vr_scale = r.number(&table, "vr_scale", "vr_scale");
        if vr_scale.is_finite() && vr_scale <= 0.0 {
            r.problem("vr_scale", format!("{} is not positive", short(vr_scale)));
        }
        let mut cameras = Vec::new();
        match table.get("cameras") {
            None => {}
            Some(Value::Array(items)) => {
                for (i, item) in items.iter().enumerate() {
                    let key = format!("cameras[{i}]");
                    match item {
                        Value::Table(t) => cameras.push(r.camera(t, &key)),
                        other => r.problem(&key, format!("expected a table, found {}", other.type_str())),
                    }
                }
            }
            Some(other) => r.problem("cameras", format!("expected an array of tables, found {}", other.type_str())),
        }
        for (i, c) in cameras.iter().enumerate() {
            if let Some(j) = cameras[..i].iter().position(|d| d.name == c.name && !c.name.is_empty()) {
                r.problem(format!("cameras[{i}].name"), format!("'{}' is also the name of cameras[{j}]", c.name));
            }
        }
        if !r.problems.is_empty() {
            return Err(CalibError::Invalid(r.problems));
        }
        Ok(CalibrationFile { version, robot_t_vr, ee_t_controller, vr_scale, cameras })
    }
}

#[derive(Default)]
struct Reader {
    problems: Vec<Problem>,
}

fn join(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}.{key}")
    }
}

impl Reader {
    fn problem(&mut self, key: impl Into<String>, message: impl Into<String>) {
        self.problems.push(Problem::new(key, message));
    }

    fn unknown_keys(&mut self, t: &Table, prefix: &str, allowed: &[&str]) {
        for k in t.keys() {
            if !allowed.contains(&k.as_str()) {
                self.problem(join(prefix, k), format!("unknown key (expected one of: {})", allowed.join(", ")));
            }
        }
    }

    /// A finite number (integer or float) at `key`; NaN after a problem.
    fn number(&mut self, t: &Table, field: &str, key: &str) -> f64 {
        match t.get(field) {
            None => {
                self.problem(key, "missing");
                f64::NAN
            }
            Some(v) => self.number_value(v, key),
        }
    }

    fn number_value(&mut self, v: &Value, key: &str) -> f64 {
        let x = match v {
            Value::Float(x) => *x,
            Value::Integer(i) => *i as f64,
            other => {
                self.problem(key, format!("expected a number, found {}", other.type_str()));
                return f64::NAN;
            }
        };
        if !x.is_finite() {
            self.problem(key, format!("{x} is not finite"));
        }
        x
    }

    /// `N` finite numbers; `None` after a problem with the array itself.
    fn numbers<const N: usize>(&mut self, t: &Table, field: &str, key: &str) -> Option<[f64; N]> {
        match t.get(field) {
            None => {
                self.problem(key, "missing");
                None
            }
            Some(Value::Array(a)) if a.len() == N => {
                let mut out = [0.0; N];
                let before = self.problems.len();
                for (i, v) in a.iter().enumerate() {
                    out[i] = self.number_value(v, &format!("{key}[{i}]"));
                }
                (self.problems.len() == before).then_some(out)
            }
            Some(Value::Array(a)) => {
                self.problem(key, format!("expected {N} numbers, found {}", a.len()));
                None
            }
            Some(other) => {
                self.problem(key, format!("expected an array of {N} numbers, found {}", other.type_str()));
                None
            }
        }
    }

    fn pose(&mut self, t: &Table, field: &str, key: &str) -> Pose {
        let p = match t.get(field) {
            None => {
                self.problem(key, "missing");
                return Pose::IDENTITY;
            }
            Some(Value::Table(p)) => p,
            Some(other) => {
                self.problem(
                    key,
                    format!("expected a table {{position, quaternion_xyzw}}, found {}", other.type_str()),
                );
                return Pose::IDENTITY;
            }
        };
        self.unknown_keys(p, key, POSE_KEYS);
        let position = self.numbers::<3>(p, "position", &join(key, "position"));
        let quaternion = self.numbers::<4>(p, "quaternion_xyzw", &join(key, "quaternion_xyzw"));
        let pose = Pose {
            position: position.unwrap_or([0.0; 3]),
            quaternion_xyzw: quaternion.unwrap_or(Pose::IDENTITY.quaternion_xyzw),
        };
        // Finite values were checked above (a bad array leaves zeros or the
        // identity here): this adds the translation bound and the unit-norm check.
        self.problems.extend(pose.problems(key));
        pose
    }

    fn positive(&mut self, t: &Table, field: &str, prefix: &str) -> f64 {
        let key = join(prefix, field);
        let v = self.number(t, field, &key);
        if v.is_finite() && v <= 0.0 {
            self.problem(key, format!("{} is not positive", short(v)));
        }
        v
    }

    fn pixels(&mut self, t: &Table, field: &str, prefix: &str) -> u32 {
        let key = join(prefix, field);
        match t.get(field) {
            None => self.problem(key, "missing"),
            Some(Value::Integer(v)) if *v > 0 && *v <= u32::MAX as i64 => return *v as u32,
            Some(Value::Integer(v)) => self.problem(key, format!("{v} is not a positive pixel count")),
            Some(other) => self.problem(key, format!("expected an integer, found {}", other.type_str())),
        }
        0
    }

    fn camera(&mut self, t: &Table, key: &str) -> Camera {
        self.unknown_keys(t, key, CAMERA_KEYS);
        let name = match t.get("name") {
            Some(Value::String(s)) if !s.trim().is_empty() => s.clone(),
            Some(Value::String(_)) => {
                self.problem(join(key, "name"), "is empty");
                String::new()
            }
            None => {
                self.problem(join(key, "name"), "missing");
                String::new()
            }
            Some(other) => {
                self.problem(join(key, "name"), format!("expected a string, found {}", other.type_str()));
                String::new()
            }
        };
        let width = self.pixels(t, "width", key);
        let height = self.pixels(t, "height", key);
        let fx = self.positive(t, "fx", key);
        let fy = self.positive(t, "fy", key);
        let cx = self.number(t, "cx", &join(key, "cx"));
        let cy = self.number(t, "cy", &join(key, "cy"));
        for (field, v, size) in [("cx", cx, width), ("cy", cy, height)] {
            if v.is_finite() && size > 0 && !(0.0..=size as f64).contains(&v) {
                let dim = if field == "cx" { "width" } else { "height" };
                self.problem(join(key, field), format!("{} is outside the image (0..={dim} {size})", short(v)));
            }
        }
        let depth_scale = self.positive(t, "depth_scale", key);
        let world_t_camera = self.pose(t, "world_T_camera", &join(key, "world_T_camera"));
        Camera { name, width, height, fx, fy, cx, cy, depth_scale, world_t_camera }
    }
}

fn float(v: f64) -> String {
    Value::Float(v).to_string()
}

fn floats(v: &[f64]) -> String {
    let items: Vec<String> = v.iter().map(|x| float(*x)).collect();
    format!("[{}]", items.join(", "))
}

fn write_pose(f: &mut fmt::Formatter<'_>, p: &Pose) -> fmt::Result {
    writeln!(f, "position = {}", floats(&p.position))?;
    writeln!(f, "quaternion_xyzw = {}", floats(&p.quaternion_xyzw))
}

impl fmt::Display for CalibrationFile {
    /// The TOML text (`to_string()`); [`CalibrationFile::from_str`] reads it back exactly.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "# teleop-rt calibration (docs/calibration.md). Metres, radians, quaternions [x, y, z, w].")?;
        writeln!(f, "version = {}", self.version)?;
        writeln!(f, "vr_scale = {}", float(self.vr_scale))?;
        writeln!(f, "\n[robot_T_vr]")?;
        write_pose(f, &self.robot_t_vr)?;
        writeln!(f, "\n[ee_T_controller]")?;
        write_pose(f, &self.ee_t_controller)?;
        for c in &self.cameras {
            writeln!(f, "\n[[cameras]]")?;
            writeln!(f, "name = {}", Value::String(c.name.clone()))?;
            writeln!(f, "width = {}", c.width)?;
            writeln!(f, "height = {}", c.height)?;
            for (k, v) in [("fx", c.fx), ("fy", c.fy), ("cx", c.cx), ("cy", c.cy), ("depth_scale", c.depth_scale)] {
                writeln!(f, "{k} = {}", float(v))?;
            }
            writeln!(f, "[cameras.world_T_camera]")?;
            write_pose(f, &c.world_t_camera)?;
        }
        Ok(())
    }
}
