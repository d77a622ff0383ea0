//! Batched multi-seed inverse kinematics on the GPU (wgpu compute shader),
//! with a CPU fallback that runs the same algorithm.
//!
//! **Not real-time.** Nothing here is on the deadline path: the 1 ms control
//! core in `rt-core` never calls or waits on this module. It is a service for
//! non-real-time work (multi-seed re-seeding, reachability queries, `teleop ik
//! --batch`, `teleop ik --backend`); results reach the core, if at all, as
//! values offered through a slot. Every call here may block (GPU submission
//! and readback, thread joins) and allocate.
//!
//! # Algorithm (identical on both backends)
//! For each of N target poses and each of its S seeds (one GPU invocation per
//! (problem, seed)): clamp the seed into the joint limits inset by
//! [`BatchIkConfig::joint_limit_margin_rad`], then up to
//! [`BatchIkConfig::max_iterations`] Levenberg-Marquardt iterations on the
//! stacked residuals
//!
//! * pose: `e = [p - p_t; log(R R_t^T)]` (metres, radians), the rotation
//!   rows of the Jacobian through `J_l^-1(e_r)` (as rt-core's solver);
//! * posture: `sqrt(w) (q - q_rest)`, `q_rest` the problem's
//!   [`IkProblem::reference`] (by default the Franka ready pose), with a
//!   small weight `w_k = w_posture posture_decay^k` at iteration `k`
//!   ([`BatchIkConfig::w_posture`], [`BatchIkConfig::posture_decay`]) that
//!   fades on a fixed schedule, accepted step or not: it steers the early
//!   steps within the redundancy and leaves no bias on the converged pose
//!   (a weight tied to the damping faded only while steps were accepted, so
//!   a seed could stall at the biased minimum of pose plus posture, a few
//!   millimetres off, with every seed of a problem pulled to the same one);
//! * collision: for every robot collision sphere on a moving frame and every
//!   obstacle of the batch ([`PreparedBatch::with_obstacles`]; the table
//!   half-space not against frame 1, as in rt-core's solver),
//!   `sqrt(w_collision) max(0, d_safe - d)` with `d` the sphere-primitive
//!   signed distance and `d_safe = collision_margin_m +
//!   collision_activation_m` (rt-core's IK-mode hard distance), its Jacobian
//!   row `-sqrt(w_collision) grad_d . J_point(centre)`;
//!
//! solving `(J^T J + lambda I) dq = -J^T r` (dof x dof Cholesky), scaled so
//! that no joint moves more than [`BatchIkConfig::max_step_rad`], clamped
//! into the limits (the limits are a hard box); the step is accepted when it
//! lowers the total cost `|r|^2` (then `lambda *= lambda_down`, floored at
//! `lambda_min`), otherwise rejected (`lambda *= lambda_up`, capped at
//! `lambda_max`). A seed has converged when `|e_p| <= tol_position_m`,
//! `|e_r| <= tol_rotation_rad` and the clearance (smallest sphere-obstacle
//! distance) is `>= collision_margin_m`; it stops once converged or when
//! the iterations run out.
//! Then per problem the seed choice rule ([`choose_best`]): a converged seed
//! beats any other; among converged seeds the closest (squared joint
//! distance) to the problem's reference configuration wins; among the others
//! the smallest `max(|e_p| / tol_p, |e_r| / tol_r, (margin - clearance) /
//! tol_p)`; ties keep the lower seed index.
//!
//! Arithmetic is `f32` on both backends (the shader in `ik.wgsl`, the fallback
//! in [`CpuIk`] transcribing it line by line); seeds come from
//! [`rt_core::optimizer::SeedRng`] on the host ([`prepare_batch`]), so both start
//! from the same bits. The GPU's `sin`, `cos`, `atan2`, `sqrt` and its use of
//! fused multiply-adds differ from Rust's in the last bits, so the two
//! backends agree closely, not bit for bit: the tests require the same chosen
//! seed for at least 90 % of problems and, where it is the same, joint
//! solutions within [`AGREEMENT_TOLERANCE_RAD`]. Final answers are checked in
//! `f64` with rt-core's forward kinematics ([`verify`]) against the success
//! criteria of `teleop ik`.
#![deny(missing_docs)]
#![allow(clippy::needless_range_loop)]

mod batch_file;
mod cpu;
mod gpu;
pub mod reseed;

pub use batch_file::{parse_batch, BatchTarget};
pub use cpu::CpuIk;
pub use gpu::GpuIk;

use bytemuck::{Pod, Zeroable};
use rt_core::geometry::Primitive;
use rt_core::kinematics::sphere_centers;
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::pose_error;
use rt_core::math::Transform;
use rt_core::model::{JointKind, JointVector, RobotModel, MAX_JOINTS, MAX_SPHERES};
use rt_core::obstacles::{FrameId, ObstacleBuffer, MAX_OBSTACLES};
use rt_core::optimizer::{SeedRng, SolverConfig};

/// IK success threshold (position) of `teleop ik`, the GPU batch and the re-seeding worker, metres.
pub const SUCCESS_POSITION_M: f64 = 1e-3;
/// IK success threshold (rotation), radians.
pub const SUCCESS_ROTATION_RAD: f64 = 0.01;
/// The solvers' own convergence tolerance (tighter than success), metres.
pub const TOL_POSITION_M: f64 = 1e-4;
/// The solvers' own convergence tolerance (tighter than success), radians.
pub const TOL_ROTATION_RAD: f64 = 1e-3;

