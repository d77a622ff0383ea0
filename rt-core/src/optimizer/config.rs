//! The optimizer's configuration: [`SolverConfig`] (weights, margins and
//! budgets shared by every mode), [`SolverMode`], the horizon mode's
//! [`HorizonConfig`] and [`ConfigError`]. Validation is not real-time (it runs
//! when configuration loads); the small time helpers are wait-free, O(1).

use crate::banded::MAX_BLOCKS;
use crate::model::{JointVector, MAX_JOINTS, READY_Q};

/// Most knots a horizon has.
pub const MAX_KNOTS: usize = MAX_BLOCKS;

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
    /// horizon of knots with the same weights, see [`super::horizon`]).
    pub mode: SolverMode,
    /// The horizon mode's settings (read only when `mode` is `horizon`).
    pub horizon: HorizonConfig,
}

/// Which optimizer the controller runs each cycle.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "kebab-case"))]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SolverMode {
    /// One configuration per cycle ([`super::Solver::step`]).
    #[default]
    SingleStep,
    /// A receding horizon of knot configurations ([`super::HorizonSolver::step`]).
    Horizon,
}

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
    /// Set the posture term's rest configuration and weight; non-finite or
    /// negative values are ignored. Wait-free, O(dof).
    pub(super) fn set_posture(&mut self, rest_q: &JointVector, w_posture: f64) {
        if rest_q.iter().all(|v| v.is_finite()) && w_posture.is_finite() && w_posture >= 0.0 {
            self.rest_q = *rest_q;
            self.w_posture = w_posture;
        }
    }

    /// Change the manipulability weight (finite and >= 0; anything else is
    /// ignored). Wait-free, O(1).
    pub(super) fn set_manipulability_weight(&mut self, w: f64) {
        if w.is_finite() && w >= 0.0 {
            self.w_manipulability = w;
        }
    }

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

/// Settings of the horizon mode (`[core.solver.horizon]`). Times in seconds.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, deny_unknown_fields))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HorizonConfig {
    /// Knots `H` optimized together, in `2..=MAX_KNOTS`.
    pub knots: u32,
    /// Spacing of knots 2.. (knot 1 is `lookahead_s` ahead), seconds.
    pub knot_dt_s: f64,
    /// Smoothness weight on the knots' accelerations, per (rad/s^2)^2 s.
    pub w_acceleration: f64,
    /// Damping of the knots' velocities, per (rad/s)^2 s.
    pub w_plan_velocity: f64,
    /// Below a future knot's (grown) hard margin plus a reserve for the
    /// approach (`collision_barrier_lead_s` times the obstacle's closing
    /// speed, plus `collision_barrier_arm_lead_s` times the plan's own),
    /// an extra collision term of the collision weight times this:
    /// the plan starts evading a moving obstacle, and braking towards any,
    /// early enough for the hard rows at knot 1 to seldom need more than the
    /// acceleration box, and still reaches a static one's margin when it
    /// comes slowly (0: none).
    pub collision_barrier_scale: f64,
    /// The reserve's lead time, seconds: an obstacle approaching a sphere at
    /// `v` m/s is kept `v` times this farther off at the future knots.
    pub collision_barrier_lead_s: f64,
    /// The same for the plan's own approach: a sphere that the plan moves
    /// towards an obstacle at `v` m/s into a knot is kept `v` times this
    /// farther off there, seconds.
    pub collision_barrier_arm_lead_s: f64,
    /// Growth of the collision margin with the prediction time (m/s): the
    /// uncertainty of the predicted obstacle positions.
    pub obstacle_margin_growth_m_per_s: f64,
    /// At most this far ahead the target is extrapolated, seconds (0: held).
    pub target_extrapolation_s: f64,
    /// No new target for this long: the operator paused, the target is held.
    pub target_hold_after_s: f64,
    /// Apparent target speeds above this are jumps (held, not extrapolated), m/s.
    pub target_max_speed_m_per_s: f64,
    /// The plan's first interval (from the command going out, at its
    /// velocity, to knot 1) accelerates each joint by at most this share of
    /// its acceleration limit: a hard box on knot 1 (0: none). The collision
    /// rows come first: when they cannot hold inside it, knot 1 gets the
    /// velocity box alone.
    pub acceleration_fraction: f64,
    /// Iteration budget per cycle.
    pub max_iterations: u32,
    /// Time budget per cycle, nanoseconds (0 = none).
    pub time_budget_ns: u64,
}

