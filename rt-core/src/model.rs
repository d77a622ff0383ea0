//! The robot model: a serial chain of at most [`MAX_JOINTS`] actuated joints,
//! its limits and its collision spheres, all in fixed-capacity storage.
//!
//! # Frames
//! Frame `0` is the chain's base link. Frame `i` (`1..=n`) is the frame of
//! actuated joint `i - 1`, rigidly attached to that joint's child link. Fixed
//! joints are folded into the next transform at build time, and every joint is
//! re-expressed so that it moves about (or along) its own `+z` axis: the
//! builder conjugates a joint with axis `a` by a constant rotation `A` with
//! `A z = a` and folds `A^T` into everything attached to the child link. The
//! URDF link frames are recovered through [`RobotModel::link_offset`].
//!
//! Building a model ([`RobotModelBuilder`]) is not real-time (it validates and
//! may iterate over names), but it never allocates: the model is a plain value
//! of fixed size.

use crate::math::{sqrt, Mat3, Transform, Vec3};

/// Most actuated joints a chain may have.
pub const MAX_JOINTS: usize = 8;
/// Frames of a chain: the base plus one per actuated joint.
pub const MAX_FRAMES: usize = MAX_JOINTS + 1;
/// Most collision spheres a model may carry.
pub const MAX_SPHERES: usize = 64;
/// Most named links (chain links and links folded in by fixed joints).
pub const MAX_LINKS: usize = 32;
/// Longest link or joint name, in bytes.
pub const NAME_LEN: usize = 48;

/// A fixed-capacity name (link or joint).
pub type Name = heapless::String<NAME_LEN>;

/// A joint-space vector of fixed capacity; entries past the chain's DoF are 0.
pub type JointVector = [f64; MAX_JOINTS];

/// The Franka "ready" pose (chain order of the FR3's seven joints), used as
/// the default rest posture and safe posture. A constant.
pub const READY_Q: [f64; 7] = [
    0.0,
    -core::f64::consts::FRAC_PI_4,
    0.0,
    -3.0 * core::f64::consts::FRAC_PI_4,
    0.0,
    core::f64::consts::FRAC_PI_2,
    core::f64::consts::FRAC_PI_4,
];

/// How an actuated joint moves.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about the joint axis, with position limits.
    Revolute,
    /// Rotation about the joint axis without position limits.
    Continuous,
    /// Translation along the joint axis, with position limits.
    Prismatic,
}

/// Limits of one joint. Units: rad or m, per second, per second squared,
/// per second cubed. Values are the robot's published limits; controllers
/// apply their own safety margins inside them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointLimits {
    /// Lower position limit (`-inf` for continuous joints).
    pub q_min: f64,
    /// Upper position limit (`+inf` for continuous joints).
    pub q_max: f64,
    /// Velocity limit (> 0).
    pub qd_max: f64,
    /// Acceleration limit (> 0, `+inf` when unknown).
    pub qdd_max: f64,
    /// Jerk limit (> 0, `+inf` when unknown).
    pub jerk_max: f64,
}

impl JointLimits {
    /// No limits at all (used only as a filler for unused slots).
    pub const UNLIMITED: JointLimits = JointLimits {
        q_min: f64::NEG_INFINITY,
        q_max: f64::INFINITY,
        qd_max: f64::INFINITY,
        qdd_max: f64::INFINITY,
        jerk_max: f64::INFINITY,
    };
}

/// One actuated joint of the chain.
#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    /// The joint's name (as in the URDF).
    pub name: Name,
    /// Revolute, continuous or prismatic.
    pub kind: JointKind,
    /// Parent joint frame -> this joint frame at `q = 0`; the joint moves about
    /// or along the `+z` axis of this frame.
    pub origin: Transform,
    /// Position, velocity, acceleration and jerk limits.
    pub limits: JointLimits,
    /// `origin.rot` as a signed permutation when it is one (within 1e-12),
    /// which lets forward kinematics pick columns instead of multiplying.
    pub origin_perm: Option<SignedPermutation>,
}

