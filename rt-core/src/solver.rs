//! The per-cycle optimizer: damped Gauss-Newton / Levenberg-Marquardt over
//! the joints with seven weighted cost terms, hard box constraints and
//! collision constraints, within an iteration and a time budget.
//!
//! # Formulation
//! The solver keeps a *desired configuration* `q_sol`, warm-started from the
//! previous cycle, which the command shaper ([`crate::shaping`]) then follows
//! within the robot's limits. Each iteration linearises the costs at the
//! current iterate and solves a small QP for the step `dq`
//! ([`crate::qp`]):
//!
//! | term | residual | active |
//! |---|---|---|
//! | pose tracking | `sqrt(w_p) (p - p_t)`, `sqrt(w_r) log(R R_t^T)` | always |
//! | joint limits | `sqrt(w_l) (zone - dist_to_limit) / zone` | within `joint_limit_zone_rad` of a limit |
//! | velocity limits | `sqrt(w_v) (abs(q - q_cmd) / lookahead - f V)` | beyond fraction `f` of the planning velocity |
//! | posture | `sqrt(w_post) (q - q_rest)` | always (small weight) |
//! | smoothness | `sqrt(w_s) (q - 2 q_prev + q_prev2)` | always (per-cycle acceleration of `q_sol`) |
//! | manipulability | `sqrt(w_m) (1/m - 1/m_th)`, `m = sqrt(det(J J^T))` | below `m_th` |
//! | collision | `sqrt(w_c) (d_pen - d)` | `d` below `d_pen = d_hard + band + lead * closing speed`, at most `influence` |
//!
//! Hard constraints: joint position limits (inset by a margin) and the
//! per-cycle velocity bound `|q - q_cmd| <= V * lookahead` as a box; and, for
//! the closest sphere of each (link, obstacle) pair within the influence
//! distance, a velocity-damper row `d + grad_d . dq >= d - xi (d - d_hard)`
//! (or a bounded push-out when already inside `d_hard`). Collision is thus a
//! constraint, not only a penalty: the penalty shapes the approach, the rows
//! keep the clearance, and neither acts when nothing is near, so tracking is
//! exact when unobstructed. The penalty's band is narrow for a still
//! obstacle (`collision_penalty_band_m` above the hard margin) and grows
//! with an obstacle's closing speed (`collision_penalty_lead_s`), so a
//! pose near a table is tracked exactly and a moving obstacle is still
//! avoided early.
//!
//! # Real-time contract
//! [`Solver::step`] is wait-free and allocation-free; its work is bounded by
//! `max_iterations * (dof^2 + spheres + candidate pairs)` plus a bounded QP.
//! It checks the time budget between iterations and returns its best
//! box-feasible iterate when a budget ends, saying which; a cycle ends early
//! once an accepted step is negligible. The broad phase is reused across
//! cycles while the obstacles are unchanged and the box stays within its
//! extra reach.

use crate::geometry::Primitive;
use crate::horizon::HorizonConfig;
use crate::kinematics::{forward_kinematics, sphere_centers, tip_jacobian, Jacobian, Kinematics};
use crate::math::{so3_left_jacobian_inverse, so3_log, sqrt, Transform, Vec3};
use crate::model::{JointKind, JointVector, RobotModel, MAX_FRAMES, MAX_JOINTS, MAX_SPHERES};
use crate::obstacles::{ObstacleBuffer, MAX_OBSTACLES};
use crate::qp::{self, Duals, MatN, QpStatus, Row, VecN, MAX_ROWS};
use nalgebra::{Cholesky, Matrix6, Vector6};

/// Most (sphere, obstacle) candidate pairs kept by the broad phase per cycle.
pub const MAX_CANDIDATES: usize = 256;

/// Weights, margins and budgets of the optimizer. All lengths in metres,
/// angles in radians, times in seconds unless the name says otherwise.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, deny_unknown_fields))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SolverConfig {
    /// Position tracking weight (1/m^2).
    pub w_position: f64,
    /// Orientation tracking weight (1/rad^2).
    pub w_orientation: f64,
    /// Joint-limit barrier weight.
    pub w_joint_limit: f64,
    /// Width of the barrier zone inside each (inset) position limit.
    pub joint_limit_zone_rad: f64,
    /// Hard inset of the position limits used by the solver's box.
    pub joint_limit_margin_rad: f64,
    /// Velocity-limit weight.
    pub w_velocity: f64,
    /// Fraction of the planning velocity beyond which the velocity cost acts.
    pub velocity_soft_fraction: f64,
    /// Fraction of each joint's velocity limit the solver plans with.
    pub velocity_fraction: f64,
    /// How far ahead of the command `q_sol` may run: box `V * lookahead_s`.
    pub lookahead_s: f64,
    /// Posture regularisation weight.
    pub w_posture: f64,
    /// Rest posture (chain order).
    pub rest_q: JointVector,
    /// Smoothness weight (acceleration of the desired configuration).
    pub w_smoothness: f64,
    /// Damping of the desired configuration's velocity (`q - q_prev`): with
    /// smoothness (inertia) and posture (spring) alone, motion in the
    /// arm's null space would ring; this makes it settle.
    pub w_damping: f64,
    /// Manipulability weight.
    pub w_manipulability: f64,
    /// Manipulability below which the cost acts.
    pub manipulability_threshold: f64,
    /// Collision penalty weight (1/m^2).
    pub w_collision: f64,
    /// Clearance the controller keeps between robot spheres and obstacles.
    pub collision_margin_m: f64,
    /// Extra clearance the hard rows aim for (absorbs the shaper's lag).
    pub collision_buffer_m: f64,
    /// Distance within which a pair is constrained (the hard rows) and may
    /// be costed.
    pub collision_influence_m: f64,
    /// The penalty acts below `margin + buffer + band + lead * closing
    /// speed` (at most `collision_influence_m`): this band above the hard
    /// margin for a still obstacle, so a pose near a table or a wall, but
    /// clear of it, is tracked exactly.
    pub collision_penalty_band_m: f64,
    /// ... plus this many seconds of the obstacle's closing speed, so a
    /// moving obstacle is avoided early (seconds).
    pub collision_penalty_lead_s: f64,
    /// Velocity damper: the gap to the hard margin may shrink at most at this
    /// rate (1/s), i.e. `d' >= -rate * (d - d_hard)`.
    pub collision_damper_rate_per_s: f64,
    /// The control period the damper is discretised with, seconds.
    pub cycle_s: f64,
    /// Largest push-out per iteration when inside the hard margin.
    pub collision_push_max_m: f64,
    /// Levenberg-Marquardt initial damping.
    pub damping: f64,
    /// Iteration budget per cycle.
    pub max_iterations: u32,
    /// Time budget per cycle, nanoseconds (0 = none).
    pub time_budget_ns: u64,
    /// Hildreth sweep budget per QP.
    pub qp_sweeps: u32,
    /// Which optimizer runs each cycle: `single-step` (default: one
    /// configuration, this struct's weights) or `horizon` (a receding
    /// horizon of knots with the same weights, see [`crate::horizon`]).
    pub mode: SolverMode,
    /// The horizon mode's settings (read only when `mode` is `horizon`).
    pub horizon: HorizonConfig,
}

/// Which optimizer the controller runs each cycle.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "kebab-case"))]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SolverMode {
    /// One configuration per cycle ([`Solver::step`]).
    #[default]
    SingleStep,
    /// A receding horizon of knot configurations ([`crate::horizon::HorizonSolver::step`]).
    Horizon,
}

/// The Franka "ready" pose, used as the default rest posture.
pub const READY_Q: [f64; 7] = [
    0.0,
    -core::f64::consts::FRAC_PI_4,
    0.0,
    -3.0 * core::f64::consts::FRAC_PI_4,
    0.0,
    core::f64::consts::FRAC_PI_2,
    core::f64::consts::FRAC_PI_4,
];

impl Default for SolverConfig {
    fn default() -> Self {
        let mut rest_q = [0.0; MAX_JOINTS];
        rest_q[..7].copy_from_slice(&READY_Q);
        Self {
            w_position: 1.0e4,
            w_orientation: 2.5e3,
            w_joint_limit: 1.0e2,
            joint_limit_zone_rad: 0.15,
            joint_limit_margin_rad: 0.02,
            w_velocity: 1.0e2,
            velocity_soft_fraction: 0.8,
            velocity_fraction: 0.5,
            lookahead_s: 0.01,
            w_posture: 1.0e-2,
            rest_q,
            w_smoothness: 10.0,
            w_damping: 2.0,
            w_manipulability: 1.0e-4,
            manipulability_threshold: 0.03,
            w_collision: 1.0e2,
            collision_margin_m: 0.03,
            collision_buffer_m: 0.01,
            collision_influence_m: 0.15,
            collision_penalty_band_m: 0.02,
            collision_penalty_lead_s: 0.5,
            collision_damper_rate_per_s: 5.0,
            cycle_s: 0.001,
            collision_push_max_m: 0.005,
            damping: 1.0e-4,
            max_iterations: 3,
            time_budget_ns: 200_000,
            qp_sweeps: 60,
            mode: SolverMode::SingleStep,
            horizon: HorizonConfig::default(),
        }
    }
}

