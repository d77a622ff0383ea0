//! Small dense convex QPs over the joint step, fixed size ([`MAX_JOINTS`]):
//! `min 0.5 x^T H x + g^T x` subject to `lb <= x <= ub` and `c_i^T x >= d_i`.
//!
//! * Box constraints only: a primal active-set method, exact in at most
//!   `2 * MAX_JOINTS + 2` passes, started from the bounds active in the
//!   caller's multipliers (a similar problem's: usually one pass).
//! * With inequality rows: Hildreth's dual coordinate ascent (box bounds as
//!   rows too), a bounded number of sweeps, then a final clamp to the box so
//!   the box always holds exactly.
//!
//! Wait-free, bounded work (O(rows * sweeps * n)), no allocation.

use crate::model::MAX_JOINTS;
use nalgebra::{Cholesky, SMatrix, SVector};

/// A joint-space vector as a nalgebra column.
pub type VecN = SVector<f64, MAX_JOINTS>;
/// A joint-space square matrix.
pub type MatN = SMatrix<f64, MAX_JOINTS, MAX_JOINTS>;

/// Hildreth stops when a sweep changes no row's value by more than this
/// (times `1 + max |d|`).
const MOVED_TOL: f64 = 1e-9;

/// Most inequality rows one QP takes (besides the box).
pub const MAX_ROWS: usize = 48;

/// One inequality row `c^T x >= d`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Row {
    /// Coefficients.
    pub c: VecN,
    /// Right-hand side.
    pub d: f64,
}

/// How the QP ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QpStatus {
    /// All constraints hold (rows within `1e-9`).
    Solved,
    /// The sweep budget ran out; the box holds, rows may be violated slightly.
    SweepBudget,
    /// `H` is not positive definite or an input is not finite; `x` is zero.
    /// (Box-only with a warm start, only `H`'s block over the joints left
    /// free is factored, so only that block is checked.)
    Failed,
}

/// Hildreth's multipliers: a warm start going in, the solution's coming out.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Duals {
    /// Per joint: the lower and the upper bound's multiplier.
    pub boxes: [[f64; 2]; MAX_JOINTS],
    /// Per row, in the order given.
    pub rows: [f64; MAX_ROWS],
}

impl Duals {
    /// All zero (a cold start).
    pub const ZERO: Duals = Duals { boxes: [[0.0; 2]; MAX_JOINTS], rows: [0.0; MAX_ROWS] };
}

/// Solve the QP; writes the step into `x`. `sweeps` bounds Hildreth's passes.
pub fn solve(h: &MatN, g: &VecN, lb: &VecN, ub: &VecN, rows: &[Row], sweeps: usize, x: &mut VecN) -> QpStatus {
    let mut duals = Duals::ZERO;
    solve_warm(h, g, lb, ub, rows, sweeps, x, &mut duals)
}

