//! Robot descriptions: URDF (via urdf-rs) -> [`rt_core::model::RobotModel`].
//!
//! Not real-time: loading parses XML and allocates. The resulting model is a
//! fixed-size value that allocates nothing afterwards.
//!
//! * The chain runs from a base link (default: the URDF root) to a tip link.
//! * Fixed joints are folded into the next transform; revolute, continuous and
//!   prismatic joints are actuated; mimic joints on the chain are held at 0.
//! * Mesh file names (`package://...`) are never opened: kinematics does not
//!   need them.
//! * Collision spheres come from the URDF's primitive collision geometry
//!   (sphere, cylinder, capsule, box; a cylinder with a sphere on each end is
//!   recognised as a capsule), from a sphere file, or are left out.
//!
//! # Sphere covering
//! Every generated sphere set *covers* its primitive (each point of the
//! primitive lies inside some sphere). Capsules and cylinders are covered by
//! spheres on the axis of radius `r + tol`, spaced so that the covering is
//! exact; the union reaches at most `tol` beyond the curved surface (and, for
//! a cylinder, at most `r + tol` beyond its flat ends). Boxes are covered by a
//! grid of spheres, one per cell, whose radius is the cell half-diagonal; the
//! cells are about as wide as the box's smallest dimension (at least `2 tol`),
//! so a box's spheres reach up to that half-diagonal beyond its faces.
//!
//! # Sphere file format
//! Text, one sphere per line: `LINK X Y Z RADIUS` (metres, centre in the
//! link's frame), separated by whitespace; `#` starts a comment.

use crate::bounds::{
    check_abs, check_positive, show, AXIS_NORM_RANGE, MAX_ANGLE_RAD, MAX_EXTENT_M, MAX_JOINT_ACCELERATION,
    MAX_JOINT_EFFORT, MAX_JOINT_JERK, MAX_JOINT_VELOCITY, MAX_POSITION_M, MAX_PRISMATIC_POSITION_M,
    MAX_REVOLUTE_POSITION_RAD,
};
use rt_core::math::{Transform, Vec3};
use rt_core::model::{JointKind, JointLimits, ModelError, RobotModel, RobotModelBuilder};
use std::collections::{HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};

/// The robots whose descriptions ship with the project.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BuiltinRobot {
    /// Franka Research 3 with the Franka Hand.
    Fr3,
    /// Franka Emika Panda with the Franka Hand.
    Panda,
}

impl BuiltinRobot {
    /// Parse `fr3` or `panda`.
    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "fr3" => Some(Self::Fr3),
            "panda" => Some(Self::Panda),
            _ => None,
        }
    }

    /// `fr3` or `panda`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Fr3 => "fr3",
            Self::Panda => "panda",
        }
    }

    /// The URDF text shipped in `robots/`.
    pub fn urdf(self) -> &'static str {
        match self {
            Self::Fr3 => include_str!("../../../robots/fr3.urdf"),
            Self::Panda => include_str!("../../../robots/panda.urdf"),
        }
    }

    /// The link names' prefix (`fr3_` or `panda_`).
    pub fn prefix(self) -> &'static str {
        match self {
            Self::Fr3 => "fr3_",
            Self::Panda => "panda_",
        }
    }

    /// The default tip: the Franka Hand's TCP.
    pub fn default_tip(self) -> String {
        format!("{}hand_tcp", self.prefix())
    }

    /// Acceleration (rad/s^2) and jerk (rad/s^3) limits of the 7 arm joints,
    /// from franka-facts.md (URDF has no field for them).
    pub fn dynamic_limits(self) -> DynamicLimits {
        match self {
            Self::Fr3 => DynamicLimits { qdd_max: vec![10.0; 7], jerk_max: vec![5000.0; 7] },
            Self::Panda => DynamicLimits {
                qdd_max: vec![15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0],
                jerk_max: vec![7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0],
            },
        }
    }

    /// The position-based velocity limits of a chain whose joints are all
    /// FR3 arm joints (`fr3_joint{k}`), in chain order; `None` for any other
    /// chain (the Panda has none).
    pub fn velocity_envelope_of_joints<'a>(
        names: impl IntoIterator<Item = &'a str>,
    ) -> Option<Vec<rt_core::model::PositionVelocityLimit>> {
        let table = rt_core::model::FR3_POSITION_VELOCITY_LIMITS;
        let rows = names
            .into_iter()
            .map(|n| {
                let k: usize = n.strip_prefix(Self::Fr3.prefix())?.strip_prefix("joint")?.parse().ok()?;
                k.checked_sub(1).and_then(|i| table.get(i).copied())
            })
            .collect::<Option<Vec<_>>>()?;
        (!rows.is_empty()).then_some(rows)
    }

    /// The built-in robot whose joint names a URDF uses, if any (so that a
    /// third-party Panda URDF gets the Panda's acceleration and jerk limits).
    pub fn from_joint_names<'a>(names: impl IntoIterator<Item = &'a str>) -> Option<Self> {
        let names: Vec<&str> = names.into_iter().collect();
        [Self::Fr3, Self::Panda].into_iter().find(|r| {
            names.len() == 7 && names.iter().enumerate().all(|(i, n)| *n == format!("{}joint{}", r.prefix(), i + 1))
        })
    }

    /// The acceleration and jerk limits of a chain whose joints are all arm
    /// joints of one built-in robot (`{prefix}joint{k}`, `k = 1..=7`): the
    /// whole arm, or a part of it (a `--base` or `--tip` inside the arm).
    pub fn dynamic_limits_of_joints<'a>(names: impl IntoIterator<Item = &'a str>) -> Option<DynamicLimits> {
        let names: Vec<&str> = names.into_iter().collect();
        [Self::Fr3, Self::Panda].into_iter().find_map(|r| {
            let table = r.dynamic_limits();
            let rows = names
                .iter()
                .map(|n| {
                    let k: usize = n.strip_prefix(r.prefix())?.strip_prefix("joint")?.parse().ok()?;
                    k.checked_sub(1).filter(|&i| i < table.qdd_max.len())
                })
                .collect::<Option<Vec<usize>>>()?;
            (!rows.is_empty()).then(|| DynamicLimits {
                qdd_max: rows.iter().map(|&i| table.qdd_max[i]).collect(),
                jerk_max: rows.iter().map(|&i| table.jerk_max[i]).collect(),
            })
        })
    }
}

