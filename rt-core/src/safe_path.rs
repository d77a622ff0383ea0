//! The safe posture's joint-space path (SUP-03).
//!
//! On entry to SafePosture the core records the command `q_start` and plans
//! the straight joint-space line to `safe_q`. The line stays inside the
//! joint limits wherever it starts (the limits are a box, both ends lie in
//! it), so it reaches `safe_q` from anywhere in the joint range, where a
//! Cartesian pull toward the safe pose can wind a redundant arm into its
//! limits and stall (issue 17 item 14: after a fast base-yaw sweep the pull
//! drove joints 1, 3 and 6 into their limits and stopped 0.33 m short).
//!
//! Each cycle [`SafePath::step`] advances a waypoint `q_wp` along the line
//! with a minimum-jerk profile (zero velocity and acceleration at both ends)
//! whose duration keeps every joint within `planning_fraction` of the
//! solver's planning velocity and within `acceleration_fraction` of its
//! acceleration and jerk limits; the profile's clock runs at the cycle's
//! speed scale (SafePosture's half speed, SUP-04a's stale scale), so the
//! scaled velocity limits hold too. The core gives the optimizer the target
//! FK(`q_wp`) and pins the posture term to `q_wp`: the solver's collision
//! rows still push the arm away from obstacles, and the shaper still
//! enforces every limit.
//!
//! The waypoint never runs ahead of the command by more than
//! `max_lag_rad` (largest joint difference): past that its clock slows
//! linearly, and stops at twice the bound, so an obstacle that holds the arm
//! off the line makes the waypoint wait. Where the path truly cannot be
//! followed the arm holds (the waypoint stays where it is, collision
//! avoidance stays active) and the status says why:
//! [`SafePathStatus::Blocked`] (the waypoint waited longer than
//! `blocked_timeout_ns`) or [`SafePathStatus::NoProgress`] (the command got
//! no closer to `safe_q` for `progress_timeout_ns`). If the cause clears
//! (the obstacle moves off) the path carries on.
//!
//! Real-time contract: [`SafePath::start`] and [`SafePath::step`] are
//! wait-free, O(dof), allocate nothing and do not panic (non-finite inputs
//! leave the waypoint where it is). Validation ([`SafePathConfig::validate`])
//! is not real-time.

use crate::model::{JointVector, RobotModel, MAX_JOINTS};

/// What the safe-posture path is doing (recorded every SafePosture cycle).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum SafePathStatus {
    /// The waypoint advances toward `safe_q`.
    Moving = 0,
    /// The command lags the waypoint by more than `max_lag_rad` (an obstacle
    /// holds the arm off the line): the waypoint slows or waits.
    Waiting = 1,
    /// The command is within `arrived_rad` of `safe_q` on every joint.
    Arrived = 2,
    /// Holding: the waypoint has waited longer than `blocked_timeout_ns`.
    Blocked = 3,
    /// Holding: the command got no closer to `safe_q` (by `progress_rad`)
    /// for `progress_timeout_ns`.
    NoProgress = 4,
}

impl SafePathStatus {
    /// The status of a wire code (`SafePathStatus as u8`). O(1).
    pub const fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(Self::Moving),
            1 => Some(Self::Waiting),
            2 => Some(Self::Arrived),
            3 => Some(Self::Blocked),
            4 => Some(Self::NoProgress),
            _ => None,
        }
    }

    /// Name for logs and recordings. O(1).
    pub const fn name(self) -> &'static str {
        match self {
            Self::Moving => "Moving",
            Self::Waiting => "Waiting",
            Self::Arrived => "Arrived",
            Self::Blocked => "Blocked",
            Self::NoProgress => "NoProgress",
        }
    }

    /// The status of a name ([`Self::name`]). O(1).
    pub fn from_name(s: &str) -> Option<Self> {
        [Self::Moving, Self::Waiting, Self::Arrived, Self::Blocked, Self::NoProgress]
            .into_iter()
            .find(|v| v.name() == s)
    }

    /// Whether the path has given up for now and holds (it says why).
    pub const fn holds(self) -> bool {
        matches!(self, Self::Blocked | Self::NoProgress)
    }
}

