//! Command shaping: turns the solver's desired configuration into the 1 kHz
//! joint-position samples that go to the robot, so that the *emitted
//! sequence* respects position, velocity, acceleration and jerk limits at
//! every sample.
//!
//! The shaper is a per-joint third-order integrator whose state is defined by
//! the same backward differences that the robot (and an independent checker)
//! computes from the samples: `v_k = (q_k - q_{k-1}) / dt`,
//! `a_k = (v_k - v_{k-1}) / dt`, `j_k = (a_k - a_{k-1}) / dt`. Each cycle it
//! chooses one jerk per joint, clamped to the jerk limit, from nested
//! time-optimal laws (position error -> velocity target -> acceleration
//! target) that use only part of each limit, so that the remaining headroom
//! absorbs discretisation. A final projection keeps velocity and position
//! inside their limits whenever the jerk limit allows it.
//!
//! The first sample equals the measured position (the shaper starts at rest
//! at the measured position). Everything here is wait-free, O(dof) and
//! allocation-free.

use crate::math::sqrt;
use crate::model::{JointLimits, JointVector, PositionVelocityLimit, RobotModel, MAX_JOINTS};

/// Fractions of the robot's published limits used by the shaper.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, deny_unknown_fields))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShapingConfig {
    /// The hard limits the emitted sequence respects, as fractions of the
    /// robot's published limits ("a hair inside", like libfranka's).
    pub hard_fraction: f64,
    /// Share of the hard acceleration limit used by the braking laws (the
    /// rest is headroom for jerk phases and discretisation).
    pub accel_use: f64,
    /// Share of the hard jerk limit used by the acceleration law.
    pub jerk_use: f64,
    /// Distance kept from the position limits, radians (or metres).
    pub position_margin: f64,
    /// Period, seconds.
    pub dt_s: f64,
    /// Gain of the linear zone of the position law, 1/s.
    pub position_gain: f64,
}

impl Default for ShapingConfig {
    fn default() -> Self {
        Self {
            hard_fraction: 0.98,
            accel_use: 0.5,
            jerk_use: 0.5,
            position_margin: 0.01,
            dt_s: 0.001,
            position_gain: 40.0,
        }
    }
}

impl ShapingConfig {
    /// Check every field; the error names the field.
    pub fn validate(&self) -> Result<(), &'static str> {
        let unit = |x: f64| x > 0.0 && x <= 1.0;
        if !unit(self.hard_fraction) {
            return Err("shaping.hard_fraction must be in (0, 1]");
        }
        if !unit(self.accel_use) {
            return Err("shaping.accel_use must be in (0, 1]");
        }
        if !unit(self.jerk_use) {
            return Err("shaping.jerk_use must be in (0, 1]");
        }
        if !(self.position_margin >= 0.0 && self.position_margin < 0.5) {
            return Err("shaping.position_margin must be in [0, 0.5)");
        }
        if !(self.dt_s > 1e-5 && self.dt_s <= 0.1) {
            return Err("shaping.dt_s must be in (1e-5, 0.1] seconds");
        }
        if !(self.position_gain > 0.0 && self.position_gain <= 1000.0) {
            return Err("shaping.position_gain must be in (0, 1000] 1/s");
        }
        Ok(())
    }
}

/// What the shaper is asked to do this cycle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ShapeMode {
    /// Move towards the desired configuration.
    Track,
    /// Come to rest as fast as the limits allow, ignoring the target.
    Stop,
}

/// Per-joint shaping limits (already scaled by [`ShapingConfig::hard_fraction`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HardLimits {
    /// Lower position bound (with margin).
    pub q_min: JointVector,
    /// Upper position bound (with margin).
    pub q_max: JointVector,
    /// Velocity bound.
    pub v_max: JointVector,
    /// Acceleration bound.
    pub a_max: JointVector,
    /// Jerk bound.
    pub j_max: JointVector,
}

