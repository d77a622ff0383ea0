//! The single-step optimizer: damped Gauss-Newton / Levenberg-Marquardt over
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
//! avoided early. The cost pieces are `optimizer::costs`, the collision model
//! `optimizer::collision`, the iteration machinery `optimizer::damping`; the
//! same iteration serves stand-alone IK ([`super::ik`]).
//!
//! # Real-time contract
//! [`Solver::step`] is wait-free and allocation-free; its work is bounded by
//! `max_iterations * (dof^2 + spheres + candidate pairs)` plus a bounded QP.
//! It checks the time budget between iterations and returns its best
//! box-feasible iterate when a budget ends, saying which; a cycle ends early
//! once an accepted step is negligible. The broad phase is reused across
//! cycles while the obstacles are unchanged and the box stays within its
//! extra reach.

use super::collision::{
    damper_target, exact_clearance, first_distance, hard_violation, joint_twists, penalty_residual, Candidate,
    DamperRows, FrameWrenches, ObstacleInput, Scene, SphereLayout, AS_MEASURED, BROAD_PHASE_SLACK_M,
};
use super::config::{ConfigError, SolverConfig};
use super::costs::{limit_and_posture, manipulability, manipulability_term, pose_tracking};
use super::cycle::{cycle_box, SolveReport, SolveStatus, StepInput};
use super::damping::{
    budget_spent, cycle_converged, cycle_schedule, diagonal_damping, model_change, model_exact, Measured, Nielsen,
    RowDuals, STEP_TOL_RAD,
};
use crate::clock::Clock;
use crate::kinematics::{forward_kinematics, sphere_centers, tip_jacobian, Jacobian, Kinematics};
use crate::math::{Transform, Vec3};
use crate::model::{JointVector, RobotModel, MAX_FRAMES, MAX_JOINTS, MAX_SPHERES};
use crate::obstacles::ObstacleBuffer;
use crate::qp::{self, Duals, MatN, QpStatus, VecN};

/// Most (sphere, obstacle) candidate pairs kept by the broad phase per cycle.
pub const MAX_CANDIDATES: usize = 256;

/// Stand-alone IK's settings of the shared iteration ([`super::ik`] sets them).
#[derive(Clone, Copy)]
pub(super) struct IkProblem {
    /// Tip position tolerance, metres.
    pub(super) tol_position_m: f64,
    /// Tip rotation tolerance, radians.
    pub(super) tol_rotation_rad: f64,
    /// Give up after this many iterations (0 = never).
    pub(super) stall_after: u32,
    /// Largest joint step per iteration (a trust region).
    pub(super) max_step_rad: f64,
    /// Scale of the joint-limit barrier's weight.
    pub(super) limit_scale: f64,
    /// Scale of the posture term's weight.
    pub(super) posture_scale: f64,
}

/// Which problem an iteration solves.
#[derive(Clone, Copy)]
pub(super) enum Problem {
    /// The per-cycle problem (velocity box around the command, all costs).
    Cycle,
    /// Stand-alone IK (joint-limit box only, pose + limits + posture + collision).
    Ik(IkProblem),
}

/// Everything an evaluation at one iterate produces.
#[derive(Clone, Copy)]
struct Eval {
    m: Measured,
    h: MatN,
    g: VecN,
}

impl Eval {
    fn empty() -> Self {
        Self { m: Measured::empty(), h: MatN::zeros(), g: VecN::zeros() }
    }
}