/// Settings of the safe-posture path (`core.safe_path`).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, deny_unknown_fields))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SafePathConfig {
    /// The waypoint's peak joint velocity as a fraction of the solver's
    /// planning velocity (`solver.velocity_fraction * qd_max`, times the
    /// cycle's speed scale), in (0, 1].
    pub planning_fraction: f64,
    /// The waypoint's peak acceleration and jerk as a fraction of each
    /// joint's `qdd_max` and `jerk_max` (at speed scale 1), in (0, 1].
    pub acceleration_fraction: f64,
    /// Farthest the waypoint may run ahead of the command (largest joint
    /// difference, rad): beyond it the waypoint slows, at twice it waits.
    pub max_lag_rad: f64,
    /// Waiting longer than this holds with [`SafePathStatus::Blocked`] (ns).
    pub blocked_timeout_ns: u64,
    /// No progress toward `safe_q` for this long holds with
    /// [`SafePathStatus::NoProgress`] (ns).
    pub progress_timeout_ns: u64,
    /// Smallest improvement of the distance to `safe_q` (largest joint
    /// difference, rad) that counts as progress.
    pub progress_rad: f64,
    /// Arrived: every joint of the command within this of `safe_q` (rad).
    pub arrived_rad: f64,
    /// Weight of the posture term pinned to the waypoint (1/rad^2): high, so
    /// the redundant arm follows the joint line instead of any other
    /// configuration with the waypoint's tip pose.
    pub posture_weight: f64,
}

impl Default for SafePathConfig {
    fn default() -> Self {
        Self {
            planning_fraction: 0.9,
            acceleration_fraction: 0.25,
            max_lag_rad: 0.2,
            blocked_timeout_ns: 2_000_000_000,
            progress_timeout_ns: 3_000_000_000,
            progress_rad: 1e-3,
            arrived_rad: 1e-3,
            posture_weight: 1.0e4,
        }
    }
}

impl SafePathConfig {
    /// Check every field; the error names it. Not real-time.
    pub fn validate(&self) -> Result<(), &'static str> {
        let frac = |v: f64| v.is_finite() && v > 0.0 && v <= 1.0;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !frac(self.planning_fraction) {
            return Err("core.safe_path.planning_fraction: in (0, 1]");
        }
        if !frac(self.acceleration_fraction) {
            return Err("core.safe_path.acceleration_fraction: in (0, 1]");
        }
        if !pos(self.max_lag_rad) || self.max_lag_rad > 1.0 {
            return Err("core.safe_path.max_lag_rad: in (0, 1] rad");
        }
        if self.blocked_timeout_ns == 0 {
            return Err("core.safe_path.blocked_timeout_ns: > 0");
        }
        if self.progress_timeout_ns == 0 {
            return Err("core.safe_path.progress_timeout_ns: > 0");
        }
        if !pos(self.progress_rad) || self.progress_rad > 0.1 {
            return Err("core.safe_path.progress_rad: in (0, 0.1] rad");
        }
        if !pos(self.arrived_rad) || self.arrived_rad > 0.1 {
            return Err("core.safe_path.arrived_rad: in (0, 0.1] rad");
        }
        if !pos(self.posture_weight) {
            return Err("core.safe_path.posture_weight: finite and > 0");
        }
        Ok(())
    }
}

/// One cycle of the path: the waypoint and the status.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SafePathStep {
    /// The waypoint the solver is given (target FK of it, posture pinned to it).
    pub q_wp: JointVector,
    /// What the path is doing.
    pub status: SafePathStatus,
    /// Path parameter in [0, 1] (the profile's normalised time).
    pub progress: f64,
}

/// The minimum-jerk profile `s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`.
fn min_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
}