/// A configuration value out of range; names the field.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConfigError {
    /// The field (as in the configuration file, `solver.<field>`).
    pub field: &'static str,
    /// What it must satisfy.
    pub requirement: &'static str,
}

impl core::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "solver.{}: {}", self.field, self.requirement)
    }
}

impl SolverConfig {
    /// Check every field. Not real-time (called when configuration loads).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let checks: [(&'static str, bool, &'static str); 27] = [
            ("w_position", pos(self.w_position), "finite and > 0"),
            ("w_orientation", nonneg(self.w_orientation), "finite and >= 0"),
            ("w_joint_limit", nonneg(self.w_joint_limit), "finite and >= 0"),
            ("joint_limit_zone_rad", pos(self.joint_limit_zone_rad) && self.joint_limit_zone_rad < 1.0, "in (0, 1)"),
            (
                "joint_limit_margin_rad",
                nonneg(self.joint_limit_margin_rad) && self.joint_limit_margin_rad < 0.5,
                "in [0, 0.5)",
            ),
            ("w_velocity", nonneg(self.w_velocity), "finite and >= 0"),
            (
                "velocity_soft_fraction",
                pos(self.velocity_soft_fraction) && self.velocity_soft_fraction <= 1.0,
                "in (0, 1]",
            ),
            ("velocity_fraction", pos(self.velocity_fraction) && self.velocity_fraction <= 1.0, "in (0, 1]"),
            ("lookahead_s", pos(self.lookahead_s) && self.lookahead_s <= 1.0, "in (0, 1] s"),
            ("w_posture", nonneg(self.w_posture), "finite and >= 0"),
            ("rest_q", self.rest_q.iter().all(|v| v.is_finite()), "finite"),
            ("w_smoothness", nonneg(self.w_smoothness), "finite and >= 0"),
            ("w_damping", nonneg(self.w_damping), "finite and >= 0"),
            ("w_manipulability", nonneg(self.w_manipulability), "finite and >= 0"),
            ("manipulability_threshold", pos(self.manipulability_threshold), "finite and > 0"),
            ("w_collision", nonneg(self.w_collision), "finite and >= 0"),
            ("collision_margin_m", nonneg(self.collision_margin_m) && self.collision_margin_m < 0.5, "in [0, 0.5) m"),
            ("collision_buffer_m", nonneg(self.collision_buffer_m) && self.collision_buffer_m < 0.2, "in [0, 0.2) m"),
            (
                "collision_influence_m",
                self.collision_influence_m.is_finite()
                    && self.collision_influence_m > self.collision_margin_m + self.collision_buffer_m
                    && self.collision_influence_m < 1.0,
                "greater than collision_margin_m + collision_buffer_m and < 1 m",
            ),
            ("collision_penalty_band_m", nonneg(self.collision_penalty_band_m), "finite and >= 0"),
            ("collision_penalty_lead_s", nonneg(self.collision_penalty_lead_s), "finite and >= 0"),
            (
                "collision_damper_rate_per_s",
                pos(self.collision_damper_rate_per_s) && self.collision_damper_rate_per_s * self.cycle_s <= 1.0,
                "> 0 and at most 1 / cycle_s",
            ),
            ("cycle_s", pos(self.cycle_s) && self.cycle_s <= 0.1, "in (0, 0.1] s"),
            (
                "collision_push_max_m",
                pos(self.collision_push_max_m) && self.collision_push_max_m < 0.1,
                "in (0, 0.1) m",
            ),
            ("damping", pos(self.damping) && self.damping < 1.0, "in (0, 1)"),
            ("max_iterations", self.max_iterations >= 1 && self.max_iterations <= 1000, "in [1, 1000]"),
            ("qp_sweeps", self.qp_sweeps >= 1 && self.qp_sweeps <= 10_000, "in [1, 10000]"),
        ];
        for (field, ok, requirement) in checks {
            if !ok {
                return Err(ConfigError { field, requirement });
            }
        }
        self.horizon.validate()
    }
}

/// Where the collision penalty of a pair starts: `d_hard` plus
/// `collision_penalty_band_m` plus `collision_penalty_lead_s` times the
/// obstacle's closing speed (`closing_mps`, positive when it comes nearer),
/// at most `collision_influence_m`. Wait-free, O(1).
#[inline]
pub(crate) fn penalty_band(cfg: &SolverConfig, d_hard: f64, closing_mps: f64) -> f64 {
    (d_hard + cfg.collision_penalty_band_m + cfg.collision_penalty_lead_s * closing_mps.max(0.0))
        .min(cfg.collision_influence_m)
}

/// A monotonic clock for the time budget.
pub trait Clock {
    /// Nanoseconds since an arbitrary origin.
    fn now_ns(&self) -> u64;
}

/// A clock that never advances: no time budget (deterministic runs, tests).
pub struct NoClock;
impl Clock for NoClock {
    fn now_ns(&self) -> u64 {
        0
    }
}

/// How a solve ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SolveStatus {
    /// The step became negligible (or the IK tolerance was met).
    Converged,
    /// The iteration budget ended first; the best iterate is returned.
    IterationBudget,
    /// The time budget ended first; the best iterate is returned.
    TimeBudget,
    /// Costs or the step were not finite; the previous solution is kept.
    NonFinite,
}

/// What one solve did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SolveReport {
    /// How it ended.
    pub status: SolveStatus,
    /// Iterations run.
    pub iterations: u32,
    /// Weighted cost of the returned iterate.
    pub cost: f64,
    /// Tip position error of the returned iterate, metres.
    pub position_error_m: f64,
    /// Tip rotation error of the returned iterate, radians.
    pub rotation_error_rad: f64,
    /// Smallest sphere-obstacle signed distance among the candidates, metres
    /// (`+inf` when no obstacle is within the broad-phase range).
    pub min_clearance_m: f64,
    /// Collision rows in the last QP.
    pub active_rows: u32,
    /// Broad-phase candidates that did not fit [`MAX_CANDIDATES`].
    pub candidates_dropped: u32,
    /// Manipulability of the returned iterate.
    pub manipulability: f64,
}

impl SolveReport {
    const EMPTY: SolveReport = SolveReport {
        status: SolveStatus::NonFinite,
        iterations: 0,
        cost: f64::INFINITY,
        position_error_m: f64::INFINITY,
        rotation_error_rad: f64::INFINITY,
        min_clearance_m: f64::INFINITY,
        active_rows: 0,
        candidates_dropped: 0,
        manipulability: 0.0,
    };
}

/// Per-cycle input.
#[derive(Clone, Copy, Debug)]
pub struct StepInput<'a> {
    /// `world_T_tip` target.
    pub target: &'a Transform,
    /// The command that is about to go out (the shaper's last sample).
    pub q_cmd: &'a JointVector,
    /// That command's velocity (the shaper's backward difference), rad/s.
    /// Horizon mode bounds the plan's first-interval acceleration from it;
    /// single-step mode does not read it.
    pub v_cmd: &'a JointVector,
    /// Obstacles, world frame, validated.
    pub obstacles: &'a ObstacleBuffer,
    /// Speed scale from the supervisor in `[0, 1]` (scales the planning velocity).
    pub speed_scale: f64,
    /// Seconds to predict obstacles ahead along their velocity (0 = as measured).
    pub obstacle_lookahead_s: f64,
}

#[derive(Clone, Copy, Debug, Default)]
struct Candidate {
    sphere: u8,
    obstacle: u8,
    /// Distance at the cycle's first iterate (the warm start); NaN until computed.
    d0: f64,
    /// A lower bound on the distance at the broad phase's reference configuration.
    lb_ref: f64,
}

/// IK scales the joint-limit barrier by this: the hard box keeps the limits,
/// and a full-weight barrier would pull the tip off the target.
const IK_LIMIT_SCALE: f64 = 0.0;
/// IK scales the posture term by this (it would bias the answer).
const IK_POSTURE_SCALE: f64 = 0.0;

/// Largest joint step per IK iteration.
const IK_MAX_STEP_RAD: f64 = 0.4;
/// IK from a random start gives up after this many iterations (most starts
/// that converge do so well within it; the rest are stuck at joint limits).
const IK_STALL_ITERATIONS: u32 = 20;

/// A conservative bound on how far any robot point moves per unit of joint
/// motion (metres per radian): the arm's reach, as in the broad phase.
const MOTION_BOUND_M: f64 = 1.3;

/// A cycle stops once an accepted step moved no joint by more than this: the
/// iterations contract (each step a fraction of the last), so the rest of
/// the way is smaller still, and the next cycle continues from here.
const CYCLE_STEP_TOL_RAD: f64 = 2e-5;