/// The WGSL source of the compute shader (entry points `solve` and `choose`).
pub const SHADER_WGSL: &str = include_str!("ik.wgsl");

/// Invocations per workgroup of both entry points (must match `ik.wgsl`).
pub const WORKGROUP_SIZE: u32 = 64;

/// Largest joint difference (radians, per joint) between the GPU and CPU
/// answers for a problem where both chose the same seed. `f32` arithmetic
/// whose transcendental functions differ in the last bits; the iterations
/// stop anywhere inside the convergence tolerance, so the two answers may sit
/// at slightly different points of the same solution. Near the shoulder
/// singularity (`q2` close to 0, joints 1 and 3 about the same axis) the pose
/// fixes only `q1 + q3`, and the split drifts apart by a few milliradians
/// (2.05e-3 rad measured on lavapipe, `q1` and `q3` in opposite directions,
/// once the posture term fades on a fixed schedule), hence 5e-3, not 2e-3.
pub const AGREEMENT_TOLERANCE_RAD: f64 = 5e-3;

/// The environment variable that chooses the backend when no flag does
/// (`gpu`, `cpu` or `auto`).
pub const BACKEND_ENV: &str = "TELEOP_GPU_IK_BACKEND";

/// Parameters of the batched solver (the same on both backends).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatchIkConfig {
    /// Levenberg-Marquardt iterations per seed (accepted or rejected steps).
    pub max_iterations: u32,
    /// Convergence: position error, metres.
    pub tol_position_m: f32,
    /// Convergence: rotation error, radians.
    pub tol_rotation_rad: f32,
    /// Initial damping.
    pub lambda_initial: f32,
    /// Smallest damping.
    pub lambda_min: f32,
    /// Largest damping.
    pub lambda_max: f32,
    /// Damping factor after a rejected step (> 1).
    pub lambda_up: f32,
    /// Damping factor after an accepted step (in (0, 1)).
    pub lambda_down: f32,
    /// Largest joint move per step, radians (or metres).
    pub max_step_rad: f32,
    /// Joint limits are inset by this much (as `teleop ik` does), radians.
    pub joint_limit_margin_rad: f64,
    /// Weight of the posture residual `q - q_rest` at the first iteration
    /// (1/rad^2, relative to the pose residual's 1/m^2 and 1/rad^2); it is
    /// multiplied by [`BatchIkConfig::posture_decay`] after every iteration,
    /// so it fades and leaves no bias on the answer. Small: it only steers
    /// the redundancy; 0 switches it off.
    pub w_posture: f32,
    /// Factor (in (0, 1)) the posture weight is multiplied by after every
    /// iteration, whether its step was accepted or not.
    pub posture_decay: f32,
    /// Weight of the collision residual `max(0, d_safe - d)` (1/m^2).
    pub w_collision: f32,
    /// Clearance a converged seed must keep from every obstacle, metres.
    pub collision_margin_m: f32,
    /// The collision residual acts below `collision_margin_m` plus this, metres.
    pub collision_activation_m: f32,
}

impl Default for BatchIkConfig {
    /// The tolerances of `teleop ik` (0.1 mm, 1e-3 rad), 100 iterations
    /// (targets near the workspace boundary converge slowly: 60 left some
    /// of them a millimetre or two short);
    /// rt-core's [`SolverConfig::default`] collision margin (0.03 m) and
    /// buffer (0.01 m, as the activation distance).
    fn default() -> Self {
        let sc = SolverConfig::default();
        Self {
            max_iterations: 100,
            tol_position_m: crate::TOL_POSITION_M as f32,
            tol_rotation_rad: crate::TOL_ROTATION_RAD as f32,
            lambda_initial: 1e-2,
            lambda_min: 1e-4,
            lambda_max: 1e4,
            lambda_up: 10.0,
            lambda_down: 0.3,
            max_step_rad: 0.5,
            joint_limit_margin_rad: 0.02,
            w_posture: 1e-2,
            posture_decay: 0.3,
            w_collision: 100.0,
            collision_margin_m: sc.collision_margin_m as f32,
            collision_activation_m: sc.collision_buffer_m as f32,
        }
    }
}

impl BatchIkConfig {
    /// Check every field; the error names the field. O(1), no allocation on success.
    pub fn validate(&self) -> Result<(), GpuIkError> {
        let bad = |field: &str, why: &str| Err(GpuIkError::BadConfig(format!("{field}: {why}")));
        let pos = |v: f32| v.is_finite() && v > 0.0;
        if self.max_iterations == 0 || self.max_iterations > 100_000 {
            return bad("max_iterations", "must be in 1..=100000");
        }
        if !pos(self.tol_position_m) {
            return bad("tol_position_m", "must be finite and > 0");
        }
        if !pos(self.tol_rotation_rad) {
            return bad("tol_rotation_rad", "must be finite and > 0");
        }
        if !pos(self.lambda_initial) || !pos(self.lambda_min) || !pos(self.lambda_max) {
            return bad("lambda_initial/lambda_min/lambda_max", "must be finite and > 0");
        }
        if self.lambda_min > self.lambda_max {
            return bad("lambda_min", "must not exceed lambda_max");
        }
        if !(self.lambda_up.is_finite() && self.lambda_up > 1.0) {
            return bad("lambda_up", "must be finite and > 1");
        }
        if !(self.lambda_down > 0.0 && self.lambda_down < 1.0) {
            return bad("lambda_down", "must be in (0, 1)");
        }
        if !pos(self.max_step_rad) {
            return bad("max_step_rad", "must be finite and > 0");
        }
        if !(self.joint_limit_margin_rad.is_finite() && self.joint_limit_margin_rad >= 0.0) {
            return bad("joint_limit_margin_rad", "must be finite and >= 0");
        }
        let nonneg = |v: f32| v.is_finite() && v >= 0.0;
        if !nonneg(self.w_posture) || self.w_posture > 1.0 {
            return bad("w_posture", "must be in [0, 1]");
        }
        if !(self.posture_decay > 0.0 && self.posture_decay < 1.0) {
            return bad("posture_decay", "must be in (0, 1)");
        }
        if !nonneg(self.w_collision) {
            return bad("w_collision", "must be finite and >= 0");
        }
        if !nonneg(self.collision_margin_m) || self.collision_margin_m >= 0.5 {
            return bad("collision_margin_m", "must be in [0, 0.5) m");
        }
        if !nonneg(self.collision_activation_m) || self.collision_activation_m >= 0.5 {
            return bad("collision_activation_m", "must be in [0, 0.5) m");
        }
        Ok(())
    }
}