/// Acceleration and jerk limits per actuated joint, in chain order.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct DynamicLimits {
    /// Acceleration limits (rad/s^2 or m/s^2).
    pub qdd_max: Vec<f64>,
    /// Jerk limits (rad/s^3 or m/s^3).
    pub jerk_max: Vec<f64>,
}

impl DynamicLimits {
    /// Read a sidecar JSON file `{"qdd_max": [...], "jerk_max": [...]}`;
    /// every value must lie in `(0, MAX_JOINT_ACCELERATION]` or
    /// `(0, MAX_JOINT_JERK]` (the error names the file, the key and the value).
    pub fn from_file(path: &Path) -> Result<Self, DescriptionError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| DescriptionError::Io { path: path.to_path_buf(), message: e.to_string() })?;
        let d: Self = serde_json::from_str(&text)
            .map_err(|e| DescriptionError::Limits { path: path.to_path_buf(), message: e.to_string() })?;
        d.check(None).map_err(|message| DescriptionError::Limits { path: path.to_path_buf(), message })?;
        Ok(d)
    }

    /// Every value finite, positive and within the bounds; the message names
    /// the key, the index (and the joint, given the names) and the value.
    pub fn check(&self, joints: Option<&[&str]>) -> Result<(), String> {
        for (key, values, max, unit) in [
            ("qdd_max", &self.qdd_max, MAX_JOINT_ACCELERATION, " rad/s^2 (or m/s^2)"),
            ("jerk_max", &self.jerk_max, MAX_JOINT_JERK, " rad/s^3 (or m/s^3)"),
        ] {
            for (i, v) in values.iter().enumerate() {
                if let Some(m) = check_positive(*v, max, unit) {
                    let joint = joints.and_then(|j| j.get(i)).map(|n| format!(" (joint '{n}')")).unwrap_or_default();
                    return Err(format!("{key}[{i}]{joint}: {m}"));
                }
            }
        }
        Ok(())
    }
}

/// Where collision spheres come from.
#[derive(Clone, Debug, PartialEq)]
pub enum CollisionSource {
    /// No spheres (kinematics only).
    None,
    /// Generated from the URDF's primitive collision geometry.
    Urdf {
        /// Covering tolerance, metres (see the module docs).
        tolerance_m: f64,
    },
    /// Read from a sphere file (see the module docs).
    SphereFile(PathBuf),
}

/// Options for loading a chain from a URDF.
#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// Base link of the chain; `None` = the URDF's root link.
    pub base: Option<String>,
    /// Tip link of the chain.
    pub tip: String,
    /// Where collision spheres come from.
    pub collision: CollisionSource,
    /// Acceleration and jerk limits; `None` = the built-in table if the joint
    /// names match a built-in robot, else unknown.
    pub dynamic_limits: Option<DynamicLimits>,
}

impl LoadOptions {
    /// Kinematics only, from the root to `tip`.
    pub fn kinematics(tip: &str) -> Self {
        Self { base: None, tip: tip.to_string(), collision: CollisionSource::None, dynamic_limits: None }
    }
}

/// A loaded chain plus facts about how it was made.
#[derive(Clone, Debug)]
pub struct LoadedRobot {
    /// The URDF's robot name.
    pub robot_name: String,
    /// The model.
    pub model: RobotModel,
    /// Links that had mesh collision geometry only and got no spheres
    /// (only with [`CollisionSource::None`]).
    pub mesh_only_links: Vec<String>,
}