// Peaks of the minimum-jerk profile's derivatives over tau in [0, 1].
const PEAK_VELOCITY: f64 = 1.875;
const PEAK_ACCELERATION: f64 = 5.773_502_691_896_258; // 10 / sqrt(3)
const PEAK_JERK: f64 = 60.0;
/// Shortest profile, seconds (a move of a few milliradians still ramps).
const MIN_DURATION_S: f64 = 0.05;

fn max_abs_diff(a: &JointVector, b: &JointVector, n: usize) -> f64 {
    let mut m = 0.0f64;
    for i in 0..n {
        let d = (a[i] - b[i]).abs();
        // A NaN difference counts as infinitely far (never "arrived", never "close").
        m = if d.is_nan() { f64::INFINITY } else { m.max(d) };
    }
    m
}

/// The joint-space path to the safe posture. A plain value: no allocation.
#[derive(Clone, Copy, Debug)]
pub struct SafePath {
    cfg: SafePathConfig,
    dof: usize,
    q_start: JointVector,
    q_goal: JointVector,
    duration_s: f64,
    tau: f64,
    q_wp: JointVector,
    waiting_since_ns: Option<u64>,
    best_remaining: f64,
    best_at_ns: u64,
    status: SafePathStatus,
}

impl SafePath {
    /// An idle path (call [`Self::start`] on entry to SafePosture). O(1).
    pub const fn new(cfg: SafePathConfig) -> Self {
        Self {
            cfg,
            dof: 0,
            q_start: [0.0; MAX_JOINTS],
            q_goal: [0.0; MAX_JOINTS],
            duration_s: MIN_DURATION_S,
            tau: 1.0,
            q_wp: [0.0; MAX_JOINTS],
            waiting_since_ns: None,
            best_remaining: f64::INFINITY,
            best_at_ns: 0,
            status: SafePathStatus::Arrived,
        }
    }

    /// Plan the line from `q_start` (the command on entry) to `q_goal`
    /// (`safe_q`, within the limits: checked when the core is built).
    /// Wait-free, O(dof), no allocation, no panic.
    pub fn start(
        &mut self,
        model: &RobotModel,
        velocity_fraction: f64,
        q_start: &JointVector,
        q_goal: &JointVector,
        now_ns: u64,
    ) {
        let n = model.dof();
        self.dof = n;
        self.q_start = *q_start;
        self.q_goal = *q_goal;
        self.q_wp = *q_start;
        let mut t = MIN_DURATION_S;
        for (i, j) in model.joints().iter().enumerate() {
            let d = (q_goal[i] - q_start[i]).abs();
            if !d.is_finite() {
                continue;
            }
            let l = &j.limits;
            let v = l.qd_max * velocity_fraction * self.cfg.planning_fraction;
            let a = l.qdd_max * self.cfg.acceleration_fraction;
            let jk = l.jerk_max * self.cfg.acceleration_fraction;
            if v > 0.0 && v.is_finite() {
                t = t.max(PEAK_VELOCITY * d / v);
            }
            if a > 0.0 && a.is_finite() {
                t = t.max(libm::sqrt(PEAK_ACCELERATION * d / a));
            }
            if jk > 0.0 && jk.is_finite() {
                t = t.max(libm::cbrt(PEAK_JERK * d / jk));
            }
        }
        self.duration_s = t;
        self.tau = 0.0;
        self.waiting_since_ns = None;
        self.best_remaining = max_abs_diff(q_start, q_goal, n);
        self.best_at_ns = now_ns;
        self.status = SafePathStatus::Moving;
    }

    /// The profile's duration at speed scale 1, seconds.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// The current waypoint.
    pub fn waypoint(&self) -> &JointVector {
        &self.q_wp
    }

    /// The last status.
    pub fn status(&self) -> SafePathStatus {
        self.status
    }