/// How many problems and seeds per problem a solver's buffers hold; the
/// buffers are allocated once, when the solver is created.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Capacity {
    /// Most target poses per batch.
    pub max_problems: usize,
    /// Most seeds per target.
    pub max_seeds: usize,
}

impl Capacity {
    /// The largest `max_problems * max_seeds` any solver accepts (a 1-D
    /// dispatch of at most 65535 workgroups of [`WORKGROUP_SIZE`]).
    pub const MAX_SLOTS: usize = 65_535 * WORKGROUP_SIZE as usize;

    fn validate(&self) -> Result<(), GpuIkError> {
        if self.max_problems == 0 || self.max_seeds == 0 {
            return Err(GpuIkError::BadConfig("capacity: max_problems and max_seeds must be > 0".into()));
        }
        match self.max_problems.checked_mul(self.max_seeds) {
            Some(n) if n <= Self::MAX_SLOTS => Ok(()),
            _ => Err(GpuIkError::BadConfig(format!(
                "capacity: max_problems x max_seeds = {} x {} exceeds {} (problem, seed) slots",
                self.max_problems,
                self.max_seeds,
                Self::MAX_SLOTS
            ))),
        }
    }
}

/// One IK problem: a target pose of the tip in the base frame, the reference
/// configuration the seed choice prefers, and optionally a seed to try first.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IkProblem {
    /// `base_T_tip` to reach.
    pub target: Transform,
    /// Among converged seeds the one closest to this wins.
    pub reference: JointVector,
    /// When `Some`, seed 0 of the problem (the rest are random).
    pub seed: Option<JointVector>,
}

/// Why the batched solver failed or refused its input. Each message names
/// what is wrong.
#[derive(Clone, Debug, PartialEq)]
pub enum GpuIkError {
    /// No wgpu adapter could be found (or a device could not be created on it).
    NoAdapter(String),
    /// The GPU failed while running (shader validation, submission, readback).
    Device(String),
    /// A configuration or capacity field is invalid (the message names it).
    BadConfig(String),
    /// A batch with more problems than the pre-allocated buffers hold.
    TooManyProblems {
        /// Problems in the batch.
        problems: usize,
        /// Problems the buffers hold.
        capacity: usize,
    },
    /// A batch with more seeds per problem than the pre-allocated buffers hold.
    TooManySeeds {
        /// Seeds per problem in the batch.
        seeds: usize,
        /// Seeds per problem the buffers hold.
        capacity: usize,
    },
    /// A problem of the batch is invalid.
    BadProblem {
        /// Index of the problem in the batch.
        index: usize,
        /// What is wrong with it.
        reason: String,
    },
    /// The batch was prepared for a model with another number of joints.
    DofMismatch {
        /// The solver's model.
        solver: usize,
        /// The batch's.
        batch: usize,
    },
}

impl std::fmt::Display for GpuIkError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            GpuIkError::NoAdapter(m) => write!(f, "gpu-ik: no usable GPU adapter: {m}"),
            GpuIkError::Device(m) => write!(f, "gpu-ik: GPU failure: {m}"),
            GpuIkError::BadConfig(m) => write!(f, "gpu-ik: bad configuration: {m}"),
            GpuIkError::TooManyProblems { problems, capacity } => write!(
                f,
                "gpu-ik: batch of {problems} problems exceeds the pre-allocated capacity of {capacity} problems"
            ),
            GpuIkError::TooManySeeds { seeds, capacity } => {
                write!(f, "gpu-ik: {seeds} seeds per problem exceeds the pre-allocated capacity of {capacity} seeds")
            }
            GpuIkError::BadProblem { index, reason } => write!(f, "gpu-ik: problem {index}: {reason}"),
            GpuIkError::DofMismatch { solver, batch } => {
                write!(f, "gpu-ik: batch prepared for {batch} joints, the solver's model has {solver}")
            }
        }
    }
}

impl std::error::Error for GpuIkError {}

// ---------------------------------------------------------------------------
// Buffer layouts shared by the shader and the CPU fallback (see `ik.wgsl`).

/// `Params` of `ik.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub(crate) struct Params {
    pub n_problems: u32,
    pub n_seeds: u32,
    pub dof: u32,
    pub max_iters: u32,
    pub tol_p: f32,
    pub tol_r: f32,
    pub lambda0: f32,
    pub lambda_min: f32,
    pub lambda_max: f32,
    pub lambda_up: f32,
    pub lambda_down: f32,
    pub max_step: f32,
    pub n_spheres: u32,
    pub n_obstacles: u32,
    pub w_posture: f32,
    pub w_collision: f32,
    pub d_safe: f32,
    pub margin: f32,
    pub chunk: u32,
    pub posture_decay: f32,
}

