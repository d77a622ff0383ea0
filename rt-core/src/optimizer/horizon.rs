//! Receding-horizon mode of the optimizer: `H` knot configurations
//! optimized together every cycle, with obstacles predicted along their
//! velocity at each knot.
//!
//! # Formulation
//! Knot 0 is the command that is about to go out (`q_cmd`, fixed). The variables are knots `x_1 .. x_H` at times
//! `t_1 = lookahead_s` (the single-step solution's horizon: knot 1 plays
//! the role of `q_sol`) and `t_k = t_1 + (k - 1) knot_dt_s`. Every knot
//! carries the single-step costs with the same weights ([`SolverConfig`]):
//! pose tracking on the target extrapolated to `t_k` from the operator's
//! recent motion (held when it pauses), the joint-limit barrier, posture,
//! manipulability, and collision against the obstacles predicted to
//! `tau_k = obstacle_lookahead_s + (t_k - t_1)` along their velocity, with
//! a margin grown by `obstacle_margin_growth_m_per_s * (t_k - t_1)`. Between
//! knots: the velocity-limit cost on `v_k = (x_k - x_{k-1}) / dt_k`, a small
//! velocity damping, and smoothness as the finite-difference accelerations
//! `a_k = (v_{k+1} - v_k) / dt_bar_k` at knots `1 .. H-1`, weighted by their
//! duration. (The shaper's own velocity is deliberately not in the cost: the
//! shaper follows knot 1, so tying the plan to it would close a positive
//! feedback loop.)
//!
//! Hard constraints are those of single-step mode, on knot 1: the box (inset
//! limits and `|x_1 - q_cmd| <= V lookahead_s`) and the collision
//! velocity-damper rows. Knots 2.. are kept inside the inset limits and
//! within `V dt_k` of the previous knot by projection; below their grown
//! margin a barrier (`collision_barrier_scale` times the collision weight)
//! pushes them out.
//!
//! # Solver
//! Levenberg-Marquardt iterations on the stacked knots. The Gauss-Newton
//! normal equations are block-pentadiagonal over knots (the accelerations
//! couple three consecutive knots; every other term is per knot), so they
//! are factored with [`crate::banded`] in the order `x_H, .., x_2`: what is
//! left is knot 1's Schur complement, on which the same QP as single-step
//! mode ([`crate::qp`]) enforces the box and the collision rows; the other
//! knots follow by back substitution. One iteration costs
//! `O(H (MAX_JOINTS^3 + spheres + candidates))`: linear in `H`. The warm
//! start is the previous plan shifted by one cycle. Knot 1 goes to the
//! command shaper exactly as single-step mode's solution does, so the
//! emitted samples keep every limit guarantee.
//!
//! # Real-time contract
//! [`HorizonSolver::step`] is wait-free and allocation-free; its work is
//! bounded by `max_iterations * H * (MAX_JOINTS^3 + spheres + candidates)`
//! plus one bounded QP per iteration and, when obstacles change or the plan
//! leaves the broad phase's reach, a broad phase of `H * frames * obstacles`
//! tests. It checks its time budget between iterations.

use super::collision::{
    damper_target, exact_clearance, first_distance, hard_violation, joint_twists, penalty_residual, wrench_rate,
    Candidate, DamperRows, FrameWrenches, ObstacleInput, Scene, SceneBounds, SphereLayout, BROAD_PHASE_SLACK_M,
};
use super::config::{ConfigError, KnotPrediction, SolverConfig, MAX_KNOTS};
use super::costs::{limit_and_posture, manipulability_cost, manipulability_term, pose_cost, pose_tracking};
use super::cycle::{cycle_box, SolveReport, SolveStatus, StepInput};
use super::damping::{
    budget_spent, cycle_converged, cycle_schedule, diagonal_damping, model_change, model_exact, Measured, RowDuals,
};
use crate::banded::{BandedCholesky, MAX_BLOCKS};
use crate::clock::Clock;
use crate::geometry::Primitive;
use crate::kinematics::{forward_kinematics, sphere_centers, tip_jacobian, Jacobian, Kinematics};
use crate::math::{rot_from_axis_angle, so3_log, sqrt, Transform, Vec3};
use crate::model::{JointVector, RobotModel, MAX_FRAMES, MAX_JOINTS, MAX_SPHERES};
use crate::obstacles::{Obstacle, MAX_OBSTACLES};
use crate::qp::{self, MatN, QpStatus, VecN};

/// Most (sphere, obstacle) candidate pairs of the horizon's broad phase.
pub const MAX_HORIZON_CANDIDATES: usize = 512;

/// When knot 1's collision rows cannot hold inside its acceleration box, the
/// shares of the acceleration limits tried next (those above the configured
/// one), then 0: the velocity box alone.
const RELAX_LEVELS: [f64; 3] = [0.7, 1.0, 0.0];
/// A hard collision row counts as holding within this (metres).
const ROW_TOL_M: f64 = 1e-4;

/// The obstacle as knot `p` sees it: moved by `velocity * tau_s`, grown by
/// `margin_growth_m` (sphere and capsule radii exactly; a box's half extents,
/// which is at least as conservative). Wait-free, O(1).
pub fn predict_obstacle(o: &Obstacle, p: &KnotPrediction) -> Primitive {
    o.primitive.translated(&(o.velocity * p.tau_s)).inflated(p.margin_growth_m)
}

#[derive(Clone, Copy)]
struct Eval {
    /// What is measured (knot 1's errors, rows and clearance; the whole plan's cost).
    m: Measured,
    /// Per knot (index 1..=H): diagonal block and gradient (halved).
    h: [MatN; MAX_KNOTS + 1],
    g: [VecN; MAX_KNOTS + 1],
    /// `couple[k][m][i]`: Hessian entry between joint `i` of knots `k` and `k + 1 + m`.
    couple: [[[f64; MAX_JOINTS]; 2]; MAX_KNOTS + 1],
}

impl Eval {
    fn empty() -> Self {
        Self {
            m: Measured::empty(),
            h: [MatN::zeros(); MAX_KNOTS + 1],
            g: [VecN::zeros(); MAX_KNOTS + 1],
            couple: [[[0.0; MAX_JOINTS]; 2]; MAX_KNOTS + 1],
        }
    }
}

/// A linear residual over up to three knots of one joint.
struct Residual {
    knots: [usize; 3],
    coeff: [f64; 3],
    len: usize,
    r: f64,
    w: f64,
}

/// The horizon optimizer's state: the plan and its warm start, the target
/// estimate, the broad phase and the factor workspace. A plain fixed-size
/// value; construct once, then call [`HorizonSolver::step`] every cycle.
#[derive(Clone)]
pub struct HorizonSolver {
    cfg: SolverConfig,
    n_knots: usize,
    t: [f64; MAX_KNOTS + 1],
    pred: [KnotPrediction; MAX_KNOTS + 1],
    /// `plan[0]`: the command the plan was made from; `plan[1..=H]` the knots.
    plan: [JointVector; MAX_KNOTS + 1],
    kin: Kinematics,
    jac: Jacobian,
    centres: [Vec3; MAX_SPHERES],
    centres_first: [Vec3; MAX_SPHERES],
    layout: SphereLayout,
    candidates: [Candidate; MAX_HORIZON_CANDIDATES],
    n_candidates: usize,
    /// Candidates right after the last whole broad phase (rescans add to them).
    n_candidates_full: usize,
    candidates_dropped: u32,
    /// `pair_index[sphere * MAX_OBSTACLES + obstacle]`: candidate index + 1 (0: none).
    pair_index: [u16; MAX_SPHERES * MAX_OBSTACLES],
    bp_ref: [JointVector; MAX_KNOTS + 1],
    bp_valid: bool,
    /// `lb[k - 1][c]`: a lower bound on candidate `c`'s (grown) distance at
    /// knot `k` when that knot was at `lb_ref[k]`; refreshed at each
    /// cycle's first evaluation (exactly where it comes within reach).
    lb: [[i16; MAX_HORIZON_CANDIDATES]; MAX_KNOTS],
    /// Each candidate's sphere frame (clamped to `MAX_FRAMES - 1`).
    cand_frame: [u8; MAX_HORIZON_CANDIDATES],
    lb_ref: [JointVector; MAX_KNOTS + 1],
    /// The obstacles as given (each knot predicts its own) and their lookahead.
    obs: ObstacleInput,
    /// Each obstacle's speed, m/s (an upper bound on its closing speed
    /// along any direction), from the last [`Self::update_obstacles`].
    obs_speed: [f64; MAX_OBSTACLES],
    /// The largest of `obs_speed` (infinite when one is not finite; 0 without obstacles).
    obs_speed_max: f64,
    /// The last QP's multipliers: the next QP's warm start.
    duals: RowDuals,
    /// Workspace, written before it is read in every cycle: the accepted
    /// iterate's and the trial's evaluations, the banded factor (they
    /// cost a cycle about 13 % of its instructions when they were zeroed
    /// on its stack), and the candidates the first pass of
    /// [`Self::collision`] leaves to the second.
    evs: [Eval; 2],
    chol: BandedCholesky,
    near: [u16; MAX_HORIZON_CANDIDATES],
    lambda: f64,
    target: Transform,
    target_known: bool,
    target_since_s: f64,
    target_v: Vec3,
    target_w: Vec3,
    /// Tests: measure every pair at every knot (no quiet skipping), and
    /// count the pairs that were skipped.
    #[cfg(test)]
    measure_every_pair: bool,
    #[cfg(test)]
    quiet_skips: u64,
    /// Tests: the whole broad phase whenever a knot leaves its slack, and
    /// the rescans done instead.
    #[cfg(test)]
    whole_broad_phase_only: bool,
    #[cfg(test)]
    rescans: u64,
}