/// Which basis vector each column of a [`SignedPermutation`] is: `XYZ` is
/// the identity order, `ZXY` has column 0 along `e_2`, column 1 along `e_0`
/// and column 2 along `e_1`, and so on. As an enum it names only real
/// permutations, so forward kinematics can pick columns with one `match`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum ColumnOrder {
    /// Columns along `e_0, e_1, e_2`.
    XYZ,
    /// Columns along `e_0, e_2, e_1`.
    XZY,
    /// Columns along `e_1, e_0, e_2`.
    YXZ,
    /// Columns along `e_1, e_2, e_0`.
    YZX,
    /// Columns along `e_2, e_0, e_1`.
    ZXY,
    /// Columns along `e_2, e_1, e_0`.
    ZYX,
}

impl ColumnOrder {
    /// The order whose column `k` is basis vector `index[k]`, if `index` is a permutation of `0, 1, 2`.
    pub const fn from_index(index: [usize; 3]) -> Option<Self> {
        Some(match index {
            [0, 1, 2] => ColumnOrder::XYZ,
            [0, 2, 1] => ColumnOrder::XZY,
            [1, 0, 2] => ColumnOrder::YXZ,
            [1, 2, 0] => ColumnOrder::YZX,
            [2, 0, 1] => ColumnOrder::ZXY,
            [2, 1, 0] => ColumnOrder::ZYX,
            _ => return None,
        })
    }

    /// Which basis vector each column is.
    pub const fn index(self) -> [usize; 3] {
        match self {
            ColumnOrder::XYZ => [0, 1, 2],
            ColumnOrder::XZY => [0, 2, 1],
            ColumnOrder::YXZ => [1, 0, 2],
            ColumnOrder::YZX => [1, 2, 0],
            ColumnOrder::ZXY => [2, 0, 1],
            ColumnOrder::ZYX => [2, 1, 0],
        }
    }
}

/// A rotation whose column `k` is `sign[k]` times basis vector `order.index()[k]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SignedPermutation {
    /// Which basis vector each column is.
    pub order: ColumnOrder,
    /// Its sign (+1 or -1).
    pub sign: [f64; 3],
}

impl SignedPermutation {
    /// Detect a signed permutation; snaps entries within `1e-12` of 0 or +-1.
    pub fn detect(r: &Mat3) -> Option<Self> {
        let mut index = [0usize; 3];
        let mut sign = [1.0; 3];
        for c in 0..3 {
            let mut found = None;
            for row in 0..3 {
                let v = r[(row, c)];
                if (v.abs() - 1.0).abs() < 1e-12 {
                    if found.is_some() {
                        return None;
                    }
                    found = Some((row, if v > 0.0 { 1.0 } else { -1.0 }));
                } else if v.abs() > 1e-12 {
                    return None;
                }
            }
            let (row, sg) = found?;
            index[c] = row;
            sign[c] = sg;
        }
        Some(Self { order: ColumnOrder::from_index(index)?, sign })
    }

    /// Which basis vector each column is.
    pub const fn index(&self) -> [usize; 3] {
        self.order.index()
    }

    /// The exact matrix.
    pub fn matrix(&self) -> Mat3 {
        let mut m = Mat3::zeros();
        let index = self.index();
        for c in 0..3 {
            m[(index[c], c)] = self.sign[c];
        }
        m
    }
}

/// A collision sphere rigidly attached to one frame of the chain.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CollisionSphere {
    /// Frame index (`0` = base, `i` = joint `i - 1`'s frame).
    pub frame: u8,
    /// Centre in that frame's coordinates, metres.
    pub center_frame: Vec3,
    /// Radius, metres (> 0).
    pub radius: f64,
    /// Index into [`RobotModel::link_name`]'s table of the link it came from.
    pub link: u8,
}