/// `Joint` of `ik.wgsl`: origin rotation columns, position (w = 1 prismatic), limits.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub(crate) struct PackedJoint {
    pub c: [[f32; 4]; 3],
    pub pos: [f32; 4],
    pub lim: [f32; 4],
}

/// `RobotSphere` of `ik.wgsl`: centre in its frame and radius; frame index.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub(crate) struct PackedSphere {
    pub c: [f32; 4],
    pub info: [u32; 4],
}

/// `Model` of `ik.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub(crate) struct PackedModel {
    pub joints: [PackedJoint; MAX_JOINTS],
    pub tip: PackedJoint,
    pub spheres: [PackedSphere; MAX_SPHERES],
}

impl Default for PackedModel {
    fn default() -> Self {
        Zeroable::zeroed()
    }
}

/// `Obstacle` of `ik.wgsl` (see there for the encoding of each kind).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub(crate) struct PackedObstacle {
    pub kind: [u32; 4],
    pub a: [f32; 4],
    pub b: [f32; 4],
    pub c: [[f32; 4]; 3],
}

/// `Target` of `ik.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub(crate) struct PackedTarget {
    pub c: [[f32; 4]; 3],
    pub pos: [f32; 4],
}

/// `Config` of `ik.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub(crate) struct PackedConfig {
    pub q: [f32; MAX_JOINTS],
}

/// `SeedResult` of `ik.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub(crate) struct PackedSeedResult {
    pub q: [f32; MAX_JOINTS],
    pub err: [f32; 4],
    pub ext: [f32; 4],
}

/// `Best` of `ik.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub(crate) struct PackedBest {
    pub q: [f32; MAX_JOINTS],
    pub err: [f32; 4],
    pub ext: [f32; 4],
    pub info: [u32; 4],
}

const _: () = assert!(size_of::<Params>() == 80 && size_of::<PackedModel>() == 720 + 32 * MAX_SPHERES);
const _: () = assert!(size_of::<PackedSeedResult>() == 64 && size_of::<PackedBest>() == 80);
const _: () = assert!(size_of::<PackedObstacle>() == 96);

pub(crate) fn pack_transform(t: &Transform) -> ([[f32; 4]; 3], [f32; 4]) {
    let mut c = [[0.0f32; 4]; 3];
    for (col, out) in c.iter_mut().enumerate() {
        for row in 0..3 {
            out[row] = t.rot[(row, col)] as f32;
        }
    }
    (c, [t.pos.x as f32, t.pos.y as f32, t.pos.z as f32, 0.0])
}

/// The joint box both backends clamp into: limits inset by `margin`, and at
/// most +-1000 (continuous joints). O(dof), no allocation.
pub fn joint_box(model: &RobotModel, margin: f64) -> (JointVector, JointVector) {
    let (mut lb, mut ub) = ([0.0; MAX_JOINTS], [0.0; MAX_JOINTS]);
    for (i, j) in model.joints().iter().enumerate() {
        lb[i] = (j.limits.q_min + margin).max(-1e3);
        ub[i] = (j.limits.q_max - margin).min(1e3);
    }
    (lb, ub)
}

pub(crate) fn pack_model(model: &RobotModel, cfg: &BatchIkConfig) -> PackedModel {
    let mut m = PackedModel::default();
    let (lb, ub) = joint_box(model, cfg.joint_limit_margin_rad);
    for (i, j) in model.joints().iter().enumerate() {
        let (c, mut pos) = pack_transform(&j.origin);
        pos[3] = if j.kind == JointKind::Prismatic { 1.0 } else { 0.0 };
        m.joints[i] = PackedJoint { c, pos, lim: [lb[i] as f32, ub[i] as f32, 0.0, 0.0] };
    }
    let (c, pos) = pack_transform(model.tip_offset());
    m.tip = PackedJoint { c, pos, lim: [0.0; 4] };
    for (o, s) in m.spheres.iter_mut().zip(model.spheres()) {
        let c = &s.center_frame;
        *o = PackedSphere { c: [c.x as f32, c.y as f32, c.z as f32, s.radius as f32], info: [s.frame as u32, 0, 0, 0] };
    }
    m
}

fn v4(v: &rt_core::math::Vec3, w: f64) -> [f32; 4] {
    [v.x as f32, v.y as f32, v.z as f32, w as f32]
}

/// One primitive in the shader's encoding.
pub(crate) fn pack_primitive(p: &Primitive) -> PackedObstacle {
    match p {
        Primitive::Sphere(s) => PackedObstacle { kind: [0; 4], a: v4(&s.center, s.radius), ..Default::default() },
        Primitive::Capsule(c) => {
            PackedObstacle { kind: [1, 0, 0, 0], a: v4(&c.a, c.radius), b: v4(&c.b, 0.0), ..Default::default() }
        }
        Primitive::Box(b) => {
            let (c, _) = pack_transform(&Transform::new(b.rot, b.center));
            PackedObstacle { kind: [2, 0, 0, 0], a: v4(&b.center, 0.0), b: v4(&b.half_extents, 0.0), c }
        }
        Primitive::HalfSpace(h) => {
            PackedObstacle { kind: [3, 0, 0, 0], a: v4(&h.normal, h.offset), ..Default::default() }
        }
    }
}