impl Default for HorizonConfig {
    fn default() -> Self {
        Self {
            knots: 8,
            knot_dt_s: 0.04,
            w_acceleration: 0.05,
            w_plan_velocity: 1.0e-3,
            collision_barrier_scale: 100.0,
            collision_barrier_lead_s: 0.6,
            collision_barrier_arm_lead_s: 0.2,
            obstacle_margin_growth_m_per_s: 0.05,
            target_extrapolation_s: 0.1,
            target_hold_after_s: 0.05,
            target_max_speed_m_per_s: 1.5,
            acceleration_fraction: 0.5,
            max_iterations: 1,
            time_budget_ns: 400_000,
        }
    }
}

impl HorizonConfig {
    /// Check every field; the error names it (`horizon.<field>`). Not real-time.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let checks: [(&'static str, bool, &'static str); 14] = [
            ("horizon.knots", self.knots >= 2 && self.knots as usize <= MAX_KNOTS, "in [2, 16]"),
            ("horizon.knot_dt_s", pos(self.knot_dt_s) && self.knot_dt_s <= 0.2, "in (0, 0.2] s"),
            ("horizon.w_acceleration", nonneg(self.w_acceleration), "finite and >= 0"),
            ("horizon.w_plan_velocity", nonneg(self.w_plan_velocity), "finite and >= 0"),
            ("horizon.collision_barrier_scale", nonneg(self.collision_barrier_scale), "finite and >= 0"),
            (
                "horizon.collision_barrier_lead_s",
                nonneg(self.collision_barrier_lead_s) && self.collision_barrier_lead_s <= 2.0,
                "in [0, 2] s",
            ),
            (
                "horizon.collision_barrier_arm_lead_s",
                nonneg(self.collision_barrier_arm_lead_s) && self.collision_barrier_arm_lead_s <= 2.0,
                "in [0, 2] s",
            ),
            (
                "horizon.obstacle_margin_growth_m_per_s",
                nonneg(self.obstacle_margin_growth_m_per_s) && self.obstacle_margin_growth_m_per_s <= 1.0,
                "in [0, 1] m/s",
            ),
            (
                "horizon.target_extrapolation_s",
                nonneg(self.target_extrapolation_s) && self.target_extrapolation_s <= 1.0,
                "in [0, 1] s",
            ),
            (
                "horizon.target_hold_after_s",
                pos(self.target_hold_after_s) && self.target_hold_after_s <= 1.0,
                "in (0, 1] s",
            ),
            ("horizon.target_max_speed_m_per_s", pos(self.target_max_speed_m_per_s), "finite and > 0"),
            (
                "horizon.acceleration_fraction",
                nonneg(self.acceleration_fraction) && self.acceleration_fraction <= 1.0,
                "in [0, 1]",
            ),
            ("horizon.max_iterations", self.max_iterations >= 1 && self.max_iterations <= 100, "in [1, 100]"),
            ("horizon.time_budget_ns", self.time_budget_ns <= 10_000_000, "at most 10 ms"),
        ];
        for (field, ok, requirement) in checks {
            if !ok {
                return Err(ConfigError { field, requirement });
            }
        }
        Ok(())
    }

    /// Time of knot `k` (0 = now, the command going out), seconds, for a
    /// first knot `lookahead_s` ahead. Wait-free, O(1).
    pub fn knot_time_s(&self, lookahead_s: f64, k: usize) -> f64 {
        if k == 0 {
            0.0
        } else {
            lookahead_s + (k - 1) as f64 * self.knot_dt_s
        }
    }

    /// How knot `k`'s collision cost predicts obstacles: how far ahead and by
    /// how much the margin has grown. Knot 1 predicts as single-step mode
    /// does (`obstacle_lookahead_s`, no growth). Wait-free, O(1).
    pub fn prediction(&self, lookahead_s: f64, obstacle_lookahead_s: f64, k: usize) -> KnotPrediction {
        let ahead = (self.knot_time_s(lookahead_s, k) - lookahead_s).max(0.0);
        KnotPrediction {
            tau_s: obstacle_lookahead_s.max(0.0) + ahead,
            margin_growth_m: self.obstacle_margin_growth_m_per_s * ahead,
        }
    }
}

/// Where a knot sees the obstacles.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KnotPrediction {
    /// Seconds ahead of the measurement the obstacles are moved along their velocity.
    pub tau_s: f64,
    /// How much every obstacle is grown for the uncertainty of that prediction, metres.
    pub margin_growth_m: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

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