/// Why a model could not be built. Each variant names what is wrong.
#[derive(Clone, Debug, PartialEq)]
pub enum ModelError {
    /// More than [`MAX_JOINTS`] actuated joints on the chain.
    TooManyJoints {
        /// The joint that did not fit.
        joint: Name,
    },
    /// More than [`MAX_SPHERES`] collision spheres.
    TooManySpheres,
    /// More than [`MAX_LINKS`] named links.
    TooManyLinks,
    /// A name longer than [`NAME_LEN`] bytes.
    NameTooLong,
    /// A joint axis of (near) zero length.
    ZeroAxis {
        /// The joint.
        joint: Name,
    },
    /// A non-finite number in a joint's origin or axis.
    NonFiniteOrigin {
        /// The joint.
        joint: Name,
    },
    /// Position limits with `q_min >= q_max`, non-finite bounds on a limited
    /// joint, or a velocity/acceleration/jerk limit that is not positive.
    BadLimits {
        /// The joint.
        joint: Name,
    },
    /// A collision sphere with a non-finite centre or a radius that is not positive.
    BadSphere {
        /// The link the sphere belongs to.
        link: Name,
    },
    /// A link name that the model does not know.
    UnknownLink {
        /// The name.
        link: Name,
    },
    /// The model has no actuated joint.
    NoJoints,
}

impl core::fmt::Display for ModelError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ModelError::TooManyJoints { joint } => {
                write!(f, "joint '{joint}': the chain has more than {MAX_JOINTS} actuated joints")
            }
            ModelError::TooManySpheres => write!(f, "more than {MAX_SPHERES} collision spheres"),
            ModelError::TooManyLinks => write!(f, "more than {MAX_LINKS} links attached to the chain"),
            ModelError::NameTooLong => write!(f, "a link or joint name is longer than {NAME_LEN} bytes"),
            ModelError::ZeroAxis { joint } => write!(f, "joint '{joint}': axis has zero length"),
            ModelError::NonFiniteOrigin { joint } => {
                write!(f, "joint '{joint}': origin or axis contains a non-finite number")
            }
            ModelError::BadLimits { joint } => write!(
                f,
                "joint '{joint}': limits must satisfy lower < upper (finite) and positive velocity, acceleration and jerk limits"
            ),
            ModelError::BadSphere { link } => {
                write!(f, "link '{link}': collision sphere needs a finite centre and a positive radius")
            }
            ModelError::UnknownLink { link } => write!(f, "unknown link '{link}'"),
            ModelError::NoJoints => write!(f, "the chain has no actuated joint"),
        }
    }
}

/// Make a [`Name`] from a `&str`.
pub fn name(s: &str) -> Result<Name, ModelError> {
    Name::try_from(s).map_err(|_| ModelError::NameTooLong)
}

/// A link known to the model: which frame it is attached to and where.
#[derive(Clone, Debug, PartialEq)]
pub struct LinkEntry {
    /// The link's name.
    pub name: Name,
    /// The frame it is rigidly attached to.
    pub frame: u8,
    /// `frame_T_link`.
    pub frame_t_link: Transform,
}

/// A serial robot: joints, limits, tip and collision spheres.
///
/// A plain fixed-size value; cloning it copies, never allocates.
#[derive(Clone, Debug)]
pub struct RobotModel {
    dof: usize,
    joints: [Joint; MAX_JOINTS],
    tip_frame_t: Transform,
    tip: u8,
    links: [LinkEntry; MAX_LINKS],
    n_links: usize,
    spheres: [CollisionSphere; MAX_SPHERES],
    n_spheres: usize,
    dynamic_limits_known: bool,
    /// The FR3's position-based velocity limits, per joint (none: rectangular).
    velocity_envelope: [Option<PositionVelocityLimit>; MAX_JOINTS],
}

/// One joint's position-based velocity limit, as the FR3's controller
/// checks it (libfranka's `JointVelocityLimitsConfig`; the Panda has none):
/// at position `q`, the joint may move towards its upper limit at
/// `max(0, min(qd_max, max(0, -offset + sqrt(max(0, 2 decel (q_max - q))))) - 1e-3)`
/// and towards its lower limit at the mirror image ([`Self::bounds`]); the
/// outer `max(0, ..)` is franka-sim's reading (standing still is allowed).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PositionVelocityLimit {
    /// Velocity offset, rad/s (>= 0).
    pub offset_rad_s: f64,
    /// Deceleration of the braking curve, rad/s^2 (> 0).
    pub decel_rad_s2: f64,
}