/// Loop iterations (of every loop) one `solve` dispatch may spend per seed,
/// well inside the budget after which Mesa's llvmpipe ends a shader's loops
/// (measured: about 26000 on this machine's lavapipe).
const LOOP_BUDGET: usize = 12_000;

/// Iterations per dispatch of the shader's `solve`: as many as fit
/// [`LOOP_BUDGET`] (about 300 loop iterations per solver iteration, plus two
/// distance evaluations per sphere-obstacle pair), at least 1.
pub(crate) fn iterations_per_dispatch(max_iterations: u32, n_spheres: usize, n_obstacles: usize) -> u32 {
    let per_iteration = 300 + 2 * n_spheres * n_obstacles;
    ((LOOP_BUDGET / per_iteration) as u32).clamp(1, max_iterations.max(1))
}

pub(crate) fn params(
    cfg: &BatchIkConfig,
    n_problems: usize,
    n_seeds: usize,
    dof: usize,
    n_spheres: usize,
    n_obstacles: usize,
) -> Params {
    Params {
        n_problems: n_problems as u32,
        n_seeds: n_seeds as u32,
        dof: dof as u32,
        max_iters: cfg.max_iterations,
        tol_p: cfg.tol_position_m,
        tol_r: cfg.tol_rotation_rad,
        lambda0: cfg.lambda_initial,
        lambda_min: cfg.lambda_min,
        lambda_max: cfg.lambda_max,
        lambda_up: cfg.lambda_up,
        lambda_down: cfg.lambda_down,
        max_step: cfg.max_step_rad,
        n_spheres: n_spheres as u32,
        n_obstacles: n_obstacles as u32,
        w_posture: cfg.w_posture,
        w_collision: cfg.w_collision,
        d_safe: cfg.collision_margin_m + cfg.collision_activation_m,
        margin: cfg.collision_margin_m,
        chunk: iterations_per_dispatch(cfg.max_iterations, n_spheres, n_obstacles),
        posture_decay: cfg.posture_decay,
    }
}

fn pack_config(q: &JointVector) -> PackedConfig {
    let mut p = PackedConfig::default();
    for (o, v) in p.q.iter_mut().zip(q) {
        *o = *v as f32;
    }
    p
}

/// A batch ready for either backend: targets, seeds and references packed in
/// `f32`. Built once by [`prepare_batch`]; both backends read the same one.
#[derive(Clone, Debug)]
pub struct PreparedBatch {
    n_problems: usize,
    n_seeds: usize,
    dof: usize,
    targets: Vec<PackedTarget>,
    seeds: Vec<PackedConfig>,
    refs: Vec<PackedConfig>,
    obstacles: [PackedObstacle; MAX_OBSTACLES],
    n_obstacles: usize,
}

impl PreparedBatch {
    /// Target poses in the batch.
    pub fn problems(&self) -> usize {
        self.n_problems
    }
    /// Seeds per problem.
    pub fn seeds_per_problem(&self) -> usize {
        self.n_seeds
    }
    /// Seed `k` of problem `p` as the backends receive it (`f32`, before clamping).
    pub fn seed(&self, p: usize, k: usize) -> [f32; MAX_JOINTS] {
        self.seeds[p * self.n_seeds + k].q
    }

    /// Obstacles the whole batch avoids (the collision residual); a fresh
    /// batch has none. Errors when the buffer is not in the world frame
    /// (the robot's base frame). The solver then needs a model with
    /// collision spheres. Not real-time; O(obstacles).
    pub fn with_obstacles(mut self, obstacles: &ObstacleBuffer) -> Result<Self, GpuIkError> {
        if obstacles.frame != FrameId::World {
            return Err(GpuIkError::BadConfig(format!(
                "obstacles: frame {:?}, the batched solver needs them in the world (base) frame",
                obstacles.frame
            )));
        }
        self.obstacles = [PackedObstacle::default(); MAX_OBSTACLES];
        for (o, ob) in self.obstacles.iter_mut().zip(obstacles.as_slice()) {
            *o = pack_primitive(&ob.primitive);
        }
        self.n_obstacles = obstacles.len();
        Ok(self)
    }

    /// Obstacles in the batch.
    pub fn obstacle_count(&self) -> usize {
        self.n_obstacles
    }
}

/// The seed generator of problem `p` of a batch with RNG seed `rng_seed`:
/// each problem has its own stream, so a problem's seeds do not depend on the
/// rest of the batch. O(1), no allocation.
pub fn problem_rng(rng_seed: u64, p: usize) -> SeedRng {
    SeedRng::new(rng_seed.wrapping_mul(0x0000_0100_0000_01B3).wrapping_add(p as u64))
}

/// Validate `problems` and draw `seeds_per_problem` seeds for each (seed 0 is
/// the problem's own seed when it has one; the rest, uniform within the joint
/// limits, from [`problem_rng`]). Not real-time; allocates the packed arrays.
pub fn prepare_batch(
    model: &RobotModel,
    problems: &[IkProblem],
    seeds_per_problem: usize,
    rng_seed: u64,
) -> Result<PreparedBatch, GpuIkError> {
    prepare_batch_from(model, problems, seeds_per_problem, rng_seed, 0)
}

