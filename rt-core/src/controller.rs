//! One control update: solver -> command shaping, with the shaper fed the
//! desired configuration and its velocity. The solver is the single-step
//! optimizer or the horizon optimizer ([`SolverConfig::mode`]); either way
//! its desired configuration goes through the same shaper. The supervisor decides the mode
//! and the speed scale; this module only computes.
//!
//! Wait-free, bounded, no allocation.

use crate::clock::Clock;
use crate::math::Transform;
use crate::model::{JointVector, RobotModel, MAX_JOINTS};
use crate::obstacles::ObstacleBuffer;
use crate::optimizer::{
    ConfigError, HorizonSolver, SolveReport, SolveStatus, Solver, SolverConfig, SolverMode, StepInput,
};
use crate::shaping::{CommandShaper, ShapeMode, ShapingConfig};

/// Why a controller could not be made.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ControllerError {
    /// A solver setting is out of range.
    Solver(ConfigError),
    /// A shaping setting is out of range (names the field).
    Shaping(&'static str),
    /// The model has no acceleration/jerk limits.
    NoDynamicLimits,
}

impl core::fmt::Display for ControllerError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Solver(e) => write!(f, "{e}"),
            Self::Shaping(e) => write!(f, "{e}"),
            Self::NoDynamicLimits => {
                write!(f, "the robot model has no acceleration and jerk limits (give a limits sidecar)")
            }
        }
    }
}

/// What the update is asked to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UpdateMode {
    /// Optimize towards the target and follow the solution.
    Track,
    /// Ignore the solver; bring the arm to rest within the limits.
    Stop,
}

/// The result of one update.
#[derive(Clone, Copy, Debug)]
pub struct UpdateOutput {
    /// The joint command to send now.
    pub q_cmd: JointVector,
    /// The solver's report (`None` when the solver did not run).
    pub report: Option<SolveReport>,
}

/// Solver plus shaper.
#[derive(Clone)]
pub struct Controller {
    solver: Solver,
    horizon: HorizonSolver,
    mode: SolverMode,
    shaper: CommandShaper,
    q_des_prev: JointVector,
    dt_s: f64,
    obstacle_lookahead_s: f64,
    stop_on_overrun: bool,
}

impl Controller {
    /// Build for `model` starting at rest at `q_measured`. Not real-time.
    pub fn new(
        model: &RobotModel,
        solver_cfg: SolverConfig,
        shaping_cfg: ShapingConfig,
        q_measured: &JointVector,
    ) -> Result<Self, ControllerError> {
        shaping_cfg.validate().map_err(ControllerError::Shaping)?;
        let solver = Solver::new(model, solver_cfg, q_measured).map_err(ControllerError::Solver)?;
        let horizon = HorizonSolver::new(model, solver_cfg, q_measured).map_err(ControllerError::Solver)?;
        let mut shaper = CommandShaper::new(model, shaping_cfg).ok_or(ControllerError::NoDynamicLimits)?;
        shaper.reset(q_measured);
        Ok(Self {
            solver,
            horizon,
            mode: solver_cfg.mode,
            shaper,
            q_des_prev: *q_measured,
            dt_s: shaping_cfg.dt_s,
            obstacle_lookahead_s: 0.05,
            stop_on_overrun: false,
        })
    }

    /// Seconds ahead that obstacles are predicted along their velocity.
    pub fn set_obstacle_lookahead(&mut self, s: f64) {
        if s.is_finite() && s >= 0.0 {
            self.obstacle_lookahead_s = s;
        }
    }

    /// Whether a solve that ran out of its time budget makes the cycle a
    /// limit-respecting stop instead of following the partial solution (SUP-05).
    pub fn set_stop_on_overrun(&mut self, on: bool) {
        self.stop_on_overrun = on;
    }

    /// Restart at rest at the measured position; the next command equals it.
    pub fn reset(&mut self, q_measured: &JointVector) {
        self.solver.reset(q_measured);
        self.horizon.reset(q_measured);
        self.shaper.reset(q_measured);
        self.q_des_prev = *q_measured;
    }

    /// The horizon solver (its plan, for diagnostics).
    pub fn horizon(&self) -> &HorizonSolver {
        &self.horizon
    }