    /// One cycle: advance the waypoint by `dt_s` of profile time scaled by
    /// `speed_scale` and by how far the command `q_cmd` lags, then judge the
    /// status. Wait-free, O(dof), no allocation, no panic.
    pub fn step(&mut self, q_cmd: &JointVector, speed_scale: f64, dt_s: f64, now_ns: u64) -> SafePathStep {
        let n = self.dof;
        let lag = max_abs_diff(q_cmd, &self.q_wp, n);
        let l = self.cfg.max_lag_rad;
        let rate = if lag <= l {
            1.0
        } else if self.status == SafePathStatus::Blocked {
            // Blocked holds the waypoint until the arm is back within the bound.
            0.0
        } else if lag < 2.0 * l {
            (2.0 * l - lag) / l
        } else {
            0.0
        };
        let scale = if speed_scale.is_finite() { speed_scale.clamp(0.0, 1.0) } else { 0.0 };
        let dt = if dt_s.is_finite() { dt_s.max(0.0) } else { 0.0 };
        if self.tau < 1.0 {
            self.tau = (self.tau + dt * scale * rate / self.duration_s).min(1.0);
            let s = min_jerk(self.tau);
            for i in 0..n {
                self.q_wp[i] = if self.tau >= 1.0 {
                    self.q_goal[i]
                } else {
                    self.q_start[i] + s * (self.q_goal[i] - self.q_start[i])
                };
            }
        }
        // Waiting: the command is held off the line by more than the bound.
        if lag > l {
            if self.waiting_since_ns.is_none() {
                self.waiting_since_ns = Some(now_ns);
            }
        } else {
            self.waiting_since_ns = None;
        }
        // Progress toward the goal.
        let remaining = max_abs_diff(q_cmd, &self.q_goal, n);
        if remaining < self.best_remaining - self.cfg.progress_rad {
            self.best_remaining = remaining;
            self.best_at_ns = now_ns;
        }
        self.status = if self.tau >= 1.0 && remaining <= self.cfg.arrived_rad {
            // Arrived resets the progress clock: a later push-away starts afresh.
            self.best_remaining = remaining;
            self.best_at_ns = now_ns;
            SafePathStatus::Arrived
        } else if let Some(t) = self.waiting_since_ns {
            if now_ns.saturating_sub(t) > self.cfg.blocked_timeout_ns {
                SafePathStatus::Blocked
            } else {
                SafePathStatus::Waiting
            }
        } else if now_ns.saturating_sub(self.best_at_ns) > self.cfg.progress_timeout_ns {
            SafePathStatus::NoProgress
        } else {
            SafePathStatus::Moving
        };
        SafePathStep { q_wp: self.q_wp, status: self.status, progress: self.tau }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::NoClock;
    use crate::control_core::{ControlCore, CoreConfig, CycleInput, CycleOutput, OperatorSample, RobotState};
    use crate::fixtures::{fr3, ready, tip};
    use crate::geometry::{Primitive, Sphere};
    use crate::kinematics::{forward_kinematics, sphere_centers, Kinematics};
    use crate::math::Vec3;
    use crate::model::MAX_SPHERES;
    use crate::obstacles::{Obstacle, ObstacleBuffer};
    use crate::supervisor::SupervisorState;
    use std::vec::Vec;

    const MS: u64 = 1_000_000;

    /// Smallest signed distance between the model's spheres at `q` and the obstacles.
    fn clearance(model: &RobotModel, q: &JointVector, obstacles: &ObstacleBuffer) -> f64 {
        let mut kin = Kinematics::new();
        forward_kinematics(model, q, &mut kin);
        let mut c = [Vec3::zeros(); MAX_SPHERES];
        sphere_centers(model, &kin, &mut c);
        let mut m = f64::INFINITY;
        for (k, s) in model.spheres().iter().enumerate() {
            for o in obstacles.as_slice() {
                m = m.min(o.primitive.distance_to_sphere(&c[k], s.radius).distance);
            }
        }
        m
    }

    /// Position, velocity, acceleration and jerk of every 1 ms sample
    /// strictly within the model's limits (finite differences, from rest).
    fn assert_within_limits(model: &RobotModel, cmds: &[JointVector], what: &str) {
        let n = model.dof();
        let dt = 1e-3;
        let (mut v0, mut a0) = ([0.0; MAX_JOINTS], [0.0; MAX_JOINTS]);
        for k in 1..cmds.len() {
            for (i, j) in model.joints().iter().enumerate().take(n) {
                let l = &j.limits;
                let q = cmds[k][i];
                let v = (q - cmds[k - 1][i]) / dt;
                let a = (v - v0[i]) / dt;
                let jk = (a - a0[i]) / dt;
                assert!(q > l.q_min && q < l.q_max, "{what}: sample {k} joint {}: q {q} outside the limits", i + 1);
                assert!(v.abs() < l.qd_max, "{what}: sample {k} joint {}: velocity {v}", i + 1);
                assert!(a.abs() < l.qdd_max, "{what}: sample {k} joint {}: acceleration {a}", i + 1);
                assert!(jk.abs() < l.jerk_max, "{what}: sample {k} joint {}: jerk {jk}", i + 1);
                v0[i] = v;
                a0[i] = a;
            }
        }
    }

    /// A core at rest at `q0`, engaged (Tracking) by an operator at the arm's
    /// pose, whose input then stops: Hold after 100 ms, SafePosture after 1 s.
    struct Run {
        // On the heap, as the executor keeps it: the core is about 200 KiB,
        // and the unoptimised test build copies it through several frames.
        core: std::boxed::Box<ControlCore>,
        now_ns: u64,
        op: OperatorSample,
        cmds: Vec<JointVector>,
        entered_ns: Option<u64>,
    }

    impl Run {
        fn new(q0: &JointVector) -> Self {
            let mut cfg = CoreConfig::default();
            cfg.supervisor.perception_required = false;
            let m = fr3();
            let core = std::boxed::Box::new(ControlCore::new(&m, cfg, q0).unwrap());
            let t = tip(&m, q0);
            let op = OperatorSample {
                seq: 1,
                stamp_ns: 0,
                deadman: false,
                clutch: false,
                gripper: false,
                position: [t.pos.x, t.pos.y, t.pos.z],
                quaternion_xyzw: t.quaternion_xyzw(),
            };
            let mut r = Run { core, now_ns: 0, op, cmds: Vec::new(), entered_ns: None };
            let empty = ObstacleBuffer::new();
            r.cycle(&empty);
            for k in 0..5 {
                r.op = OperatorSample { seq: 2 + k, stamp_ns: r.now_ns, deadman: true, ..r.op };
                r.cycle(&empty);
            }
            assert_eq!(r.core.state(), SupervisorState::Tracking);
            r
        }

        fn cycle(&mut self, obstacles: &ObstacleBuffer) -> CycleOutput {
            let robot = RobotState::at_rest(self.now_ns, *self.core.last_command()).answering(self.core.command_seq());
            let input = CycleInput {
                now_ns: self.now_ns,
                operator: Some(&self.op),
                robot: Some(&robot),
                obstacles,
                watchdog_fault: false,
                recording_failed: false,
                suggestion: None,
            };
            let out = self.core.cycle(&input, &NoClock);
            if self.entered_ns.is_none() && out.decision.state == SupervisorState::SafePosture {
                self.entered_ns = Some(self.now_ns);
            }
            self.cmds.push(out.q_cmd);
            self.now_ns += MS;
            out
        }
    }

    fn dist(a: &JointVector, b: &JointVector) -> f64 {
        max_abs_diff(a, b, 7)
    }

    /// Start configurations over the joint range: every joint near its upper
    /// or lower limit, the wound-up pose of a base-yaw sweep (joints 1, 3, 6
    /// near their limits) and a spread of pseudo-random ones.
    fn starts() -> Vec<(&'static str, JointVector)> {
        let m = fr3();
        let (lo, hi) = (m.q_min(), m.q_max());
        let inset = 0.05;
        let mut v = Vec::new();
        let mut q = ready();
        for i in 0..7 {
            q[i] = hi[i] - inset;
        }
        v.push(("all upper", q));
        for i in 0..7 {
            q[i] = lo[i] + inset;
        }
        v.push(("all lower", q));
        let mut w = ready();
        w[0] = hi[0] - inset;
        w[2] = lo[2] + inset;
        w[5] = hi[5] - inset;
        w[1] = 0.6;
        w[3] = -1.2;
        v.push(("wound up 1, 3, 6", w));
        let mut w = ready();
        w[0] = lo[0] + inset;
        w[2] = hi[2] - inset;
        w[5] = lo[5] + inset;
        w[6] = hi[6] - inset;
        v.push(("wound up the other way", w));
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        for name in ["spread 1", "spread 2", "spread 3", "spread 4"] {
            let mut q = ready();
            for i in 0..7 {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                let u = (seed >> 11) as f64 / (1u64 << 53) as f64;
                q[i] = lo[i] + inset + u * (hi[i] - lo[i] - 2.0 * inset);
            }
            v.push((name, q));
        }
        v
    }

    /// Run to the safe posture; returns (seconds from entry to arrival, min clearance).
    fn reach(name: &str, q0: &JointVector, obstacles: &ObstacleBuffer, bound_s: f64) -> (f64, f64) {
        let (t, c, last) = reach_or_hold(name, q0, obstacles, bound_s);
        let t = t.unwrap_or_else(|| panic!("{name}: not at safe_q within {bound_s} s ({last:?})"));
        (t, c)
    }

    /// Run toward the safe posture within the limits; returns (seconds from
    /// entry to arrival if it arrived, min clearance, the last path status).
    fn reach_or_hold(
        name: &str,
        q0: &JointVector,
        obstacles: &ObstacleBuffer,
        bound_s: f64,
    ) -> (Option<f64>, f64, Option<SafePathStatus>) {
        let m = fr3();
        let safe = CoreConfig::default().safe_q;
        let mut r = Run::new(q0);
        let mut min_c = f64::INFINITY;
        let limit = 1_200 + (bound_s * 1000.0) as u64;
        let mut arrived = None;
        let mut last = None;
        for _ in 0..limit {
            let out = r.cycle(obstacles);
            last = out.safe_path;
            min_c = min_c.min(clearance(&m, &out.q_cmd, obstacles));
            if out.safe_path == Some(SafePathStatus::Arrived) && arrived.is_none() {
                arrived = Some(r.now_ns);
            }
            if arrived.is_some_and(|t| r.now_ns > t + 200 * MS) {
                break;
            }
        }
        assert_within_limits(&m, &r.cmds, name);
        let entered = r.entered_ns.unwrap_or_else(|| panic!("{name}: never entered SafePosture"));
        let q = r.core.last_command();
        match arrived {
            Some(at) => {
                assert!(dist(q, &safe) <= 1e-3, "{name}: {} rad from safe_q", dist(q, &safe));
                (Some((at - entered) as f64 * 1e-9), min_c, last)
            }
            None => (None, min_c, last),
        }
    }

    #[test]
    fn the_profile_starts_and_ends_at_rest_and_stays_within_the_planning_velocity() {
        let m = fr3();
        let mut p = SafePath::new(SafePathConfig::default());
        let (a, b) = (starts()[0].1, ready());
        p.start(&m, 0.5, &a, &b, 0);
        let mut prev = a;
        let mut peak = [0.0f64; MAX_JOINTS];
        let mut k = 0u64;
        loop {
            // The command follows the waypoint exactly.
            let s = p.step(&prev, 0.5, 1e-3, k * MS);
            for i in 0..7 {
                peak[i] = peak[i].max((s.q_wp[i] - prev[i]).abs() / 1e-3);
            }
            prev = s.q_wp;
            k += 1;
            if s.status == SafePathStatus::Arrived {
                break;
            }
            assert!(k < 100_000, "never arrived");
        }
        for (i, j) in m.joints().iter().enumerate() {
            let cap = j.limits.qd_max * 0.5 * 0.9 * 0.5;
            assert!(peak[i] <= cap * (1.0 + 1e-9), "joint {}: {} rad/s over {cap}", i + 1, peak[i]);
        }
        // The slowest joint uses its cap: the duration is the velocity bound.
        assert!((k as f64 * 1e-3 - p.duration_s() / 0.5).abs() < 2e-3, "{k} ms vs {}", p.duration_s());
        assert_eq!(prev, b);
    }

    #[test]
    fn a_waypoint_never_runs_ahead_of_a_command_that_is_held_back() {
        let m = fr3();
        let cfg = SafePathConfig::default();
        let mut p = SafePath::new(cfg);
        let (a, b) = (starts()[2].1, ready());
        p.start(&m, 0.5, &a, &b, 0);
        // The command never moves (an obstacle holds it): the waypoint stops
        // within twice the lag bound, waits, then holds with Blocked.
        let mut last = None;
        for k in 0..4000u64 {
            let s = p.step(&a, 1.0, 1e-3, k * MS);
            assert!(dist(&s.q_wp, &a) <= 2.0 * cfg.max_lag_rad + 1e-9, "ran ahead: {}", dist(&s.q_wp, &a));
            last = Some((k, s));
        }
        let (_, s) = last.unwrap();
        assert_eq!(s.status, SafePathStatus::Blocked);
        assert!(s.status.holds());
        // Released, it carries on.
        let mut q = a;
        let mut statuses = Vec::new();
        for k in 4000..40_000u64 {
            let s = p.step(&q, 1.0, 1e-3, k * MS);
            q = s.q_wp;
            statuses.push(s.status);
            if s.status == SafePathStatus::Arrived {
                break;
            }
        }
        assert_eq!(statuses.last(), Some(&SafePathStatus::Arrived), "resumed and arrived");
    }

    #[test]
    fn safe_posture_reaches_safe_q_from_anywhere_in_the_joint_range_within_the_limits() {
        let empty = ObstacleBuffer::new();
        for (name, q0) in starts() {
            let (t, _) = reach(name, &q0, &empty, 14.0);
            std::eprintln!("{name}: at safe_q {t:.2} s after entering SafePosture");
        }
    }

    fn sphere_at(c: Vec3, r: f64) -> ObstacleBuffer {
        let mut b = ObstacleBuffer::new();
        b.push(Obstacle {
            id: 1,
            primitive: Primitive::Sphere(Sphere { center: c, radius: r }),
            velocity: Vec3::zeros(),
        })
        .unwrap();
        b.seq = 1;
        b
    }

    /// The tip position half-way along the joint line from `q0` to `safe_q`.
    fn mid_tip(q0: &JointVector) -> Vec3 {
        let safe = CoreConfig::default().safe_q;
        let mut q = *q0;
        for i in 0..7 {
            q[i] = 0.5 * (q0[i] + safe[i]);
        }
        tip(&fr3(), &q).pos
    }

    /// A ball of radius `r` beside the unobstructed run from `q0`: its
    /// centre on the ray from the tip's half-way point along `dir`, as far
    /// out as leaves the unobstructed commands `gap` metres of clearance.
    /// `None` when that ball would be within 5 cm of the start or of `safe_q`
    /// (then it is not beside the path but at its ends).
    fn ball_beside_the_path(q0: &JointVector, dir: Vec3, r: f64, gap: f64) -> Option<ObstacleBuffer> {
        let m = fr3();
        let mut run = Run::new(q0);
        let empty = ObstacleBuffer::new();
        for _ in 0..11_000 {
            run.cycle(&empty);
        }
        let entered = (run.entered_ns.unwrap() / MS) as usize;
        let samples: Vec<JointVector> = run.cmds[entered..].iter().step_by(10).copied().collect();
        let c0 = mid_tip(q0);
        let (mut lo, mut hi) = (0.0, 1.0);
        for _ in 0..30 {
            let s = 0.5 * (lo + hi);
            let b = sphere_at(c0 + dir * s, r);
            let c = samples.iter().map(|q| clearance(&m, q, &b)).fold(f64::INFINITY, f64::min);
            if c < gap {
                lo = s;
            } else {
                hi = s;
            }
        }
        let b = sphere_at(c0 + dir * hi, r);
        let ends = [run.cmds[entered], CoreConfig::default().safe_q];
        ends.iter().all(|q| clearance(&m, q, &b) > 0.05).then_some(b)
    }

    #[test]
    fn safe_posture_passes_an_obstacle_near_its_path_without_entering_it() {
        let margin = CoreConfig::default().solver.collision_margin_m;
        let starts = starts();
        let (mut tried, mut arrived) = (0, 0);
        for (name, q0) in starts.iter().filter(|(n, _)| n.starts_with("wound up") || *n == "all lower") {
            for dir in [Vec3::new(0.0, 0.0, 1.0), Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, -1.0, 0.0)] {
                // A ball 8 cm across 1.5 cm from where the unobstructed run goes: inside the
                // margin the solver keeps (3 cm + 1 cm buffer), so the arm has to give way.
                let Some(obstacles) = ball_beside_the_path(q0, dir, 0.04, 0.015) else {
                    std::eprintln!("{name}, ball along {dir:?}: at an end of the path, skipped");
                    continue;
                };
                tried += 1;
                let (t, min_c, last) = reach_or_hold(name, q0, &obstacles, 16.0);
                std::eprintln!(
                    "{name}, ball along {dir:?}: at safe_q after {t:?} s, last {last:?}, min clearance {min_c:.4} m"
                );
                // Never inside; at least 2 cm, 1 cm under the 3 cm margin: measured 3.64 cm
                // where the arm gets past, 2.17 cm where the ball traps the line and the arm
                // is held against it (the shaper lags the solver's collision rows).
                assert!(min_c > margin - 0.01, "{name}: clearance {min_c} m (margin {margin} m)");
                match t {
                    Some(_) => arrived += 1,
                    // Where the ball traps the joint line it holds, and says why.
                    None => assert!(last.is_some_and(|s| s.holds()), "{name}: neither arrived nor holds ({last:?})"),
                }
            }
        }
        std::eprintln!("{arrived} of {tried} runs past an obstacle reached safe_q");
        assert!(tried >= 6 && arrived >= tried - 1, "{arrived} of {tried} arrived");
    }