/// Velocity kept inside a position-based velocity limit, rad/s, on top of
/// the hard fraction: headroom for the jerk-limited following of its curve
/// and for the robot's own check of its *measured* velocity (0.1 rad/s over
/// the limit is a reflex; against franka-sim the measured velocity strayed
/// 0.11-0.16 rad/s from the command near a limit).
pub const ENVELOPE_MARGIN_RAD_S: f64 = 0.1;

/// The shaper's state: last emitted sample and its backward differences.
#[derive(Clone, Copy, Debug)]
pub struct CommandShaper {
    cfg: ShapingConfig,
    lim: HardLimits,
    /// Position-based velocity limits (FR3), already scaled: the curve's
    /// deceleration and top speed by the hard fraction, against the robot's
    /// own position limits.
    env: [Option<(PositionVelocityLimit, JointLimits)>; MAX_JOINTS],
    dof: usize,
    q: JointVector,
    v: JointVector,
    a: JointVector,
    initialised: bool,
}

/// Signed square-root law: the speed from which a constant deceleration `acc`
/// stops within `|err|`, with a linear zone of gain `k` near zero.
#[inline(always)]
fn braking_law(err: f64, acc: f64, k: f64) -> f64 {
    let e = err.abs();
    let lin = k * e;
    let sq = sqrt(2.0 * acc * e);
    let mag = if lin < sq { lin } else { sq };
    if err < 0.0 {
        -mag
    } else {
        mag
    }
}

#[inline(always)]
fn clamp(x: f64, lo: f64, hi: f64) -> f64 {
    if x < lo {
        lo
    } else if x > hi {
        hi
    } else {
        x
    }
}

impl CommandShaper {
    /// A shaper for `model` (requires known acceleration and jerk limits;
    /// `None` otherwise or when `cfg` is invalid). Not real-time (called once).
    pub fn new(model: &RobotModel, cfg: ShapingConfig) -> Option<Self> {
        if !model.dynamic_limits_known() || cfg.validate().is_err() {
            return None;
        }
        let f = cfg.hard_fraction;
        let mut lim = HardLimits {
            q_min: [0.0; MAX_JOINTS],
            q_max: [0.0; MAX_JOINTS],
            v_max: [0.0; MAX_JOINTS],
            a_max: [0.0; MAX_JOINTS],
            j_max: [0.0; MAX_JOINTS],
        };
        let mut env = [None; MAX_JOINTS];
        for (i, j) in model.joints().iter().enumerate() {
            let l = &j.limits;
            if let Some(e) = model.velocity_envelope(i) {
                let scaled = PositionVelocityLimit { offset_rad_s: e.offset_rad_s, decel_rad_s2: e.decel_rad_s2 * f };
                env[i] = Some((scaled, JointLimits { qd_max: l.qd_max * f, ..*l }));
            }
            lim.q_min[i] = l.q_min + cfg.position_margin;
            lim.q_max[i] = l.q_max - cfg.position_margin;
            lim.v_max[i] = l.qd_max * f;
            lim.a_max[i] = l.qdd_max * f;
            lim.j_max[i] = l.jerk_max * f;
        }
        Some(Self {
            cfg,
            lim,
            env,
            dof: model.dof(),
            q: [0.0; MAX_JOINTS],
            v: [0.0; MAX_JOINTS],
            a: [0.0; MAX_JOINTS],
            initialised: false,
        })
    }

    /// The limits the emitted sequence respects.
    pub fn limits(&self) -> &HardLimits {
        &self.lim
    }

    /// Joint `i`'s velocity bounds for a sample at position `q`: the
    /// rectangular hard limit, tightened by the robot's position-based limit
    /// (scaled, less [`ENVELOPE_MARGIN_RAD_S`]) where it has one. Wait-free, O(1).
    #[inline]
    pub fn velocity_bounds(&self, i: usize, q: f64) -> (f64, f64) {
        let vm = self.lim.v_max[i];
        match &self.env[i] {
            None => (-vm, vm),
            Some((e, l)) => {
                let (lo, hi) = e.bounds(l, q);
                (clamp(lo + ENVELOPE_MARGIN_RAD_S, -vm, 0.0), clamp(hi - ENVELOPE_MARGIN_RAD_S, 0.0, vm))
            }
        }
    }