/// A lower bound on candidate `c`'s distance now, from its bound `lb_ref` at
/// the broad phase's reference and (after the first evaluation) its distance
/// at the cycle's first iterate, less how far its frame may have moved from each.
#[inline(always)]
fn candidate_bound(c: &Candidate, lb_ref: f64, mv_ref: f64, mv_first: f64, first: bool) -> f64 {
    let mut bound = lb_ref - mv_ref;
    if !first && !c.d0.is_nan() {
        bound = bound.max(c.d0 - mv_first);
    }
    bound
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
    layout: SphereLayout,
    candidates: [Candidate; MAX_CANDIDATES],
    /// Each candidate's lower bound on the distance at the broad phase's reference configuration.
    cand_lb: [f64; MAX_CANDIDATES],
    n_candidates: usize,
    candidates_dropped: u32,
    /// The broad phase's reference configuration.
    q_ref: JointVector,
    /// The cycle's first iterate (where `Candidate::d0` is measured).
    q_first: JointVector,
    /// Sphere centres at `q_first`.
    centres_first: [Vec3; MAX_SPHERES],
    /// The obstacles as predicted by the lookahead.
    predicted: ObstacleBuffer,
    /// The per-cycle input `predicted` was made from, and its lookahead.
    obs: ObstacleInput,
    /// The candidates cover every pair that can come within the influence
    /// distance while points stay within `bp_reach - influence` of `q_ref`.
    bp_valid: bool,
    bp_reach: [f64; MAX_FRAMES],
    /// The last per-cycle QP's multipliers: the next QP's warm start.
    duals: RowDuals,
    /// The accepted iterate's and the trial's evaluations.
    evs: [Eval; 2],
    lambda: f64,
}

