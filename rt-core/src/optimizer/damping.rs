//! The damped Gauss-Newton / Levenberg-Marquardt machinery both optimizers
//! iterate with: the merit (cost plus weighted violation), the damping of the
//! normal equations and its schedules, the Gauss-Newton model's predicted
//! decrease, the per-cycle stopping tests with their tolerances (one name
//! each), the time budget, and the QP multipliers carried from one cycle to
//! the next by row key. Everything here is wait-free, O(1) unless stated,
//! and allocation-free.

use super::collision::DamperRows;
use super::cycle::{SolveReport, SolveStatus};
use crate::clock::Clock;
use crate::qp::{Duals, MatN, VecN, MAX_ROWS};

/// A per-cycle solve stops once an accepted step moved no joint (of any
/// knot) by more than this: the iterations contract (each step a fraction of
/// the last), so the rest of the way is smaller still, and the next cycle
/// continues from there.
pub(super) const STEP_TOL_RAD: f64 = 2e-5;

/// A per-cycle solve also stops after an accepted, feasible step whose
/// actual decrease matched the Gauss-Newton model's prediction to this
/// fraction: the model is exact there, so the next step would be negligible.
pub(super) const MODEL_TOL: f64 = 0.02;

/// A step below this (radians, any joint) is no step at all: the solve stops,
/// accepted or not.
pub(super) const NEGLIGIBLE_STEP_RAD: f64 = 1e-10;

/// The merit weighs each metre of hard-margin violation like this much cost:
/// an infeasible iterate never beats a feasible one by cost alone.
const VIOLATION_WEIGHT: f64 = 1.0e8;

/// Per-cycle schedule: an accepted step scales the damping by this ...
const ACCEPT_FACTOR: f64 = 0.3;
/// ... down to this.
const LAMBDA_FLOOR: f64 = 1e-9;
/// A rejected step scales it by this ...
const REJECT_FACTOR: f64 = 8.0;
/// ... up to this (every schedule's ceiling).
const LAMBDA_CEILING: f64 = 1e3;
/// Nielsen's schedule (IK): the damping's floor.
const NIELSEN_FLOOR: f64 = 1e-12;
/// Nielsen's schedule: an accepted step scales the damping by at least this.
const NIELSEN_MIN_SCALE: f64 = 1.0 / 3.0;
/// Nielsen's schedule: the first rejection's growth factor (doubling after each).
const NIELSEN_NU0: f64 = 2.0;

/// The merit of an iterate: its cost plus [`VIOLATION_WEIGHT`] times its
/// hard-margin violation (metres).
#[inline(always)]
pub(super) fn merit(cost: f64, violation: f64) -> f64 {
    cost + VIOLATION_WEIGHT * violation
}

/// What the damping adds to each diagonal entry of the normal equations:
/// `lambda (1 + max diagonal)`, scaled to the problem.
#[inline(always)]
pub(super) fn diagonal_damping(lambda: f64, diag_max: f64) -> f64 {
    lambda * (1.0 + diag_max)
}

/// `2 g . d + d^T H d`: the Gauss-Newton model's decrease for step `d` is its
/// negative (cost = sum of w r^2, with `g` and `H` halved). O(MAX_JOINTS^2).
#[inline(always)]
pub(super) fn model_change(g: &VecN, h: &MatN, d: &VecN) -> f64 {
    2.0 * g.dot(d) + (h * d).dot(d)
}

/// The per-cycle schedule after a step: accepted, the damping shrinks
/// ([`ACCEPT_FACTOR`], at least [`LAMBDA_FLOOR`]); rejected, it grows
/// ([`REJECT_FACTOR`], at most [`LAMBDA_CEILING`]).
#[inline(always)]
pub(super) fn cycle_schedule(lambda: f64, accepted: bool) -> f64 {
    if accepted {
        (lambda * ACCEPT_FACTOR).max(LAMBDA_FLOOR)
    } else {
        (lambda * REJECT_FACTOR).min(LAMBDA_CEILING)
    }
}

/// Nielsen's damping schedule with the gain ratio (stand-alone IK).
#[derive(Clone, Copy)]
pub(super) struct Nielsen {
    nu: f64,
}

impl Nielsen {
    /// A fresh schedule.
    pub(super) fn new() -> Self {
        Self { nu: NIELSEN_NU0 }
    }

    /// The damping after an accepted step with gain ratio `rho` (actual over
    /// predicted decrease).
    #[inline(always)]
    pub(super) fn accept(&mut self, lambda: f64, rho: f64) -> f64 {
        let t = 2.0 * rho - 1.0;
        self.nu = NIELSEN_NU0;
        (lambda * (1.0 - t * t * t).max(NIELSEN_MIN_SCALE)).clamp(NIELSEN_FLOOR, LAMBDA_CEILING)
    }