/// [`prepare_batch`] for a chunk of a longer list whose first problem is
/// number `first_index` of that list: each problem draws its seeds from
/// [`problem_rng`] of its index in the whole list, so chunking does not change
/// them, and error indices count in the whole list.
pub fn prepare_batch_from(
    model: &RobotModel,
    problems: &[IkProblem],
    seeds_per_problem: usize,
    rng_seed: u64,
    first_index: usize,
) -> Result<PreparedBatch, GpuIkError> {
    if problems.is_empty() {
        return Err(GpuIkError::BadConfig("the batch has no problems".into()));
    }
    if seeds_per_problem == 0 {
        return Err(GpuIkError::BadConfig("seeds per problem must be > 0".into()));
    }
    let dof = model.dof();
    let mut targets = Vec::with_capacity(problems.len());
    let mut seeds = Vec::with_capacity(problems.len() * seeds_per_problem);
    let mut refs = Vec::with_capacity(problems.len());
    for (i, pr) in problems.iter().enumerate() {
        let p = first_index + i;
        if !pr.target.is_finite() {
            return Err(GpuIkError::BadProblem { index: p, reason: "target pose has a NaN or infinite entry".into() });
        }
        let r = &pr.target.rot;
        if ((r.transpose() * r) - rt_core::math::Mat3::identity()).abs().max() > 1e-6 {
            return Err(GpuIkError::BadProblem { index: p, reason: "target rotation is not orthonormal".into() });
        }
        if !pr.reference[..dof].iter().all(|v| v.is_finite()) {
            return Err(GpuIkError::BadProblem { index: p, reason: "reference configuration is not finite".into() });
        }
        let (c, pos) = pack_transform(&pr.target);
        targets.push(PackedTarget { c, pos });
        refs.push(pack_config(&pr.reference));
        let mut rng = problem_rng(rng_seed, p);
        for k in 0..seeds_per_problem {
            let q = match (k, &pr.seed) {
                (0, Some(s)) => {
                    if !s[..dof].iter().all(|v| v.is_finite()) {
                        return Err(GpuIkError::BadProblem { index: p, reason: "seed is not finite".into() });
                    }
                    *s
                }
                _ => rng.config(model),
            };
            seeds.push(pack_config(&q));
        }
    }
    Ok(PreparedBatch {
        n_problems: problems.len(),
        n_seeds: seeds_per_problem,
        dof,
        targets,
        seeds,
        refs,
        obstacles: [PackedObstacle::default(); MAX_OBSTACLES],
        n_obstacles: 0,
    })
}

/// The outcome of one seed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SeedOutcome {
    /// Final configuration (`f32`; entries past the DoF are the seed's).
    pub q: [f32; MAX_JOINTS],
    /// Final position error, metres (`f32`, as the solver saw it).
    pub position_error_m: f32,
    /// Final rotation error, radians (`f32`, as the solver saw it).
    pub rotation_error_rad: f32,
    /// Iterations run.
    pub iterations: u32,
    /// Within the convergence tolerances and clear of the obstacles by the margin.
    pub converged: bool,
    /// Smallest sphere-obstacle distance at `q` (`f32`, metres); `f32::INFINITY`
    /// when the batch has no obstacles (or the model no spheres).
    pub clearance_m: f32,
}

fn clearance_of(ext: f32) -> f32 {
    if ext >= 1e29 {
        f32::INFINITY
    } else {
        ext
    }
}

impl SeedOutcome {
    fn from_packed(r: &PackedSeedResult) -> Self {
        Self {
            q: r.q,
            position_error_m: r.err[0],
            rotation_error_rad: r.err[1],
            iterations: r.err[2] as u32,
            converged: r.err[3] > 0.5,
            clearance_m: clearance_of(r.ext[0]),
        }
    }
}

/// The chosen answer of one problem.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatchAnswer {
    /// The chosen seed's final configuration (`f32` widened; past the DoF 0).
    pub q: JointVector,
    /// Which seed (0-based) was chosen.
    pub seed_index: u32,
    /// Whether the chosen seed converged (in `f32`).
    pub converged: bool,
    /// How many of the problem's seeds converged.
    pub converged_seeds: u32,
    /// Iterations of all the problem's seeds together.
    pub total_iterations: u32,
    /// The chosen seed's position error in `f32`, metres.
    pub position_error_m_f32: f32,
    /// The chosen seed's rotation error in `f32`, radians.
    pub rotation_error_rad_f32: f32,
    /// The chosen seed's clearance in `f32`, metres (`f32::INFINITY` without obstacles).
    pub min_clearance_m_f32: f32,
}

impl BatchAnswer {
    pub(crate) fn from_packed(b: &PackedBest, dof: usize) -> Self {
        let mut q = [0.0; MAX_JOINTS];
        for i in 0..dof {
            q[i] = b.q[i] as f64;
        }
        Self {
            q,
            seed_index: b.info[0],
            converged: b.info[1] != 0,
            converged_seeds: b.info[2],
            total_iterations: b.info[3],
            position_error_m_f32: b.err[0],
            rotation_error_rad_f32: b.err[1],
            min_clearance_m_f32: clearance_of(b.ext[0]),
        }
    }
}

/// The seed choice rule (see the module docs), over one problem's seed
/// outcomes in seed order. The shader's `choose` is its transcription.
/// O(seeds x dof); allocates a packed copy of `outcomes`. Panics when
/// `outcomes` is empty.
pub fn choose_best(
    outcomes: &[SeedOutcome],
    reference: &[f32; MAX_JOINTS],
    dof: usize,
    cfg: &BatchIkConfig,
) -> BatchAnswer {
    let packed: Vec<PackedSeedResult> = outcomes
        .iter()
        .map(|o| PackedSeedResult {
            q: o.q,
            err: [o.position_error_m, o.rotation_error_rad, o.iterations as f32, if o.converged { 1.0 } else { 0.0 }],
            ext: [o.clearance_m.min(1e30), 0.0, 0.0, 0.0],
        })
        .collect();
    let p = params(cfg, 1, outcomes.len(), dof, 0, 0);
    BatchAnswer::from_packed(&cpu::choose(&p, &packed, reference), dof)
}