    #[test]
    fn an_obstacle_on_the_path_makes_it_wait_then_hold_as_blocked_and_it_resumes_when_it_goes() {
        let m = fr3();
        let (name, q0) = starts().into_iter().find(|(n, _)| *n == "wound up 1, 3, 6").unwrap();
        // A ball 30 cm across on the tip's half-way point: the joint line runs through it.
        let blocking = sphere_at(mid_tip(&q0), 0.15);
        let mut r = Run::new(&q0);
        let mut min_c = f64::INFINITY;
        let mut seen = Vec::new();
        for _ in 0..12_000 {
            let out = r.cycle(&blocking);
            min_c = min_c.min(clearance(&m, &out.q_cmd, &blocking));
            if let Some(s) = out.safe_path {
                if seen.last() != Some(&s) {
                    seen.push(s);
                }
            }
        }
        std::eprintln!("{name}, blocked: statuses {seen:?}, min clearance {min_c:.4} m");
        assert!(min_c > 0.0, "entered the obstacle: {min_c} m");
        assert!(seen.contains(&SafePathStatus::Waiting), "{seen:?}");
        assert_eq!(seen.last(), Some(&SafePathStatus::Blocked), "holds and says why: {seen:?}");
        let held = *r.core.last_command();
        assert!(dist(&held, &CoreConfig::default().safe_q) > 0.1, "did not get through");
        // The obstacle goes: the path carries on to safe_q.
        let empty = sphere_at(Vec3::new(5.0, 5.0, 5.0), 0.01);
        let mut arrived = false;
        for _ in 0..15_000 {
            if r.cycle(&empty).safe_path == Some(SafePathStatus::Arrived) {
                arrived = true;
                break;
            }
        }
        assert!(
            arrived,
            "resumed and arrived ({:.3} rad off)",
            dist(r.core.last_command(), &CoreConfig::default().safe_q)
        );
        assert_within_limits(&m, &r.cmds, name);
    }
}