/// The FR3's figures ([`PositionVelocityLimit`] per joint), from
/// `franka-facts.md` (libfranka's FR3 configuration).
pub const FR3_POSITION_VELOCITY_LIMITS: [PositionVelocityLimit; 7] = [
    PositionVelocityLimit { offset_rad_s: 0.30, decel_rad_s2: 6.0 },
    PositionVelocityLimit { offset_rad_s: 0.20, decel_rad_s2: 2.585 },
    PositionVelocityLimit { offset_rad_s: 0.20, decel_rad_s2: 3.5 },
    PositionVelocityLimit { offset_rad_s: 0.30, decel_rad_s2: 4.0 },
    PositionVelocityLimit { offset_rad_s: 0.35, decel_rad_s2: 17.0 },
    PositionVelocityLimit { offset_rad_s: 0.35, decel_rad_s2: 5.5 },
    PositionVelocityLimit { offset_rad_s: 0.35, decel_rad_s2: 17.0 },
];

impl PositionVelocityLimit {
    /// `(lower, upper)` velocity bounds at position `q` for a joint with
    /// limits `l`, exactly the robot's rule. Wait-free, O(1).
    #[inline]
    pub fn bounds(&self, l: &JointLimits, q: f64) -> (f64, f64) {
        let up_d = l.q_max - q;
        let lo_d = q - l.q_min;
        let up_s = crate::math::sqrt(if up_d > 0.0 { 2.0 * self.decel_rad_s2 * up_d } else { 0.0 });
        let lo_s = crate::math::sqrt(if lo_d > 0.0 { 2.0 * self.decel_rad_s2 * lo_d } else { 0.0 });
        let up = ((-self.offset_rad_s + up_s).max(0.0).min(l.qd_max) - 1e-3).max(0.0);
        let lo = ((self.offset_rad_s - lo_s).min(0.0).max(-l.qd_max) + 1e-3).min(0.0);
        (lo, up)
    }

    /// Whether both figures are finite and in range.
    pub fn is_valid(&self) -> bool {
        self.offset_rad_s.is_finite()
            && self.offset_rad_s >= 0.0
            && self.decel_rad_s2.is_finite()
            && self.decel_rad_s2 > 0.0
    }
}

impl RobotModel {
    /// Number of actuated joints (degrees of freedom).
    #[inline(always)]
    pub fn dof(&self) -> usize {
        self.dof
    }

    /// The actuated joints in chain order.
    #[inline(always)]
    pub fn joints(&self) -> &[Joint] {
        &self.joints[..self.dof]
    }

    /// `frame_n_T_tip`: the tip link in the last joint frame.
    #[inline(always)]
    pub fn tip_offset(&self) -> &Transform {
        &self.tip_frame_t
    }

    /// The tip link's entry.
    pub fn tip_link(&self) -> &LinkEntry {
        &self.links[self.tip as usize]
    }

    /// The base link's entry (frame 0, identity offset).
    pub fn base_link(&self) -> &LinkEntry {
        &self.links[0]
    }

    /// All links attached to the chain.
    pub fn links(&self) -> &[LinkEntry] {
        &self.links[..self.n_links]
    }

    /// Look a link up by name. O(number of links); not for the hot path.
    pub fn link(&self, link_name: &str) -> Option<&LinkEntry> {
        self.links().iter().find(|l| l.name.as_str() == link_name)
    }

    /// `frame_i_T_link` of the URDF link that frame `i` belongs to.
    pub fn link_offset(&self, frame: usize) -> Transform {
        self.links().iter().find(|l| l.frame as usize == frame).map(|l| l.frame_t_link).unwrap_or(Transform::IDENTITY)
    }

    /// The collision spheres, ordered by frame.
    #[inline(always)]
    pub fn spheres(&self) -> &[CollisionSphere] {
        &self.spheres[..self.n_spheres]
    }