    /// The damping after a rejected step.
    #[inline(always)]
    pub(super) fn reject(&mut self, lambda: f64) -> f64 {
        let l = (lambda * self.nu).min(LAMBDA_CEILING);
        self.nu *= 2.0;
        l
    }
}

/// Whether an accepted, feasible step's actual decrease matched the model's
/// `predicted` one to [`MODEL_TOL`].
#[inline(always)]
pub(super) fn model_exact(accepted: bool, violation: f64, actual: f64, predicted: f64) -> bool {
    accepted && violation == 0.0 && predicted > 0.0 && (actual / predicted - 1.0).abs() < MODEL_TOL
}

/// Whether a per-cycle solve stops after a step of largest joint change
/// `step`: negligible, accepted below [`STEP_TOL_RAD`], or model-exact.
#[inline(always)]
pub(super) fn cycle_converged(step: f64, accepted: bool, model_exact: bool) -> bool {
    step < NEGLIGIBLE_STEP_RAD || (accepted && step < STEP_TOL_RAD) || model_exact
}

/// Whether the time budget `budget_ns` (0: none) since `t0` is spent.
/// One clock read when there is a budget.
#[inline(always)]
pub(super) fn budget_spent(clock: &dyn Clock, t0: u64, budget_ns: u64) -> bool {
    budget_ns > 0 && clock.now_ns().saturating_sub(t0) >= budget_ns
}

/// What an evaluation measures at an iterate, whatever the mode: its cost
/// and violation (the merit), the hard rows, and what a report says.
#[derive(Clone, Copy)]
pub(super) struct Measured {
    /// Weighted cost (NaN: not finite).
    pub(super) cost: f64,
    /// Hard-margin violation, metres.
    pub(super) violation: f64,
    /// The hard collision rows (single-step: of the configuration; horizon: of knot 1).
    pub(super) rows: DamperRows,
    /// Tip position error, metres.
    pub(super) pos_err: f64,
    /// Tip rotation error, radians.
    pub(super) rot_err: f64,
    /// Smallest distance among the candidates, metres.
    pub(super) min_dist: f64,
    /// Manipulability.
    pub(super) manip: f64,
}

impl Measured {
    /// Nothing measured (infinite cost and errors). O(MAX_ROWS).
    pub(super) fn empty() -> Self {
        Self {
            cost: f64::INFINITY,
            violation: 0.0,
            rows: DamperRows::empty(),
            pos_err: f64::INFINITY,
            rot_err: f64::INFINITY,
            min_dist: f64::INFINITY,
            manip: 0.0,
        }
    }

    /// The iterate's merit ([`merit`]).
    pub(super) fn merit(&self) -> f64 {
        merit(self.cost, self.violation)
    }

    /// The report of a solve that ended with `status` after `iterations` at this iterate.
    pub(super) fn report(&self, status: SolveStatus, iterations: u32, candidates_dropped: u32) -> SolveReport {
        SolveReport {
            status,
            iterations,
            cost: self.cost,
            position_error_m: self.pos_err,
            rotation_error_rad: self.rot_err,
            min_clearance_m: self.min_dist,
            active_rows: self.rows.n as u32,
            candidates_dropped,
            manipulability: self.manip,
        }
    }
}

/// The last per-cycle QP's multipliers, its rows named by their (frame,
/// obstacle) key: the next QP's warm start. A plain fixed-size value.
#[derive(Clone, Copy)]
pub(super) struct RowDuals {
    duals: Duals,
    keys: [u16; MAX_ROWS],
    n: usize,
}

impl RowDuals {
    /// No multipliers yet.
    pub(super) const ZERO: RowDuals = RowDuals { duals: Duals::ZERO, keys: [0; MAX_ROWS], n: 0 };

    /// The warm start for a QP whose rows are keyed `keys[..n]`: the last
    /// box multipliers, and each row's last multiplier where its key had one.
    /// O(MAX_ROWS^2).
    #[inline(always)]
    pub(super) fn warm_start(&self, keys: &[u16; MAX_ROWS], n: usize) -> Duals {
        let mut duals = Duals::ZERO;
        duals.boxes = self.duals.boxes;
        for k in 0..n {
            for m in 0..self.n {
                if self.keys[m] == keys[k] {
                    duals.rows[k] = self.duals.rows[m];
                    break;
                }
            }
        }
        duals
    }

    /// Keep a solved QP's multipliers, its rows keyed `keys[..n]`.
    pub(super) fn keep(&mut self, duals: &Duals, keys: &[u16; MAX_ROWS], n: usize) {
        self.duals = *duals;
        self.keys = *keys;
        self.n = n;
    }
}
