//! An independent checker of emitted joint-command sequences.
//!
//! It knows nothing of the shaper: it differentiates the samples the way the
//! robot does (backward differences at the period, starting at rest at the
//! first sample) and compares with the robot's published limits, the FR3's
//! position-based velocity limits among them. Used by
//! the hil-tests and by `teleop certify`. Not real-time.

// Limit checks are written `!(x < limit)` on purpose: a NaN must fail them.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use rt_core::model::RobotModel;

/// Which limit a sample broke.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LimitKind {
    /// Position outside `[q_min, q_max]`.
    Position,
    /// Velocity.
    Velocity,
    /// Velocity outside the robot's position-based velocity limit at the
    /// sample's position (the FR3's; `limit` is the bound broken).
    PositionVelocity,
    /// Acceleration.
    Acceleration,
    /// Jerk.
    Jerk,
}

/// The first violation found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Violation {
    /// Sample index.
    pub sample: usize,
    /// Joint index.
    pub joint: usize,
    /// Which limit.
    pub kind: LimitKind,
    /// The measured value.
    pub value: f64,
    /// The limit.
    pub limit: f64,
}

/// Peak use of each limit over a sequence, as a fraction of the limit.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LimitUse {
    /// Largest `|v| / qd_max`.
    pub velocity: f64,
    /// Largest `|a| / qdd_max`.
    pub acceleration: f64,
    /// Largest `|j| / jerk_max`.
    pub jerk: f64,
    /// Smallest distance to a position limit, radians.
    pub position_clearance: f64,
}

/// Check `samples` (each `dof` values) emitted every `dt_s` seconds.
/// `first_equals` (the measured position) must equal the first sample.
pub fn check(
    model: &RobotModel,
    samples: &[Vec<f64>],
    dt_s: f64,
    first_equals: Option<&[f64]>,
) -> Result<LimitUse, Violation> {
    check_following(model, samples, &[], dt_s, first_equals)
}