    /// Restart at rest at the measured position: the next sample emitted
    /// equals `q_measured`. Wait-free, O(dof).
    pub fn reset(&mut self, q_measured: &JointVector) {
        self.q = *q_measured;
        self.v = [0.0; MAX_JOINTS];
        self.a = [0.0; MAX_JOINTS];
        self.initialised = false;
    }

    /// Continue from the command history the robot reports it applied
    /// (libfranka's `q_d`, `dq_d`, `ddq_d`: the last applied waypoint and its
    /// backward-difference velocity and acceleration). After a cycle the
    /// robot extrapolated ("keep acceleration constant and integrate") its
    /// reference is ahead of the last sample emitted here; the next sample
    /// must be one cycle from the robot's reference, not from this shaper's,
    /// or the robot differences a step backwards the size of the gap (a
    /// `joint_motion_generator_velocity_discontinuity`). Joints past the
    /// model's are ignored. Refused (false, nothing changed) when an entry
    /// is not finite. Wait-free, O(dof), no allocation.
    pub fn rebase(&mut self, q: &JointVector, v: &JointVector, a: &JointVector) -> bool {
        let n = self.dof;
        if !(q[..n].iter().chain(&v[..n]).chain(&a[..n]).all(|x| x.is_finite())) {
            return false;
        }
        self.q[..n].copy_from_slice(&q[..n]);
        self.v[..n].copy_from_slice(&v[..n]);
        self.a[..n].copy_from_slice(&a[..n]);
        self.initialised = true;
        true
    }

    /// The last emitted sample.
    pub fn position(&self) -> &JointVector {
        &self.q
    }

    /// The last emitted sample's velocity (backward difference).
    pub fn velocity(&self) -> &JointVector {
        &self.v
    }

    /// The last emitted sample's acceleration (backward difference).
    pub fn acceleration(&self) -> &JointVector {
        &self.a
    }

    /// True when every joint is at rest (velocity and acceleration below `tol`).
    pub fn at_rest(&self, tol: f64) -> bool {
        (0..self.dof).all(|i| self.v[i].abs() <= tol && self.a[i].abs() <= tol)
    }

    /// Emit the next sample. The first call after [`Self::reset`] returns the
    /// measured position unchanged. A non-finite `q_des` entry is treated as
    /// [`ShapeMode::Stop`] for the whole arm. Wait-free, O(dof), no allocation.
    pub fn step(&mut self, q_des: &JointVector, v_ff: &JointVector, mode: ShapeMode) -> JointVector {
        self.step_with_acceleration(q_des, v_ff, &[0.0; MAX_JOINTS], mode)
    }