/// An answer checked in `f64` with rt-core's forward kinematics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Verified {
    /// `|p - p_t|`, metres.
    pub position_error_m: f64,
    /// `|log(R R_t^T)|`, radians.
    pub rotation_error_rad: f64,
    /// Every joint within the model's (published) position limits.
    pub within_limits: bool,
    /// Smallest signed distance (metres, rt-core's `f64` geometry) between a
    /// robot collision sphere on a moving frame and an obstacle (the table
    /// half-space not against frame 1), the pairs the solver measures;
    /// `f64::INFINITY` without obstacles or spheres.
    pub min_clearance_m: f64,
    /// The success criteria of `teleop ik`: within [`crate::SUCCESS_POSITION_M`]
    /// and [`crate::SUCCESS_ROTATION_RAD`], within limits, and
    /// (with obstacles) `min_clearance_m >= margin_m` of [`verify_with_obstacles`].
    pub success: bool,
}

/// Check `q` against `target` with `f64` forward kinematics, no obstacles.
/// O(dof), no allocation.
pub fn verify(model: &RobotModel, target: &Transform, q: &JointVector) -> Verified {
    verify_with_obstacles(model, target, q, &ObstacleBuffer::new(), 0.0)
}

/// [`verify`], plus the clearance from `obstacles` in `f64` (rt-core's
/// geometry): `success` also needs `min_clearance_m >= margin_m`. O(dof +
/// spheres x obstacles), no allocation.
pub fn verify_with_obstacles(
    model: &RobotModel,
    target: &Transform,
    q: &JointVector,
    obstacles: &ObstacleBuffer,
    margin_m: f64,
) -> Verified {
    let mut kin = Kinematics::new();
    forward_kinematics(model, q, &mut kin);
    let (ep, er) = pose_error(&kin.world_t_tip, target);
    let within_limits = model.joints().iter().zip(q).all(|(j, v)| *v >= j.limits.q_min && *v <= j.limits.q_max);
    let min_clearance_m = clearance(model, &kin, obstacles);
    let success = ep <= crate::SUCCESS_POSITION_M
        && er <= crate::SUCCESS_ROTATION_RAD
        && within_limits
        && min_clearance_m >= margin_m;
    Verified { position_error_m: ep, rotation_error_rad: er, within_limits, min_clearance_m, success }
}

/// The smallest sphere-obstacle distance at the frames of `kin`, over the
/// pairs the batched solver measures. O(spheres x obstacles), no allocation.
pub fn clearance(model: &RobotModel, kin: &Kinematics, obstacles: &ObstacleBuffer) -> f64 {
    let mut centres = [rt_core::math::Vec3::zeros(); MAX_SPHERES];
    sphere_centers(model, kin, &mut centres);
    let mut best = f64::INFINITY;
    for (s, c) in model.spheres().iter().zip(&centres) {
        if s.frame == 0 || s.frame as usize > model.dof() {
            continue;
        }
        for o in obstacles.as_slice() {
            if matches!(o.primitive, Primitive::HalfSpace(_)) && s.frame <= 1 {
                continue;
            }
            best = best.min(o.primitive.distance_to_sphere(c, s.radius).distance);
        }
    }
    best
}

/// Which backend to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendChoice {
    /// wgpu when an adapter (including a software one such as lavapipe) is found, else the CPU fallback.
    Auto,
    /// wgpu only; failing when no adapter is found.
    Gpu,
    /// The CPU fallback only.
    Cpu,
}

impl BackendChoice {
    /// `flag` when given, else [`BACKEND_ENV`] when set, else `Auto`. Errors
    /// name the variable and its value.
    pub fn resolve(flag: Option<BackendChoice>) -> Result<BackendChoice, GpuIkError> {
        if let Some(f) = flag {
            return Ok(f);
        }
        match std::env::var(BACKEND_ENV) {
            Err(_) => Ok(BackendChoice::Auto),
            Ok(v) => match v.trim().to_ascii_lowercase().as_str() {
                "" | "auto" => Ok(BackendChoice::Auto),
                "gpu" => Ok(BackendChoice::Gpu),
                "cpu" => Ok(BackendChoice::Cpu),
                _ => Err(GpuIkError::BadConfig(format!("{BACKEND_ENV}='{v}': expected gpu, cpu or auto"))),
            },
        }
    }
}

/// Which backend a solver runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendKind {
    /// wgpu.
    Gpu,
    /// The CPU fallback.
    Cpu,
}

impl BackendKind {
    /// `"gpu"` or `"cpu"`.
    pub fn as_str(self) -> &'static str {
        match self {
            BackendKind::Gpu => "gpu",
            BackendKind::Cpu => "cpu",
        }
    }
}

/// A batched IK solver on either backend, created once and reused across
/// batches. Not real-time: creation may take seconds (adapter discovery,
/// shader compilation) and allocates; each [`BatchIk::solve`] blocks until
/// the batch is done and allocates its result vector.
#[allow(clippy::large_enum_variant)]
pub enum BatchIk {
    /// wgpu.
    Gpu(GpuIk),
    /// The CPU fallback.
    Cpu(CpuIk),
}

