//! An independent checker of emitted joint-command sequences.
//!
//! It knows nothing of the shaper: it differentiates the samples the way the
//! robot does (backward differences at the period, starting at rest at the
//! first sample) and compares with the robot's published limits. Used by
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
