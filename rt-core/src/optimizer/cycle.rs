//! What one control cycle gives an optimizer and gets back, whatever the
//! mode: [`StepInput`], [`SolveStatus`], [`SolveReport`], and the per-cycle
//! box both modes put around the command.

use super::config::SolverConfig;
use crate::math::Transform;
use crate::model::{JointVector, RobotModel};
use crate::obstacles::ObstacleBuffer;
use crate::qp::VecN;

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
    /// Broad-phase candidates that did not fit its capacity
    /// ([`super::MAX_CANDIDATES`], [`super::MAX_HORIZON_CANDIDATES`]).
    pub candidates_dropped: u32,
    /// Manipulability of the returned iterate.
    pub manipulability: f64,
}

impl SolveReport {
    /// The report of a solve that produced nothing (non-finite, infinite
    /// errors): what a solve starts from. A constant.
    pub(super) const EMPTY: SolveReport = SolveReport {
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

/// The per-cycle box: inset position limits intersected with the velocity
/// bound `V * lookahead_s` around the command. Wait-free, O(dof).
pub(super) fn cycle_box(cfg: &SolverConfig, model: &RobotModel, q_cmd: &JointVector, speed_scale: f64) -> (VecN, VecN) {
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