/// [`solve`] with Hildreth started from `duals` (any non-negative values;
/// those of a similar problem make it converge in fewer sweeps), which are
/// left at the solution's. Without rows the box-only method starts its
/// active set from the bounds whose multiplier in `duals` is positive.
#[allow(clippy::too_many_arguments)]
pub fn solve_warm(
    h: &MatN,
    g: &VecN,
    lb: &VecN,
    ub: &VecN,
    rows: &[Row],
    sweeps: usize,
    x: &mut VecN,
    duals: &mut Duals,
) -> QpStatus {
    x.fill(0.0);
    if !g.iter().all(|v| v.is_finite()) {
        *duals = Duals::ZERO;
        return QpStatus::Failed;
    }
    if rows.is_empty() {
        // The active set starts from the bounds with a positive multiplier
        // in `duals` (a similar problem's: often the answer, one pass), and
        // leaves the solution's multipliers there. A guess that does not
        // settle within the pass budget is retried from the empty set.
        let mut fixed = [0i8; MAX_JOINTS];
        for j in 0..MAX_JOINTS {
            let (lo, hi) = (duals.boxes[j][0], duals.boxes[j][1]);
            fixed[j] = if lo > 0.0 && lo >= hi {
                -1
            } else if hi > 0.0 {
                1
            } else {
                0
            };
        }
        let warm = fixed != [0i8; MAX_JOINTS];
        *duals = Duals::ZERO;
        let st = solve_box(h, g, lb, ub, x, &mut fixed, &mut duals.boxes);
        if st == QpStatus::Failed && warm {
            *duals = Duals::ZERO;
            return solve_box(h, g, lb, ub, x, &mut [0i8; MAX_JOINTS], &mut duals.boxes);
        }
        return st;
    }
    let Some(chol) = Cholesky::new(*h) else {
        *duals = Duals::ZERO;
        return QpStatus::Failed;
    };
    let hinv = chol.inverse();
    let x0 = -(hinv * g);
    *x = x0;
    // Rows: the box (2 per joint) and the given rows, as (c, d, u = H^-1 c, c^T u).
    let n_rows = rows.len().min(MAX_ROWS);
    let mut lam_box = [[0.0f64; 2]; MAX_JOINTS];
    let mut lam = [0.0f64; MAX_ROWS];
    // Only the rows given (no zeroing of the unused capacity).
    let mut u: heapless::Vec<VecN, MAX_ROWS> = heapless::Vec::new();
    let mut m: heapless::Vec<f64, MAX_ROWS> = heapless::Vec::new();
    for r in &rows[..n_rows] {
        let uk = hinv * r.c;
        let mk = r.c.dot(&uk).max(1e-300);
        // Cannot fail: at most MAX_ROWS rows.
        let _ = u.push(uk);
        let _ = m.push(mk);
    }
    // The warm start: x = x0 + H^-1 (sum of the multipliers' rows).
    for j in 0..MAX_JOINTS {
        let (lo, hi) = (duals.boxes[j][0], duals.boxes[j][1]);
        let (lo, hi) = (if lo > 0.0 { lo } else { 0.0 }, if hi > 0.0 { hi } else { 0.0 });
        if lo != hi {
            *x += hinv.column(j) * (lo - hi);
        }
        lam_box[j] = [lo, hi];
    }
    for k in 0..n_rows {
        let l = duals.rows[k];
        if l > 0.0 {
            *x += u[k] * l;
            lam[k] = l;
        }
    }
    let mut rhs_scale = 0.0f64;
    for r in &rows[..n_rows] {
        rhs_scale = rhs_scale.max(r.d.abs());
    }
    let mut status = QpStatus::SweepBudget;
    for _ in 0..sweeps {
        let mut worst = 0.0f64;
        let mut moved = 0.0f64;
        for j in 0..MAX_JOINTS {
            let hjj = hinv[(j, j)].max(1e-300);
            // x_j >= lb_j
            let w = (lb[j] - x[j]) / hjj;
            let new = (lam_box[j][0] + w).max(0.0);
            let delta = new - lam_box[j][0];
            if delta != 0.0 {
                *x += hinv.column(j) * delta;
                lam_box[j][0] = new;
                moved = moved.max((delta * hjj).abs());
            }
            worst = worst.max(lb[j] - x[j]);
            // -x_j >= -ub_j
            let w = (x[j] - ub[j]) / hjj;
            let new = (lam_box[j][1] + w).max(0.0);
            let delta = new - lam_box[j][1];
            if delta != 0.0 {
                *x -= hinv.column(j) * delta;
                lam_box[j][1] = new;
                moved = moved.max((delta * hjj).abs());
            }
            worst = worst.max(x[j] - ub[j]);
        }
        for k in 0..n_rows {
            let r = &rows[k];
            let w = (r.d - r.c.dot(x)) / m[k];
            let new = (lam[k] + w).max(0.0);
            let delta = new - lam[k];
            if delta != 0.0 {
                *x += u[k] * delta;
                lam[k] = new;
                moved = moved.max((delta * m[k]).abs());
            }
            worst = worst.max(r.d - r.c.dot(x));
        }
        // Converged: feasible, and the last sweep barely moved any row's value
        // (relative to the rows' scale).
        if worst <= 1e-9 && moved <= MOVED_TOL * (1.0 + rhs_scale) {
            status = QpStatus::Solved;
            break;
        }
    }
    for j in 0..MAX_JOINTS {
        x[j] = x[j].clamp(lb[j], ub[j]);
    }
    if !x.iter().all(|v| v.is_finite()) {
        x.fill(0.0);
        *duals = Duals::ZERO;
        return QpStatus::Failed;
    }
    duals.boxes = lam_box;
    duals.rows = lam;
    status
}