impl HorizonSolver {
    /// A horizon solver for `model` with `cfg` (its `horizon` section sets
    /// the horizon), the plan at rest at `q_start`. Validates `cfg`. Not
    /// real-time (called once).
    pub fn new(model: &RobotModel, cfg: SolverConfig, q_start: &JointVector) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let n_knots = cfg.horizon.knots as usize;
        let mut t = [0.0; MAX_KNOTS + 1];
        let mut pred = [KnotPrediction { tau_s: 0.0, margin_growth_m: 0.0 }; MAX_KNOTS + 1];
        for k in 0..=MAX_KNOTS {
            t[k] = cfg.horizon.knot_time_s(cfg.lookahead_s, k);
            pred[k] = cfg.horizon.prediction(cfg.lookahead_s, 0.0, k);
        }
        Ok(Self {
            cfg,
            n_knots,
            t,
            pred,
            plan: [*q_start; MAX_KNOTS + 1],
            kin: Kinematics::new(),
            jac: Jacobian::zeros(),
            centres: [Vec3::zeros(); MAX_SPHERES],
            centres_first: [Vec3::zeros(); MAX_SPHERES],
            layout: SphereLayout::new(model),
            candidates: [Candidate::default(); MAX_HORIZON_CANDIDATES],
            n_candidates: 0,
            n_candidates_full: 0,
            candidates_dropped: 0,
            pair_index: [0; MAX_SPHERES * MAX_OBSTACLES],
            bp_ref: [*q_start; MAX_KNOTS + 1],
            bp_valid: false,
            lb: [[0; MAX_HORIZON_CANDIDATES]; MAX_KNOTS],
            cand_frame: [0; MAX_HORIZON_CANDIDATES],
            lb_ref: [*q_start; MAX_KNOTS + 1],
            obs: ObstacleInput::new(),
            obs_speed: [0.0; MAX_OBSTACLES],
            obs_speed_max: 0.0,
            duals: RowDuals::ZERO,
            evs: [Eval::empty(), Eval::empty()],
            chol: BandedCholesky::new(),
            near: [0; MAX_HORIZON_CANDIDATES],
            lambda: cfg.damping,
            target: Transform::IDENTITY,
            target_known: false,
            target_since_s: 0.0,
            target_v: Vec3::zeros(),
            target_w: Vec3::zeros(),
            #[cfg(test)]
            measure_every_pair: false,
            #[cfg(test)]
            quiet_skips: 0,
            #[cfg(test)]
            whole_broad_phase_only: false,
            #[cfg(test)]
            rescans: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SolverConfig {
        &self.cfg
    }

    /// Knots in the horizon (`H`).
    pub fn knots(&self) -> usize {
        self.n_knots
    }

    /// The plan: index 0 is the command it was made from, `1..=H` the knots.
    /// Wait-free, O(1).
    pub fn plan(&self) -> &[JointVector] {
        self.plan.get(..=self.n_knots).unwrap_or(&[])
    }

    /// (Sphere, obstacle) pairs the broad phase keeps. Wait-free, O(1).
    pub fn candidate_count(&self) -> usize {
        self.n_candidates
    }

    /// Knot times (index 0 = now), seconds. Wait-free, O(1).
    pub fn knot_times_s(&self) -> &[f64] {
        self.t.get(..=self.n_knots).unwrap_or(&[])
    }

    /// Restart the plan at rest at `q`. Wait-free, O(H).
    pub fn reset(&mut self, q: &JointVector) {
        self.plan = [*q; MAX_KNOTS + 1];
        self.lambda = self.cfg.damping;
        self.bp_valid = false;
        self.target_known = false;
        self.target_v = Vec3::zeros();
        self.target_w = Vec3::zeros();
    }

    /// Move every knot of the plan `alpha` of the way to `q` (a re-seeding
    /// suggestion; knot 0 stays the command). Ignored unless `alpha` is in
    /// `[0, 1]` and `q` is finite. The next cycle's clamps, projection and
    /// broad-phase check apply as to any plan. Wait-free, O(H dof).
    pub fn blend_warm_start(&mut self, q: &JointVector, alpha: f64) {
        if !(0.0..=1.0).contains(&alpha) || !q.iter().all(|v| v.is_finite()) {
            return;
        }
        for k in 1..=self.n_knots {
            for i in 0..MAX_JOINTS {
                self.plan[k][i] += alpha * (q[i] - self.plan[k][i]);
            }
        }
    }

    /// Change the posture term's rest configuration and weight. Non-finite
    /// or negative values are ignored. Wait-free, O(dof).
    pub fn set_posture(&mut self, rest_q: &JointVector, w_posture: f64) {
        self.cfg.set_posture(rest_q, w_posture);
    }

    /// Change the manipulability weight (finite and >= 0, else ignored).
    /// Wait-free, O(1).
    pub fn set_manipulability_weight(&mut self, w: f64) {
        self.cfg.set_manipulability_weight(w);
    }

    /// The target extrapolated `tau_s` ahead from the operator's recent
    /// motion (held when it paused or jumped). Wait-free, O(1).
    pub fn target_at(&self, tau_s: f64) -> Transform {
        let s = tau_s.clamp(0.0, self.cfg.horizon.target_extrapolation_s);
        let pos = self.target.pos + self.target_v * s;
        let wn = sqrt(self.target_w.norm_squared());
        let rot = if wn * s > 1e-12 {
            rot_from_axis_angle(&(self.target_w / wn), wn * s) * self.target.rot
        } else {
            self.target.rot
        };
        Transform::new(rot, pos)
    }

    /// The target's estimated linear velocity, m/s (zero while held).
    pub fn target_velocity(&self) -> Vec3 {
        self.target_v
    }

    /// Update the target's motion estimate with this cycle's target.
    fn observe_target(&mut self, target: &Transform) {
        let h = &self.cfg.horizon;
        if !self.target_known {
            self.target = *target;
            self.target_known = true;
            self.target_since_s = 0.0;
            self.target_v = Vec3::zeros();
            self.target_w = Vec3::zeros();
            return;
        }
        self.target_since_s += self.cfg.cycle_s;
        if target.pos != self.target.pos || target.rot != self.target.rot {
            let dt = self.target_since_s.max(self.cfg.cycle_s);
            let v = (target.pos - self.target.pos) / dt;
            let w = so3_log(&(target.rot * self.target.rot.transpose())) / dt;
            let ok = v.iter().chain(w.iter()).all(|x| x.is_finite());
            if ok && v.norm_squared() <= h.target_max_speed_m_per_s * h.target_max_speed_m_per_s {
                // A light filter: half the new estimate.
                self.target_v = (self.target_v + v) * 0.5;
                self.target_w = (self.target_w + w) * 0.5;
            } else {
                // A jump (a new goal, a re-grip): hold rather than extrapolate.
                self.target_v = Vec3::zeros();
                self.target_w = Vec3::zeros();
            }
            self.target = *target;
            self.target_since_s = 0.0;
        } else if self.target_since_s > h.target_hold_after_s {
            self.target_v = Vec3::zeros();
            self.target_w = Vec3::zeros();
        }
    }

    /// One control cycle: shift the plan, iterate, return knot 1 (the
    /// configuration for the command shaper) and the report (knot 1's
    /// errors and clearance). Wait-free,
    /// bounded (see the module docs), no allocation, no panic. On
    /// [`SolveStatus::NonFinite`] the previous plan is kept.
    pub fn step(&mut self, model: &RobotModel, input: &StepInput<'_>, clock: &dyn Clock) -> (JointVector, SolveReport) {
        let t0 = clock.now_ns();
        let h_n = self.n_knots;
        self.observe_target(input.target);
        let (vlb, vub) = cycle_box(&self.cfg, model, input.q_cmd, input.speed_scale);
        let (lb, ub) = self.acceleration_box(model, input, &vlb, &vub);
        let backup = self.plan;
        self.shift_plan(input.q_cmd);
        for i in 0..model.dof() {
            self.plan[1][i] = self.plan[1][i].clamp(lb[i], ub[i]);
        }
        self.project(model, input.speed_scale);
        let changed = self.update_obstacles(input);
        if changed || !self.bp_valid {
            self.broad_phase(model);
        } else {
            for c in self.candidates[..self.n_candidates].iter_mut() {
                c.d0 = f64::NAN;
            }
            self.cover(model);
        }
        let mut report = SolveReport { candidates_dropped: self.candidates_dropped, ..SolveReport::EMPTY };
        let mut cur = 0;
        // The accepted iterate's and the trial's evaluations (`self.evs[cur]`,
        // `self.evs[1 - cur]`) and the factor are workspace: each cycle
        // writes what it reads.
        self.evaluate(model, input.q_cmd, true, true, cur);
        if !self.evs[cur].m.cost.is_finite() {
            self.plan = backup;
            report.iterations = 1;
            return (self.plan[1], report);
        }
        let mut status = SolveStatus::IterationBudget;
        let mut it = 0;
        // Knot 1's box this cycle: the acceleration box, or the wider box
        // (70 %, 100 % of the limit, the velocity box) that an iteration's
        // rows needed.
        let (mut relaxed_lb, mut relaxed_ub) = (lb, ub);
        while it < self.cfg.horizon.max_iterations {
            it += 1;
            // Assemble the banded normal equations, knots in the order H .. 1.
            let ev = &self.evs[cur];
            let mut diag_max = 0.0f64;
            for k in 1..=h_n {
                diag_max = diag_max.max(ev.h[k].diagonal().amax());
            }
            let damp = diagonal_damping(self.lambda, diag_max);
            let mut rhs = [VecN::zeros(); MAX_BLOCKS];
            for k in 1..=h_n {
                rhs[h_n - k] = -ev.g[k];
            }
            // Block b is knot H - b; A[b][b - 1 - m] couples knots k and k + 1 + m (diagonal).
            let diag = |b: usize| {
                let mut d = ev.h[h_n - b];
                for i in 0..MAX_JOINTS {
                    d[(i, i)] += damp;
                }
                d
            };
            let sub = |b: usize, m: usize| {
                let mut s = MatN::zeros();
                for i in 0..MAX_JOINTS {
                    s[(i, i)] = ev.couple[h_n - b][m][i];
                }
                s
            };
            if self.chol.factor_with(h_n, h_n - 1, diag, sub).is_err() {
                status = SolveStatus::NonFinite;
                break;
            }
            let r = self.chol.forward(&mut rhs);
            let s = self.chol.schur();
            let s = (s + s.transpose()) * 0.5;
            // Knot 1's QP: the same box and rows as single-step mode.
            let mut dlb = VecN::zeros();
            let mut dub = VecN::zeros();
            for i in 0..MAX_JOINTS {
                dlb[i] = relaxed_lb[i] - self.plan[1][i];
                dub[i] = relaxed_ub[i] - self.plan[1][i];
            }
            let mut duals = self.duals.warm_start(&ev.m.rows.key, ev.m.rows.n);
            let mut dx1 = VecN::zeros();
            let rows = ev.m.rows.as_slice();
            let warm = duals;
            let sweeps = self.cfg.qp_sweeps as usize;
            let mut qs = qp::solve_warm(&s, &(-r), &dlb, &dub, rows, sweeps, &mut dx1, &mut duals);
            // The rows cannot hold inside the acceleration box: clearance
            // first. Knot 1 gets a box for a larger acceleration, then the
            // velocity box alone, the first that lets the rows hold.
            let mut level = if self.follows_plan() { 0 } else { RELAX_LEVELS.len() };
            while qs != QpStatus::Failed
                && level < RELAX_LEVELS.len()
                && rows.iter().any(|row| row.c.dot(&dx1) < row.d - ROW_TOL_M)
            {
                let f = RELAX_LEVELS[level];
                level += 1;
                let (rlb, rub) = if f <= 0.0 {
                    (vlb, vub)
                } else if f > self.cfg.horizon.acceleration_fraction {
                    self.acceleration_box_for(model, input, &vlb, &vub, f)
                } else {
                    continue;
                };
                for i in 0..MAX_JOINTS {
                    dlb[i] = rlb[i] - self.plan[1][i];
                    dub[i] = rub[i] - self.plan[1][i];
                }
                duals = warm;
                qs = qp::solve_warm(&s, &(-r), &dlb, &dub, rows, sweeps, &mut dx1, &mut duals);
                relaxed_lb = rlb;
                relaxed_ub = rub;
            }
            if qs == QpStatus::Failed {
                status = SolveStatus::NonFinite;
                break;
            }
            self.duals.keep(&duals, &ev.m.rows.key, ev.m.rows.n);
            self.chol.backward(&mut rhs, &dx1);
            let merit_old = ev.m.merit();
            let accepted_plan = self.plan;
            let mut step = 0.0f64;
            for k in 1..=h_n {
                let dx = rhs[h_n - k];
                for i in 0..model.dof() {
                    step = step.max(dx[i].abs());
                    self.plan[k][i] += dx[i];
                }
            }
            for i in 0..model.dof() {
                self.plan[1][i] = self.plan[1][i].clamp(relaxed_lb[i], relaxed_ub[i]);
            }
            self.project(model, input.speed_scale);
            // Knots of the trial that left the candidates' reach: collect them around it.
            self.cover(model);
            // The Gauss-Newton model's decrease for the step actually taken
            // (after the clamp and the projection; cost = sum of w r^2, g and H halved).
            let ev = &self.evs[cur];
            let mut predicted = 0.0;
            for k in 1..=h_n {
                let d = VecN::from_fn(|i, _| self.plan[k][i] - accepted_plan[k][i]);
                predicted -= model_change(&ev.g[k], &ev.h[k], &d);
                for m in 0..2 {
                    let k2 = k + 1 + m;
                    if k2 <= h_n {
                        for i in 0..MAX_JOINTS {
                            predicted -= 2.0 * ev.couple[k][m][i] * d[i] * (self.plan[k2][i] - accepted_plan[k2][i]);
                        }
                    }
                }
            }
            // The last iteration's trial is only judged (merit) and
            // reported: its Gauss-Newton model is not formed.
            let last = it >= self.cfg.horizon.max_iterations;
            self.evaluate(model, input.q_cmd, false, !last, 1 - cur);
            if !self.evs[1 - cur].m.cost.is_finite() {
                self.plan = accepted_plan;
                status = SolveStatus::NonFinite;
                break;
            }
            let merit_new = self.evs[1 - cur].m.merit();
            let accepted = merit_new <= merit_old;
            // As in single-step mode: a feasible step whose decrease the model
            // predicted ends the cycle.
            let exact = model_exact(accepted, self.evs[1 - cur].m.violation, merit_old - merit_new, predicted);
            if accepted {
                cur = 1 - cur;
            } else {
                self.plan = accepted_plan;
            }
            self.lambda = cycle_schedule(self.lambda, accepted);
            if cycle_converged(step, accepted, exact) {
                status = SolveStatus::Converged;
                break;
            }
            if budget_spent(clock, t0, self.cfg.horizon.time_budget_ns) {
                status = SolveStatus::TimeBudget;
                break;
            }
        }
        if status == SolveStatus::NonFinite {
            self.plan = backup;
            report.iterations = it.max(1);
            return (self.plan[1], report);
        }
        let report = self.evs[cur].m.report(status, it, self.candidates_dropped);
        (self.plan[1], report)
    }

    /// Whether knot 1 is bounded by the acceleration box, so that the plan
    /// starts at the command's velocity and the shaper can follow it
    /// ([`Self::first_interval_acceleration`]). Wait-free, O(1).
    pub fn follows_plan(&self) -> bool {
        self.cfg.horizon.acceleration_fraction > 0.0
    }

    /// The plan's acceleration on its first interval: from `(q_cmd, v_cmd)`
    /// to knot 1 at constant acceleration, `a = 2 (q_1 - q_cmd - v_cmd t_1) / t_1^2`
    /// (rad/s^2). Wait-free, O(dof).
    pub fn first_interval_acceleration(&self, q_cmd: &JointVector, v_cmd: &JointVector) -> JointVector {
        let t1 = self.t[1];
        let mut a = [0.0; MAX_JOINTS];
        for i in 0..MAX_JOINTS {
            a[i] = 2.0 * (self.plan[1][i] - q_cmd[i] - v_cmd[i] * t1) / (t1 * t1);
        }
        a
    }

    /// Knot 1's box: the velocity box `(vlb, vub)` intersected with where
    /// knot 1 can be when the first interval starts at the command's
    /// velocity and accelerates at most `acceleration_fraction` of each
    /// joint's limit (`q + v t1 +- a t1^2 / 2`). Where the two do not meet
    /// (the command moves faster than the velocity box allows), the velocity
    /// box's edge nearest the extrapolation. Wait-free, O(dof).
    fn acceleration_box(&self, model: &RobotModel, input: &StepInput<'_>, vlb: &VecN, vub: &VecN) -> (VecN, VecN) {
        self.acceleration_box_for(model, input, vlb, vub, self.cfg.horizon.acceleration_fraction)
    }

    /// [`Self::acceleration_box`] for the share `frac` of the acceleration limits.
    fn acceleration_box_for(
        &self,
        model: &RobotModel,
        input: &StepInput<'_>,
        vlb: &VecN,
        vub: &VecN,
        frac: f64,
    ) -> (VecN, VecN) {
        let t1 = self.t[1];
        let (mut lb, mut ub) = (*vlb, *vub);
        if frac <= 0.0 {
            return (lb, ub);
        }
        for (i, j) in model.joints().iter().enumerate() {
            let v = input.v_cmd[i];
            let reach = 0.5 * frac * j.limits.qdd_max * t1 * t1;
            if !(v.is_finite() && reach.is_finite()) {
                continue;
            }
            let c = input.q_cmd[i] + v * t1;
            let (l, u) = ((c - reach).max(vlb[i]), (c + reach).min(vub[i]));
            if l <= u {
                lb[i] = l;
                ub[i] = u;
            } else {
                let e = c.clamp(vlb[i], vub[i]);
                lb[i] = e;
                ub[i] = e;
            }
        }
        (lb, ub)
    }

    /// The warm start: the previous plan one cycle later (linear between
    /// knots, the last knot held), anchored at the new command.
    fn shift_plan(&mut self, q_cmd: &JointVector) {
        let h_n = self.n_knots;
        let old = self.plan;
        let dt = self.cfg.cycle_s;
        for k in 1..=h_n {
            let tau = self.t[k] + dt;
            let mut j = 0;
            while j < h_n && self.t[j + 1] < tau {
                j += 1;
            }
            if j >= h_n {
                self.plan[k] = old[h_n];
            } else {
                let (ta, tb) = (self.t[j], self.t[j + 1]);
                let a = if tb > ta { ((tau - ta) / (tb - ta)).clamp(0.0, 1.0) } else { 1.0 };
                for i in 0..MAX_JOINTS {
                    self.plan[k][i] = old[j][i] + a * (old[j + 1][i] - old[j][i]);
                }
            }
        }
        self.plan[0] = *q_cmd;
    }

    /// Knots 2..: inside the inset limits and within the planning velocity of the previous knot.
    fn project(&mut self, model: &RobotModel, speed_scale: f64) {
        let scale = if speed_scale.is_finite() { speed_scale.clamp(0.0, 1.0) } else { 0.0 };
        let m = self.cfg.joint_limit_margin_rad;
        for k in 2..=self.n_knots {
            let dt = self.t[k] - self.t[k - 1];
            for (i, j) in model.joints().iter().enumerate() {
                let reach = j.limits.qd_max * self.cfg.velocity_fraction * scale * dt;
                let prev = self.plan[k - 1][i];
                let mut x = self.plan[k][i].clamp(prev - reach, prev + reach);
                let lo = j.limits.q_min + m;
                let hi = j.limits.q_max - m;
                if lo <= hi {
                    x = x.clamp(lo, hi);
                }
                self.plan[k][i] = x;
            }
        }
    }

    /// Take this cycle's obstacles; returns whether they (or their lookahead) changed.
    fn update_obstacles(&mut self, input: &StepInput<'_>) -> bool {
        let dt = if input.obstacle_lookahead_s.is_finite() { input.obstacle_lookahead_s.max(0.0) } else { 0.0 };
        if !self.obs.update(input.obstacles, dt) {
            return false;
        }
        self.obs_speed_max = 0.0;
        for (speed, o) in self.obs_speed.iter_mut().zip(self.obs.buffer.as_slice()) {
            *speed = sqrt(o.velocity.norm_squared());
            // A speed that is not finite makes the maximum infinite.
            let s = if speed.is_finite() { *speed } else { f64::INFINITY };
            self.obs_speed_max = self.obs_speed_max.max(s);
        }
        for k in 0..=MAX_KNOTS {
            self.pred[k] = self.cfg.horizon.prediction(self.cfg.lookahead_s, dt, k);
        }
        true
    }

    /// Bring the candidates to the current plan: nothing while every knot
    /// stays within the broad phase's slack of where it was last scanned;
    /// else a rescan of the knots that left it ([`Self::rescan`]), or the
    /// whole broad phase when the candidates are not valid or the rescans
    /// have added more than an eighth to them since it last ran (a pair no
    /// longer near still costs every knot its bound check). Wait-free,
    /// O(H dof^2) when covered.
    fn cover(&mut self, model: &RobotModel) {
        if !self.bp_valid {
            self.broad_phase(model);
            return;
        }
        let mut left = 0u32;
        for k in 1..=self.n_knots {
            let mv = self.layout.motion(model.dof(), &self.bp_ref[k], &self.plan[k]);
            if mv.iter().any(|m| *m > BROAD_PHASE_SLACK_M) {
                left |= 1 << k;
            }
        }
        if left == 0 {
            return;
        }
        #[cfg(test)]
        if self.whole_broad_phase_only {
            self.broad_phase(model);
            return;
        }
        if self.n_candidates * 8 > 9 * self.n_candidates_full + 8 {
            self.broad_phase(model);
        } else {
            #[cfg(test)]
            {
                self.rescans += 1;
            }
            self.rescan(model, left);
        }
    }

    /// The broad phase of the knots in `knots` (bit `k`: knot `k`) only,
    /// adding the pairs they find to the candidates (none is removed until
    /// the whole broad phase runs again). A pair not among the candidates
    /// was at least the broad phase's reach away at every other knot `j`
    /// when `j` was last scanned, so it starts with that bound less how far
    /// `j` has moved since (to `lb_ref[j]`). Wait-free, O(knots rescanned
    /// * frames * obstacles).
    fn rescan(&mut self, model: &RobotModel, knots: u32) {
        let obstacles = self.obs.buffer.as_slice();
        let reach = self.cfg.collision_influence_m + BROAD_PHASE_SLACK_M;
        let dof = model.dof();
        let h_n = self.n_knots;
        let rescanned = |k: usize| knots & (1 << k) != 0;
        // `unseen[k - 1][f]`: the bound of a new pair of frame `f` at knot `k`.
        let mut unseen = [[lower_q(reach); MAX_FRAMES]; MAX_KNOTS];
        for k in 1..=h_n {
            if !rescanned(k) {
                let mv = self.layout.motion(dof, &self.bp_ref[k], &self.lb_ref[k]);
                for f in 0..MAX_FRAMES {
                    unseen[k - 1][f] = lower_q(reach - mv[f]);
                }
            }
        }
        let bounds = *Scene::new(obstacles).bounds();
        for k in 1..=h_n {
            if !rescanned(k) {
                continue;
            }
            self.bp_ref[k] = self.plan[k];
            self.lb_ref[k] = self.plan[k];
            // Not kept by this scan: at least `reach` away.
            for b in self.lb[k - 1][..self.n_candidates].iter_mut() {
                *b = lower_q(reach);
            }
            if self.obs.buffer.as_slice().is_empty() || model.spheres().is_empty() {
                continue;
            }
            self.scan_knot(model, &bounds, k, reach, &unseen);
        }
        self.bp_valid = self.candidates_dropped == 0;
    }

    /// Collect (sphere, obstacle) pairs within the influence distance plus
    /// the slack at some knot of the current plan, obstacles as each knot
    /// predicts them.
    fn broad_phase(&mut self, model: &RobotModel) {
        for c in self.candidates[..self.n_candidates].iter() {
            let idx = c.sphere as usize * MAX_OBSTACLES + c.obstacle as usize;
            if let Some(p) = self.pair_index.get_mut(idx) {
                *p = 0;
            }
        }
        self.n_candidates = 0;
        self.candidates_dropped = 0;
        self.bp_ref = self.plan;
        self.lb_ref = self.plan;
        self.bp_valid = true;
        let obstacles = self.obs.buffer.as_slice();
        if obstacles.is_empty() || model.spheres().is_empty() {
            return;
        }
        let reach = self.cfg.collision_influence_m + BROAD_PHASE_SLACK_M;
        let bounds = *Scene::new(obstacles).bounds();
        // Not within reach at the other knots (so far): at least `reach` away there.
        let unseen = [[lower_q(reach); MAX_FRAMES]; MAX_KNOTS];
        for k in 1..=self.n_knots {
            self.scan_knot(model, &bounds, k, reach, &unseen);
        }
        self.n_candidates_full = self.n_candidates;
        // Too many pairs: the reach is not guaranteed; rebuild next cycle.
        self.bp_valid = self.candidates_dropped == 0;
    }

    /// Knot `k`'s broad phase at the current plan: every pair within
    /// `reach` there lowers its bound at `k`, or becomes a candidate with
    /// the bounds `unseen[j - 1][frame]` at the other knots `j`.
    fn scan_knot(
        &mut self,
        model: &RobotModel,
        bounds: &SceneBounds,
        k: usize,
        reach: f64,
        unseen: &[[i16; MAX_FRAMES]; MAX_KNOTS],
    ) {
        let scene = Scene::with_bounds(self.obs.buffer.as_slice(), bounds);
        let q = self.plan[k];
        forward_kinematics(model, &q, &mut self.kin);
        sphere_centers(model, &self.kin, &mut self.centres);
        let pred = self.pred[k];
        for f in 1..=model.dof() {
            let fi = f.min(MAX_FRAMES - 1);
            self.layout.frame_pairs(model, &self.kin, &self.centres, f, &scene, reach, &pred, |si, oi, lb| {
                let idx = si * MAX_OBSTACLES + oi;
                let Some(slot) = self.pair_index.get(idx).copied() else { return };
                if slot > 0 {
                    let b = &mut self.lb[k - 1][slot as usize - 1];
                    *b = (*b).min(lower_q(lb));
                } else if self.n_candidates < MAX_HORIZON_CANDIDATES {
                    self.candidates[self.n_candidates] =
                        Candidate { sphere: si as u8, obstacle: oi as u8, d0: f64::NAN };
                    for kk in 0..MAX_KNOTS {
                        self.lb[kk][self.n_candidates] = unseen[kk][fi];
                    }
                    self.lb[k - 1][self.n_candidates] = lower_q(lb);
                    self.cand_frame[self.n_candidates] = fi as u8;
                    self.n_candidates += 1;
                    self.pair_index[idx] = self.n_candidates as u16;
                } else {
                    self.candidates_dropped += 1;
                }
            });
        }
    }

    /// Costs, gradients, the banded Gauss-Newton Hessian and knot 1's rows
    /// at the current plan.
    ///
    /// With `gauss_newton` false only what is measured is (cost, violation,
    /// knot 1's errors, rows and clearance): the blocks and gradients of the
    /// pose, manipulability and collision terms are left out, the cost is
    /// the same to the bit.
    fn evaluate(&mut self, model: &RobotModel, q_cmd: &JointVector, first: bool, gauss_newton: bool, e: usize) {
        let n = model.dof();
        let h_n = self.n_knots;
        let cfg = self.cfg;
        // Reset what this evaluation accumulates into (the per-knot blocks
        // and gradients are assigned below; the rows past `n_rows` are unused).
        self.evs[e].m.cost = 0.0;
        self.evs[e].m.violation = 0.0;
        self.evs[e].m.rows.n = 0;
        self.evs[e].m.pos_err = f64::INFINITY;
        self.evs[e].m.rot_err = f64::INFINITY;
        self.evs[e].m.min_dist = f64::INFINITY;
        self.evs[e].m.manip = 0.0;
        for c in self.evs[e].couple.iter_mut().take(h_n + 1) {
            *c = [[0.0; MAX_JOINTS]; 2];
        }
        let mut cost = 0.0;
        for k in 1..=h_n {
            let q = self.plan[k];
            let cost_before = cost;
            forward_kinematics(model, &q, &mut self.kin);
            tip_jacobian(model, &self.kin, &mut self.jac);
            let mut h = MatN::zeros();
            let mut g = VecN::zeros();
            for i in n..MAX_JOINTS {
                h[(i, i)] = 1.0;
            }
            // 1. Pose tracking on the extrapolated target.
            let target = self.target_at(self.t[k]);
            let (pos_err, rot_err) = if gauss_newton {
                pose_tracking(&cfg, &self.kin, &self.jac, &target, &mut h, &mut g, &mut cost)
            } else {
                pose_cost(&cfg, &self.kin, &target, &mut cost)
            };
            if k == 1 {
                self.evs[e].m.pos_err = pos_err;
                self.evs[e].m.rot_err = rot_err;
            }
            // 2. Joint-limit barrier, 4. posture.
            for (i, joint) in model.joints().iter().enumerate() {
                limit_and_posture(&cfg, joint, i, q[i], cfg.w_joint_limit, cfg.w_posture, &mut h, &mut g, &mut cost);
            }
            // 6. Manipulability.
            let manip = if gauss_newton {
                manipulability_term(&cfg, model, &self.kin, &self.jac, &mut h, &mut g, &mut cost)
            } else {
                manipulability_cost(&cfg, &self.jac, &mut cost)
            };
            if let Some(m) = manip {
                if k == 1 {
                    self.evs[e].m.manip = m;
                }
            }
            // 7. Collision against the obstacles predicted for this knot.
            if self.n_candidates > 0 {
                let c = self.collision(model, k, &q, first, gauss_newton, e, &mut h, &mut g);
                if !c.is_finite() {
                    self.evs[e].m.cost = f64::NAN;
                    return;
                }
                cost += c;
            }
            // The running costs as a quadrature over time: each knot weighs
            // its interval (knot 1, `lookahead_s` after the command, less).
            let wk = (self.t[k] - self.t[k - 1]) / cfg.horizon.knot_dt_s;
            cost = cost_before + wk * (cost - cost_before);
            h *= wk;
            g *= wk;
            for i in n..MAX_JOINTS {
                h[(i, i)] = 1.0;
            }
            self.evs[e].h[k] = h;
            self.evs[e].g[k] = g;
        }
        // Terms between knots, per joint: 3. velocity limits (and damping), 5. smoothness.
        for (i, joint) in model.joints().iter().enumerate() {
            let v_plan = joint.limits.qd_max * cfg.velocity_fraction;
            let x = |k: usize| if k == 0 { q_cmd[i] } else { self.plan[k][i] };
            for k in 1..=h_n {
                let dt = self.t[k] - self.t[k - 1];
                let v = (x(k) - x(k - 1)) / dt;
                let over = v.abs() - cfg.velocity_soft_fraction * v_plan;
                if over > 0.0 {
                    let s = if v < 0.0 { -1.0 } else { 1.0 };
                    let res = Residual {
                        knots: [k - 1, k, 0],
                        coeff: [-s / dt, s / dt, 0.0],
                        len: 2,
                        r: over,
                        w: cfg.w_velocity,
                    };
                    cost += add_residual(&mut self.evs[e], i, &res, gauss_newton);
                }
                let w_v = cfg.horizon.w_plan_velocity * dt;
                if w_v > 0.0 {
                    let res =
                        Residual { knots: [k - 1, k, 0], coeff: [-1.0 / dt, 1.0 / dt, 0.0], len: 2, r: v, w: w_v };
                    cost += add_residual(&mut self.evs[e], i, &res, gauss_newton);
                }
            }
            let w_a = cfg.horizon.w_acceleration;
            if w_a > 0.0 {
                for k in 1..h_n {
                    let da = self.t[k] - self.t[k - 1];
                    let db = self.t[k + 1] - self.t[k];
                    let bar = 0.5 * (da + db);
                    let a = ((x(k + 1) - x(k)) / db - (x(k) - x(k - 1)) / da) / bar;
                    let res = Residual {
                        knots: [k - 1, k, k + 1],
                        coeff: [1.0 / (da * bar), -(1.0 / da + 1.0 / db) / bar, 1.0 / (db * bar)],
                        len: 3,
                        r: a,
                        w: w_a * bar,
                    };
                    cost += add_residual(&mut self.evs[e], i, &res, gauss_newton);
                }
            }
        }
        let finite = cost.is_finite() && (1..=h_n).all(|k| self.evs[e].g[k].iter().all(|v| v.is_finite()));
        self.evs[e].m.cost = if finite { cost } else { f64::NAN };
    }

    /// Knot `k`'s collision terms into `h`, `g` (and, for knot 1, the hard
    /// rows, the violation and the clearance into `ev`); returns their cost
    /// (NaN on a non-finite distance).
    #[allow(clippy::too_many_arguments)]
    fn collision(
        &mut self,
        model: &RobotModel,
        k: usize,
        q: &JointVector,
        first: bool,
        gauss_newton: bool,
        e: usize,
        h: &mut MatN,
        g: &mut VecN,
    ) -> f64 {
        let cfg = &self.cfg;
        let n = model.dof();
        sphere_centers(model, &self.kin, &mut self.centres);
        if k == 1 && first {
            self.centres_first = self.centres;
        }
        let mv = self.layout.motion(n, &self.lb_ref[k], q);
        let infl = cfg.collision_influence_m;
        let d_hard = cfg.collision_margin_m + cfg.collision_buffer_m;
        let rate = cfg.collision_damper_rate_per_s * cfg.cycle_s;
        let w_c = cfg.w_collision;
        let w_b = w_c * cfg.horizon.collision_barrier_scale;
        let pred = self.pred[k];
        let spheres = model.spheres();
        let obstacles = self.obs.buffer.as_slice();
        // Obstacle `o` as knot `k` sees it, at sphere centre `p` of radius `r`.
        let distance = |o: &Obstacle, p: &Vec3, r: f64| {
            let sd = o.primitive.distance_to_sphere(&(p - o.velocity * pred.tau_s), r);
            (sd.distance - pred.margin_growth_m, sd.gradient)
        };
        let mut cost = 0.0;
        let mut skipped_min = f64::INFINITY;
        // Knots 2..: a pair matters only below its penalty band or its
        // barrier; `quiet_from` bounds both from above (see `Quiet`), so a
        // pair whose distance (or its lower bound) is at least that adds
        // nothing to any term, and is skipped without changing the result.
        // Knot 1 measures every pair within the influence distance (its
        // rows and its reported clearance need them).
        // The twists are needed only once a pair is within the influence
        // distance (knots 2.. with a barrier: for the arm's approach).
        let mut twist = None;
        let mut quiet = if k >= 2 {
            let mut frame_twist = [[0.0f64; 6]; MAX_FRAMES];
            if w_b > 0.0 {
                let s = twist.get_or_insert_with(|| joint_twists(model, &self.kin));
                let dt = self.t[k] - self.t[k - 1];
                let mut acc = [0.0f64; 6];
                for j in 0..n.min(MAX_FRAMES - 1) {
                    let v = (self.plan[k][j] - self.plan[k - 1][j]) / dt;
                    for a in 0..6 {
                        acc[a] += s[j][a] * v;
                    }
                    frame_twist[j + 1] = acc;
                }
                // Frames past the chain's joints move with all of them.
                for t in frame_twist.iter_mut().skip(n + 1) {
                    *t = acc;
                }
            }
            Some(Quiet::new(cfg, d_hard, w_b > 0.0, frame_twist))
        } else {
            None
        };
        #[cfg(test)]
        if self.measure_every_pair {
            quiet = None;
        }
        // Pass 1, in whole units of `lower_q`: a pair whose bound is at or
        // beyond its frame's quiet distance (every pair of the frame is quiet
        // from there, `Quiet::frame_from`; knot 1: the influence distance)
        // is skipped without a float operation; the rest go to pass 2.
        let mut far_q = [i32::MAX; MAX_FRAMES];
        let mut mv_q = [0i32; MAX_FRAMES];
        for f in 0..MAX_FRAMES {
            mv_q[f] = motion_q(mv[f]);
            let (c_local, r) = self.layout.frame_bound(f);
            if r >= 0.0 {
                let from = match &quiet {
                    Some(qt) => {
                        qt.frame_from(self.obs_speed_max, f, &self.kin.world_t_frame[f].transform_point(&c_local), r)
                    }
                    None => infl,
                };
                far_q[f] = threshold_q(from);
            }
        }
        let mut n_near = 0;
        let mut far_min_q = i32::MAX;
        #[cfg(test)]
        let infl_q = threshold_q(infl);
        let lbk = &mut self.lb[k - 1];
        for ci in 0..self.n_candidates {
            let fr = self.cand_frame[ci] as usize;
            let b = lbk[ci] as i32 - mv_q[fr];
            if b >= far_q[fr] {
                if first {
                    // Still a lower bound at the new reference (this iterate).
                    lbk[ci] = b.max(i16::MIN as i32) as i16;
                }
                far_min_q = far_min_q.min(b);
                #[cfg(test)]
                if b < infl_q {
                    self.quiet_skips += 1;
                }
            } else {
                self.near[n_near] = ci as u16;
                n_near += 1;
            }
        }
        if far_min_q < i32::MAX {
            skipped_min = far_min_q as f64 * 1e-4;
        }
        // Pass 2: the pairs near enough to matter, one by one.
        let mut wrenches = FrameWrenches::new();
        for ni in 0..n_near {
            let ci = self.near[ni] as usize;
            let fr = self.cand_frame[ci] as usize;
            let c = self.candidates[ci];
            let moved = mv[fr];
            let bound = lb_m(self.lb[k - 1][ci]) - moved;
            let quiet_from = match &mut quiet {
                Some(qt) if bound < infl => {
                    let v_o = self.obs_speed.get(c.obstacle as usize).copied().unwrap_or(f64::INFINITY);
                    qt.from(v_o, fr, c.sphere as usize, &self.centres)
                }
                _ => infl,
            };
            if bound >= quiet_from {
                #[cfg(test)]
                if bound < infl {
                    self.quiet_skips += 1;
                }
                if first && moved > 0.0 {
                    // Still a lower bound at the new reference (this iterate).
                    self.lb[k - 1][ci] = lower_q(bound);
                }
                skipped_min = skipped_min.min(bound);
                continue;
            }
            let s = &spheres[c.sphere as usize];
            let Some(o) = obstacles.get(c.obstacle as usize) else { continue };
            let p = self.centres[c.sphere as usize];
            let (d, u) = distance(o, &p, s.radius);
            if !d.is_finite() {
                return f64::NAN;
            }
            if first {
                self.lb[k - 1][ci] = lower_q(d);
            }
            if k == 1 {
                self.evs[e].m.min_dist = self.evs[e].m.min_dist.min(d);
            }
            if d >= quiet_from {
                #[cfg(test)]
                if d < infl {
                    self.quiet_skips += 1;
                }
                continue;
            }
            let twist = twist.get_or_insert_with(|| joint_twists(model, &self.kin));
            let (w, fj) = wrenches.pair(&p, &u, fr.min(n));
            let (mut wh, mut wg) = (0.0, 0.0);
            if let Some(r) = penalty_residual(cfg, d_hard, d, o.velocity.dot(&u)) {
                cost += w_c * r * r;
                (wh, wg) = (w_c, w_c * r);
            }
            // The reserve: what the obstacle's approach covers in its lead
            // time, plus what the plan's own approach into knot k covers in
            // the arm's (the plan brakes before it needs the velocity box).
            let mut d_rate = 0.0;
            if k >= 2 && w_b > 0.0 {
                let dt = self.t[k] - self.t[k - 1];
                for j in 0..fj {
                    d_rate += wrench_rate(&w, &twist[j]) * (self.plan[k][j] - self.plan[k - 1][j]) / dt;
                }
            }
            let reserve = (cfg.horizon.collision_barrier_lead_s * o.velocity.dot(&u)
                - cfg.horizon.collision_barrier_arm_lead_s * d_rate)
                .max(0.0);
            let d_bar = d_hard + reserve;
            if k >= 2 && d < d_bar && w_b > 0.0 {
                let rb = d_bar - d;
                cost += w_b * rb * rb;
                wh += w_b;
                wg += w_b * rb;
            }
            if gauss_newton {
                wrenches.add_summed(fj, &w, wh, wg);
            }
            if k == 1 {
                let at_first = &self.centres_first[c.sphere as usize];
                let d0 = first_distance(&mut self.candidates[ci], first, d, || distance(o, at_first, s.radius).0);
                self.evs[e].m.violation += hard_violation(d, d_hard);
                let d_req = damper_target(d0, d_hard, rate, cfg.collision_push_max_m);
                self.evs[e].m.rows.offer(DamperRows::key_of(s.frame, c.obstacle), d, d_req - d, &w, fj);
            }
        }
        if let (Some(twist), true) = (&twist, gauss_newton) {
            wrenches.fold(twist, h, g);
            if k == 1 {
                self.evs[e].m.rows.fill_coefficients(twist);
            }
        }
        if first {
            self.lb_ref[k] = *q;
        }
        // Knot 1's reported clearance stays exact among the candidates.
        if k == 1 && skipped_min < self.evs[e].m.min_dist {
            let (lb, cand_frame, candidates, centres) = (&self.lb, &self.cand_frame, &self.candidates, &self.centres);
            // After the refresh on a first evaluation the bound is relative to `q` itself.
            let bound = |ci: usize| lb_m(lb[k - 1][ci]) - if first { 0.0 } else { mv[cand_frame[ci] as usize] };
            let measure = |ci: usize| {
                let c = &candidates[ci];
                match obstacles.get(c.obstacle as usize) {
                    Some(o) => distance(o, &centres[c.sphere as usize], spheres[c.sphere as usize].radius).0,
                    None => f64::INFINITY,
                }
            };
            self.evs[e].m.min_dist = exact_clearance(self.n_candidates, infl, self.evs[e].m.min_dist, bound, measure);
        }
        cost
    }
}

/// A distance lower bound in units of 0.1 mm, rounded down (lower bounds
/// stay lower bounds; beyond 3.2 m it saturates, which only lowers it).
fn lower_q(v: f64) -> i16 {
    let u = v * 1e4;
    if u >= i16::MAX as f64 {
        i16::MAX
    } else if u <= i16::MIN as f64 {
        i16::MIN
    } else {
        // `floor` by truncation, exact on this range (`libm::floor` is a
        // software routine on the baseline x86-64 target, which has no
        // SSE4.1 `roundsd`, and was a visible share of a horizon cycle).
        // NaN gives 0, as `floor` then `as` did.
        let t = u as i32;
        (if t as f64 > u { t - 1 } else { t }) as i16
    }
}

/// Where a pair of knot `k >= 2` stops mattering: its penalty band
/// (`d_hard + band + lead * closing`, at most the influence distance) and
/// its barrier (`d_hard + barrier_lead * closing + arm_lead * approach`),
/// each bounded from above: the obstacle's speed for its closing speed, and
/// the speed of the sphere centre under the knot's joint rates for the
/// arm's approach (the approach is that velocity along the distance's unit
/// gradient). A pair at or beyond it adds nothing to the cost, gradient or
/// Hessian. A plain value, built once per knot evaluation.
struct Quiet {
    /// `d_hard + band`, the penalty's lead (s), the influence distance.
    band_m: f64,
    lead_s: f64,
    infl_m: f64,
    /// `d_hard`, the barrier's two leads (s) (`None`: no barrier).
    d_hard_m: f64,
    barrier: Option<(f64, f64)>,
    /// Per frame: its spatial velocity under the knot's joint rates
    /// (origin velocity, angular velocity; the twists summed).
    frame_twist: [[f64; 6]; MAX_FRAMES],
    /// Per sphere: its centre's speed, m/s, once measured (NaN: not yet).
    sphere_speed: [f64; MAX_SPHERES],
}

impl Quiet {
    /// Above the bounds by this (metres), for the rounding of the exact terms.
    const SLACK_M: f64 = 1e-9;

    fn new(cfg: &SolverConfig, d_hard: f64, barrier: bool, frame_twist: [[f64; 6]; MAX_FRAMES]) -> Self {
        Self {
            band_m: d_hard + cfg.collision_penalty_band_m,
            lead_s: cfg.collision_penalty_lead_s,
            infl_m: cfg.collision_influence_m,
            d_hard_m: d_hard,
            barrier: barrier
                .then_some((cfg.horizon.collision_barrier_lead_s, cfg.horizon.collision_barrier_arm_lead_s)),
            frame_twist,
            sphere_speed: [f64::NAN; MAX_SPHERES],
        }
    }

    /// At least [`Self::from`] for every sphere of frame `f` and every
    /// obstacle of speed at most `v_max`: a sphere's centre speed bounded
    /// by the frame's bounding sphere (centre `c`, world; radius `r`).
    /// Wait-free, O(1).
    #[inline(always)]
    fn frame_from(&self, v_max: f64, f: usize, c: &Vec3, r: f64) -> f64 {
        let speed = match (self.barrier, self.frame_twist.get(f)) {
            (Some(_), Some(s)) => {
                let (v, w) = (Vec3::new(s[0], s[1], s[2]), Vec3::new(s[3], s[4], s[5]));
                Some(sqrt((v + w.cross(c)).norm_squared()) + sqrt(w.norm_squared()) * r)
            }
            _ => None,
        };
        self.quiet_at(v_max, speed)
    }

    /// Where a pair with an obstacle of speed `v_o` and a sphere centre of
    /// speed `arm_speed` (m/s; `None`: not known, so no bound from the
    /// barrier) stops mattering, at most the influence distance (NaN gives
    /// the influence distance). Wait-free, O(1).
    #[inline(always)]
    fn quiet_at(&self, v_o: f64, arm_speed: Option<f64>) -> f64 {
        let pen = (self.band_m + self.lead_s * v_o).min(self.infl_m);
        let bar = match (self.barrier, arm_speed) {
            (Some((lead, arm_lead)), Some(speed)) => self.d_hard_m + lead * v_o + arm_lead * speed,
            (Some(_), None) => f64::INFINITY,
            (None, _) => f64::NEG_INFINITY,
        };
        let q = if bar.is_nan() { self.infl_m } else { pen.max(bar) + Self::SLACK_M };
        if q < self.infl_m {
            q
        } else {
            self.infl_m
        }
    }

    /// The distance from which a pair of sphere `si` (on frame `f`, centres
    /// `centres`) and an obstacle of speed `v_o` (m/s) adds nothing: at most
    /// the influence distance (NaN gives the influence distance).
    /// Wait-free, O(1).
    #[inline(always)]
    fn from(&mut self, v_o: f64, f: usize, si: usize, centres: &[Vec3; MAX_SPHERES]) -> f64 {
        let speed = match (self.barrier, self.frame_twist.get(f), self.sphere_speed.get_mut(si), centres.get(si)) {
            (Some(_), Some(s), Some(speed), Some(p)) => {
                if speed.is_nan() {
                    let (v, w) = (Vec3::new(s[0], s[1], s[2]), Vec3::new(s[3], s[4], s[5]));
                    *speed = sqrt((v + w.cross(p)).norm_squared());
                }
                Some(*speed)
            }
            _ => None,
        };
        self.quiet_at(v_o, speed)
    }
}

/// `ceil(u)` by truncation, for `|u| < 2^31` (see `lower_q`).
fn ceil_i32(u: f64) -> i32 {
    let t = u as i32;
    if (t as f64) < u {
        t + 1
    } else {
        t
    }
}

/// A motion bound (metres) in whole units of [`lower_q`], rounded up (0
/// for none; NaN or beyond 100 km: so large that no bound survives it).
fn motion_q(m: f64) -> i32 {
    let u = m * 1e4;
    if u <= 0.0 {
        0
    } else if u < 1e9 {
        ceil_i32(u)
    } else {
        1_000_000_000
    }
}

/// The smallest [`lower_q`] value whose metres are certainly beyond `d`
/// (one unit above it, for the rounding; NaN: never reached).
fn threshold_q(d: f64) -> i32 {
    let u = d * 1e4;
    if u > -1e9 && u < 1e9 {
        ceil_i32(u) + 1
    } else if u <= -1e9 {
        i32::MIN
    } else {
        i32::MAX
    }
}

/// The metres of a [`lower_q`] value.
fn lb_m(q: i16) -> f64 {
    q as f64 * 1e-4
}

/// Add `w r^2` of a residual linear in up to three knots of joint `i`
/// (knot 0 is fixed) to the gradient, the diagonal blocks and the
/// couplings (without `gauss_newton`: nothing, the cost only); returns its cost.
fn add_residual(ev: &mut Eval, i: usize, res: &Residual, gauss_newton: bool) -> f64 {
    if !gauss_newton {
        return res.w * res.r * res.r;
    }
    let wr = res.w * res.r;
    for p in 0..res.len {
        let kp = res.knots[p];
        if kp == 0 {
            continue;
        }
        ev.g[kp][i] += wr * res.coeff[p];
        for q in 0..=p {
            let kq = res.knots[q];
            if kq == 0 {
                continue;
            }
            let v = res.w * res.coeff[p] * res.coeff[q];
            if kp == kq {
                ev.h[kp][(i, i)] += if p == q { v } else { 2.0 * v };
            } else {
                let (lo, hi) = if kp < kq { (kp, kq) } else { (kq, kp) };
                let m = hi - lo - 1;
                if m < 2 {
                    ev.couple[lo][m][i] += v;
                }
            }
        }
    }
    res.w * res.r * res.r
}

#[cfg(test)]
mod tests {
    use super::super::config::{HorizonConfig, SolverMode};
    use super::super::single_step::Solver;
    use super::*;
    use crate::clock::NoClock;
    use crate::fixtures::fr3_chain;
    use crate::geometry::{Capsule, Sphere};
    use crate::model::READY_Q;
    use crate::obstacles::ObstacleBuffer;

    fn cfg_h(knots: u32) -> SolverConfig {
        SolverConfig {
            mode: SolverMode::Horizon,
            horizon: HorizonConfig { knots, ..Default::default() },
            ..Default::default()
        }
    }

    #[test]
    fn config_validation_names_the_field() {
        let mut c = HorizonConfig::default();
        assert_eq!(c.validate(), Ok(()));
        c.knots = 1;
        assert_eq!(c.validate().unwrap_err().field, "horizon.knots");
        c.knots = 17;
        assert_eq!(c.validate().unwrap_err().field, "horizon.knots");
        c.knots = 16;
        assert_eq!(c.validate(), Ok(()));
        c.knot_dt_s = 0.0;
        assert_eq!(c.validate().unwrap_err().field, "horizon.knot_dt_s");
        c.knot_dt_s = f64::NAN;
        assert_eq!(c.validate().unwrap_err().field, "horizon.knot_dt_s");
        c = HorizonConfig::default();
        c.w_acceleration = f64::INFINITY;
        assert_eq!(c.validate().unwrap_err().field, "horizon.w_acceleration");
        c = HorizonConfig::default();
        c.w_plan_velocity = -1.0;
        assert_eq!(c.validate().unwrap_err().field, "horizon.w_plan_velocity");
        c = HorizonConfig::default();
        c.obstacle_margin_growth_m_per_s = f64::NAN;
        assert_eq!(c.validate().unwrap_err().field, "horizon.obstacle_margin_growth_m_per_s");
        c = HorizonConfig::default();
        c.max_iterations = 0;
        assert_eq!(c.validate().unwrap_err().field, "horizon.max_iterations");
        c = HorizonConfig::default();
        c.acceleration_fraction = 1.5;
        assert_eq!(c.validate().unwrap_err().field, "horizon.acceleration_fraction");
        c.acceleration_fraction = 0.0;
        assert_eq!(c.validate(), Ok(()));
        c.collision_barrier_lead_s = -0.1;
        assert_eq!(c.validate().unwrap_err().field, "horizon.collision_barrier_lead_s");
        c = HorizonConfig::default();
        c.collision_barrier_arm_lead_s = f64::NAN;
        assert_eq!(c.validate().unwrap_err().field, "horizon.collision_barrier_arm_lead_s");
        // Through the solver configuration, with the section's prefix.
        let mut s = SolverConfig::default();
        s.horizon.knots = 0;
        let e = s.validate().unwrap_err();
        assert_eq!(std::format!("{e}"), "solver.horizon.knots: in [2, 16]");
    }

    #[test]
    fn predicted_obstacles_move_with_their_velocity_and_grow_with_the_prediction_time() {
        let h = HorizonConfig { knots: 5, knot_dt_s: 0.05, obstacle_margin_growth_m_per_s: 0.1, ..Default::default() };
        let o = Obstacle {
            id: 1,
            primitive: Primitive::Sphere(Sphere { center: Vec3::new(0.5, 0.0, 0.3), radius: 0.05 }),
            velocity: Vec3::new(0.0, 0.4, 0.0),
        };
        let mut last_growth = -1.0;
        for k in 1..=5 {
            let p = h.prediction(0.01, 0.05, k);
            let ahead = 0.05 * (k - 1) as f64;
            assert!((p.tau_s - (0.05 + ahead)).abs() < 1e-12);
            assert!((p.margin_growth_m - 0.1 * ahead).abs() < 1e-12);
            assert!(p.margin_growth_m > last_growth);
            last_growth = p.margin_growth_m;
            let Primitive::Sphere(s) = predict_obstacle(&o, &p) else { panic!("a sphere stays a sphere") };
            assert!((s.center - Vec3::new(0.5, 0.4 * p.tau_s, 0.3)).norm() < 1e-12);
            assert!((s.radius - (0.05 + p.margin_growth_m)).abs() < 1e-12);
        }
        // The cost's shifted-sphere distance equals the distance to the predicted primitive.
        let cap = Obstacle {
            id: 2,
            primitive: Primitive::Capsule(Capsule {
                a: Vec3::new(0.3, -0.1, 0.2),
                b: Vec3::new(0.3, 0.1, 0.25),
                radius: 0.03,
            }),
            velocity: Vec3::new(0.2, -0.1, 0.05),
        };
        let p = h.prediction(0.01, 0.05, 4);
        let x = Vec3::new(0.45, 0.05, 0.3);
        let direct = predict_obstacle(&cap, &p).distance_to_sphere(&x, 0.04).distance;
        let shifted =
            cap.primitive.distance_to_sphere(&(x - cap.velocity * p.tau_s), 0.04).distance - p.margin_growth_m;
        assert!((direct - shifted).abs() < 1e-12, "{direct} vs {shifted}");
        // Knot 1 predicts as single-step mode does: no growth.
        assert_eq!(h.prediction(0.01, 0.05, 1), KnotPrediction { tau_s: 0.05, margin_growth_m: 0.0 });
    }

    /// Run the horizon closed-loop, the command following the plan's first
    /// interval, as the shaper does; `each` sees every cycle's solver and
    /// command (position, velocity). Returns the solver and the last command.
    fn follow_plan(
        m: &RobotModel,
        cfg: SolverConfig,
        q0: &JointVector,
        target: &Transform,
        cycles: usize,
        mut each: impl FnMut(&HorizonSolver, &JointVector, &JointVector),
    ) -> (HorizonSolver, JointVector) {
        let mut hs = HorizonSolver::new(m, cfg, q0).unwrap();
        let obstacles = ObstacleBuffer::new();
        let mut q_cmd = *q0;
        let mut v_cmd = [0.0; MAX_JOINTS];
        for _ in 0..cycles {
            let input = StepInput {
                target,
                q_cmd: &q_cmd,
                v_cmd: &v_cmd,
                obstacles: &obstacles,
                speed_scale: 1.0,
                obstacle_lookahead_s: 0.05,
            };
            let (_, r) = hs.step(m, &input, &NoClock);
            assert_ne!(r.status, SolveStatus::NonFinite);
            each(&hs, &q_cmd, &v_cmd);
            let a = hs.first_interval_acceleration(&q_cmd, &v_cmd);
            for i in 0..MAX_JOINTS {
                v_cmd[i] += a[i] * cfg.cycle_s;
                q_cmd[i] += v_cmd[i] * cfg.cycle_s;
            }
        }
        (hs, q_cmd)
    }

    fn settle_horizon(
        m: &RobotModel,
        cfg: SolverConfig,
        q0: &JointVector,
        target: &Transform,
        cycles: usize,
    ) -> HorizonSolver {
        follow_plan(m, cfg, q0, target, cycles, |_, _, _| {}).0
    }

    /// The FR3-like arm at the ready pose, horizon mode (H = 8), and a target
    /// far enough away that the plan wants to run.
    fn far_target() -> (RobotModel, JointVector, SolverConfig, Transform) {
        let m = fr3_chain();
        let mut q0 = [0.0; MAX_JOINTS];
        q0[..7].copy_from_slice(&READY_Q);
        let mut kin = Kinematics::new();
        forward_kinematics(&m, &q0, &mut kin);
        let target = Transform::new(kin.world_t_tip.rot, kin.world_t_tip.pos + Vec3::new(-0.3, 0.4, 0.2));
        (m, q0, cfg_h(8), target)
    }

    #[test]
    fn without_obstacles_the_horizon_settles_on_the_single_step_answer() {
        let m = fr3_chain();
        let mut q0 = [0.0; MAX_JOINTS];
        q0[..7].copy_from_slice(&READY_Q);
        let mut kin = Kinematics::new();
        forward_kinematics(&m, &q0, &mut kin);
        let target = Transform::new(kin.world_t_tip.rot, kin.world_t_tip.pos + Vec3::new(0.05, -0.04, 0.03));
        for knots in [2u32, 8] {
            let hs = settle_horizon(&m, cfg_h(knots), &q0, &target, 3000);
            // Single-step mode, the same closed loop.
            let mut s = Solver::new(&m, SolverConfig::default(), &q0).unwrap();
            let obstacles = ObstacleBuffer::new();
            let mut q_cmd = q0;
            for _ in 0..3000 {
                let input = StepInput {
                    target: &target,
                    q_cmd: &q_cmd,
                    v_cmd: &[0.0; MAX_JOINTS],
                    obstacles: &obstacles,
                    speed_scale: 1.0,
                    obstacle_lookahead_s: 0.05,
                };
                let (q, _) = s.step(&m, &input, &NoClock);
                for i in 0..MAX_JOINTS {
                    q_cmd[i] += 0.2 * (q[i] - q_cmd[i]);
                }
            }
            let single = *s.solution();
            let plan = hs.plan();
            for (k, x) in plan.iter().enumerate().skip(1) {
                let mut kin = Kinematics::new();
                forward_kinematics(&m, x, &mut kin);
                let (pe, re) = crate::math::pose_error(&kin.world_t_tip, &target);
                assert!(pe < 2e-4 && re < 2e-3, "H {knots} knot {k}: pose error {pe} m {re} rad");
                for i in 0..7 {
                    assert!((x[i] - single[i]).abs() < 2e-3, "H {knots} knot {k} joint {i}: {} vs {}", x[i], single[i]);
                }
            }
        }
    }

    #[test]
    fn the_target_is_extrapolated_while_it_moves_and_held_when_it_pauses() {
        let m = fr3_chain();
        let mut q0 = [0.0; MAX_JOINTS];
        q0[..7].copy_from_slice(&READY_Q);
        let mut hs = HorizonSolver::new(&m, cfg_h(4), &q0).unwrap();
        let mut kin = Kinematics::new();
        forward_kinematics(&m, &q0, &mut kin);
        let base = kin.world_t_tip;
        let obstacles = ObstacleBuffer::new();
        // 0.1 m/s along x, published every 11 cycles (90 Hz).
        let mut tgt = base;
        for c in 0..200u32 {
            if c % 11 == 0 {
                tgt = Transform::new(base.rot, base.pos + Vec3::new(0.1 * c as f64 * 1e-3, 0.0, 0.0));
            }
            let input = StepInput {
                target: &tgt,
                q_cmd: &q0,
                v_cmd: &[0.0; MAX_JOINTS],
                obstacles: &obstacles,
                speed_scale: 1.0,
                obstacle_lookahead_s: 0.0,
            };
            hs.step(&m, &input, &NoClock);
        }
        let est = hs.target_velocity();
        assert!((est.x - 0.1).abs() < 0.01 && est.y.abs() < 1e-9, "estimate {est:?}");
        let ahead = hs.target_at(0.05);
        assert!((ahead.pos.x - (tgt.pos.x + 0.005)).abs() < 5e-4);
        // Beyond the extrapolation limit it stops growing.
        let far = hs.target_at(10.0);
        assert!((far.pos.x - tgt.pos.x - 0.1 * 0.1).abs() < 1e-3);
        // Paused for longer than the hold time: held.
        for _ in 0..80 {
            let input = StepInput {
                target: &tgt,
                q_cmd: &q0,
                v_cmd: &[0.0; MAX_JOINTS],
                obstacles: &obstacles,
                speed_scale: 1.0,
                obstacle_lookahead_s: 0.0,
            };
            hs.step(&m, &input, &NoClock);
        }
        assert_eq!(hs.target_velocity(), Vec3::zeros());
        assert_eq!(hs.target_at(0.1).pos, tgt.pos);
        // A jump is not extrapolated.
        let jump = Transform::new(base.rot, base.pos + Vec3::new(0.0, 0.5, 0.0));
        let input = StepInput {
            target: &jump,
            q_cmd: &q0,
            v_cmd: &[0.0; MAX_JOINTS],
            obstacles: &obstacles,
            speed_scale: 1.0,
            obstacle_lookahead_s: 0.0,
        };
        hs.step(&m, &input, &NoClock);
        assert_eq!(hs.target_velocity(), Vec3::zeros());
    }

    #[test]
    fn the_first_interval_stays_inside_the_acceleration_box() {
        // From rest towards a far target, no obstacles: every cycle's
        // first-interval acceleration is within the configured share of the
        // limit, and the command still gets going.
        let (m, q0, cfg, target) = far_target();
        let mut peak = 0.0f64;
        let (_, q_cmd) = follow_plan(&m, cfg, &q0, &target, 400, |hs, q_cmd, v_cmd| {
            let a = hs.first_interval_acceleration(q_cmd, v_cmd);
            for (i, j) in m.joints().iter().enumerate() {
                let cap = cfg.horizon.acceleration_fraction * j.limits.qdd_max;
                assert!(a[i].abs() <= cap * (1.0 + 1e-6), "joint {i}: {} > {cap}", a[i]);
                peak = peak.max(a[i].abs() / cap);
            }
        });
        assert!(peak > 0.5, "the box was used: {peak}");
        let moved: f64 = (0..7).map(|i| (q_cmd[i] - q0[i]).abs()).sum();
        assert!(moved > 0.05, "moved {moved} rad");
    }

    /// The FR3 with collision spheres at the ready pose, horizon mode
    /// (H = 8), and the tip's pose there.
    fn fr3_at_ready() -> (RobotModel, JointVector, SolverConfig, Transform) {
        let m = crate::fixtures::fr3();
        let q0 = crate::fixtures::ready();
        let mut kin = Kinematics::new();
        forward_kinematics(&m, &q0, &mut kin);
        (m, q0, cfg_h(8), kin.world_t_tip)
    }

    /// Two horizon solvers on the same closed loop, the command following
    /// `a`'s plan; `scene(cycle)` gives each cycle's target and obstacles,
    /// `each` sees both solvers and their reports after every cycle.
    #[allow(clippy::too_many_arguments)]
    fn side_by_side(
        m: &RobotModel,
        cfg: SolverConfig,
        q0: &JointVector,
        a: &mut HorizonSolver,
        b: &mut HorizonSolver,
        cycles: u32,
        mut scene: impl FnMut(u32) -> (Transform, ObstacleBuffer),
        mut each: impl FnMut(u32, &HorizonSolver, &SolveReport, &HorizonSolver, &SolveReport),
    ) {
        let mut q_cmd = *q0;
        let mut v_cmd = [0.0; MAX_JOINTS];
        for c in 0..cycles {
            let (target, obstacles) = scene(c);
            let input = StepInput {
                target: &target,
                q_cmd: &q_cmd,
                v_cmd: &v_cmd,
                obstacles: &obstacles,
                speed_scale: 1.0,
                obstacle_lookahead_s: 0.05,
            };
            let (_, ra) = a.step(m, &input, &NoClock);
            let (_, rb) = b.step(m, &input, &NoClock);
            each(c, a, &ra, b, &rb);
            let acc = a.first_interval_acceleration(&q_cmd, &v_cmd);
            for i in 0..MAX_JOINTS {
                v_cmd[i] += acc[i] * cfg.cycle_s;
                q_cmd[i] += v_cmd[i] * cfg.cycle_s;
            }
        }
    }

    fn table() -> Primitive {
        Primitive::HalfSpace(crate::geometry::HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0), offset: 0.0 })
    }