    /// Whether acceleration and jerk limits came from a table or sidecar
    /// (they are `+inf` otherwise and the controller refuses the model).
    pub fn dynamic_limits_known(&self) -> bool {
        self.dynamic_limits_known
    }

    /// Lower position limits as a joint vector.
    pub fn q_min(&self) -> JointVector {
        let mut v = [0.0; MAX_JOINTS];
        for (i, j) in self.joints().iter().enumerate() {
            v[i] = j.limits.q_min;
        }
        v
    }

    /// Upper position limits as a joint vector.
    pub fn q_max(&self) -> JointVector {
        let mut v = [0.0; MAX_JOINTS];
        for (i, j) in self.joints().iter().enumerate() {
            v[i] = j.limits.q_max;
        }
        v
    }

    /// Replace the collision spheres (used when a sphere file overrides the URDF).
    pub fn clear_spheres(&mut self) {
        self.n_spheres = 0;
    }

    /// Add a collision sphere on a named link, centre in that link's frame.
    pub fn add_sphere(&mut self, link_name: &str, center_link: Vec3, radius: f64) -> Result<(), ModelError> {
        let (idx, entry) = self
            .links()
            .iter()
            .enumerate()
            .find(|(_, l)| l.name.as_str() == link_name)
            .ok_or_else(|| ModelError::UnknownLink { link: name(link_name).unwrap_or_default() })?;
        if radius.is_nan() || radius <= 0.0 || !radius.is_finite() || !center_link.iter().all(|v| v.is_finite()) {
            return Err(ModelError::BadSphere { link: entry.name.clone() });
        }
        if self.n_spheres >= MAX_SPHERES {
            return Err(ModelError::TooManySpheres);
        }
        let frame = entry.frame;
        let center_frame = entry.frame_t_link.transform_point(&center_link);
        // Keep the spheres ordered by frame (insertion sort step).
        let mut at = self.n_spheres;
        while at > 0 && self.spheres[at - 1].frame > frame {
            self.spheres[at] = self.spheres[at - 1];
            at -= 1;
        }
        self.spheres[at] = CollisionSphere { frame, center_frame, radius, link: idx as u8 };
        self.n_spheres += 1;
        Ok(())
    }

    /// Joint `i`'s position-based velocity limit, if the robot has one.
    /// Wait-free, O(1).
    #[inline]
    pub fn velocity_envelope(&self, i: usize) -> Option<&PositionVelocityLimit> {
        self.velocity_envelope.get(i).and_then(|e| e.as_ref())
    }

    /// Joint `i`'s velocity bounds at position `q`: the position-based
    /// limit where the robot has one, else `(-qd_max, qd_max)`. Wait-free, O(1).
    #[inline]
    pub fn velocity_bounds_at(&self, i: usize, q: f64) -> (f64, f64) {
        let l = &self.joints[i].limits;
        match self.velocity_envelope(i) {
            Some(e) => e.bounds(l, q),
            None => (-l.qd_max, l.qd_max),
        }
    }

    /// Set the position-based velocity limits (per joint, chain order; an
    /// empty slice clears them). Errors name the joint whose figures are
    /// out of range. Not real-time.
    pub fn set_velocity_envelope(&mut self, limits: &[PositionVelocityLimit]) -> Result<(), ModelError> {
        if limits.is_empty() {
            self.velocity_envelope = [None; MAX_JOINTS];
            return Ok(());
        }
        if limits.len() != self.dof {
            return Err(ModelError::BadLimits {
                joint: self.joints[limits.len().min(self.dof.saturating_sub(1))].name.clone(),
            });
        }
        for (i, e) in limits.iter().enumerate() {
            if !e.is_valid() {
                return Err(ModelError::BadLimits { joint: self.joints[i].name.clone() });
            }
        }
        for (i, e) in limits.iter().enumerate() {
            self.velocity_envelope[i] = Some(*e);
        }
        Ok(())
    }