/// Why a robot description could not be loaded; every variant names the file
/// and the element at fault.
#[derive(Clone, Debug, PartialEq)]
pub enum DescriptionError {
    /// The file could not be read.
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        message: String,
    },
    /// The XML is not a URDF urdf-rs can read.
    Parse {
        /// The source.
        source: String,
        /// What went wrong.
        message: String,
    },
    /// A joint of a type the chain cannot use (floating, planar, spherical, or unknown).
    UnsupportedJoint {
        /// The source.
        source: String,
        /// The joint.
        joint: String,
        /// Its type.
        kind: String,
    },
    /// The base or tip link is not in the URDF.
    MissingLink {
        /// The source.
        source: String,
        /// The link.
        link: String,
        /// "base" or "tip".
        role: &'static str,
    },
    /// The base is not an ancestor of the tip.
    NotAChain {
        /// The source.
        source: String,
        /// Base link.
        base: String,
        /// Tip link.
        tip: String,
    },
    /// The joints form a cycle (or a link has two parents).
    Cycle {
        /// The source.
        source: String,
        /// A link on the cycle.
        link: String,
    },
    /// A link's collision geometry is meshes only, and spheres were asked for.
    MeshOnlyLink {
        /// The source.
        source: String,
        /// The link.
        link: String,
    },
    /// The XML nests elements deeper than [`MAX_XML_DEPTH`] (refused before
    /// the parser recurses, so a hostile file cannot overflow the stack).
    TooDeep {
        /// The source.
        source: String,
        /// 1-based line of the first element past the bound.
        line: usize,
        /// The bound.
        limit: usize,
    },
    /// A value outside its physically sane bound (`crate::bounds`).
    OutOfBounds {
        /// The source.
        source: String,
        /// The element and field (`joint 'j1' origin xyz[2]`).
        element: String,
        /// The value and the bound.
        message: String,
    },
    /// A collision primitive with bad dimensions.
    BadGeometry {
        /// The source.
        source: String,
        /// The link.
        link: String,
        /// What is wrong.
        message: String,
    },
    /// The model rejected a joint, limit or sphere.
    Model {
        /// The source.
        source: String,
        /// The model's error (names the joint or link).
        error: ModelError,
    },
    /// A sphere file line that does not parse.
    SphereFile {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A limits sidecar that does not parse or does not fit the chain.
    Limits {
        /// The file (or "table").
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl fmt::Display for DescriptionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, message } => write!(f, "{}: cannot read: {message}", path.display()),
            Self::Parse { source, message } => write!(f, "{source}: not a readable URDF: {message}"),
            Self::UnsupportedJoint { source, joint, kind } => {
                write!(f, "{source}: joint '{joint}' has type '{kind}', which a serial chain cannot use (revolute, continuous, prismatic or fixed)")
            }
            Self::MissingLink { source, link, role } => write!(f, "{source}: {role} link '{link}' is not in the URDF"),
            Self::NotAChain { source, base, tip } => {
                write!(f, "{source}: link '{base}' is not an ancestor of tip link '{tip}'")
            }
            Self::Cycle { source, link } => {
                write!(f, "{source}: the joints form a cycle or give a link two parents (at link '{link}')")
            }
            Self::MeshOnlyLink { source, link } => write!(
                f,
                "{source}: link '{link}' has only mesh collision geometry, so no collision spheres can be generated; \
                 supply spheres with a sphere file (--spheres FILE, one 'LINK X Y Z RADIUS' per line, metres, link frame)"
            ),
            Self::TooDeep { source, line, limit } => write!(
                f,
                "{source}:{line}: XML elements nested more than {limit} deep (a URDF needs about 5); refused before parsing"
            ),
            Self::BadGeometry { source, link, message } => write!(f, "{source}: link '{link}': {message}"),
            Self::OutOfBounds { source, element, message } => write!(f, "{source}: {element}: {message}"),
            Self::Model { source, error } => write!(f, "{source}: {error}"),
            Self::SphereFile { path, line, message } => write!(f, "{}:{line}: {message}", path.display()),
            Self::Limits { path, message } => write!(f, "{}: limits: {message}", path.display()),
        }
    }
}

impl std::error::Error for DescriptionError {}

/// Load a built-in robot. Its acceleration and jerk limits come from the table
/// (the rows of the chain's joints) unless `opts` gives some.
pub fn load_builtin(robot: BuiltinRobot, opts: &LoadOptions) -> Result<LoadedRobot, DescriptionError> {
    // Without explicit limits, `load_urdf_str` takes the built-in table's
    // rows of the chain's joints (all 7, or fewer with a --base or --tip
    // inside the arm).
    load_urdf_str(robot.urdf(), robot.name(), opts)
}

/// Load a URDF file. Mesh files it names are not opened.
pub fn load_urdf_file(path: &Path, opts: &LoadOptions) -> Result<LoadedRobot, DescriptionError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| DescriptionError::Io { path: path.to_path_buf(), message: e.to_string() })?;
    load_urdf_str(&text, &path.display().to_string(), opts)
}