/// [`check`] of commands sent to a robot that extrapolated missed cycles:
/// where `references[k]` is given (the robot's applied reference in the
/// state that sample `k` answers, [`rt_core::control_core::RobotState::reference`]),
/// sample `k` is differenced against it, as the robot differences it, not
/// against sample `k - 1`. `references` may be shorter than `samples`.
pub fn check_following(
    model: &RobotModel,
    samples: &[Vec<f64>],
    references: &[Option<rt_core::control_core::CommandReference>],
    dt_s: f64,
    first_equals: Option<&[f64]>,
) -> Result<LimitUse, Violation> {
    let n = model.dof();
    let mut peak = LimitUse { position_clearance: f64::INFINITY, ..Default::default() };
    if samples.is_empty() {
        return Ok(peak);
    }
    if let Some(m) = first_equals {
        for j in 0..n {
            if samples[0][j] != m[j] {
                return Err(Violation {
                    sample: 0,
                    joint: j,
                    kind: LimitKind::Position,
                    value: samples[0][j],
                    limit: m[j],
                });
            }
        }
    }
    let mut prev_q: Vec<f64> = samples[0].clone();
    let mut prev_v = vec![0.0; n];
    let mut prev_a = vec![0.0; n];
    for (k, s) in samples.iter().enumerate() {
        if let Some(Some(r)) = references.get(k) {
            prev_q.copy_from_slice(&r.q_rad[..n]);
            prev_v.copy_from_slice(&r.qd_rad_s[..n]);
            prev_a.copy_from_slice(&r.qdd_rad_s2[..n]);
        }
        for j in 0..n {
            let l = &model.joints()[j].limits;
            let q = s[j];
            let v = (q - prev_q[j]) / dt_s;
            let a = (v - prev_v[j]) / dt_s;
            let jerk = (a - prev_a[j]) / dt_s;
            let bad = |kind, value, limit| Violation { sample: k, joint: j, kind, value, limit };
            if !(q > l.q_min && q < l.q_max) {
                return Err(bad(LimitKind::Position, q, if q <= l.q_min { l.q_min } else { l.q_max }));
            }
            if !(v.abs() < l.qd_max) {
                return Err(bad(LimitKind::Velocity, v, l.qd_max));
            }
            let (v_lo, v_hi) = model.velocity_bounds_at(j, q);
            if !(v <= v_hi && v >= v_lo) {
                return Err(bad(LimitKind::PositionVelocity, v, if v > v_hi { v_hi } else { v_lo }));
            }
            if !(a.abs() < l.qdd_max) {
                return Err(bad(LimitKind::Acceleration, a, l.qdd_max));
            }
            if !(jerk.abs() < l.jerk_max) {
                return Err(bad(LimitKind::Jerk, jerk, l.jerk_max));
            }
            peak.velocity = peak.velocity.max(v.abs() / l.qd_max);
            peak.acceleration = peak.acceleration.max(a.abs() / l.qdd_max);
            peak.jerk = peak.jerk.max(jerk.abs() / l.jerk_max);
            peak.position_clearance = peak.position_clearance.min((q - l.q_min).min(l.q_max - q));
            prev_q[j] = q;
            prev_v[j] = v;
            prev_a[j] = a;
        }
    }
    Ok(peak)
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_description::robot_description::{load_builtin, BuiltinRobot, LoadOptions};

    /// Joint 1 swept at 1.5 rad/s into its upper limit under the old
    /// braking rule (`sqrt(2 * 4.9 * d)`, stopping 0.01 rad inside, 4.9
    /// rad/s^2 at most): inside the rectangular limits, but faster than the
    /// FR3 allows near the limit (the base-yaw sweep).
    fn sweep(model: &RobotModel) -> Vec<Vec<f64>> {
        let mut q = rt_core::model::READY_Q.to_vec();
        let mut v = 0.0f64;
        let q_max = model.joints()[0].limits.q_max;
        let mut out = vec![q.clone()];
        for _ in 0..6000 {
            let target = (2.0 * 4.9 * (q_max - 0.01 - q[0]).max(0.0)).sqrt().min(1.5);
            v += (target - v).clamp(-0.0049, 0.0049);
            q[0] += v * 1e-3;
            out.push(q.clone());
        }
        out
    }

    #[test]
    fn the_fr3_position_based_velocity_limit_is_judged_and_the_panda_has_none() {
        let fr3 =
            load_builtin(BuiltinRobot::Fr3, &LoadOptions::kinematics(&BuiltinRobot::Fr3.default_tip())).unwrap().model;
        let samples = sweep(&fr3);
        let v = check(&fr3, &samples, 1e-3, None).unwrap_err();
        assert_eq!((v.kind, v.joint), (LimitKind::PositionVelocity, 0), "{v:?}");
        assert!(v.value > v.limit && v.limit < 1.5, "{v:?}");
        // Without the envelope the same sweep is inside every limit.
        let mut rect = fr3.clone();
        rect.set_velocity_envelope(&[]).unwrap();
        assert!(check(&rect, &samples, 1e-3, None).is_ok());
        let panda = load_builtin(BuiltinRobot::Panda, &LoadOptions::kinematics(&BuiltinRobot::Panda.default_tip()))
            .unwrap()
            .model;
        assert!((0..7).all(|j| panda.velocity_envelope(j).is_none()));
        assert!((0..7).all(|j| fr3.velocity_envelope(j).is_some()));
    }

    #[test]
    fn after_missed_cycles_a_command_is_judged_against_the_robots_reference() {
        let fr3 =
            load_builtin(BuiltinRobot::Fr3, &LoadOptions::kinematics(&BuiltinRobot::Fr3.default_tip())).unwrap().model;
        // Joint 1 at a constant 2 rad/s^2: what the robot extrapolates
        // missed cycles at is then exactly the stream it missed.
        let (dt, acc) = (1e-3, 2.0);
        let mut q = rt_core::model::READY_Q.to_vec();
        let mut v = 0.0;
        let mut all = vec![q.clone()];
        let mut state = vec![(q[0], 0.0)];
        for _ in 0..500 {
            v += acc * dt;
            q[0] += v * dt;
            all.push(q.clone());
            state.push((q[0], v));
        }
        assert!(check(&fr3, &all, dt, None).is_ok());
        // Samples 300-302 never reached the robot; it extrapolated them, and
        // the state sample 303 answers reports the reference at 302.
        let mut sent = all.clone();
        sent.drain(300..303);
        let mut r = rt_core::control_core::CommandReference {
            q_rad: [0.0; rt_core::model::MAX_JOINTS],
            qd_rad_s: [0.0; rt_core::model::MAX_JOINTS],
            qdd_rad_s2: [0.0; rt_core::model::MAX_JOINTS],
        };
        r.q_rad[..7].copy_from_slice(&all[302]);
        r.qd_rad_s[0] = state[302].1;
        r.qdd_rad_s2[0] = acc;
        let mut refs = vec![None; 300];
        refs.push(Some(r));
        let v = check(&fr3, &sent, dt, None).unwrap_err();
        assert_eq!((v.sample, v.kind), (300, LimitKind::Acceleration), "{v:?}");
        let u = check_following(&fr3, &sent, &refs, dt, None).unwrap();
        assert!(u.acceleration < 0.5 && u.acceleration > 0.1, "{u:?}");
    }
}
