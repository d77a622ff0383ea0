//! Stand-alone inverse kinematics on the single-step optimizer's iteration
//! ([`Solver::solve_ik`]): the joint-limit box (no velocity box), pose +
//! collision (the limit barrier and posture scaled out), Nielsen's damping
//! schedule and a trust region; multi-start ([`ik_multistart`]) from
//! [`SeedRng`]'s deterministic random configurations.

use super::cycle::{SolveReport, SolveStatus};
use super::single_step::{IkProblem, Problem, Solver};
use crate::clock::NoClock;
use crate::math::Transform;
use crate::model::{JointVector, RobotModel, MAX_JOINTS};
use crate::obstacles::ObstacleBuffer;
use crate::qp::VecN;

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

impl Solver {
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
        let m = self.config().joint_limit_margin_rad;
        for (i, j) in model.joints().iter().enumerate() {
            lb[i] = (j.limits.q_min + m).max(-1e3);
            ub[i] = (j.limits.q_max - m).min(1e3);
        }
        let mut q = *seed;
        for i in 0..model.dof() {
            q[i] = q[i].clamp(lb[i], ub[i]);
        }
        self.reset(&q);
        self.take_fixed_obstacles(obstacles);
        // The whole joint range is reachable: box-wide broad phase.
        self.broad_phase(model, &q, &lb, &ub, 0.0);
        let problem = Problem::Ik(IkProblem {
            tol_position_m,
            tol_rotation_rad,
            stall_after,
            max_step_rad: IK_MAX_STEP_RAD,
            limit_scale: IK_LIMIT_SCALE,
            posture_scale: IK_POSTURE_SCALE,
        });
        let report = self.iterate(model, target, problem, &lb, &ub, &q, &NoClock, 0, max_iterations);
        (*self.solution(), report)
    }
}

/// A deterministic pseudo-random generator for multi-start seeds (no std):
/// SplitMix64. Every method is wait-free, O(1) (O(dof) for [`SeedRng::config`]),
/// no allocation.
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
