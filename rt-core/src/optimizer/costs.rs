//! The cost terms both optimizers evaluate at a configuration (the
//! numbering is the single-step table's, [`super::single_step`]): 1 pose
//! tracking, 2 the joint-limit barrier, 4 posture, 6 manipulability. Each adds
//! its Gauss-Newton Hessian, gradient (halved) and cost in place. The terms
//! between configurations (3 velocity, 5 smoothness) differ by mode and live
//! with it; 7 collision is [`super::collision`]. All wait-free, no allocation.

use super::config::SolverConfig;
use crate::kinematics::{Jacobian, Kinematics};
use crate::math::{so3_left_jacobian_inverse, so3_log, Transform, Vec3};
use crate::model::{JointKind, JointVector, RobotModel, MAX_JOINTS};
use crate::qp::{MatN, VecN};
use nalgebra::{Cholesky, Matrix6, Vector6};

/// Joint `i` at `qi`: the joint-limit barrier (cost 2; quadratic inside
/// `joint_limit_zone_rad` of the inset limit, weight `w_limit`; none for a
/// continuous joint) and the posture term (cost 4, towards `rest_q`, weight
/// `w_posture`), added to `h`, `g` and `cost`.
/// Wait-free, O(1), no allocation.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn limit_and_posture(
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
/// and `cost`; returns the position and rotation errors. Wait-free, O(dof), no allocation.
#[inline(always)]
pub(super) fn pose_tracking(
    cfg: &SolverConfig,
    kin: &Kinematics,
    jac: &Jacobian,
    target: &Transform,
    h: &mut MatN,
    g: &mut VecN,
    cost: &mut f64,
) -> (f64, f64) {
    let (e_p, e_r) = pose_errors(kin, target);
    let jl_inv = so3_left_jacobian_inverse(&e_r);
    let jv = jac.fixed_rows::<3>(0).into_owned();
    let jw = jl_inv * jac.fixed_rows::<3>(3);
    *h += jv.transpose() * jv * cfg.w_position + jw.transpose() * jw * cfg.w_orientation;
    *g += jv.transpose() * e_p * cfg.w_position + jw.transpose() * e_r * cfg.w_orientation;
    add_pose_cost(cfg, &e_p, &e_r, cost)
}

/// The tip's position error and SO(3) log rotation error against `target`.
/// Wait-free, O(1).
#[inline(always)]
fn pose_errors(kin: &Kinematics, target: &Transform) -> (Vec3, Vec3) {
    let tip = &kin.world_t_tip;
    (tip.pos - target.pos, so3_log(&(tip.rot * target.rot.transpose())))
}

/// Pose tracking's cost of errors `e_p`, `e_r` into `cost`; returns their
/// norms. Wait-free, O(1).
#[inline(always)]
fn add_pose_cost(cfg: &SolverConfig, e_p: &Vec3, e_r: &Vec3, cost: &mut f64) -> (f64, f64) {
    *cost += cfg.w_position * e_p.norm_squared() + cfg.w_orientation * e_r.norm_squared();
    (e_p.norm(), e_r.norm())
}

/// [`pose_tracking`]'s cost and errors alone (no Jacobian): the same cost
/// to the bit. Wait-free, O(1), no allocation.
#[inline(always)]
pub(super) fn pose_cost(cfg: &SolverConfig, kin: &Kinematics, target: &Transform, cost: &mut f64) -> (f64, f64) {
    let (e_p, e_r) = pose_errors(kin, target);
    add_pose_cost(cfg, &e_p, &e_r, cost)
}

/// [`manipulability_term`]'s cost and measure alone (no gradient): the same
/// cost to the bit. Wait-free, O(1), no allocation.
#[inline(always)]
pub(super) fn manipulability_cost(cfg: &SolverConfig, jac: &Jacobian, cost: &mut f64) -> Option<f64> {
    let (_, m) = manipulability(jac)?;
    if let Some((_, r)) = manipulability_residual(cfg, m) {
        *cost += cfg.w_manipulability * r * r;
    }
    Some(m)
}

/// Below the threshold (and with a weight), `(1 / m, 1 / m - 1 / threshold)`
/// for measure `m`: the manipulability residual. Wait-free, O(1).
#[inline(always)]
fn manipulability_residual(cfg: &SolverConfig, m: f64) -> Option<(f64, f64)> {
    if cfg.w_manipulability > 0.0 && m < cfg.manipulability_threshold {
        let inv_m = 1.0 / m.max(1e-9);
        Some((inv_m, inv_m - 1.0 / cfg.manipulability_threshold))
    } else {
        None
    }
}

/// Manipulability (cost 6): below `manipulability_threshold`, the inverse of
/// the Yoshikawa measure as a residual with its analytic gradient, added to
/// `h`, `g` and `cost`. Returns the measure (`None`: exactly singular; the
/// damping keeps the step bounded). Wait-free,
/// O(dof^2), no allocation.
#[inline(always)]
pub(super) fn manipulability_term(
    cfg: &SolverConfig,
    model: &RobotModel,
    kin: &Kinematics,
    jac: &Jacobian,
    h: &mut MatN,
    g: &mut VecN,
    cost: &mut f64,
) -> Option<f64> {
    let (ch, m) = manipulability(jac)?;
    if let Some((inv_m, r)) = manipulability_residual(cfg, m) {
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

/// The Yoshikawa manipulability `sqrt(det(J J^T))` of the tip Jacobian, with
/// the Cholesky factor of `J J^T` (`None` when exactly singular).
/// Wait-free, O(1) (a 6 x 6 factor), no allocation.
pub(super) fn manipulability(jac: &Jacobian) -> Option<(Cholesky<f64, nalgebra::Const<6>>, f64)> {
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
/// Wait-free, O(dof^2), no allocation.
pub(super) fn manipulability_gradient(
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