    #[test]
    fn skipping_the_quiet_pairs_of_the_future_knots_changes_no_bit_of_the_plan() {
        // A moving target, a sphere sweeping across the arm, a capsule
        // closing in and a table: pairs inside the influence distance but
        // outside their penalty band and barrier, at knots 2.., are skipped;
        // measuring every one of them instead must give the same plan, bit
        // for bit, every cycle.
        let (m, q0, cfg, start) = fr3_at_ready();
        let tip = start.pos;
        let mut fast = HorizonSolver::new(&m, cfg, &q0).unwrap();
        let mut every = HorizonSolver::new(&m, cfg, &q0).unwrap();
        every.measure_every_pair = true;
        let scene = |c: u32| {
            let t = c as f64 * 1e-3;
            let target = Transform::new(start.rot, tip + Vec3::new(0.0, 0.1 * t, -0.05 * t));
            let mut obstacles = ObstacleBuffer::new();
            let sweep = Primitive::Sphere(Sphere { center: tip + Vec3::new(0.15, -0.3 + 0.5 * t, 0.0), radius: 0.04 });
            let cap = Primitive::Capsule(Capsule {
                a: tip + Vec3::new(-0.1, 0.12 - 0.05 * t, -0.1),
                b: tip + Vec3::new(-0.1, 0.12 - 0.05 * t, 0.1),
                radius: 0.02,
            });
            for (id, p, v) in [
                (0, table(), Vec3::zeros()),
                (1, sweep, Vec3::new(0.0, 0.5, 0.0)),
                (2, cap, Vec3::new(0.0, -0.05, 0.0)),
            ] {
                obstacles.push(Obstacle { id, primitive: p, velocity: v }).unwrap();
            }
            (target, obstacles)
        };
        side_by_side(&m, cfg, &q0, &mut fast, &mut every, 600, scene, |c, a, ra, b, rb| {
            assert_eq!(ra.cost.to_bits(), rb.cost.to_bits(), "cycle {c}: cost");
            for (k, (x, y)) in a.plan().iter().zip(b.plan()).enumerate() {
                for i in 0..MAX_JOINTS {
                    assert_eq!(x[i].to_bits(), y[i].to_bits(), "cycle {c} knot {k} joint {i}: {} vs {}", x[i], y[i]);
                }
            }
        });
        assert_eq!(every.quiet_skips, 0);
        assert!(fast.quiet_skips > 10_000, "the skip was exercised: {} pairs", fast.quiet_skips);
    }