/// A cycle also stops after an accepted, feasible step whose actual
/// decrease matched the Gauss-Newton model's prediction to this fraction:
/// the model is exact there, so the next step would be negligible.
const CYCLE_MODEL_TOL: f64 = 0.02;

/// Extra reach of the broad phase (metres), so that its candidates serve the
/// following cycles while the command moves less than this.
const BROAD_PHASE_SLACK_M: f64 = 0.05;

/// Row and column of each entry of a packed upper triangle of a 6 x 6 matrix.
const TRI_A: [usize; 21] = [0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 4, 4, 5];
const TRI_B: [usize; 21] = [0, 1, 2, 3, 4, 5, 1, 2, 3, 4, 5, 2, 3, 4, 5, 3, 4, 5, 4, 5, 5];

/// Which problem an iteration solves.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// The per-cycle problem (velocity box around the command, all costs).
    Cycle,
    /// Stand-alone IK (joint-limit box only, pose + limits + posture + collision).
    Ik,
}

/// Everything an evaluation at one iterate produces.
#[derive(Clone, Copy)]
struct Eval {
    cost: f64,
    violation: f64,
    h: MatN,
    g: VecN,
    rows: [Row; MAX_ROWS],
    row_dist: [f64; MAX_ROWS],
    row_key: [u16; MAX_ROWS],
    /// Each row's wrench `(u, p x u)` and the joints it acts through.
    row_w: [[f64; 6]; MAX_ROWS],
    row_frame: [u8; MAX_ROWS],
    n_rows: usize,
    pos_err: f64,
    rot_err: f64,
    min_dist: f64,
    manip: f64,
}

impl Eval {
    fn empty() -> Self {
        Self {
            cost: f64::INFINITY,
            violation: 0.0,
            h: MatN::zeros(),
            g: VecN::zeros(),
            rows: [Row { c: VecN::zeros(), d: 0.0 }; MAX_ROWS],
            row_dist: [0.0; MAX_ROWS],
            row_key: [0; MAX_ROWS],
            row_w: [[0.0; 6]; MAX_ROWS],
            row_frame: [0; MAX_ROWS],
            n_rows: 0,
            pos_err: f64::INFINITY,
            rot_err: f64::INFINITY,
            min_dist: f64::INFINITY,
            manip: 0.0,
        }
    }
    fn merit(&self) -> f64 {
        self.cost + 1.0e8 * self.violation
    }
}

/// The optimizer's state. A plain fixed-size value; construct once, then
/// call [`Solver::step`] every cycle.
#[derive(Clone)]
pub struct Solver {
    cfg: SolverConfig,
    q_sol: JointVector,
    q_prev: JointVector,
    q_prev2: JointVector,
    kin: Kinematics,
    jac: Jacobian,
    centres: [Vec3; MAX_SPHERES],
    frame_bound: [(Vec3, f64); MAX_FRAMES],
    candidates: [Candidate; MAX_CANDIDATES],
    n_candidates: usize,
    candidates_dropped: u32,
    /// The broad phase's reference configuration.
    q_ref: JointVector,
    /// The cycle's first iterate (where `Candidate::d0` is measured).
    q_first: JointVector,
    /// Sphere centres at `q_first`.
    centres_first: [Vec3; MAX_SPHERES],
    /// Sphere indices grouped by frame (ascending within a frame).
    frame_spheres: [u8; MAX_SPHERES],
    /// `frame_spheres[frame_start[f]..frame_start[f + 1]]` are frame `f`'s spheres.
    frame_start: [u8; MAX_FRAMES + 1],
    predicted: ObstacleBuffer,
    /// The per-cycle input `predicted` was made from, and its lookahead.
    obs_input: ObstacleBuffer,
    obs_dt: f64,
    /// `predicted` is the prediction of `obs_input` (else recompute).
    obs_valid: bool,
    /// The candidates cover every pair that can come within the influence
    /// distance while points stay within `bp_reach - influence` of `q_ref`.
    bp_valid: bool,
    bp_reach: [f64; MAX_FRAMES],
    /// `lever[f][j]`: how far any sphere centre of frame `f` moves per unit
    /// of joint `j` (metres per radian), from the link lengths.
    lever: [[f64; MAX_JOINTS]; MAX_FRAMES],
    /// The last per-cycle QP's multipliers, rows named by their (frame,
    /// obstacle) key: the next QP's warm start.
    duals: Duals,
    dual_keys: [u16; MAX_ROWS],
    n_duals: usize,
    /// The accepted iterate's and the trial's evaluations.
    evs: [Eval; 2],
    lambda: f64,
}

/// Bounding sphere (frame coordinates) of each frame's collision spheres.
pub(crate) fn frame_bounds(model: &RobotModel) -> [(Vec3, f64); MAX_FRAMES] {
    let mut out = [(Vec3::zeros(), -1.0); MAX_FRAMES];
    for f in 0..=model.dof() {
        let mut sum = Vec3::zeros();
        let mut n = 0.0;
        for s in model.spheres().iter().filter(|s| s.frame as usize == f) {
            sum += s.center_frame;
            n += 1.0;
        }
        if n == 0.0 {
            continue;
        }
        let c = sum / n;
        let mut r = 0.0f64;
        for s in model.spheres().iter().filter(|s| s.frame as usize == f) {
            r = r.max((s.center_frame - c).norm() + s.radius);
        }
        out[f] = (c, r);
    }
    out
}

/// `out[f][j]`: a bound on how far any sphere centre of frame `f` moves per
/// unit of joint `j < f`, whatever the configuration: the link offsets from
/// joint `j`'s axis to the frame plus the farthest sphere centre (prismatic
/// joints: 1, and their travel in between), at most [`MOTION_BOUND_M`].
pub(crate) fn lever_bounds(model: &RobotModel) -> [[f64; MAX_JOINTS]; MAX_FRAMES] {
    let n = model.dof();
    let joints = model.joints();
    let mut ext = [0.0f64; MAX_FRAMES];
    for s in model.spheres() {
        let f = s.frame as usize;
        if f < MAX_FRAMES {
            ext[f] = ext[f].max(s.center_frame.norm());
        }
    }
    let mut out = [[0.0; MAX_JOINTS]; MAX_FRAMES];
    for f in 1..=n {
        for j in 0..f {
            let l = if joints[j].kind == JointKind::Prismatic {
                1.0
            } else {
                let mut r = ext[f];
                for m in (j + 1)..f {
                    r += joints[m].origin.pos.norm();
                    if joints[m].kind == JointKind::Prismatic {
                        r += joints[m].limits.q_min.abs().max(joints[m].limits.q_max.abs());
                    }
                }
                r
            };
            // Not finite (e.g. an unbounded prismatic joint): the arm's reach.
            out[f][j] = if l.is_finite() { l.min(MOTION_BOUND_M) } else { MOTION_BOUND_M };
        }
    }
    out
}

/// Sphere indices grouped by frame, and where each frame's group starts.
pub(crate) fn frame_sphere_lists(model: &RobotModel) -> ([u8; MAX_SPHERES], [u8; MAX_FRAMES + 1]) {
    let mut list = [0u8; MAX_SPHERES];
    let mut start = [0u8; MAX_FRAMES + 1];
    let mut k = 0usize;
    for f in 0..MAX_FRAMES {
        start[f] = k as u8;
        for (si, s) in model.spheres().iter().enumerate() {
            if s.frame as usize == f && k < MAX_SPHERES {
                list[k] = si as u8;
                k += 1;
            }
        }
    }
    start[MAX_FRAMES] = k as u8;
    (list, start)
}