impl Solver {
    /// A solver for `model`, starting at `q_start`. Not real-time (called once).
    pub fn new(model: &RobotModel, cfg: SolverConfig, q_start: &JointVector) -> Result<Self, ConfigError> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            q_sol: *q_start,
            q_prev: *q_start,
            q_prev2: *q_start,
            kin: Kinematics::new(),
            jac: Jacobian::zeros(),
            centres: [Vec3::zeros(); MAX_SPHERES],
            layout: SphereLayout::new(model),
            candidates: [Candidate::default(); MAX_CANDIDATES],
            cand_lb: [0.0; MAX_CANDIDATES],
            n_candidates: 0,
            candidates_dropped: 0,
            q_ref: *q_start,
            q_first: *q_start,
            centres_first: [Vec3::zeros(); MAX_SPHERES],
            predicted: ObstacleBuffer::new(),
            obs: ObstacleInput::new(),
            bp_valid: false,
            bp_reach: [0.0; MAX_FRAMES],
            duals: RowDuals::ZERO,
            evs: [Eval::empty(); 2],
            lambda: cfg.damping,
        })
    }

    /// The configuration. Wait-free, O(1).
    pub fn config(&self) -> &SolverConfig {
        &self.cfg
    }

    /// The current desired configuration. Wait-free, O(1).
    pub fn solution(&self) -> &JointVector {
        &self.q_sol
    }

    /// Change the posture term's rest configuration and weight (e.g. towards
    /// the safe posture). Non-finite or negative values are ignored. Wait-free, O(dof).
    pub fn set_posture(&mut self, rest_q: &JointVector, w_posture: f64) {
        self.cfg.set_posture(rest_q, w_posture);
    }

    /// Change the manipulability weight (finite and >= 0, else ignored).
    /// Wait-free, O(1).
    pub fn set_manipulability_weight(&mut self, w: f64) {
        self.cfg.set_manipulability_weight(w);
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
        let (lb, ub) = cycle_box(&self.cfg, model, input.q_cmd, input.speed_scale);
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
        let max_iterations = self.cfg.max_iterations;
        let mut report =
            self.iterate(model, input.target, Problem::Cycle, &lb, &ub, input.q_cmd, clock, t0, max_iterations);
        if report.status == SolveStatus::NonFinite {
            self.q_sol = self.q_prev;
            report.iterations = report.iterations.max(1);
        } else {
            self.q_prev2 = self.q_prev;
            self.q_prev = self.q_sol;
        }
        (self.q_sol, report)
    }

    /// Take fixed obstacles (no prediction) for a solve that is not a
    /// cycle's (stand-alone IK): the next cycle predicts and collects anew.
    /// Wait-free, O(obstacle capacity).
    pub(super) fn take_fixed_obstacles(&mut self, obstacles: &ObstacleBuffer) {
        self.predicted = *obstacles;
        self.obs.invalidate();
        self.bp_valid = false;
    }

    /// Move obstacles along their velocity by the lookahead (prediction),
    /// unless they and the lookahead are as last cycle. Returns whether the
    /// prediction changed.
    fn predict_obstacles(&mut self, input: &StepInput<'_>) -> bool {
        let dt = input.obstacle_lookahead_s;
        if !self.obs.update(input.obstacles, dt) {
            return false;
        }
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
        let m = self.layout.lever_sum(model.dof(), &excursion);
        let mut out = [0.0; MAX_FRAMES];
        for f in 0..=model.dof() {
            out[f] = m[f].min(2.0) + self.cfg.collision_influence_m;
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
    /// `slack` farther away. Wait-free, O(frames * obstacles * spheres).
    pub(super) fn broad_phase(&mut self, model: &RobotModel, q_ref: &JointVector, lb: &VecN, ub: &VecN, slack: f64) {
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
        let scene = Scene::new(obstacles);
        for f in 1..=model.dof() {
            // The predicted buffer is already where the cycle sees it.
            self.layout.frame_pairs(model, &self.kin, &self.centres, f, &scene, reach[f], &AS_MEASURED, |si, k, lb| {
                if self.n_candidates < MAX_CANDIDATES {
                    self.candidates[self.n_candidates] =
                        Candidate { sphere: si as u8, obstacle: k as u8, d0: f64::NAN };
                    self.cand_lb[self.n_candidates] = lb;
                    self.n_candidates += 1;
                } else {
                    self.candidates_dropped += 1;
                }
            });
        }
    }

    /// The shared Levenberg-Marquardt iteration over one configuration, from
    /// the warm start `q_sol` clamped into the box `[lb, ub]`: the per-cycle
    /// problem or stand-alone IK. Wait-free, at most `max_iterations`
    /// evaluations and QPs, no allocation.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn iterate(
        &mut self,
        model: &RobotModel,
        target: &Transform,
        problem: Problem,
        lb: &VecN,
        ub: &VecN,
        q_cmd: &JointVector,
        clock: &dyn Clock,
        t0: u64,
        max_iterations: u32,
    ) -> SolveReport {
        // Warm start clamped into the box.
        for i in 0..model.dof() {
            self.q_sol[i] = self.q_sol[i].clamp(lb[i], ub[i]);
        }
        let q0 = self.q_sol;
        // `cur` holds the evaluation of the accepted iterate, the other the trial.
        let mut cur = 0;
        self.evaluate(model, target, problem, &q0, q_cmd, true, cur);
        if !self.evs[cur].m.cost.is_finite() {
            return SolveReport::EMPTY;
        }
        let converged = |ev: &Eval| match problem {
            Problem::Ik(p) => {
                ev.m.pos_err <= p.tol_position_m && ev.m.rot_err <= p.tol_rotation_rad && ev.m.violation == 0.0
            }
            Problem::Cycle => false,
        };
        let mut status = SolveStatus::IterationBudget;
        let mut it = 0;
        let mut dq = VecN::zeros();
        let mut nielsen = Nielsen::new();
        let mut ik_boxes = [[0.0f64; 2]; MAX_JOINTS];
        while it < max_iterations {
            if converged(&self.evs[cur]) {
                status = SolveStatus::Converged;
                break;
            }
            if let Problem::Ik(p) = problem {
                if p.stall_after > 0 && it >= p.stall_after {
                    // No convergence within the stall budget: give the next start a go.
                    break;
                }
            }
            it += 1;
            let ev = &self.evs[cur];
            let mut h = ev.h;
            let damp = diagonal_damping(self.lambda, h.diagonal().amax());
            for i in 0..MAX_JOINTS {
                h[(i, i)] += damp;
            }
            let mut dlb = VecN::zeros();
            let mut dub = VecN::zeros();
            for i in 0..MAX_JOINTS {
                dlb[i] = lb[i] - self.q_sol[i];
                dub[i] = ub[i] - self.q_sol[i];
                if let Problem::Ik(p) = problem {
                    if i < model.dof() {
                        // A trust region: large steps from far away overshoot.
                        dlb[i] = dlb[i].clamp(-p.max_step_rad, 0.0);
                        dub[i] = dub[i].clamp(0.0, p.max_step_rad);
                    }
                }
            }
            let rows = ev.m.rows.as_slice();
            let sweeps = self.cfg.qp_sweeps as usize;
            // Per cycle, the QP starts from the last QP's multipliers of the
            // same rows (IK: from this solve's last bounds' only).
            let mut duals = match problem {
                Problem::Cycle => self.duals.warm_start(&ev.m.rows.key, ev.m.rows.n),
                Problem::Ik(_) => Duals { boxes: ik_boxes, ..Duals::ZERO },
            };
            let qs = qp::solve_warm(&h, &ev.g, &dlb, &dub, rows, sweeps, &mut dq, &mut duals);
            if qs == QpStatus::Failed {
                status = SolveStatus::NonFinite;
                break;
            }
            match problem {
                Problem::Cycle => self.duals.keep(&duals, &ev.m.rows.key, ev.m.rows.n),
                Problem::Ik(_) => ik_boxes = duals.boxes,
            }
            // Decrease of the cost's Gauss-Newton model.
            let predicted = -model_change(&ev.g, &ev.h, &dq);
            let merit_old = ev.m.merit();
            let mut q_try = self.q_sol;
            for i in 0..model.dof() {
                q_try[i] = (q_try[i] + dq[i]).clamp(lb[i], ub[i]);
            }
            if matches!(problem, Problem::Cycle) && it > 1 && dq.amax() < STEP_TOL_RAD && predicted >= 0.0 {
                // The QP's step is below the tolerance after a full step:
                // take it without evaluating it (the cycle ends here either
                // way, and the next cycle's first evaluation measures it).
                // The report describes the last evaluated iterate, which is
                // within the tolerance of the returned one.
                self.q_sol = q_try;
                status = SolveStatus::Converged;
                break;
            }
            self.evaluate(model, target, problem, &q_try, q_cmd, false, 1 - cur);
            let merit_new = self.evs[1 - cur].m.merit();
            if !self.evs[1 - cur].m.cost.is_finite() {
                status = SolveStatus::NonFinite;
                break;
            }
            let step = dq.amax();
            let mut accepted = false;
            match problem {
                Problem::Cycle => {
                    accepted = merit_new <= merit_old;
                    if accepted {
                        self.q_sol = q_try;
                        cur = 1 - cur;
                    }
                    self.lambda = cycle_schedule(self.lambda, accepted);
                }
                Problem::Ik(_) => {
                    // Levenberg-Marquardt with the gain ratio (Nielsen's schedule).
                    // (IK stops on its tolerance, not on the step: `accepted` stays false.)
                    let actual = merit_old - merit_new;
                    if actual >= 0.0 {
                        self.q_sol = q_try;
                        cur = 1 - cur;
                        let rho = if predicted > 0.0 { actual / predicted } else { 1.0 };
                        self.lambda = nielsen.accept(self.lambda, rho);
                    } else {
                        self.lambda = nielsen.reject(self.lambda);
                    }
                }
            }
            let exact = matches!(problem, Problem::Cycle)
                && model_exact(accepted, self.evs[cur].m.violation, merit_old - merit_new, predicted);
            if cycle_converged(step, accepted, exact) {
                status = SolveStatus::Converged;
                break;
            }
            if budget_spent(clock, t0, self.cfg.time_budget_ns) {
                status = SolveStatus::TimeBudget;
                break;
            }
        }
        let ev = &self.evs[cur];
        let is_ik = matches!(problem, Problem::Ik(_));
        if is_ik && status != SolveStatus::NonFinite {
            status = if converged(ev) { SolveStatus::Converged } else { SolveStatus::IterationBudget };
        }
        let mut report = ev.m.report(status, it, self.candidates_dropped);
        if is_ik {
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
        problem: Problem,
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
        (ev.m.pos_err, ev.m.rot_err) = pose_tracking(cfg, &self.kin, &self.jac, target, &mut h, &mut g, &mut cost);

        let cycle = matches!(problem, Problem::Cycle);
        let (w_limit, w_posture) = match problem {
            Problem::Cycle => (cfg.w_joint_limit, cfg.w_posture),
            Problem::Ik(p) => (cfg.w_joint_limit * p.limit_scale, cfg.w_posture * p.posture_scale),
        };
        for (i, joint) in model.joints().iter().enumerate() {
            let qi = q[i];
            // 2. Joint-limit barrier, 4. posture.
            limit_and_posture(cfg, joint, i, qi, w_limit, w_posture, &mut h, &mut g, &mut cost);
            if cycle {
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
        ev.m.manip = 0.0;
        if cycle {
            if let Some(m) = manipulability_term(cfg, model, &self.kin, &self.jac, &mut h, &mut g, &mut cost) {
                ev.m.manip = m;
            }
            // Exactly singular: the damping term keeps the step bounded.
        }

        // 7. Collision.
        ev.m.rows.n = 0;
        ev.m.min_dist = f64::INFINITY;
        ev.m.violation = 0.0;
        if self.n_candidates > 0 {
            sphere_centers(model, &self.kin, &mut self.centres);
            if first {
                self.centres_first = self.centres;
                self.q_first = *q;
            }
            // How far each frame's points may have moved from the broad
            // phase's reference and from the first iterate (lower bounds on
            // the distances without computing them).
            let mv_ref = self.layout.motion(n, &self.q_ref, q);
            let mv_first = self.layout.motion(n, &self.q_first, q);
            let d_hard = cfg.collision_margin_m + cfg.collision_buffer_m;
            let infl = cfg.collision_influence_m;
            let spheres = model.spheres();
            let obstacles = self.predicted.as_slice();
            let rate = cfg.collision_damper_rate_per_s * cfg.cycle_s;
            let twist = joint_twists(model, &self.kin);
            let mut wrenches = FrameWrenches::new();
            // Smallest lower bound among the candidates not measured.
            let mut skipped_min = f64::INFINITY;
            for ci in 0..self.n_candidates {
                let c = self.candidates[ci];
                let s = &spheres[c.sphere as usize];
                let fr = s.frame as usize;
                let bound = candidate_bound(&c, self.cand_lb[ci], mv_ref[fr], mv_first[fr], first);
                if bound >= infl {
                    skipped_min = skipped_min.min(bound);
                    continue;
                }
                let o = &obstacles[c.obstacle as usize];
                let p = self.centres[c.sphere as usize];
                let sd = o.primitive.distance_to_sphere(&p, s.radius);
                let d = sd.distance;
                if !d.is_finite() {
                    ev.m.cost = f64::NAN;
                    return;
                }
                let at_first = &self.centres_first[c.sphere as usize];
                let d0 = first_distance(&mut self.candidates[ci], first, d, || {
                    o.primitive.distance_to_sphere(at_first, s.radius).distance
                });
                if d < ev.m.min_dist {
                    ev.m.min_dist = d;
                }
                if d >= infl {
                    continue;
                }
                let u = sd.gradient;
                let (w, fj) = wrenches.pair(&p, &u, fr.min(n));
                if let Some(r) = penalty_residual(cfg, d_hard, d, o.velocity.dot(&u)) {
                    cost += cfg.w_collision * r * r;
                    wrenches.add_residual(fj, &w, cfg.w_collision, r);
                }
                ev.m.violation += hard_violation(d, d_hard);
                // Hard row for the closest sphere of each (frame, obstacle):
                // a velocity damper on the distance at the cycle's start
                // (in IK mode: directly the hard margin).
                let d_req = match problem {
                    Problem::Ik(_) => d_hard,
                    Problem::Cycle => damper_target(d0, d_hard, rate, cfg.collision_push_max_m),
                };
                ev.m.rows.offer(DamperRows::key_of(s.frame, c.obstacle), d, d_req - d, &w, fj);
            }
            wrenches.fold(&twist, &mut h, &mut g);
            ev.m.rows.fill_coefficients(&twist);
            // The reported clearance stays exact: measure the skipped
            // candidates that could still be the closest.
            if skipped_min < ev.m.min_dist {
                let (candidates, cand_lb, centres) = (&self.candidates, &self.cand_lb, &self.centres);
                let bound = |ci: usize| {
                    let c = &candidates[ci];
                    let fr = spheres[c.sphere as usize].frame as usize;
                    candidate_bound(c, cand_lb[ci], mv_ref[fr], mv_first[fr], first)
                };
                let distance = |ci: usize| {
                    let c = &candidates[ci];
                    let s = &spheres[c.sphere as usize];
                    obstacles[c.obstacle as usize]
                        .primitive
                        .distance_to_sphere(&centres[c.sphere as usize], s.radius)
                        .distance
                };
                ev.m.min_dist = exact_clearance(self.n_candidates, infl, ev.m.min_dist, bound, distance);
            }
        }
        let finite = cost.is_finite() && g.iter().all(|v| v.is_finite());
        ev.m.cost = if finite { cost } else { f64::NAN };
        ev.h = h;
        ev.g = g;
    }
}