    /// [`Self::step`] with an acceleration feed-forward `a_ff` (rad/s^2),
    /// which the acceleration law aims at (clamped to the limit, reached at
    /// the jerk limit). Given the last sample's own position and velocity as
    /// `q_des` and `v_ff`, the shaper follows `a_ff` alone: that is how the
    /// horizon mode's first interval is executed. The limit projections are
    /// unchanged. A non-finite `a_ff` entry is treated as [`ShapeMode::Stop`].
    /// Wait-free, O(dof), no allocation.
    pub fn step_with_acceleration(
        &mut self,
        q_des: &JointVector,
        v_ff: &JointVector,
        a_ff: &JointVector,
        mode: ShapeMode,
    ) -> JointVector {
        if !self.initialised {
            self.initialised = true;
            return self.q;
        }
        let finite = q_des.iter().take(self.dof).all(|x| x.is_finite())
            && v_ff.iter().take(self.dof).all(|x| x.is_finite())
            && a_ff.iter().take(self.dof).all(|x| x.is_finite());
        let mode = if finite { mode } else { ShapeMode::Stop };
        let dt = self.cfg.dt_s;
        for i in 0..self.dof {
            let (q, v, a) = (self.q[i], self.v[i], self.a[i]);
            let (vm, am, jm) = (self.lim.v_max[i], self.lim.a_max[i], self.lim.j_max[i]);
            let a_b = am * self.cfg.accel_use;
            let j_b = jm * self.cfg.jerk_use;
            // Velocity target.
            let v_t = match mode {
                ShapeMode::Stop => 0.0,
                ShapeMode::Track => {
                    let target = clamp(q_des[i], self.lim.q_min[i], self.lim.q_max[i]);
                    // Feed-forward the target's own velocity, but never into a limit.
                    let ff = if (target >= self.lim.q_max[i] && v_ff[i] > 0.0)
                        || (target <= self.lim.q_min[i] && v_ff[i] < 0.0)
                    {
                        0.0
                    } else {
                        clamp(v_ff[i], -vm, vm)
                    };
                    // Aim at where joint and target will be once the current
                    // acceleration has been ramped out.
                    let tau = a.abs() / j_b;
                    let err = (target + ff * tau) - (q + v * tau);
                    clamp(ff + braking_law(err, a_b, self.cfg.position_gain), -vm, vm)
                }
            };
            // Never faster towards a position bound than braking allows.
            let tau = a.abs() / j_b;
            let q_pred = q + v * tau;
            let up = braking_law(self.lim.q_max[i] - q_pred, a_b, self.cfg.position_gain);
            let down = braking_law(self.lim.q_min[i] - q_pred, a_b, self.cfg.position_gain);
            // And never faster than the robot's position-based limit, judged
            // one sample beyond the predicted position.
            let (env_lo, env_hi) = self.velocity_bounds(i, q_pred + v * dt);
            let v_t = clamp(v_t, down.max(env_lo), up.min(env_hi));
            // Acceleration target, accounting for the velocity that the
            // current acceleration still adds while it is ramped to zero.
            // (Relative to the acceleration feed-forward, zero when stopping.)
            let a_f = match mode {
                ShapeMode::Stop => 0.0,
                ShapeMode::Track => clamp(a_ff[i], -am, am),
            };
            let a_rel = a - a_f;
            let dv = v_t - (v + a_rel * a_rel.abs() / (2.0 * j_b));
            let k_a = (j_b / (am * 0.25).max(1e-9)).min(0.3 / dt);
            let a_t = clamp(a_f + braking_law(dv, j_b, k_a), -am, am);
            let mut jerk = clamp((a_t - a) / dt, -jm, jm);
            // Projection: never let the velocity step past its limit, and
            // never move past a position bound when braking can avoid it.
            let mut a_n = a + jerk * dt;
            let mut v_n = v + a_n * dt;
            // The bounds at the sample this velocity reaches (tightening the
            // velocity only moves the sample back, where they are looser).
            let (v_lo, v_hi) = self.velocity_bounds(i, q + v_n * dt);
            if v_n > v_hi || v_n < v_lo {
                let v_lim = clamp(v_n, v_lo, v_hi);
                let a_need = (v_lim - v) / dt;
                jerk = clamp((a_need - a) / dt, -jm, jm);
                a_n = a + jerk * dt;
                v_n = v + a_n * dt;
            }
            let q_n = q + v_n * dt;
            self.q[i] = q_n;
            self.v[i] = v_n;
            self.a[i] = a_n;
        }
        self.q
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fixtures::{fr3, fr3_chain, ready};

    #[test]
    fn a_model_without_dynamic_limits_is_refused() {
        assert!(CommandShaper::new(&fr3_chain(), ShapingConfig::default()).is_none());
    }

    #[test]
    fn a_step_command_is_reached_within_the_velocity_acceleration_and_jerk_limits() {
        let m = fr3();
        let cfg = ShapingConfig::default();
        let mut sh = CommandShaper::new(&m, cfg).unwrap();
        let q0 = ready();
        sh.reset(&q0);
        // The first sample is the measured position.
        assert_eq!(sh.step(&q0, &[0.0; MAX_JOINTS], ShapeMode::Track), q0);
        let mut q_des = q0;
        q_des[0] += 0.5;
        q_des[3] -= 0.3;
        let lim = *sh.limits();
        let dt = cfg.dt_s;
        let (mut q_prev, mut v_prev, mut a_prev) = (q0, [0.0; MAX_JOINTS], [0.0; MAX_JOINTS]);
        let mut v_peak = 0.0f64;
        for _ in 0..3000 {
            let q = sh.step(&q_des, &[0.0; MAX_JOINTS], ShapeMode::Track);
            for i in 0..7 {
                // The checker's backward differences.
                let v = (q[i] - q_prev[i]) / dt;
                let a = (v - v_prev[i]) / dt;
                let j = (a - a_prev[i]) / dt;
                assert!(v.abs() <= lim.v_max[i] * (1.0 + 1e-9), "joint {i}: v {v}");
                assert!(a.abs() <= lim.a_max[i] * (1.0 + 1e-6), "joint {i}: a {a}");
                assert!(j.abs() <= lim.j_max[i] * (1.0 + 1e-6), "joint {i}: jerk {j}");
                assert!(q[i] >= lim.q_min[i] && q[i] <= lim.q_max[i]);
                v_peak = v_peak.max(v.abs());
                (v_prev[i], a_prev[i]) = (v, a);
            }
            q_prev = q;
        }
        // Not merely slow: it got going and arrived, at rest.
        assert!(v_peak > 0.5, "peak speed {v_peak}");
        for i in 0..7 {
            assert!((q_prev[i] - q_des[i]).abs() < 1e-6, "joint {i}: {} vs {}", q_prev[i], q_des[i]);
        }
        assert!(sh.at_rest(1e-6));
    }

    #[test]
    fn after_a_rebase_on_an_extrapolated_reference_the_next_sample_is_one_cycle_from_it() {
        let m = fr3();
        let cfg = ShapingConfig::default();
        let dt = cfg.dt_s;
        let mut sh = CommandShaper::new(&m, cfg).unwrap();
        let q0 = ready();
        sh.reset(&q0);
        let mut q_des = q0;
        q_des[0] += 1.0;
        for _ in 0..200 {
            sh.step(&q_des, &[0.0; MAX_JOINTS], ShapeMode::Track);
        }
        let (q, v, a) = (*sh.position(), *sh.velocity(), *sh.acceleration());
        assert!(v[0] > 0.3 && a[0].abs() > 1.0, "moving and accelerating: v {} a {}", v[0], a[0]);
        // The robot missed three cycles and extrapolated them at constant
        // acceleration (v += a dt, then q += v dt).
        let (mut qr, mut vr) = (q, v);
        for _ in 0..3 {
            for i in 0..7 {
                vr[i] += a[i] * dt;
                qr[i] += vr[i] * dt;
            }
        }
        assert!(!sh.rebase(&qr, &vr, &[f64::NAN; MAX_JOINTS]), "a non-finite history is refused");
        assert_eq!(*sh.position(), q, "and changes nothing");
        assert!(sh.rebase(&qr, &vr, &a));
        let lim = *sh.limits();
        let (mut q_prev, mut v_prev, mut a_prev) = (qr, vr, a);
        for k in 0..3000 {
            let qn = sh.step(&q_des, &[0.0; MAX_JOINTS], ShapeMode::Track);
            for i in 0..7 {
                // The robot's differences, from its own (extrapolated) reference.
                let v = (qn[i] - q_prev[i]) / dt;
                let a = (v - v_prev[i]) / dt;
                let j = (a - a_prev[i]) / dt;
                assert!(v.abs() <= lim.v_max[i] * (1.0 + 1e-9), "sample {k} joint {i}: v {v}");
                assert!(a.abs() <= lim.a_max[i] * (1.0 + 1e-6), "sample {k} joint {i}: a {a}");
                assert!(j.abs() <= lim.j_max[i] * (1.0 + 1e-6), "sample {k} joint {i}: jerk {j}");
                (v_prev[i], a_prev[i]) = (v, a);
            }
            q_prev = qn;
        }
        assert!((q_prev[0] - q_des[0]).abs() < 1e-6 && sh.at_rest(1e-6));
        // Without the rebase the next sample, differenced against the
        // robot's reference, steps backwards: far past the acceleration limit.
        let mut sh2 = CommandShaper::new(&m, cfg).unwrap();
        sh2.reset(&q0);
        for _ in 0..200 {
            sh2.step(&q_des, &[0.0; MAX_JOINTS], ShapeMode::Track);
        }
        let qn = sh2.step(&q_des, &[0.0; MAX_JOINTS], ShapeMode::Track);
        let acc = ((qn[0] - qr[0]) / dt - vr[0]) / dt;
        assert!(acc.abs() > 10.0 * lim.a_max[0], "{acc}");
    }

    #[test]
    fn stop_brings_a_moving_joint_to_rest_and_a_non_finite_target_stops() {
        let m = fr3();
        let mut sh = CommandShaper::new(&m, ShapingConfig::default()).unwrap();
        let q0 = ready();
        sh.reset(&q0);
        let mut q_des = q0;
        q_des[1] += 1.0;
        for _ in 0..300 {
            sh.step(&q_des, &[0.0; MAX_JOINTS], ShapeMode::Track);
        }
        assert!(!sh.at_rest(1e-3), "moving before the stop");
        let mut nan = q_des;
        nan[2] = f64::NAN;
        for _ in 0..2000 {
            let q = sh.step(&nan, &[0.0; MAX_JOINTS], ShapeMode::Track);
            assert!(q.iter().all(|v| v.is_finite()));
        }
        assert!(sh.at_rest(1e-9));
        assert!((sh.position()[1] - q_des[1]).abs() > 1e-3, "stopped short of the target, not tracking it");
    }

    #[test]
    fn each_fr3_joint_driven_into_each_limit_at_full_speed_stays_inside_the_position_based_velocity_limits() {
        use crate::model::FR3_POSITION_VELOCITY_LIMITS;
        let mut m = fr3();
        m.set_velocity_envelope(&FR3_POSITION_VELOCITY_LIMITS).unwrap();
        let cfg = ShapingConfig::default();
        let dt = cfg.dt_s;
        for joint in 0..7 {
            for toward_max in [true, false] {
                let mut sh = CommandShaper::new(&m, cfg).unwrap();
                let q0 = ready();
                sh.reset(&q0);
                let mut q_des = q0;
                let l = m.joints()[joint].limits;
                q_des[joint] = if toward_max { l.q_max + 1.0 } else { l.q_min - 1.0 };
                let (mut q_prev, mut v_prev, mut a_prev) = (q0, [0.0; MAX_JOINTS], [0.0; MAX_JOINTS]);
                let mut v_peak = 0.0f64;
                for k in 0..8000 {
                    let q = sh.step(&q_des, &[0.0; MAX_JOINTS], ShapeMode::Track);
                    for j in 0..7 {
                        let v = (q[j] - q_prev[j]) / dt;
                        let a = (v - v_prev[j]) / dt;
                        let jerk = (a - a_prev[j]) / dt;
                        // The robot's own rule, at the commanded position.
                        let (lo, hi) = m.velocity_bounds_at(j, q[j]);
                        assert!(
                            v <= hi && v >= lo,
                            "joint {j} (driving {joint}), sample {k}: v {v} at q {} outside [{lo}, {hi}]",
                            q[j]
                        );
                        let lj = m.joints()[j].limits;
                        assert!(a.abs() <= lj.qdd_max, "joint {j}, sample {k}: a {a}");
                        assert!(jerk.abs() <= lj.jerk_max, "joint {j}, sample {k}: jerk {jerk}");
                        assert!(q[j] > lj.q_min && q[j] < lj.q_max);
                        (v_prev[j], a_prev[j]) = (v, a);
                    }
                    v_peak = v_peak.max(v_prev[joint].abs());
                    q_prev = q;
                }
                // It drove at speed and came to rest near the limit.
                assert!(v_peak > 0.9, "joint {joint}: peak {v_peak}");
                let gap = if toward_max { l.q_max - q_prev[joint] } else { q_prev[joint] - l.q_min };
                assert!(gap < 0.03 && gap > 0.0, "joint {joint} toward_max {toward_max}: {gap} rad from the limit");
                assert!(sh.at_rest(1e-6));
            }
        }
    }
}