/// An origin's `xyz` within [`MAX_POSITION_M`] and `rpy` within [`MAX_ANGLE_RAD`].
fn check_pose(p: &urdf_rs::Pose, element: &str, src: &str) -> Result<(), DescriptionError> {
    let out = |field: String, message: String| DescriptionError::OutOfBounds {
        source: src.to_string(),
        element: format!("{element} {field}"),
        message,
    };
    for i in 0..3 {
        if let Some(m) = check_abs(p.xyz[i], MAX_POSITION_M, " m") {
            return Err(out(format!("xyz[{i}]"), m));
        }
        if let Some(m) = check_abs(p.rpy[i], MAX_ANGLE_RAD, " rad") {
            return Err(out(format!("rpy[{i}]"), m));
        }
    }
    Ok(())
}

/// A chain joint's origin, axis and limits within `crate::bounds`.
fn check_joint(j: &urdf_rs::Joint, src: &str) -> Result<(), DescriptionError> {
    check_pose(&j.origin, &format!("joint '{}' origin", j.name), src)?;
    let out = |field: &str, message: String| DescriptionError::OutOfBounds {
        source: src.to_string(),
        element: format!("joint '{}' {field}", j.name),
        message,
    };
    let actuated = j.mimic.is_none()
        && matches!(
            j.joint_type,
            urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous | urdf_rs::JointType::Prismatic
        );
    if !actuated {
        return Ok(());
    }
    let a = j.axis.xyz;
    for i in 0..3 {
        if !a[i].is_finite() || a[i].abs() > AXIS_NORM_RANGE.1 {
            return Err(out(
                &format!("axis xyz[{i}]"),
                format!(
                    "{} is not a unit-vector component (norm must lie in [{}, {}])",
                    show(a[i]),
                    AXIS_NORM_RANGE.0,
                    AXIS_NORM_RANGE.1
                ),
            ));
        }
    }
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    // A zero axis is the model's own error (`ZeroAxis`).
    if n >= 1e-9 && !(AXIS_NORM_RANGE.0..=AXIS_NORM_RANGE.1).contains(&n) {
        return Err(out(
            "axis",
            format!(
                "norm {} is outside [{}, {}] (a URDF axis is a unit vector)",
                show(n),
                AXIS_NORM_RANGE.0,
                AXIS_NORM_RANGE.1
            ),
        ));
    }
    let l = &j.limit;
    let (pos_max, unit, vel_unit, eff_unit) = match j.joint_type {
        urdf_rs::JointType::Prismatic => (MAX_PRISMATIC_POSITION_M, " m", " m/s", " N"),
        _ => (MAX_REVOLUTE_POSITION_RAD, " rad", " rad/s", " N m"),
    };
    if !matches!(j.joint_type, urdf_rs::JointType::Continuous) {
        for (field, v) in [("limits (lower)", l.lower), ("limits (upper)", l.upper)] {
            if let Some(m) = check_abs(v, pos_max, unit) {
                return Err(out(field, m));
            }
        }
    }
    if let Some(m) = check_positive(l.velocity, MAX_JOINT_VELOCITY, vel_unit) {
        return Err(out("limits (velocity)", m));
    }
    // Effort is not used by the controller, but 0 (urdf-rs's default) is common.
    if !(l.effort.is_finite() && (0.0..=MAX_JOINT_EFFORT).contains(&l.effort)) {
        return Err(out(
            "limits (effort)",
            format!("{} is outside [0, {}]{eff_unit}", show(l.effort), show(MAX_JOINT_EFFORT)),
        ));
    }
    Ok(())
}

/// One collision element's origin and dimensions within `crate::bounds`.
fn check_collision(link: &urdf_rs::Link, i: usize, c: &urdf_rs::Collision, src: &str) -> Result<(), DescriptionError> {
    let element = format!("link '{}' collision[{i}]", link.name);
    check_pose(&c.origin, &format!("{element} origin"), src)?;
    let dims: Vec<(String, f64)> = match &c.geometry {
        urdf_rs::Geometry::Sphere { radius } => vec![("sphere radius".into(), *radius)],
        urdf_rs::Geometry::Cylinder { radius, length } => {
            vec![("cylinder radius".into(), *radius), ("cylinder length".into(), *length)]
        }
        urdf_rs::Geometry::Capsule { radius, length } => {
            vec![("capsule radius".into(), *radius), ("capsule length".into(), *length)]
        }
        urdf_rs::Geometry::Box { size } => (0..3).map(|k| (format!("box size[{k}]"), size[k])).collect(),
        urdf_rs::Geometry::Mesh { .. } => Vec::new(),
    };
    for (field, v) in dims {
        // Lengths may be 0 (a capsule that is a sphere); the positivity of the
        // rest is checked, with its own message, where they are covered.
        let m = if field.ends_with("length") {
            (v.is_finite() && v > MAX_EXTENT_M).then(|| format!("{} is outside [0, {}] m", show(v), show(MAX_EXTENT_M)))
        } else {
            (v.is_finite() && v > MAX_EXTENT_M).then(|| format!("{} is outside (0, {}] m", show(v), show(MAX_EXTENT_M)))
        };
        if let Some(message) = m {
            return Err(DescriptionError::OutOfBounds {
                source: src.to_string(),
                element: format!("{element} {field}"),
                message,
            });
        }
    }
    Ok(())
}