    /// Which optimizer runs.
    pub fn mode(&self) -> SolverMode {
        self.mode
    }

    /// Blend `q` into the warm start of whichever optimizer runs (the
    /// single-step solution, or every knot of the plan) by `alpha` in
    /// `[0, 1]`; anything else, or a non-finite `q`, is ignored. Wait-free,
    /// O(knots dof).
    pub fn blend_warm_start(&mut self, q: &JointVector, alpha: f64) {
        match self.mode {
            SolverMode::SingleStep => self.solver.blend_warm_start(q, alpha),
            SolverMode::Horizon => self.horizon.blend_warm_start(q, alpha),
        }
    }

    /// The running optimizer's current solution: the single-step solution,
    /// or the plan's knot 1. Wait-free, O(1).
    pub fn solution(&self) -> &JointVector {
        match self.mode {
            SolverMode::SingleStep => self.solver.solution(),
            SolverMode::Horizon => self.horizon.plan().get(1).unwrap_or(self.solver.solution()),
        }
    }

    /// Change the posture term's rest configuration and weight in whichever
    /// optimizer runs. Wait-free, O(dof).
    pub fn set_posture(&mut self, rest_q: &JointVector, w_posture: f64) {
        self.solver.set_posture(rest_q, w_posture);
        self.horizon.set_posture(rest_q, w_posture);
    }

    /// Change the manipulability weight in both optimizers (finite and >= 0,
    /// else ignored). Wait-free, O(1).
    pub fn set_manipulability_weight(&mut self, w: f64) {
        self.solver.set_manipulability_weight(w);
        self.horizon.set_manipulability_weight(w);
    }

    /// Continue the command from the robot's applied reference (see
    /// [`CommandShaper::rebase`]); false (nothing changed) for a non-finite
    /// one. Wait-free, O(dof).
    pub fn rebase_shaper(&mut self, q: &JointVector, v: &JointVector, a: &JointVector) -> bool {
        self.shaper.rebase(q, v, a)
    }

    /// The shaper.
    pub fn shaper(&self) -> &CommandShaper {
        &self.shaper
    }