/// In-place Cholesky factor (lower, row-major) of the leading `n` x `n`
/// block of `a`; `false` when that block is not positive definite.
#[inline]
fn cholesky_in_place(a: &mut [[f64; MAX_JOINTS]; MAX_JOINTS], n: usize) -> bool {
    for j in 0..n {
        let mut d = a[j][j];
        for k in 0..j {
            d -= a[j][k] * a[j][k];
        }
        // Also rejects NaN.
        if d.is_nan() || d <= 0.0 {
            return false;
        }
        let d = crate::math::sqrt(d);
        a[j][j] = d;
        let inv = 1.0 / d;
        for i in (j + 1)..n {
            let mut s = a[i][j];
            for k in 0..j {
                s -= a[i][k] * a[j][k];
            }
            a[i][j] = s * inv;
        }
    }
    true
}

/// Solve `L L^T y = b` in place for the leading `n` entries.
#[inline]
fn cholesky_solve(l: &[[f64; MAX_JOINTS]; MAX_JOINTS], n: usize, b: &mut [f64; MAX_JOINTS]) {
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * b[k];
        }
        b[i] = s / l[i][i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in (i + 1)..n {
            s -= l[k][i] * b[k];
        }
        b[i] = s / l[i][i];
    }
}

/// Box-constrained QP by a primal active-set method. Each pass factors
/// only the free joints' block.
/// Box-only QP by a primal active set, starting from `fixed` (per joint: 0
/// free, -1 at the lower bound, +1 at the upper bound; left at the
/// solution's), writing the bounds' multipliers into `mult` (`[lower, upper]`).
/// The first pass factors the free block of `H`, so an indefinite `H` over
/// the free joints fails.
fn solve_box(
    h: &MatN,
    g: &VecN,
    lb: &VecN,
    ub: &VecN,
    x: &mut VecN,
    fixed: &mut [i8; MAX_JOINTS],
    mult: &mut [[f64; 2]; MAX_JOINTS],
) -> QpStatus {
    for _ in 0..(2 * MAX_JOINTS + 2) {
        // Reduced system over the free joints, fixed joints pinned to their bound.
        let mut xr = VecN::zeros();
        let mut free = [0usize; MAX_JOINTS];
        let mut nf = 0;
        for j in 0..MAX_JOINTS {
            match fixed[j] {
                0 => {
                    free[nf] = j;
                    nf += 1;
                }
                s => xr[j] = if s < 0 { lb[j] } else { ub[j] },
            }
        }
        let mut m = [[0.0f64; MAX_JOINTS]; MAX_JOINTS];
        let mut rhs = [0.0f64; MAX_JOINTS];
        for a in 0..nf {
            let i = free[a];
            let mut r = -g[i];
            for k in 0..MAX_JOINTS {
                if fixed[k] != 0 {
                    r -= h[(i, k)] * xr[k];
                }
            }
            rhs[a] = r;
            for b in 0..=a {
                m[a][b] = h[(i, free[b])];
            }
        }
        if !cholesky_in_place(&mut m, nf) {
            x.fill(0.0);
            return QpStatus::Failed;
        }
        cholesky_solve(&m, nf, &mut rhs);
        for a in 0..nf {
            xr[free[a]] = rhs[a];
        }
        // Add the most violated bound, if any.
        let mut worst = 0.0;
        let mut add = None;
        for j in 0..MAX_JOINTS {
            if fixed[j] == 0 {
                if lb[j] - xr[j] > worst {
                    worst = lb[j] - xr[j];
                    add = Some((j, -1));
                }
                if xr[j] - ub[j] > worst {
                    worst = xr[j] - ub[j];
                    add = Some((j, 1));
                }
            }
        }
        if let Some((j, s)) = add {
            fixed[j] = s;
            continue;
        }
        // Release a bound whose multiplier has the wrong sign.
        let mut release = None;
        let mut best = 1e-12;
        for j in 0..MAX_JOINTS {
            if fixed[j] == 0 {
                continue;
            }
            let grad = h.row(j).transpose().dot(&xr) + g[j];
            // At the lower bound the gradient must be >= 0; at the upper, <= 0.
            let wrong = if fixed[j] < 0 { -grad } else { grad };
            if wrong > best {
                best = wrong;
                release = Some(j);
            }
        }
        match release {
            Some(j) => fixed[j] = 0,
            None => {
                if !xr.iter().all(|v| v.is_finite()) {
                    x.fill(0.0);
                    return QpStatus::Failed;
                }
                for j in 0..MAX_JOINTS {
                    let grad = h.row(j).transpose().dot(&xr) + g[j];
                    mult[j] = match fixed[j] {
                        -1 => [grad.max(0.0), 0.0],
                        1 => [0.0, (-grad).max(0.0)],
                        _ => [0.0, 0.0],
                    };
                }
                *x = xr;
                for j in 0..MAX_JOINTS {
                    x[j] = x[j].clamp(lb[j], ub[j]);
                }
                return QpStatus::Solved;
            }
        }
    }
    x.fill(0.0);
    QpStatus::Failed
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spd(seed: u64) -> MatN {
        let mut s = seed;
        let mut a = MatN::zeros();
        for v in a.iter_mut() {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            *v = ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5;
        }
        a * a.transpose() + MatN::identity() * 0.1
    }

    /// Brute-force check of the KKT conditions for the box-only case.
    #[test]
    fn box_qp_satisfies_kkt() {
        for seed in 0..200u64 {
            let h = spd(seed);
            let g = VecN::from_fn(|i, _| ((seed as f64 + i as f64) * 1.7).sin() * 3.0);
            let lb = VecN::repeat(-0.5);
            let ub = VecN::repeat(0.4);
            let mut x = VecN::zeros();
            assert_eq!(solve(&h, &g, &lb, &ub, &[], 50, &mut x), QpStatus::Solved);
            let grad = h * x + g;
            for j in 0..MAX_JOINTS {
                assert!(x[j] >= lb[j] - 1e-12 && x[j] <= ub[j] + 1e-12);
                if x[j] > lb[j] + 1e-9 && x[j] < ub[j] - 1e-9 {
                    assert!(grad[j].abs() < 1e-8, "free joint {j} has gradient {}", grad[j]);
                } else if x[j] <= lb[j] + 1e-9 {
                    assert!(grad[j] >= -1e-8);
                } else {
                    assert!(grad[j] <= 1e-8);
                }
            }
        }
    }

    /// The box-only method's warm start (the bounds with a positive
    /// multiplier) changes where the active set starts, never the answer:
    /// from the solution's own multipliers, from a similar problem's, and
    /// from arbitrary (wrong) guesses.
    #[test]
    fn box_qp_warm_start_gives_the_cold_answer() {
        let mut s = 99u64;
        let mut rnd = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut active_seen = 0;
        for seed in 0..300u64 {
            let h = spd(seed + 77);
            let g = VecN::from_fn(|i, _| ((seed as f64 * 0.37 + i as f64) * 2.3).sin() * 4.0);
            let lb = VecN::from_fn(|_, _| -0.1 - 0.5 * rnd());
            let ub = VecN::from_fn(|_, _| 0.1 + 0.5 * rnd());
            let mut cold = VecN::zeros();
            let mut d_cold = Duals::ZERO;
            assert_eq!(solve_warm(&h, &g, &lb, &ub, &[], 50, &mut cold, &mut d_cold), QpStatus::Solved);
            // The multipliers are the bounds' KKT multipliers.
            let grad = h * cold + g;
            for j in 0..MAX_JOINTS {
                let [lo, hi] = d_cold.boxes[j];
                assert!(lo >= 0.0 && hi >= 0.0 && (lo == 0.0 || hi == 0.0));
                if lo > 0.0 {
                    assert_eq!(cold[j], lb[j]);
                    assert!((grad[j] - lo).abs() < 1e-9);
                }
                if hi > 0.0 {
                    assert_eq!(cold[j], ub[j]);
                    assert!((grad[j] + hi).abs() < 1e-9);
                }
                active_seen += (lo > 0.0 || hi > 0.0) as usize;
            }
            let mut guesses = [d_cold, Duals::ZERO, Duals::ZERO];
            for j in 0..MAX_JOINTS {
                guesses[1].boxes[j] = [rnd() - 0.5, rnd() - 0.5];
                guesses[2].boxes[j] = [1.0, 0.0];
            }
            for (k, mut d) in guesses.into_iter().enumerate() {
                let mut warm = VecN::zeros();
                assert_eq!(solve_warm(&h, &g, &lb, &ub, &[], 50, &mut warm, &mut d), QpStatus::Solved);
                assert!((warm - cold).amax() < 1e-12, "seed {seed}, guess {k}: {warm} vs {cold}");
                assert_eq!(d.boxes.map(|b| [b[0] > 0.0, b[1] > 0.0]), d_cold.boxes.map(|b| [b[0] > 0.0, b[1] > 0.0]));
            }
        }
        assert!(active_seen > 300, "the problems exercise active bounds ({active_seen})");
    }

    #[test]
    fn rows_are_respected_and_hildreth_matches_box_solution_when_inactive() {
        for seed in 0..100u64 {
            let h = spd(seed + 1000);
            let g = VecN::from_fn(|i, _| ((seed as f64 * 0.3 + i as f64) * 2.1).cos());
            let lb = VecN::repeat(-1.0);
            let ub = VecN::repeat(1.0);
            let mut xb = VecN::zeros();
            solve(&h, &g, &lb, &ub, &[], 50, &mut xb);
            // An inactive row gives the same answer.
            let far = Row { c: VecN::from_fn(|i, _| if i == 0 { 1.0 } else { 0.0 }), d: -100.0 };
            let mut xh = VecN::zeros();
            let st = solve(&h, &g, &lb, &ub, &[far], 2000, &mut xh);
            assert_eq!(st, QpStatus::Solved);
            assert!((xb - xh).amax() < 1e-6, "{seed}: {xb} vs {xh}");
            // An active row holds.
            let c = VecN::from_fn(|i, _| (i as f64 + 1.0) / 8.0);
            let d = c.dot(&xb) + 0.05;
            let mut xa = VecN::zeros();
            solve(&h, &g, &lb, &ub, &[Row { c, d }], 5000, &mut xa);
            assert!(c.dot(&xa) >= d - 1e-6, "row violated: {} < {d}", c.dot(&xa));
        }
    }

    #[test]
    fn non_finite_or_indefinite_inputs_fail_cleanly() {
        let mut x = VecN::repeat(7.0);
        let h = MatN::identity() * -1.0;
        assert_eq!(
            solve(&h, &VecN::zeros(), &VecN::repeat(-1.0), &VecN::repeat(1.0), &[], 10, &mut x),
            QpStatus::Failed
        );
        assert_eq!(x, VecN::zeros());
        let mut g = VecN::zeros();
        g[2] = f64::NAN;
        assert_eq!(
            solve(&MatN::identity(), &g, &VecN::repeat(-1.0), &VecN::repeat(1.0), &[], 10, &mut x),
            QpStatus::Failed
        );
    }
}