fn pose_transform(p: &urdf_rs::Pose) -> Transform {
    Transform::from_xyz_rpy(p.xyz.0, p.rpy.0)
}

fn joint_type_name(t: &urdf_rs::JointType) -> &'static str {
    match t {
        urdf_rs::JointType::Revolute => "revolute",
        urdf_rs::JointType::Continuous => "continuous",
        urdf_rs::JointType::Prismatic => "prismatic",
        urdf_rs::JointType::Fixed => "fixed",
        urdf_rs::JointType::Floating => "floating",
        urdf_rs::JointType::Planar => "planar",
        urdf_rs::JointType::Spherical => "spherical",
    }
}

/// Find a joint whose `type` attribute urdf-rs does not know, to name it.
fn find_unknown_joint_type(xml: &str) -> Option<(String, String)> {
    const KNOWN: [&str; 7] = ["revolute", "continuous", "prismatic", "fixed", "floating", "planar", "spherical"];
    let mut rest = xml;
    while let Some(at) = rest.find("<joint") {
        rest = &rest[at + 6..];
        let end = rest.find('>').unwrap_or(rest.len());
        let tag = &rest[..end];
        let attr = |key: &str| -> Option<String> {
            let k = format!("{key}=");
            let i = tag.find(&k)? + k.len();
            let q = tag[i..].chars().next()?;
            let s = &tag[i + 1..];
            Some(s[..s.find(q)?].to_string())
        };
        if let (Some(name), Some(kind)) = (attr("name"), attr("type")) {
            if !KNOWN.contains(&kind.as_str()) {
                return Some((name, kind));
            }
        }
    }
    None
}

/// Deepest element nesting a URDF may have. The robots in `robots/` nest 5
/// deep (robot > link > collision > geometry > cylinder); 64 leaves room for
/// any real description and keeps the parser's recursion far from the stack
/// limit (a 20,000-deep file overflowed it: exit 134).
pub const MAX_XML_DEPTH: usize = 64;

/// The 1-based line of the first element nested deeper than `limit`, if
/// any: a linear scan of the tags (comments, CDATA, processing instructions
/// and declarations skipped; quoted attribute values may hold `>`), no
/// recursion. Not real-time.
pub fn xml_too_deep(xml: &str, limit: usize) -> Option<usize> {
    let b = xml.as_bytes();
    let (mut i, mut depth) = (0usize, 0usize);
    let line = |at: usize| 1 + b[..at].iter().filter(|c| **c == b'\n').count();
    let skip_to = |from: usize, end: &[u8]| -> usize {
        b[from..].windows(end.len()).position(|w| w == end).map_or(b.len(), |p| from + p + end.len())
    };
    while i < b.len() {
        if b[i] != b'<' {
            i += 1;
            continue;
        }
        let rest = &b[i..];
        if rest.starts_with(b"<!--") {
            i = skip_to(i + 4, b"-->");
        } else if rest.starts_with(b"<![CDATA[") {
            i = skip_to(i + 9, b"]]>");
        } else if rest.starts_with(b"<?") {
            i = skip_to(i + 2, b"?>");
        } else if rest.starts_with(b"<!") {
            i = skip_to(i + 2, b">");
        } else if rest.starts_with(b"</") {
            depth = depth.saturating_sub(1);
            i = skip_to(i + 2, b">");
        } else {
            // A start tag: find its end outside quotes; `/>` closes it at once.
            let start = i;
            let mut j = i + 1;
            let mut quote = 0u8;
            while j < b.len() {
                let c = b[j];
                if quote != 0 {
                    if c == quote {
                        quote = 0;
                    }
                } else if c == b'"' || c == b'\'' {
                    quote = c;
                } else if c == b'>' {
                    break;
                }
                j += 1;
            }
            let self_closing = j > 0 && j < b.len() && b[j - 1] == b'/';
            if depth + 1 > limit {
                return Some(line(start));
            }
            if !self_closing {
                depth += 1;
            }
            i = j + 1;
        }
    }
    None
}