    #[test]
    fn rescanning_the_knots_that_left_their_slack_plans_as_the_whole_broad_phase_does() {
        // Static obstacles near the arm and a target circling for 3 s: knots
        // leave the broad phase's slack one by one. Rescanning only those
        // must find every pair the whole broad phase finds; the plans may
        // differ only by the order the pairs are summed in.
        let (m, q0, cfg, start) = fr3_at_ready();
        let tip = start.pos;
        let mut obstacles = ObstacleBuffer::new();
        let ball = Primitive::Sphere(Sphere { center: tip + Vec3::new(0.0, 0.16, 0.0), radius: 0.04 });
        let bar = Primitive::Capsule(Capsule {
            a: tip + Vec3::new(-0.15, -0.1, -0.2),
            b: tip + Vec3::new(-0.15, -0.1, 0.1),
            radius: 0.03,
        });
        for (id, p) in [(0, table()), (1, ball), (2, bar)] {
            obstacles.push(Obstacle { id, primitive: p, velocity: Vec3::zeros() }).unwrap();
        }
        let mut partial = HorizonSolver::new(&m, cfg, &q0).unwrap();
        let mut whole = HorizonSolver::new(&m, cfg, &q0).unwrap();
        whole.whole_broad_phase_only = true;
        let scene = |c: u32| {
            let a = c as f64 * 1e-3 * 0.25 / 0.06;
            let off = Vec3::new(0.06 * (libm::cos(a) - 1.0), 0.06 * libm::sin(a), 0.0);
            (Transform::new(start.rot, tip + off), obstacles)
        };
        side_by_side(&m, cfg, &q0, &mut partial, &mut whole, 3000, scene, |c, a, ra, b, rb| {
            assert!((ra.min_clearance_m - rb.min_clearance_m).abs() < 1e-9, "cycle {c}: clearance");
            for (k, (x, y)) in a.plan().iter().zip(b.plan()).enumerate() {
                for i in 0..MAX_JOINTS {
                    assert!((x[i] - y[i]).abs() < 1e-9, "cycle {c} knot {k} joint {i}: {} vs {}", x[i], y[i]);
                }
            }
        });
        assert_eq!(whole.rescans, 0);
        assert!(partial.rescans > 50, "knots were rescanned: {}", partial.rescans);
        assert!(partial.candidate_count() > 0);
    }

    #[test]
    fn the_plan_respects_joint_and_velocity_limits_between_knots() {
        let (m, q0, cfg, target) = far_target();
        let hs = settle_horizon(&m, cfg, &q0, &target, 50);
        let plan = hs.plan();
        let t = hs.knot_times_s();
        for k in 2..plan.len() {
            for (i, j) in m.joints().iter().enumerate() {
                let v = (plan[k][i] - plan[k - 1][i]).abs() / (t[k] - t[k - 1]);
                assert!(v <= j.limits.qd_max * cfg.velocity_fraction + 1e-9, "knot {k} joint {i}: {v}");
                assert!(plan[k][i] >= j.limits.q_min + cfg.joint_limit_margin_rad - 1e-12);
                assert!(plan[k][i] <= j.limits.q_max - cfg.joint_limit_margin_rad + 1e-12);
            }
        }
        // And it is moving: the last knot is farther along than the first.
        let d1: f64 = (0..7).map(|i| (plan[1][i] - q0[i]).abs()).sum();
        let dh: f64 = (0..7).map(|i| (plan[plan.len() - 1][i] - q0[i]).abs()).sum();
        assert!(dh > d1, "{dh} vs {d1}");
    }
}