impl BatchIk {
    /// Create the solver for `model`. With `Auto`, a GPU failure is logged to
    /// stderr (one line saying why and that the CPU fallback is used) and the
    /// CPU fallback returned; with `Gpu` it is an error. With `Auto`, a GPU
    /// failure during a later [`BatchIk::solve`] also falls back (see there).
    pub fn new(
        model: &RobotModel,
        cfg: BatchIkConfig,
        capacity: Capacity,
        choice: BackendChoice,
    ) -> Result<Self, GpuIkError> {
        match choice {
            BackendChoice::Cpu => Ok(BatchIk::Cpu(CpuIk::new(model, cfg, capacity)?)),
            BackendChoice::Gpu => Ok(BatchIk::Gpu(GpuIk::new(model, cfg, capacity)?)),
            BackendChoice::Auto => match GpuIk::new(model, cfg, capacity) {
                Ok(mut g) => {
                    g.auto_fallback = true;
                    Ok(BatchIk::Gpu(g))
                }
                Err(e @ (GpuIkError::BadConfig(_) | GpuIkError::DofMismatch { .. })) => Err(e),
                Err(e) => {
                    eprintln!("teleop: gpu-ik: {e}; using the CPU fallback");
                    let mut c = CpuIk::new(model, cfg, capacity)?;
                    c.fallback_reason = Some(e.to_string());
                    Ok(BatchIk::Cpu(c))
                }
            },
        }
    }

    /// Which backend this is.
    pub fn kind(&self) -> BackendKind {
        match self {
            BatchIk::Gpu(_) => BackendKind::Gpu,
            BatchIk::Cpu(_) => BackendKind::Cpu,
        }
    }

    /// A description of the device: the adapter's name, driver and type, or
    /// the CPU fallback's thread count.
    pub fn adapter(&self) -> String {
        match self {
            BatchIk::Gpu(g) => g.adapter_description(),
            BatchIk::Cpu(c) => format!("cpu fallback ({} threads)", c.threads()),
        }
    }

    /// The buffers' capacity.
    pub fn capacity(&self) -> Capacity {
        match self {
            BatchIk::Gpu(g) => g.capacity(),
            BatchIk::Cpu(c) => c.capacity(),
        }
    }

    /// Why this solver runs on the CPU although `auto` was asked for (no
    /// adapter at creation, or a GPU failure during a batch); `None` on the
    /// GPU or when the CPU was chosen.
    pub fn fallback_reason(&self) -> Option<&str> {
        match self {
            BatchIk::Gpu(_) => None,
            BatchIk::Cpu(c) => c.fallback_reason.as_deref(),
        }
    }

    /// Solve a batch: one answer per problem, in order. Blocks; allocates the result.
    ///
    /// Created with `Auto`: when the GPU fails during the batch (device lost,
    /// validation error, mapping failure: [`GpuIkError::Device`]), one line
    /// goes to stderr, the solver replaces itself with the CPU fallback
    /// (same model, configuration and capacity; the GPU is not retried: it
    /// keeps using the CPU, [`BatchIk::kind`] then says `Cpu` and
    /// [`BatchIk::fallback_reason`] why) and re-runs the batch there.
    pub fn solve(&mut self, batch: &PreparedBatch) -> Result<Vec<BatchAnswer>, GpuIkError> {
        match self {
            BatchIk::Gpu(g) => match g.solve(batch) {
                Err(GpuIkError::Device(m)) if g.auto_fallback => {
                    let reason = GpuIkError::Device(m).to_string();
                    eprintln!("teleop: gpu-ik: {reason}; re-running the batch on the CPU fallback, used from now on");
                    let c = g.cpu_fallback(reason)?;
                    *self = BatchIk::Cpu(c);
                    self.solve(batch)
                }
                r => r,
            },
            BatchIk::Cpu(c) => c.solve(batch),
        }
    }
}

pub(crate) fn check_batch(
    batch: &PreparedBatch,
    capacity: Capacity,
    dof: usize,
    n_spheres: usize,
) -> Result<(), GpuIkError> {
    if batch.dof != dof {
        return Err(GpuIkError::DofMismatch { solver: dof, batch: batch.dof });
    }
    if batch.n_obstacles > 0 && n_spheres == 0 {
        return Err(GpuIkError::BadConfig(format!(
            "the batch has {} obstacles but the solver's robot model has no collision spheres \
             (load the model with its spheres)",
            batch.n_obstacles
        )));
    }
    if batch.n_problems > capacity.max_problems {
        return Err(GpuIkError::TooManyProblems { problems: batch.n_problems, capacity: capacity.max_problems });
    }
    if batch.n_seeds > capacity.max_seeds {
        return Err(GpuIkError::TooManySeeds { seeds: batch.n_seeds, capacity: capacity.max_seeds });
    }
    Ok(())
}

/// Test hook: the CPU fallback's `f32` `sphere_distance` (the shader's
/// transcription) for every (query sphere, primitive) pair, query-major:
/// `(signed distance, unit gradient)`. Not real-time; allocates.
#[doc(hidden)]
pub fn probe_distances_cpu(queries: &[(rt_core::math::Vec3, f64)], primitives: &[Primitive]) -> Vec<(f32, [f32; 3])> {
    let packed: Vec<PackedObstacle> = primitives.iter().map(pack_primitive).collect();
    let mut out = Vec::with_capacity(queries.len() * packed.len());
    for (c, r) in queries {
        for o in &packed {
            let (d, g) = cpu::sphere_distance([c.x as f32, c.y as f32, c.z as f32], *r as f32, o);
            out.push((d, g));
        }
    }
    out
}