    /// Set acceleration and jerk limits (per joint, chain order) from a table.
    pub fn set_dynamic_limits(&mut self, qdd_max: &[f64], jerk_max: &[f64]) -> Result<(), ModelError> {
        for i in 0..self.dof {
            let (a, j) = (qdd_max.get(i).copied(), jerk_max.get(i).copied());
            match (a, j) {
                (Some(a), Some(j)) if a > 0.0 && j > 0.0 && a.is_finite() && j.is_finite() => {
                    self.joints[i].limits.qdd_max = a;
                    self.joints[i].limits.jerk_max = j;
                }
                _ => return Err(ModelError::BadLimits { joint: self.joints[i].name.clone() }),
            }
        }
        self.dynamic_limits_known = true;
        Ok(())
    }
}

/// Builds a [`RobotModel`] joint by joint from URDF-style data (origins in
/// the parent *link* frame, arbitrary axes). Not real-time; no allocation.
pub struct RobotModelBuilder {
    model: RobotModel,
    /// `frame_T_link` of the current end of the chain (the last added link).
    end_link: Transform,
    /// The frame the current end of the chain is attached to.
    end_frame: u8,
    /// Index of the current end link in the link table.
    end_idx: u8,
}

fn filler_joint() -> Joint {
    Joint {
        name: Name::new(),
        kind: JointKind::Revolute,
        origin: Transform::IDENTITY,
        limits: JointLimits::UNLIMITED,
        origin_perm: None,
    }
}

/// A rotation `A` with `A * z = axis` (axis unit), identity for `+z`.
fn rotation_taking_z_to(axis: &Vec3) -> Mat3 {
    let z = Vec3::new(0.0, 0.0, 1.0);
    let c = axis.dot(&z);
    if c > 1.0 - 1e-12 {
        return Mat3::identity();
    }
    if c < -1.0 + 1e-12 {
        // Half turn about x.
        return Mat3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
    }
    let v = z.cross(axis);
    let s = sqrt(v.dot(&v));
    let k = crate::math::skew(&(v / s));
    let angle = crate::math::atan2(s, c);
    let (sa, ca) = crate::math::sincos(angle);
    Mat3::identity() + k * sa + (k * k) * (1.0 - ca)
}

impl RobotModelBuilder {
    /// Start a chain at the base link.
    pub fn new(base_link: &str) -> Result<Self, ModelError> {
        let link0 = LinkEntry { name: name(base_link)?, frame: 0, frame_t_link: Transform::IDENTITY };
        let links: [LinkEntry; MAX_LINKS] = core::array::from_fn(|i| {
            if i == 0 {
                link0.clone()
            } else {
                LinkEntry { name: Name::new(), frame: 0, frame_t_link: Transform::IDENTITY }
            }
        });
        Ok(Self {
            model: RobotModel {
                dof: 0,
                joints: core::array::from_fn(|_| filler_joint()),
                tip_frame_t: Transform::IDENTITY,
                tip: 0,
                links,
                n_links: 1,
                spheres: [CollisionSphere { frame: 0, center_frame: Vec3::zeros(), radius: 0.0, link: 0 }; MAX_SPHERES],
                n_spheres: 0,
                dynamic_limits_known: false,
                velocity_envelope: [None; MAX_JOINTS],
            },
            end_link: Transform::IDENTITY,
            end_frame: 0,
            end_idx: 0,
        })
    }

    /// Append a fixed joint: `parent_link_T_child_link = origin`. The child
    /// link becomes the new end of the chain.
    pub fn add_fixed(&mut self, joint_name: &str, origin: Transform, child_link: &str) -> Result<(), ModelError> {
        if !origin.is_finite() {
            return Err(ModelError::NonFiniteOrigin { joint: name(joint_name)? });
        }
        self.end_link = self.end_link.mul(&origin);
        self.push_link(child_link, self.end_frame, self.end_link)?;
        self.end_idx = (self.model.n_links - 1) as u8;
        Ok(())
    }