impl Solver {
    /// A solver for `model`, starting at `q_start`. Not real-time (called once).
    pub fn new(model: &RobotModel, cfg: SolverConfig, q_start: &JointVector) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let (frame_spheres, frame_start) = frame_sphere_lists(model);
        Ok(Self {
            cfg,
            q_sol: *q_start,
            q_prev: *q_start,
            q_prev2: *q_start,
            kin: Kinematics::new(),
            jac: Jacobian::zeros(),
            centres: [Vec3::zeros(); MAX_SPHERES],
            frame_bound: frame_bounds(model),
            candidates: [Candidate::default(); MAX_CANDIDATES],
            n_candidates: 0,
            candidates_dropped: 0,
            q_ref: *q_start,
            q_first: *q_start,
            centres_first: [Vec3::zeros(); MAX_SPHERES],
            frame_spheres,
            frame_start,
            predicted: ObstacleBuffer::new(),
            obs_input: ObstacleBuffer::new(),
            obs_dt: 0.0,
            obs_valid: false,
            bp_valid: false,
            bp_reach: [0.0; MAX_FRAMES],
            lever: lever_bounds(model),
            duals: Duals::ZERO,
            dual_keys: [0; MAX_ROWS],
            n_duals: 0,
            evs: [Eval::empty(); 2],
            lambda: cfg.damping,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SolverConfig {
        &self.cfg
    }

    /// The current desired configuration.
    pub fn solution(&self) -> &JointVector {
        &self.q_sol
    }

    /// Change the posture term's rest configuration and weight (e.g. towards
    /// the safe posture). Non-finite or negative values are ignored. Wait-free, O(dof).
    pub fn set_posture(&mut self, rest_q: &JointVector, w_posture: f64) {
        if rest_q.iter().all(|v| v.is_finite()) && w_posture.is_finite() && w_posture >= 0.0 {
            self.cfg.rest_q = *rest_q;
            self.cfg.w_posture = w_posture;
        }
    }

    /// Restart the warm start at `q` (e.g. the measured position). Wait-free.
    pub fn reset(&mut self, q: &JointVector) {
        self.q_sol = *q;
        self.q_prev = *q;
        self.q_prev2 = *q;
        self.lambda = self.cfg.damping;
    }

    /// Blend a suggestion (e.g. from batched IK) into the warm start.
    /// `alpha` in `[0, 1]`; non-finite suggestions are ignored. Wait-free.
    pub fn blend_warm_start(&mut self, q: &JointVector, alpha: f64) {
        if !(0.0..=1.0).contains(&alpha) || !q.iter().all(|v| v.is_finite()) {
            return;
        }
        for i in 0..MAX_JOINTS {
            self.q_sol[i] += alpha * (q[i] - self.q_sol[i]);
        }
    }

    /// One control cycle: a few iterations from the warm start towards the
    /// target, returning the desired configuration. Wait-free, bounded, no
    /// allocation. On [`SolveStatus::NonFinite`] the previous solution is kept.
    pub fn step(&mut self, model: &RobotModel, input: &StepInput<'_>, clock: &dyn Clock) -> (JointVector, SolveReport) {
        let t0 = clock.now_ns();
        let (lb, ub) = self.cycle_box(model, input);
        let changed = self.predict_obstacles(input);
        // The broad phase is kept while the obstacles are the same and this
        // cycle's box stays within the margin it was made with.
        if changed || !self.bp_valid || !self.box_covered(model, &lb, &ub) {
            self.broad_phase(model, input.q_cmd, &lb, &ub, BROAD_PHASE_SLACK_M);
            self.bp_valid = self.candidates_dropped == 0;
            if !self.bp_valid {
                // Too many pairs with the margin: this cycle's box alone.
                self.broad_phase(model, input.q_cmd, &lb, &ub, 0.0);
            }
        } else {
            for c in self.candidates[..self.n_candidates].iter_mut() {
                c.d0 = f64::NAN;
            }
        }
        let mut report = self.iterate(
            model,
            input.target,
            Mode::Cycle,
            &lb,
            &ub,
            input.q_cmd,
            clock,
            t0,
            self.cfg.max_iterations,
            0.0,
            0.0,
            0,
        );
        if report.status == SolveStatus::NonFinite {
            self.q_sol = self.q_prev;
            report.iterations = report.iterations.max(1);
        } else {
            self.q_prev2 = self.q_prev;
            self.q_prev = self.q_sol;
        }
        (self.q_sol, report)
    }

    /// Stand-alone IK from `seed` (joint-limit box, pose + limits + posture +
    /// collision), until the tip is within `tol_position_m` and
    /// `tol_rotation_rad` or `max_iterations` pass. Wait-free, bounded, no
    /// allocation. The solver's warm start is left at the result.
    #[allow(clippy::too_many_arguments)]
    pub fn solve_ik(
        &mut self,
        model: &RobotModel,
        target: &Transform,
        seed: &JointVector,
        obstacles: &ObstacleBuffer,
        max_iterations: u32,
        tol_position_m: f64,
        tol_rotation_rad: f64,
    ) -> (JointVector, SolveReport) {
        self.solve_ik_inner(model, target, seed, obstacles, max_iterations, tol_position_m, tol_rotation_rad, 0)
    }

    /// [`Solver::solve_ik`], giving up after `stall_after` iterations (0 = never).
    #[allow(clippy::too_many_arguments)]
    fn solve_ik_inner(
        &mut self,
        model: &RobotModel,
        target: &Transform,
        seed: &JointVector,
        obstacles: &ObstacleBuffer,
        max_iterations: u32,
        tol_position_m: f64,
        tol_rotation_rad: f64,
        stall_after: u32,
    ) -> (JointVector, SolveReport) {
        let mut lb = VecN::zeros();
        let mut ub = VecN::zeros();
        let m = self.cfg.joint_limit_margin_rad;
        for (i, j) in model.joints().iter().enumerate() {
            lb[i] = (j.limits.q_min + m).max(-1e3);
            ub[i] = (j.limits.q_max - m).min(1e3);
        }
        self.q_sol = *seed;
        for i in 0..model.dof() {
            self.q_sol[i] = self.q_sol[i].clamp(lb[i], ub[i]);
        }
        self.q_prev = self.q_sol;
        self.q_prev2 = self.q_sol;
        self.lambda = self.cfg.damping;
        self.predicted = *obstacles;
        self.obs_valid = false;
        self.bp_valid = false;
        // The whole joint range is reachable: box-wide broad phase.
        let q = self.q_sol;
        self.broad_phase(model, &q, &lb, &ub, 0.0);
        let report = self.iterate(
            model,
            target,
            Mode::Ik,
            &lb,
            &ub,
            &q,
            &NoClock,
            0,
            max_iterations,
            tol_position_m,
            tol_rotation_rad,
            stall_after,
        );
        (self.q_sol, report)
    }

    /// The per-cycle box: inset position limits intersected with the
    /// velocity bound around the command.
    fn cycle_box(&self, model: &RobotModel, input: &StepInput<'_>) -> (VecN, VecN) {
        cycle_box(&self.cfg, model, input.q_cmd, input.speed_scale)
    }

    /// Move obstacles along their velocity by the lookahead (prediction),
    /// unless they and the lookahead are as last cycle. Returns whether the
    /// prediction changed.
    fn predict_obstacles(&mut self, input: &StepInput<'_>) -> bool {
        let dt = input.obstacle_lookahead_s;
        if self.obs_valid
            && self.obs_dt.to_bits() == dt.to_bits()
            && self.obs_input.frame == input.obstacles.frame
            && self.obs_input.same_obstacles(input.obstacles)
        {
            return false;
        }
        self.obs_input = *input.obstacles;
        self.obs_dt = dt;
        self.obs_valid = true;
        self.predicted = *input.obstacles;
        if dt > 0.0 && dt.is_finite() {
            self.predicted.translate_by_velocity(dt);
        }
        true
    }

    /// For each frame, how far from `q_ref` its sphere centres may move
    /// anywhere inside the box (joint excursions times lever bounds, at most
    /// 2 m), plus the influence distance.
    fn box_reach(&self, model: &RobotModel, q_ref: &JointVector, lb: &VecN, ub: &VecN) -> [f64; MAX_FRAMES] {
        let mut excursion = [0.0; MAX_JOINTS];
        for i in 0..model.dof() {
            excursion[i] = (ub[i] - q_ref[i]).abs().max((q_ref[i] - lb[i]).abs());
        }
        let mut out = [0.0; MAX_FRAMES];
        for f in 0..=model.dof() {
            let mut m = 0.0;
            for j in 0..f {
                m += self.lever[f][j] * excursion[j];
            }
            out[f] = m.min(2.0) + self.cfg.collision_influence_m;
        }
        out
    }

    /// Whether the candidates (made around `q_ref`) cover this box.
    fn box_covered(&self, model: &RobotModel, lb: &VecN, ub: &VecN) -> bool {
        let need = self.box_reach(model, &self.q_ref, lb, ub);
        (0..=model.dof()).all(|f| need[f] <= self.bp_reach[f])
    }

    /// Collect (sphere, obstacle) pairs that could come within the influence
    /// distance anywhere inside the box this cycle, or with points up to
    /// `slack` farther away.
    fn broad_phase(&mut self, model: &RobotModel, q_ref: &JointVector, lb: &VecN, ub: &VecN, slack: f64) {
        self.n_candidates = 0;
        self.candidates_dropped = 0;
        let mut reach = self.box_reach(model, q_ref, lb, ub);
        for r in reach.iter_mut() {
            *r += slack;
        }
        self.bp_reach = reach;
        self.q_ref = *q_ref;
        let obstacles = self.predicted.as_slice();
        if obstacles.is_empty() || model.spheres().is_empty() {
            return;
        }
        forward_kinematics(model, q_ref, &mut self.kin);
        sphere_centers(model, &self.kin, &mut self.centres);
        let mut obs_bounds = [(Vec3::zeros(), -1.0f64); MAX_OBSTACLES];
        for (k, o) in obstacles.iter().enumerate() {
            if let Some(b) = o.primitive.bounding_sphere() {
                obs_bounds[k] = b;
            }
        }
        let spheres = model.spheres();
        let reach2 = |gap_centre: f64| gap_centre * gap_centre;
        for f in 1..=model.dof() {
            let reach = reach[f];
            let (c_local, r_frame) = self.frame_bound[f];
            if r_frame < 0.0 {
                continue;
            }
            let c_frame = self.kin.world_t_frame[f].transform_point(&c_local);
            let group = &self.frame_spheres[self.frame_start[f] as usize..self.frame_start[f + 1] as usize];
            for (k, o) in obstacles.iter().enumerate() {
                let (oc, or) = obs_bounds[k];
                let is_half = matches!(o.primitive, Primitive::HalfSpace(_));
                if is_half {
                    // The table half-space never constrains the first moving link.
                    if f <= 1 {
                        continue;
                    }
                } else if (oc - c_frame).norm_squared() > reach2(reach + or + r_frame) {
                    continue;
                }
                for &si in group {
                    let si = si as usize;
                    let s = &spheres[si];
                    let lb = if is_half {
                        o.primitive.distance_to_sphere(&self.centres[si], s.radius).distance
                    } else {
                        let lim = reach + or + s.radius;
                        let d2 = (oc - self.centres[si]).norm_squared();
                        if d2 > lim * lim {
                            continue;
                        }
                        sqrt(d2) - or - s.radius
                    };
                    if lb <= reach {
                        if self.n_candidates < MAX_CANDIDATES {
                            self.candidates[self.n_candidates] =
                                Candidate { sphere: si as u8, obstacle: k as u8, d0: f64::NAN, lb_ref: lb };
                            self.n_candidates += 1;
                        } else {
                            self.candidates_dropped += 1;
                        }
                    }
                }
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn iterate(
        &mut self,
        model: &RobotModel,
        target: &Transform,
        mode: Mode,
        lb: &VecN,
        ub: &VecN,
        q_cmd: &JointVector,
        clock: &dyn Clock,
        t0: u64,
        max_iterations: u32,
        tol_p: f64,
        tol_r: f64,
        stall_after: u32,
    ) -> SolveReport {
        let mut report = SolveReport::EMPTY;
        // Warm start clamped into the box.
        for i in 0..model.dof() {
            self.q_sol[i] = self.q_sol[i].clamp(lb[i], ub[i]);
        }
        let q0 = self.q_sol;
        // `cur` holds the evaluation of the accepted iterate, the other the trial.
        let mut cur = 0;
        self.evaluate(model, target, mode, &q0, q_cmd, true, cur);
        if !self.evs[cur].cost.is_finite() {
            return report;
        }
        let converged =
            |ev: &Eval| mode == Mode::Ik && ev.pos_err <= tol_p && ev.rot_err <= tol_r && ev.violation == 0.0;
        let mut status = SolveStatus::IterationBudget;
        let mut it = 0;
        let mut dq = VecN::zeros();
        let mut nu = 2.0;
        let mut ik_boxes = [[0.0f64; 2]; MAX_JOINTS];
        while it < max_iterations {
            if converged(&self.evs[cur]) {
                status = SolveStatus::Converged;
                break;
            }
            if mode == Mode::Ik && stall_after > 0 && it >= stall_after {
                // No convergence within the stall budget: give the next start a go.
                break;
            }
            it += 1;
            let ev = &self.evs[cur];
            let mut h = ev.h;
            let diag_scale = 1.0 + h.diagonal().amax();
            for i in 0..MAX_JOINTS {
                h[(i, i)] += self.lambda * diag_scale;
            }
            let mut dlb = VecN::zeros();
            let mut dub = VecN::zeros();
            for i in 0..MAX_JOINTS {
                dlb[i] = lb[i] - self.q_sol[i];
                dub[i] = ub[i] - self.q_sol[i];
                if mode == Mode::Ik && i < model.dof() {
                    // A trust region: large steps from far away overshoot.
                    dlb[i] = dlb[i].clamp(-IK_MAX_STEP_RAD, 0.0);
                    dub[i] = dub[i].clamp(0.0, IK_MAX_STEP_RAD);
                }
            }
            let rows = &ev.rows[..ev.n_rows];
            let sweeps = self.cfg.qp_sweeps as usize;
            // Per cycle, the QP starts from the last QP's multipliers of the
            // same rows (IK: from this solve's last bounds' only).
            let mut duals = Duals::ZERO;
            if mode == Mode::Ik {
                duals.boxes = ik_boxes;
            }
            if mode == Mode::Cycle {
                duals.boxes = self.duals.boxes;
                for k in 0..ev.n_rows {
                    for m in 0..self.n_duals {
                        if self.dual_keys[m] == ev.row_key[k] {
                            duals.rows[k] = self.duals.rows[m];
                            break;
                        }
                    }
                }
            }
            let qs = qp::solve_warm(&h, &ev.g, &dlb, &dub, rows, sweeps, &mut dq, &mut duals);
            if qs == QpStatus::Failed {
                status = SolveStatus::NonFinite;
                break;
            }
            if mode == Mode::Cycle {
                self.duals = duals;
                self.dual_keys = ev.row_key;
                self.n_duals = ev.n_rows;
            } else {
                ik_boxes = duals.boxes;
            }
            // Decrease of the cost's Gauss-Newton model (cost = sum of w r^2, g and H halved).
            let predicted = -(2.0 * ev.g.dot(&dq) + (ev.h * dq).dot(&dq));
            let merit_old = ev.merit();
            let mut q_try = self.q_sol;
            for i in 0..model.dof() {
                q_try[i] = (q_try[i] + dq[i]).clamp(lb[i], ub[i]);
            }
            if mode == Mode::Cycle && it > 1 && dq.amax() < CYCLE_STEP_TOL_RAD && predicted >= 0.0 {
                // The QP's step is below the tolerance after a full step:
                // take it without evaluating it (the cycle ends here either
                // way, and the next cycle's first evaluation measures it).
                // The report describes the last evaluated iterate, which is
                // within the tolerance of the returned one.
                self.q_sol = q_try;
                status = SolveStatus::Converged;
                break;
            }
            self.evaluate(model, target, mode, &q_try, q_cmd, false, 1 - cur);
            let merit_new = self.evs[1 - cur].merit();
            if !self.evs[1 - cur].cost.is_finite() {
                status = SolveStatus::NonFinite;
                break;
            }
            let step = dq.amax();
            let mut accepted = false;
            match mode {
                Mode::Cycle => {
                    if merit_new <= merit_old {
                        self.q_sol = q_try;
                        cur = 1 - cur;
                        accepted = true;
                        self.lambda = (self.lambda * 0.3).max(1e-9);
                    } else {
                        self.lambda = (self.lambda * 8.0).min(1e3);
                    }
                }
                Mode::Ik => {
                    // Levenberg-Marquardt with the gain ratio (Nielsen's schedule).
                    let actual = merit_old - merit_new;
                    if actual >= 0.0 {
                        self.q_sol = q_try;
                        cur = 1 - cur;
                        let rho = if predicted > 0.0 { actual / predicted } else { 1.0 };
                        let t = 2.0 * rho - 1.0;
                        self.lambda = (self.lambda * (1.0 - t * t * t).max(1.0 / 3.0)).clamp(1e-12, 1e3);
                        nu = 2.0;
                    } else {
                        self.lambda = (self.lambda * nu).min(1e3);
                        nu *= 2.0;
                    }
                }
            }
            let model_exact = mode == Mode::Cycle
                && accepted
                && self.evs[cur].violation == 0.0
                && predicted > 0.0
                && ((merit_old - merit_new) / predicted - 1.0).abs() < CYCLE_MODEL_TOL;
            if step < 1e-10 || (accepted && step < CYCLE_STEP_TOL_RAD) || model_exact {
                status = SolveStatus::Converged;
                break;
            }
            if self.cfg.time_budget_ns > 0 && clock.now_ns().saturating_sub(t0) >= self.cfg.time_budget_ns {
                status = SolveStatus::TimeBudget;
                break;
            }
        }
        let ev = &self.evs[cur];
        if mode == Mode::Ik && status != SolveStatus::NonFinite {
            status = if converged(ev) { SolveStatus::Converged } else { SolveStatus::IterationBudget };
        }
        report.status = status;
        report.iterations = it;
        report.cost = ev.cost;
        report.position_error_m = ev.pos_err;
        report.rotation_error_rad = ev.rot_err;
        report.min_clearance_m = ev.min_dist;
        report.active_rows = ev.n_rows as u32;
        report.manipulability = ev.manip;
        report.candidates_dropped = self.candidates_dropped;
        if mode == Mode::Ik {
            // Measured only at the returned iterate.
            forward_kinematics(model, &self.q_sol, &mut self.kin);
            tip_jacobian(model, &self.kin, &mut self.jac);
            report.manipulability = manipulability(&self.jac).map_or(0.0, |(_, m)| m);
        }
        report
    }

    /// Costs, gradient, Gauss-Newton Hessian and collision rows at `q`.
    #[allow(clippy::too_many_arguments)]
    fn evaluate(
        &mut self,
        model: &RobotModel,
        target: &Transform,
        mode: Mode,
        q: &JointVector,
        q_cmd: &JointVector,
        first: bool,
        which: usize,
    ) {
        let cfg = &self.cfg;
        let ev = &mut self.evs[which];
        let n = model.dof();
        forward_kinematics(model, q, &mut self.kin);
        tip_jacobian(model, &self.kin, &mut self.jac);
        let mut h = MatN::zeros();
        let mut g = VecN::zeros();
        let mut cost = 0.0;
        // Unused joints: pinned by an identity block.
        for i in n..MAX_JOINTS {
            h[(i, i)] = 1.0;
        }

        // 1. Pose tracking.
        (ev.pos_err, ev.rot_err) = pose_tracking(cfg, &self.kin, &self.jac, target, &mut h, &mut g, &mut cost);

        let (w_limit, w_posture) = match mode {
            Mode::Cycle => (cfg.w_joint_limit, cfg.w_posture),
            Mode::Ik => (cfg.w_joint_limit * IK_LIMIT_SCALE, cfg.w_posture * IK_POSTURE_SCALE),
        };
        for (i, joint) in model.joints().iter().enumerate() {
            let qi = q[i];
            // 2. Joint-limit barrier, 4. posture.
            limit_and_posture(cfg, joint, i, qi, w_limit, w_posture, &mut h, &mut g, &mut cost);
            if mode == Mode::Cycle {
                // 3. Velocity relative to the command.
                let v_plan = joint.limits.qd_max * cfg.velocity_fraction;
                let v = (qi - q_cmd[i]) / cfg.lookahead_s;
                let over = v.abs() - cfg.velocity_soft_fraction * v_plan;
                if over > 0.0 {
                    let s = if v < 0.0 { -1.0 } else { 1.0 };
                    let dr = s / cfg.lookahead_s;
                    cost += cfg.w_velocity * over * over;
                    h[(i, i)] += cfg.w_velocity * dr * dr;
                    g[i] += cfg.w_velocity * over * dr;
                }
                // 5. Smoothness (acceleration of the desired configuration).
                let ra = qi - 2.0 * self.q_prev[i] + self.q_prev2[i];
                cost += cfg.w_smoothness * ra * ra;
                h[(i, i)] += cfg.w_smoothness;
                g[i] += cfg.w_smoothness * ra;
                // Velocity damping of the desired configuration.
                let rv = qi - self.q_prev[i];
                cost += cfg.w_damping * rv * rv;
                h[(i, i)] += cfg.w_damping;
                g[i] += cfg.w_damping * rv;
            }
        }

        // 6. Manipulability (Yoshikawa), penalising its inverse below the
        // threshold. IK measures it only at the returned iterate.
        ev.manip = 0.0;
        if mode == Mode::Cycle {
            if let Some(m) = manipulability_term(cfg, model, &self.kin, &self.jac, &mut h, &mut g, &mut cost) {
                ev.manip = m;
            }
            // Exactly singular: the damping term keeps the step bounded.
        }

        // 7. Collision.
        ev.n_rows = 0;
        ev.min_dist = f64::INFINITY;
        ev.violation = 0.0;
        if self.n_candidates > 0 {
            sphere_centers(model, &self.kin, &mut self.centres);
            if first {
                self.centres_first = self.centres;
                self.q_first = *q;
            }
            // How far each frame's points may have moved from the broad
            // phase's reference and from the first iterate (lower bounds on
            // the distances without computing them).
            let mut mv_ref = [0.0f64; MAX_FRAMES];
            let mut mv_first = [0.0f64; MAX_FRAMES];
            let mut dq_ref = [0.0f64; MAX_JOINTS];
            let mut dq_first = [0.0f64; MAX_JOINTS];
            for i in 0..n {
                dq_ref[i] = (q[i] - self.q_ref[i]).abs();
                dq_first[i] = (q[i] - self.q_first[i]).abs();
            }
            for f in 1..=n {
                let (mut a, mut b) = (0.0, 0.0);
                for j in 0..f {
                    a += self.lever[f][j] * dq_ref[j];
                    b += self.lever[f][j] * dq_first[j];
                }
                mv_ref[f] = a;
                mv_first[f] = b;
            }
            let d_hard = cfg.collision_margin_m + cfg.collision_buffer_m;
            let infl = cfg.collision_influence_m;
            let spheres = model.spheres();
            let obstacles = self.predicted.as_slice();
            let rate = cfg.collision_damper_rate_per_s * cfg.cycle_s;
            // A distance's gradient along `u` at point `p` of a frame after
            // joint `j` is `w . s_j`, with the wrench `w = (u, p x u)` and the
            // joint's twist `s_j` (origin velocity, angular velocity). The
            // collision terms' Gauss-Newton Hessian `sum w_c a a^T` is then
            // `S^T (sum w_c w w^T) S`, accumulated per frame as 6 x 6 sums.
            let mut twist = [[0.0f64; 6]; MAX_JOINTS];
            for (j, joint) in model.joints().iter().enumerate() {
                let f = &self.kin.world_t_frame[j + 1];
                let z = f.rot.column(2).into_owned();
                twist[j] = match joint.kind {
                    JointKind::Revolute | JointKind::Continuous => {
                        let v = f.pos.cross(&z);
                        [v.x, v.y, v.z, z.x, z.y, z.z]
                    }
                    JointKind::Prismatic => [z.x, z.y, z.z, 0.0, 0.0, 0.0],
                };
            }
            // Upper triangles, packed (`TRI_A`, `TRI_B`).
            let mut m_frame = [[0.0f64; 21]; MAX_FRAMES];
            let mut g_frame = [[0.0f64; 6]; MAX_FRAMES];
            let mut top = 0usize;
            // Smallest lower bound among the candidates not measured.
            let mut skipped_min = f64::INFINITY;
            for ci in 0..self.n_candidates {
                let c = self.candidates[ci];
                let s = &spheres[c.sphere as usize];
                let fr = s.frame as usize;
                let mut bound = c.lb_ref - mv_ref[fr];
                if !first && !c.d0.is_nan() {
                    bound = bound.max(c.d0 - mv_first[fr]);
                }
                if bound >= infl {
                    skipped_min = skipped_min.min(bound);
                    continue;
                }
                let o = &obstacles[c.obstacle as usize];
                let p = self.centres[c.sphere as usize];
                let sd = o.primitive.distance_to_sphere(&p, s.radius);
                let d = sd.distance;
                if !d.is_finite() {
                    ev.cost = f64::NAN;
                    return;
                }
                let d0 = if first {
                    self.candidates[ci].d0 = d;
                    d
                } else if c.d0.is_nan() {
                    let d0 = o.primitive.distance_to_sphere(&self.centres_first[c.sphere as usize], s.radius).distance;
                    self.candidates[ci].d0 = d0;
                    d0
                } else {
                    c.d0
                };
                if d < ev.min_dist {
                    ev.min_dist = d;
                }
                if d >= infl {
                    continue;
                }
                let u = sd.gradient;
                let pu = p.cross(&u);
                let w = [u.x, u.y, u.z, pu.x, pu.y, pu.z];
                let fj = fr.min(n);
                top = top.max(fj);
                let pen = penalty_band(cfg, d_hard, o.velocity.dot(&u));
                if d < pen {
                    let r = pen - d;
                    cost += cfg.w_collision * r * r;
                    let mut ww = [0.0f64; 6];
                    for a in 0..6 {
                        ww[a] = cfg.w_collision * w[a];
                        g_frame[fj][a] += ww[a] * r;
                    }
                    let mf = &mut m_frame[fj];
                    for t in 0..21 {
                        mf[t] += ww[TRI_A[t]] * w[TRI_B[t]];
                    }
                }
                if d < d_hard {
                    ev.violation += d_hard - d;
                }
                // Hard row for the closest sphere of each (frame, obstacle):
                // a velocity damper on the distance at the cycle's start
                // (in IK mode: directly the hard margin). Its coefficients
                // (`w . s_j`) are filled in once the closest is known.
                let key = ((s.frame as u16) << 8) | c.obstacle as u16;
                let d_req = match mode {
                    Mode::Ik => d_hard,
                    Mode::Cycle if d0 >= d_hard => d0 - rate * (d0 - d_hard),
                    Mode::Cycle => d0 + (d_hard - d0).min(cfg.collision_push_max_m),
                };
                let rhs = d_req - d;
                if let Some(k) = row_slot(&ev.row_key, &ev.row_dist, &mut ev.n_rows, key, d) {
                    ev.rows[k].d = rhs;
                    ev.row_dist[k] = d;
                    ev.row_key[k] = key;
                    ev.row_w[k] = w;
                    ev.row_frame[k] = fj as u8;
                }
            }
            fold_frame_wrenches(&twist, &m_frame, &g_frame, top, &mut h, &mut g);
            for k in 0..ev.n_rows {
                let w = &ev.row_w[k];
                let fj = ev.row_frame[k] as usize;
                let mut c = VecN::zeros();
                for j in 0..fj {
                    let sj = &twist[j];
                    c[j] = w[0] * sj[0] + w[1] * sj[1] + w[2] * sj[2] + w[3] * sj[3] + w[4] * sj[4] + w[5] * sj[5];
                }
                ev.rows[k].c = c;
            }
            // The reported clearance stays exact: measure the skipped
            // candidates that could still be the closest.
            if skipped_min < ev.min_dist {
                for ci in 0..self.n_candidates {
                    let c = self.candidates[ci];
                    let s = &spheres[c.sphere as usize];
                    let fr = s.frame as usize;
                    let mut bound = c.lb_ref - mv_ref[fr];
                    if !first && !c.d0.is_nan() {
                        bound = bound.max(c.d0 - mv_first[fr]);
                    }
                    if bound < infl || bound >= ev.min_dist {
                        continue;
                    }
                    let o = &obstacles[c.obstacle as usize];
                    let d = o.primitive.distance_to_sphere(&self.centres[c.sphere as usize], s.radius).distance;
                    if d < ev.min_dist {
                        ev.min_dist = d;
                    }
                }
            }
        }
        let finite = cost.is_finite() && g.iter().all(|v| v.is_finite());
        ev.cost = if finite { cost } else { f64::NAN };
        ev.h = h;
        ev.g = g;
    }
}

/// Joint `i` at `qi`: the joint-limit barrier (cost 2; quadratic inside
/// `joint_limit_zone_rad` of the inset limit, weight `w_limit`; none for a
/// continuous joint) and the posture term (cost 4, towards `rest_q`, weight
/// `w_posture`), added to `h`, `g` and `cost`. Shared by both optimizers.
/// Wait-free, O(1), no allocation.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn limit_and_posture(
    cfg: &SolverConfig,
    joint: &crate::model::Joint,
    i: usize,
    qi: f64,
    w_limit: f64,
    w_posture: f64,
    h: &mut MatN,
    g: &mut VecN,
    cost: &mut f64,
) {
    if joint.kind != JointKind::Continuous {
        let z = cfg.joint_limit_zone_rad;
        let lo = joint.limits.q_min + cfg.joint_limit_margin_rad + z;
        let hi = joint.limits.q_max - cfg.joint_limit_margin_rad - z;
        let w = w_limit / (z * z);
        if qi < lo {
            let r = lo - qi;
            *cost += w * r * r;
            h[(i, i)] += w;
            g[i] -= w * r;
        } else if qi > hi {
            let r = qi - hi;
            *cost += w * r * r;
            h[(i, i)] += w;
            g[i] += w * r;
        }
    }
    let rp = qi - cfg.rest_q[i];
    *cost += w_posture * rp * rp;
    h[(i, i)] += w_posture;
    g[i] += w_posture * rp;
}

/// Pose tracking (cost 1): the SE(3) log error of the tip against `target`,
/// position and orientation weighted apart, the orientation rows through the
/// inverse left Jacobian of SO(3). Adds to the Gauss-Newton `h`, `g` (halved)
/// and `cost`; returns the position and rotation errors. Shared by both
/// optimizers. Wait-free, O(dof), no allocation.
#[inline(always)]
pub(crate) fn pose_tracking(
    cfg: &SolverConfig,
    kin: &Kinematics,
    jac: &Jacobian,
    target: &Transform,
    h: &mut MatN,
    g: &mut VecN,
    cost: &mut f64,
) -> (f64, f64) {
    let tip = &kin.world_t_tip;
    let e_p = tip.pos - target.pos;
    let e_r = so3_log(&(tip.rot * target.rot.transpose()));
    let jl_inv = so3_left_jacobian_inverse(&e_r);
    let jv = jac.fixed_rows::<3>(0).into_owned();
    let jw = jl_inv * jac.fixed_rows::<3>(3);
    *h += jv.transpose() * jv * cfg.w_position + jw.transpose() * jw * cfg.w_orientation;
    *g += jv.transpose() * e_p * cfg.w_position + jw.transpose() * e_r * cfg.w_orientation;
    *cost += cfg.w_position * e_p.norm_squared() + cfg.w_orientation * e_r.norm_squared();
    (e_p.norm(), e_r.norm())
}

/// Manipulability (cost 6): below `manipulability_threshold`, the inverse of
/// the Yoshikawa measure as a residual with its analytic gradient, added to
/// `h`, `g` and `cost`. Returns the measure (`None`: exactly singular; the
/// damping keeps the step bounded). Shared by both optimizers. Wait-free,
/// O(dof^2), no allocation.
#[inline(always)]
pub(crate) fn manipulability_term(
    cfg: &SolverConfig,
    model: &RobotModel,
    kin: &Kinematics,
    jac: &Jacobian,
    h: &mut MatN,
    g: &mut VecN,
    cost: &mut f64,
) -> Option<f64> {
    let (ch, m) = manipulability(jac)?;
    if cfg.w_manipulability > 0.0 && m < cfg.manipulability_threshold {
        let inv_m = 1.0 / m.max(1e-9);
        let r = inv_m - 1.0 / cfg.manipulability_threshold;
        let mut dm = [0.0; MAX_JOINTS];
        manipulability_gradient(model, kin, jac, &ch, m, &mut dm);
        *cost += cfg.w_manipulability * r * r;
        // dr/dq = -dm / m^2
        let mut row = VecN::zeros();
        for k in 0..model.dof() {
            row[k] = -dm[k] * inv_m * inv_m;
        }
        *h += row * row.transpose() * cfg.w_manipulability;
        *g += row * (cfg.w_manipulability * r);
    }
    Some(m)
}

/// Where the hard row of `key` (a (frame, obstacle) pair) at distance `d`
/// goes among the `n_rows` rows so far: its own slot if this is closer than
/// the row it has, a new slot while there is room, else the farthest row's
/// if this is closer; `None` to drop it. One row per key, the closest.
/// Wait-free, O(n_rows), no allocation.
#[inline(always)]
pub(crate) fn row_slot(
    row_key: &[u16; MAX_ROWS],
    row_dist: &[f64; MAX_ROWS],
    n_rows: &mut usize,
    key: u16,
    d: f64,
) -> Option<usize> {
    for k in 0..*n_rows {
        if row_key[k] == key {
            return if d < row_dist[k] { Some(k) } else { None };
        }
    }
    if *n_rows < MAX_ROWS {
        *n_rows += 1;
        return Some(*n_rows - 1);
    }
    // Full: replace the farthest row if this one is closer.
    let mut far = 0;
    for k in 1..*n_rows {
        if row_dist[k] > row_dist[far] {
            far = k;
        }
    }
    if d < row_dist[far] {
        Some(far)
    } else {
        None
    }
}

/// Adds the collision terms accumulated per frame (packed upper triangles
/// `m_frame[f]` of `sum w_c w w^T` and gradients `g_frame[f]` of
/// `sum w_c r w`, over wrenches `w` on frames `1..=top`) to the joint-space
/// Gauss-Newton Hessian `h` and gradient `g` through the joints' twists:
/// `H_ij += s_i . (sum over frames after joint max(i, j) of M_f) s_j`,
/// `g_j -= s_j . (sum over frames after joint j of G_f)`. Shared by both
/// optimizers. Wait-free, O(top^2), no allocation.
#[inline(always)]
pub(crate) fn fold_frame_wrenches(
    twist: &[[f64; 6]; MAX_JOINTS],
    m_frame: &[[f64; 21]; MAX_FRAMES],
    g_frame: &[[f64; 6]; MAX_FRAMES],
    top: usize,
    h: &mut MatN,
    g: &mut VecN,
) {
    let mut c_sum = [0.0f64; 21];
    let mut g_sum = [0.0f64; 6];
    for j in (0..top).rev() {
        for k in 0..21 {
            c_sum[k] += m_frame[j + 1][k];
        }
        for a in 0..6 {
            g_sum[a] += g_frame[j + 1][a];
        }
        let sj = &twist[j];
        let mut t = [0.0f64; 6];
        for k in 0..21 {
            let (a, b) = (TRI_A[k], TRI_B[k]);
            t[a] += c_sum[k] * sj[b];
            if a != b {
                t[b] += c_sum[k] * sj[a];
            }
        }
        for i in 0..=j {
            let si = &twist[i];
            let mut v = 0.0;
            for a in 0..6 {
                v += si[a] * t[a];
            }
            h[(i, j)] += v;
            if i != j {
                h[(j, i)] += v;
            }
        }
        let mut gj = 0.0;
        for a in 0..6 {
            gj += sj[a] * g_sum[a];
        }
        g[j] -= gj;
    }
}

/// The per-cycle box: inset position limits intersected with the velocity
/// bound `V * lookahead_s` around the command. Wait-free, O(dof).
pub(crate) fn cycle_box(cfg: &SolverConfig, model: &RobotModel, q_cmd: &JointVector, speed_scale: f64) -> (VecN, VecN) {
    let mut lb = VecN::zeros();
    let mut ub = VecN::zeros();
    let scale = if speed_scale.is_finite() { speed_scale.clamp(0.0, 1.0) } else { 0.0 };
    for (i, j) in model.joints().iter().enumerate() {
        let reach = j.limits.qd_max * cfg.velocity_fraction * scale * cfg.lookahead_s;
        let lo = j.limits.q_min + cfg.joint_limit_margin_rad;
        let hi = j.limits.q_max - cfg.joint_limit_margin_rad;
        let c = q_cmd[i];
        let mut l = (c - reach).max(lo);
        let mut u = (c + reach).min(hi);
        if l > u {
            // The command sits outside the inset limits: allow motion back inside only.
            let inside = c.clamp(lo, hi);
            l = c.min(inside);
            u = c.max(inside);
        }
        lb[i] = l;
        ub[i] = u;
    }
    (lb, ub)
}

/// The Yoshikawa manipulability `sqrt(det(J J^T))` of the tip Jacobian, with
/// the Cholesky factor of `J J^T` (`None` when exactly singular).
pub(crate) fn manipulability(jac: &Jacobian) -> Option<(Cholesky<f64, nalgebra::Const<6>>, f64)> {
    let j6: nalgebra::SMatrix<f64, 6, MAX_JOINTS> = *jac;
    let jjt: Matrix6<f64> = j6 * j6.transpose();
    let ch = Cholesky::new(jjt)?;
    let l = ch.l_dirty();
    let mut det_sqrt = 1.0;
    for k in 0..6 {
        det_sqrt *= l[(k, k)];
    }
    let m = det_sqrt.abs();
    Some((ch, m))
}

/// `dm/dq` of the Yoshikawa measure `m = sqrt(det(J J^T))` of the tip
/// Jacobian, from the analytic derivative of the geometric Jacobian:
/// `dm/dq_k = m * sum_i P_i . dJ_i/dq_k` with `P_i = (J J^T)^-1 J_i`.
pub(crate) fn manipulability_gradient(
    model: &RobotModel,
    kin: &Kinematics,
    jac: &Jacobian,
    ch: &Cholesky<f64, nalgebra::Const<6>>,
    m: f64,
    out: &mut JointVector,
) {
    let n = model.dof();
    let p_tip = kin.world_t_tip.pos;
    let mut z = [Vec3::zeros(); MAX_JOINTS];
    let mut o = [Vec3::zeros(); MAX_JOINTS];
    let mut lin = [Vec3::zeros(); MAX_JOINTS];
    let mut p = [Vector6::zeros(); MAX_JOINTS];
    let mut revolute = [false; MAX_JOINTS];
    for i in 0..n {
        let f = &kin.world_t_frame[i + 1];
        z[i] = f.rot.column(2).into_owned();
        o[i] = f.pos;
        lin[i] = Vec3::new(jac[(0, i)], jac[(1, i)], jac[(2, i)]);
        revolute[i] = model.joints()[i].kind != JointKind::Prismatic;
        let col: Vector6<f64> = jac.fixed_view::<6, 1>(0, i).into_owned();
        p[i] = ch.solve(&col);
    }
    for k in 0..n {
        let mut acc = 0.0;
        if revolute[k] {
            for i in 0..n {
                // dJ_i/dq_k
                let (dl, da) = if k <= i {
                    let zkzi = z[k].cross(&z[i]);
                    if revolute[i] {
                        let r = p_tip - o[i];
                        (zkzi.cross(&r) + z[i].cross(&z[k].cross(&r)), zkzi)
                    } else {
                        (zkzi, Vec3::zeros())
                    }
                } else if revolute[i] {
                    (z[i].cross(&lin[k]), Vec3::zeros())
                } else {
                    (Vec3::zeros(), Vec3::zeros())
                };
                let pi = &p[i];
                acc += pi[0] * dl.x + pi[1] * dl.y + pi[2] * dl.z + pi[3] * da.x + pi[4] * da.y + pi[5] * da.z;
            }
        }
        out[k] = m * acc;
    }
}

/// A deterministic pseudo-random generator for multi-start seeds (no std).
#[derive(Clone, Copy, Debug)]
pub struct SeedRng(u64);

impl SeedRng {
    /// A generator from a seed.
    pub const fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    /// Uniform in `[0, 1)`.
    pub fn next_f64(&mut self) -> f64 {
        // SplitMix64.
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
    /// A configuration uniform within the joint limits (continuous joints in `[-pi, pi]`).
    pub fn config(&mut self, model: &RobotModel) -> JointVector {
        let mut q = [0.0; MAX_JOINTS];
        for (i, j) in model.joints().iter().enumerate() {
            let lo = j.limits.q_min.max(-core::f64::consts::PI);
            let hi = j.limits.q_max.min(core::f64::consts::PI);
            q[i] = lo + (hi - lo) * self.next_f64();
        }
        q
    }
}

/// Result of a multi-start IK.
#[derive(Clone, Copy, Debug)]
pub struct IkOutcome {
    /// The best configuration found.
    pub q: JointVector,
    /// Its report (status `Converged` when within tolerance).
    pub report: SolveReport,
    /// Total iterations over all starts.
    pub total_iterations: u32,
    /// Starts tried.
    pub starts: u32,
}

/// Multi-start IK: the seed first (if any), then random starts, until one
/// converges or `max_starts` have run. Wait-free, bounded, no allocation.
#[allow(clippy::too_many_arguments)]
pub fn ik_multistart(
    solver: &mut Solver,
    model: &RobotModel,
    target: &Transform,
    seed: Option<&JointVector>,
    obstacles: &ObstacleBuffer,
    rng: &mut SeedRng,
    max_starts: u32,
    iterations_per_start: u32,
    tol_position_m: f64,
    tol_rotation_rad: f64,
) -> IkOutcome {
    let mut best: Option<(JointVector, SolveReport)> = None;
    let mut total = 0;
    let mut starts = 0;
    for s in 0..max_starts.max(1) {
        let start = match (s, seed) {
            (0, Some(q)) => *q,
            _ => rng.config(model),
        };
        // Random starts that do not converge quickly rarely do: try the next (the last runs in full).
        let stall = if s + 1 < max_starts.max(1) { IK_STALL_ITERATIONS } else { 0 };
        let (q, r) = solver.solve_ik_inner(
            model,
            target,
            &start,
            obstacles,
            iterations_per_start,
            tol_position_m,
            tol_rotation_rad,
            stall,
        );
        total += r.iterations;
        starts += 1;
        let better = match &best {
            None => true,
            Some((_, b)) => {
                r.cost < b.cost || (r.status == SolveStatus::Converged && b.status != SolveStatus::Converged)
            }
        };
        if better && r.cost.is_finite() {
            best = Some((q, r));
        }
        if r.status == SolveStatus::Converged {
            break;
        }
    }
    let (q, report) = best.unwrap_or(([0.0; MAX_JOINTS], SolveReport::EMPTY));
    IkOutcome { q, report, total_iterations: total, starts }
}

/// The weighted sum of squares of a pose error, for reports.
pub fn pose_error(world_t_tip: &Transform, target: &Transform) -> (f64, f64) {
    let e_p = world_t_tip.pos - target.pos;
    let e_r = so3_log(&(world_t_tip.rot * target.rot.transpose()));
    (sqrt(e_p.norm_squared()), sqrt(e_r.norm_squared()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_penalty_band_is_narrow_for_a_still_obstacle_and_grows_with_closing_speed() {
        let cfg = SolverConfig::default();
        let d_hard = cfg.collision_margin_m + cfg.collision_buffer_m;
        assert!((penalty_band(&cfg, d_hard, 0.0) - 0.06).abs() < 1e-12);
        // Receding counts as still.
        assert!((penalty_band(&cfg, d_hard, -0.5) - 0.06).abs() < 1e-12);
        assert!((penalty_band(&cfg, d_hard, 0.1) - 0.11).abs() < 1e-12);
        // At most the influence distance.
        assert_eq!(penalty_band(&cfg, d_hard, 0.3), cfg.collision_influence_m);
    }

    #[test]
    fn bad_penalty_settings_are_refused_by_name() {
        for v in [-0.01, f64::NAN, f64::INFINITY] {
            let c = SolverConfig { collision_penalty_band_m: v, ..Default::default() };
            assert_eq!(c.validate().unwrap_err().field, "collision_penalty_band_m");
            let c = SolverConfig { collision_penalty_lead_s: v, ..Default::default() };
            assert_eq!(c.validate().unwrap_err().field, "collision_penalty_lead_s");
        }
        assert!(SolverConfig { collision_penalty_band_m: 0.0, collision_penalty_lead_s: 0.0, ..Default::default() }
            .validate()
            .is_ok());
    }
}