/// Load a chain from URDF text. `source` names it in errors (and XML nested
/// deeper than [`MAX_XML_DEPTH`] is refused before parsing).
pub fn load_urdf_str(xml: &str, source: &str, opts: &LoadOptions) -> Result<LoadedRobot, DescriptionError> {
    let src = source.to_string();
    if let Some(line) = xml_too_deep(xml, MAX_XML_DEPTH) {
        return Err(DescriptionError::TooDeep { source: src, line, limit: MAX_XML_DEPTH });
    }
    let urdf = urdf_rs::read_from_string(xml).map_err(|e| {
        if let Some((joint, kind)) = find_unknown_joint_type(xml) {
            DescriptionError::UnsupportedJoint { source: src.clone(), joint, kind }
        } else {
            DescriptionError::Parse { source: src.clone(), message: e.to_string() }
        }
    })?;
    let model_err = |error: ModelError| DescriptionError::Model { source: src.clone(), error };

    let links: HashMap<&str, &urdf_rs::Link> = urdf.links.iter().map(|l| (l.name.as_str(), l)).collect();
    let mut parent_joint: HashMap<&str, &urdf_rs::Joint> = HashMap::new();
    for j in &urdf.joints {
        if parent_joint.insert(j.child.link.as_str(), j).is_some() {
            return Err(DescriptionError::Cycle { source: src.clone(), link: j.child.link.clone() });
        }
    }
    let root = match opts.base.as_deref() {
        Some(b) => b,
        None => {
            let roots: Vec<&str> =
                urdf.links.iter().map(|l| l.name.as_str()).filter(|n| !parent_joint.contains_key(n)).collect();
            match roots.as_slice() {
                [r] => *r,
                [] => {
                    let link = urdf.links.first().map(|l| l.name.clone()).unwrap_or_default();
                    return Err(DescriptionError::Cycle { source: src.clone(), link });
                }
                many => {
                    return Err(DescriptionError::Parse {
                        source: src.clone(),
                        message: format!(
                            "the URDF has several root links ({}); choose one with --base",
                            many.join(", ")
                        ),
                    })
                }
            }
        }
    };
    if !links.contains_key(root) {
        return Err(DescriptionError::MissingLink { source: src.clone(), link: root.to_string(), role: "base" });
    }
    if !links.contains_key(opts.tip.as_str()) {
        return Err(DescriptionError::MissingLink { source: src.clone(), link: opts.tip.clone(), role: "tip" });
    }
    // Walk from the tip up to the base.
    let mut chain: Vec<&urdf_rs::Joint> = Vec::new();
    let mut at = opts.tip.as_str();
    let mut seen: HashSet<&str> = HashSet::new();
    while at != root {
        if !seen.insert(at) {
            return Err(DescriptionError::Cycle { source: src.clone(), link: at.to_string() });
        }
        match parent_joint.get(at) {
            Some(j) => {
                chain.push(j);
                at = j.parent.link.as_str();
            }
            None => {
                return Err(DescriptionError::NotAChain {
                    source: src.clone(),
                    base: root.to_string(),
                    tip: opts.tip.clone(),
                })
            }
        }
    }
    chain.reverse();

    let mut b = RobotModelBuilder::new(root).map_err(model_err)?;
    let mut chain_links: Vec<&str> = vec![root];
    for j in &chain {
        check_joint(j, &src)?;
        let origin = pose_transform(&j.origin);
        let child = j.child.link.as_str();
        let kind = match j.joint_type {
            _ if j.mimic.is_some() => None,
            urdf_rs::JointType::Revolute => Some(JointKind::Revolute),
            urdf_rs::JointType::Continuous => Some(JointKind::Continuous),
            urdf_rs::JointType::Prismatic => Some(JointKind::Prismatic),
            urdf_rs::JointType::Fixed => None,
            ref other => {
                return Err(DescriptionError::UnsupportedJoint {
                    source: src.clone(),
                    joint: j.name.clone(),
                    kind: joint_type_name(other).to_string(),
                })
            }
        };
        match kind {
            None => b.add_fixed(&j.name, origin, child).map_err(model_err)?,
            Some(kind) => {
                let limits = JointLimits {
                    q_min: j.limit.lower,
                    q_max: j.limit.upper,
                    qd_max: j.limit.velocity,
                    qdd_max: f64::INFINITY,
                    jerk_max: f64::INFINITY,
                };
                let axis = Vec3::new(j.axis.xyz[0], j.axis.xyz[1], j.axis.xyz[2]);
                b.add_joint(&j.name, kind, origin, axis, limits, child).map_err(model_err)?;
            }
        }
        chain_links.push(child);
    }
    // Links hanging rigidly off the chain (fixed joints), and gripper fingers
    // (prismatic or mimic joints off the chain) held at their zero position.
    let on_chain: HashSet<&str> = chain_links.iter().copied().collect();
    let mut frontier: Vec<&str> = chain_links.clone();
    let mut attached: HashSet<&str> = on_chain.clone();
    while let Some(parent) = frontier.pop() {
        for j in urdf.joints.iter().filter(|j| j.parent.link == parent) {
            let child = j.child.link.as_str();
            if attached.contains(child) {
                continue;
            }
            let rigid = matches!(j.joint_type, urdf_rs::JointType::Fixed)
                || (j.mimic.is_some() || matches!(j.joint_type, urdf_rs::JointType::Prismatic));
            if rigid {
                check_pose(&j.origin, &format!("joint '{}' origin", j.name), &src)?;
                b.attach_link(parent, pose_transform(&j.origin), child).map_err(model_err)?;
                attached.insert(child);
                frontier.push(child);
            }
        }
    }

    let mut model = b.build().map_err(model_err)?;
    let mut mesh_only_links = Vec::new();
    let link_names: Vec<String> = model.links().iter().map(|l| l.name.to_string()).collect();
    match &opts.collision {
        CollisionSource::None => {
            for ln in &link_names {
                let l = links[ln.as_str()];
                if !l.collision.is_empty()
                    && l.collision.iter().all(|c| matches!(c.geometry, urdf_rs::Geometry::Mesh { .. }))
                {
                    mesh_only_links.push(ln.clone());
                }
            }
        }
        CollisionSource::Urdf { tolerance_m } => {
            if !(*tolerance_m > 0.0 && tolerance_m.is_finite()) {
                return Err(DescriptionError::Parse {
                    source: src.clone(),
                    message: format!(
                        "sphere covering tolerance must be a positive number of metres, got {tolerance_m}"
                    ),
                });
            }
            for ln in &link_names {
                let l = links[ln.as_str()];
                let spheres = cover_link(l, *tolerance_m, &src)?;
                for (c, r) in spheres {
                    model.add_sphere(ln, c, r).map_err(model_err)?;
                }
            }
        }
        CollisionSource::SphereFile(path) => {
            for (line, link, c, r) in read_sphere_file(path)? {
                model.add_sphere(&link, c, r).map_err(|e| DescriptionError::SphereFile {
                    path: path.clone(),
                    line,
                    message: e.to_string(),
                })?;
            }
        }
    }
    let dynamic = opts
        .dynamic_limits
        .clone()
        .or_else(|| BuiltinRobot::dynamic_limits_of_joints(model.joints().iter().map(|j| j.name.as_str())));
    if let Some(d) = dynamic {
        let names: Vec<&str> = model.joints().iter().map(|j| j.name.as_str()).collect();
        d.check(Some(&names)).map_err(|message| DescriptionError::Limits { path: PathBuf::from(source), message })?;
        if d.qdd_max.len() != model.dof() || d.jerk_max.len() != model.dof() {
            return Err(DescriptionError::Limits {
                path: PathBuf::from(source),
                message: format!(
                    "{} acceleration and {} jerk limits given for a chain of {} joints",
                    d.qdd_max.len(),
                    d.jerk_max.len(),
                    model.dof()
                ),
            });
        }
        model.set_dynamic_limits(&d.qdd_max, &d.jerk_max).map_err(model_err)?;
    }
    // The FR3's position-based velocity limits, for a chain of FR3 arm joints.
    if let Some(env) = BuiltinRobot::velocity_envelope_of_joints(model.joints().iter().map(|j| j.name.as_str())) {
        model.set_velocity_envelope(&env).map_err(model_err)?;
    }
    Ok(LoadedRobot { robot_name: urdf.name.clone(), model, mesh_only_links })
}