    /// One update. In `Track` mode a non-finite solver result switches this
    /// cycle to a limit-respecting stop (the report says `NonFinite`).
    /// Wait-free, bounded, no allocation.
    pub fn update(
        &mut self,
        model: &RobotModel,
        target: &Transform,
        obstacles: &ObstacleBuffer,
        speed_scale: f64,
        mode: UpdateMode,
        clock: &dyn Clock,
    ) -> UpdateOutput {
        match mode {
            UpdateMode::Stop => {
                let q = self.shaper.step(&self.q_des_prev, &[0.0; MAX_JOINTS], ShapeMode::Stop);
                // Keep the solver's warm start with the arm.
                self.solver.reset(&q);
                self.horizon.reset(&q);
                self.q_des_prev = q;
                UpdateOutput { q_cmd: q, report: None }
            }
            UpdateMode::Track => {
                let q_cmd_now = *self.shaper.position();
                let v_cmd_now = *self.shaper.velocity();
                let input = StepInput {
                    target,
                    q_cmd: &q_cmd_now,
                    v_cmd: &v_cmd_now,
                    obstacles,
                    speed_scale,
                    obstacle_lookahead_s: self.obstacle_lookahead_s,
                };
                let t0 = clock.now_ns();
                let (q_des, mut report, budget) = match self.mode {
                    SolverMode::SingleStep => {
                        let (q, r) = self.solver.step(model, &input, clock);
                        (q, r, self.solver.config().time_budget_ns)
                    }
                    SolverMode::Horizon => {
                        let (q, r) = self.horizon.step(model, &input, clock);
                        (q, r, self.horizon.config().horizon.time_budget_ns)
                    }
                };
                // An overrun is a solve that ended past its budget, whether or not
                // the solver noticed between iterations.
                if budget > 0 && clock.now_ns().saturating_sub(t0) > budget && report.status != SolveStatus::NonFinite {
                    report.status = SolveStatus::TimeBudget;
                }
                let overrun = report.status == SolveStatus::TimeBudget && self.stop_on_overrun;
                if report.status == SolveStatus::NonFinite || overrun {
                    let q = self.shaper.step(&self.q_des_prev, &[0.0; MAX_JOINTS], ShapeMode::Stop);
                    return UpdateOutput { q_cmd: q, report: Some(report) };
                }
                if self.mode == SolverMode::Horizon && self.horizon.follows_plan() {
                    // The plan starts at the command and its velocity: the
                    // shaper follows its first interval's acceleration.
                    self.q_des_prev = q_des;
                    let a_ff = self.horizon.first_interval_acceleration(&q_cmd_now, &v_cmd_now);
                    let q = self.shaper.step_with_acceleration(&q_cmd_now, &v_cmd_now, &a_ff, ShapeMode::Track);
                    return UpdateOutput { q_cmd: q, report: Some(report) };
                }
                // Feed-forward the solution's velocity, capped at the planning speed.
                let mut v_ff = [0.0; MAX_JOINTS];
                let scale = if speed_scale.is_finite() { speed_scale.clamp(0.0, 1.0) } else { 0.0 };
                for (i, j) in model.joints().iter().enumerate() {
                    let cap = j.limits.qd_max * self.solver.config().velocity_fraction * scale;
                    v_ff[i] = ((q_des[i] - self.q_des_prev[i]) / self.dt_s).clamp(-cap, cap);
                }
                self.q_des_prev = q_des;
                let q = self.shaper.step(&q_des, &v_ff, ShapeMode::Track);
                UpdateOutput { q_cmd: q, report: Some(report) }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::NoClock;
    use crate::fixtures::{fr3, fr3_chain, ready, tip};
    use crate::math::{pose_error, Vec3};

    #[test]
    fn a_model_without_dynamic_limits_is_refused() {
        let r = Controller::new(&fr3_chain(), SolverConfig::default(), ShapingConfig::default(), &ready());
        assert_eq!(r.err(), Some(ControllerError::NoDynamicLimits));
    }

    #[test]
    fn both_modes_track_a_reachable_target_and_the_first_command_is_the_start() {
        let m = fr3();
        let q0 = ready();
        let start = tip(&m, &q0);
        let target = Transform::new(start.rot, start.pos + Vec3::new(0.06, -0.04, 0.05));
        let obstacles = ObstacleBuffer::new();
        for mode in [SolverMode::SingleStep, SolverMode::Horizon] {
            let cfg = SolverConfig { mode, ..Default::default() };
            let mut c = Controller::new(&m, cfg, ShapingConfig::default(), &q0).unwrap();
            let first = c.update(&m, &target, &obstacles, 1.0, UpdateMode::Track, &NoClock);
            assert_eq!(first.q_cmd, q0, "{mode:?}");
            let mut q = first.q_cmd;
            for _ in 0..2000 {
                let out = c.update(&m, &target, &obstacles, 1.0, UpdateMode::Track, &NoClock);
                assert!(out.report.is_some_and(|r| r.status != SolveStatus::NonFinite));
                q = out.q_cmd;
            }
            let (pe, re) = pose_error(&tip(&m, &q), &target);
            assert!(pe < 1e-3 && re < 1e-2, "{mode:?}: {pe} m, {re} rad");
        }
    }

    #[test]
    fn stop_comes_to_rest_without_running_the_solver() {
        let m = fr3();
        let q0 = ready();
        let start = tip(&m, &q0);
        let target = Transform::new(start.rot, start.pos + Vec3::new(0.0, 0.2, 0.0));
        let obstacles = ObstacleBuffer::new();
        let mut c = Controller::new(&m, SolverConfig::default(), ShapingConfig::default(), &q0).unwrap();
        for _ in 0..200 {
            c.update(&m, &target, &obstacles, 1.0, UpdateMode::Track, &NoClock);
        }
        assert!(!c.shaper().at_rest(1e-3), "moving before the stop");
        for _ in 0..2000 {
            let out = c.update(&m, &target, &obstacles, 1.0, UpdateMode::Stop, &NoClock);
            assert!(out.report.is_none());
        }
        assert!(c.shaper().at_rest(1e-9));
        assert!(pose_error(&tip(&m, c.shaper().position()), &target).0 > 0.05, "stopped, not tracked");
    }
}