    /// Attach a link that hangs off a chain link (not on the chain) rigidly:
    /// `parent_link_T_link = origin`. Used for fixed side links and for
    /// gripper fingers held at a fixed opening.
    pub fn attach_link(&mut self, parent_link: &str, origin: Transform, link: &str) -> Result<(), ModelError> {
        let parent = self
            .model
            .link(parent_link)
            .cloned()
            .ok_or_else(|| ModelError::UnknownLink { link: name(parent_link).unwrap_or_default() })?;
        if !origin.is_finite() {
            return Err(ModelError::NonFiniteOrigin { joint: name(link)? });
        }
        self.push_link(link, parent.frame, parent.frame_t_link.mul(&origin))
    }

    fn push_link(&mut self, link: &str, frame: u8, frame_t_link: Transform) -> Result<(), ModelError> {
        if self.model.n_links >= MAX_LINKS {
            return Err(ModelError::TooManyLinks);
        }
        self.model.links[self.model.n_links] = LinkEntry { name: name(link)?, frame, frame_t_link };
        self.model.n_links += 1;
        Ok(())
    }

    /// Append an actuated joint with `origin` (`parent_link_T_joint` at q = 0)
    /// and `axis` in the joint frame (normalised here). The child link
    /// becomes the new end of the chain.
    pub fn add_joint(
        &mut self,
        joint_name: &str,
        kind: JointKind,
        origin: Transform,
        axis: Vec3,
        limits: JointLimits,
        child_link: &str,
    ) -> Result<(), ModelError> {
        let jname = name(joint_name)?;
        if !origin.is_finite() || !axis.iter().all(|v| v.is_finite()) {
            return Err(ModelError::NonFiniteOrigin { joint: jname });
        }
        let n = sqrt(axis.dot(&axis));
        if n < 1e-9 {
            return Err(ModelError::ZeroAxis { joint: jname });
        }
        let axis = axis / n;
        let lim_ok = match kind {
            JointKind::Continuous => true,
            _ => limits.q_min.is_finite() && limits.q_max.is_finite() && limits.q_min < limits.q_max,
        } && limits.qd_max > 0.0
            && limits.qdd_max > 0.0
            && limits.jerk_max > 0.0
            && !limits.qd_max.is_nan();
        if !lim_ok {
            return Err(ModelError::BadLimits { joint: jname });
        }
        let mut limits = limits;
        if kind == JointKind::Continuous {
            limits.q_min = f64::NEG_INFINITY;
            limits.q_max = f64::INFINITY;
        }
        if self.model.dof >= MAX_JOINTS {
            return Err(ModelError::TooManyJoints { joint: jname });
        }
        // joint frame = (end link) * origin * A, moving about its own z.
        let a = rotation_taking_z_to(&axis);
        let mut joint_origin = self.end_link.mul(&origin).mul(&Transform::new(a, Vec3::zeros()));
        let origin_perm = SignedPermutation::detect(&joint_origin.rot);
        if let Some(p) = &origin_perm {
            joint_origin.rot = p.matrix();
        }
        for v in joint_origin.pos.iter_mut() {
            if v.abs() < 1e-15 {
                *v = 0.0;
            }
        }
        self.model.joints[self.model.dof] = Joint { name: jname, kind, origin: joint_origin, limits, origin_perm };
        self.model.dof += 1;
        self.end_frame = self.model.dof as u8;
        // child link = joint frame * A^T
        self.end_link = Transform::new(a.transpose(), Vec3::zeros());
        self.push_link(child_link, self.end_frame, self.end_link)?;
        self.end_idx = (self.model.n_links - 1) as u8;
        Ok(())
    }

    /// Finish: the current end of the chain is the tip link.
    pub fn build(mut self) -> Result<RobotModel, ModelError> {
        if self.model.dof == 0 {
            return Err(ModelError::NoJoints);
        }
        self.model.tip = self.end_idx;
        self.model.tip_frame_t = self.end_link;
        Ok(self.model)
    }

    /// The model as built so far (to add spheres before [`Self::build`]).
    pub fn model_mut(&mut self) -> &mut RobotModel {
        &mut self.model
    }
}