/// Parse a sphere file into `(line, link, centre, radius)`.
pub fn read_sphere_file(path: &Path) -> Result<Vec<(usize, String, Vec3, f64)>, DescriptionError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| DescriptionError::Io { path: path.to_path_buf(), message: e.to_string() })?;
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let err = |message: String| DescriptionError::SphereFile { path: path.to_path_buf(), line: i + 1, message };
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != 5 {
            return Err(err(format!("expected 'LINK X Y Z RADIUS', got {} fields", fields.len())));
        }
        let mut v = [0.0; 4];
        for (k, f) in fields[1..].iter().enumerate() {
            v[k] = f.parse::<f64>().map_err(|_| err(format!("'{f}' is not a number")))?;
            if !v[k].is_finite() {
                return Err(err(format!("'{f}' is not finite")));
            }
        }
        for (k, axis) in ["X", "Y", "Z"].iter().enumerate() {
            if let Some(m) = check_abs(v[k], MAX_POSITION_M, " m") {
                return Err(err(format!("link '{}' centre {axis}: {m}", fields[0])));
            }
        }
        if let Some(m) = check_positive(v[3], MAX_EXTENT_M, " m") {
            return Err(err(format!("link '{}' radius: {m}", fields[0])));
        }
        out.push((i + 1, fields[0].to_string(), Vec3::new(v[0], v[1], v[2]), v[3]));
    }
    Ok(out)
}

/// Spheres `(centre in link frame, radius)` covering a link's primitive collision geometry.
fn cover_link(link: &urdf_rs::Link, tol: f64, src: &str) -> Result<Vec<(Vec3, f64)>, DescriptionError> {
    let bad =
        |message: String| DescriptionError::BadGeometry { source: src.to_string(), link: link.name.clone(), message };
    let geoms = &link.collision;
    if !geoms.is_empty() && geoms.iter().all(|c| matches!(c.geometry, urdf_rs::Geometry::Mesh { .. })) {
        return Err(DescriptionError::MeshOnlyLink { source: src.to_string(), link: link.name.clone() });
    }
    for (i, c) in geoms.iter().enumerate() {
        check_collision(link, i, c, src)?;
    }
    let mut used = vec![false; geoms.len()];
    let mut out = Vec::new();
    // Capsules written as cylinder + end spheres.
    for (i, c) in geoms.iter().enumerate() {
        if let urdf_rs::Geometry::Cylinder { radius, length } = c.geometry {
            let t = pose_transform(&c.origin);
            let axis = t.rot.column(2).into_owned();
            let ends = [t.pos - axis * (length / 2.0), t.pos + axis * (length / 2.0)];
            let mut found = [None, None];
            for (k, s) in geoms.iter().enumerate() {
                if used[k] || k == i {
                    continue;
                }
                if let urdf_rs::Geometry::Sphere { radius: rs } = s.geometry {
                    let p = Vec3::from(s.origin.xyz.0);
                    for e in 0..2 {
                        if found[e].is_none() && (rs - radius).abs() < 1e-9 && (p - ends[e]).norm() < 1e-9 {
                            found[e] = Some(k);
                        }
                    }
                }
            }
            if let [Some(a), Some(b)] = found {
                if a != b {
                    used[i] = true;
                    used[a] = true;
                    used[b] = true;
                    cover_capsule(&ends[0], &ends[1], radius, tol, &mut out);
                }
            }
        }
    }
    for (i, c) in geoms.iter().enumerate() {
        if used[i] {
            continue;
        }
        let t = pose_transform(&c.origin);
        if !t.is_finite() {
            return Err(bad("collision origin is not finite".into()));
        }
        match &c.geometry {
            urdf_rs::Geometry::Sphere { radius } => {
                if !(*radius > 0.0 && radius.is_finite()) {
                    return Err(bad(format!("sphere radius must be positive, got {radius}")));
                }
                out.push((t.pos, *radius));
            }
            urdf_rs::Geometry::Cylinder { radius, length } | urdf_rs::Geometry::Capsule { radius, length } => {
                if !(*radius > 0.0 && radius.is_finite() && *length >= 0.0 && length.is_finite()) {
                    return Err(bad(format!(
                        "cylinder/capsule needs radius > 0 and length >= 0, got {radius}, {length}"
                    )));
                }
                let axis = t.rot.column(2).into_owned();
                let a = t.pos - axis * (length / 2.0);
                let b = t.pos + axis * (length / 2.0);
                if matches!(c.geometry, urdf_rs::Geometry::Capsule { .. }) {
                    cover_capsule(&a, &b, *radius, tol, &mut out);
                } else {
                    cover_cylinder(&t, *radius, *length, tol, &mut out);
                }
            }
            urdf_rs::Geometry::Box { size } => {
                if !size.iter().all(|s| *s > 0.0 && s.is_finite()) {
                    return Err(bad(format!("box size must be positive, got {:?}", size.0)));
                }
                cover_box(&t, size.0, tol, &mut out);
            }
            urdf_rs::Geometry::Mesh { .. } => {}
        }
    }
    Ok(out)
}

/// Spheres of radius `r + tol` on segment a-b, spaced so that they cover the capsule.
pub fn cover_capsule(a: &Vec3, b: &Vec3, r: f64, tol: f64, out: &mut Vec<(Vec3, f64)>) {
    let big_r = r + tol;
    let spacing = 2.0 * (big_r * big_r - r * r).sqrt();
    let len = (b - a).norm();
    let n = ((len / spacing).ceil() as usize).max(1) + 1;
    for k in 0..n {
        let t = k as f64 / (n - 1) as f64;
        out.push((a + (b - a) * t, big_r));
    }
}

/// Spheres covering a cylinder (axis = z of `t`), flat ends included.
pub fn cover_cylinder(t: &Transform, r: f64, length: f64, tol: f64, out: &mut Vec<(Vec3, f64)>) {
    let big_r = r + tol;
    let half_gap = (big_r * big_r - r * r).sqrt();
    let axis = t.rot.column(2).into_owned();
    let inner = length / 2.0 - half_gap;
    if inner <= 0.0 {
        // One sphere at the centre reaching the rims of both ends.
        out.push((t.pos, (r * r + length * length / 4.0).sqrt().max(big_r)));
        return;
    }
    let n = ((2.0 * inner / (2.0 * half_gap)).ceil() as usize) + 1;
    for k in 0..n {
        let s = -inner + 2.0 * inner * k as f64 / (n - 1) as f64;
        out.push((t.pos + axis * s, big_r));
    }
}

/// A grid of spheres covering a box of full `size` at `t`.
pub fn cover_box(t: &Transform, size: [f64; 3], tol: f64, out: &mut Vec<(Vec3, f64)>) {
    let smallest = size[0].min(size[1]).min(size[2]);
    let cell = smallest.max(2.0 * tol);
    let n: [usize; 3] = core::array::from_fn(|i| ((size[i] / cell).ceil() as usize).max(1));
    let h: [f64; 3] = core::array::from_fn(|i| size[i] / n[i] as f64 / 2.0);
    let radius = (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt();
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                let p = Vec3::new(
                    -size[0] / 2.0 + h[0] * (2 * i + 1) as f64,
                    -size[1] / 2.0 + h[1] * (2 * j + 1) as f64,
                    -size[2] / 2.0 + h[2] * (2 * k + 1) as f64,
                );
                out.push((t.transform_point(&p), radius));
            }
        }
    }
}
