//! The simulated robot: follows joint-position commands with a configurable
//! lag, noise and communication delay; checks every received command against
//! the robot's limits the way the real robot does (q, qd, qdd and jerk of the
//! command sequence, first sample equal to the measured position) and
//! answers a violation with a reflex error; a gripper that closes on a block.
//!
//! Not real-time in the strict sense (it runs in the simulation thread or in
//! its own process), but it allocates nothing per step.

use rt_core::control_core::RobotState;
use rt_core::model::{JointVector, RobotModel, MAX_JOINTS};
use rt_core::optimizer::SeedRng;

/// Plant settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlantConfig {
    /// First-order tracking time constant of each joint, seconds (0: exact).
    pub lag_s: f64,
    /// Standard deviation of the measured-position noise, radians.
    pub noise_rad: f64,
    /// Commands take effect this many periods after they are received.
    pub delay_cycles: usize,
    /// Period, seconds.
    pub dt_s: f64,
    /// Check received commands against the limits (reflex on violation).
    pub reflex_checks: bool,
    /// Width of the block the gripper closes on, metres (0: none).
    pub block_width_m: f64,
    /// Seed of the noise.
    pub seed: u64,
    /// Consecutive missing commands that abort the motion (Franka: 20).
    pub max_missed: u32,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            lag_s: 0.0,
            noise_rad: 0.0,
            delay_cycles: 0,
            dt_s: 0.001,
            reflex_checks: true,
            block_width_m: 0.0,
            seed: 1,
            max_missed: MAX_MISSED_COMMANDS,
        }
    }
}

/// Why the plant stopped following commands (as the real robot's reflexes).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Reflex {
    /// The first command was not the measured position (`start_pose_invalid`).
    StartPoseInvalid {
        /// Joint.
        joint: usize,
    },
    /// A commanded position outside the joint limits.
    PositionLimit {
        /// Joint.
        joint: usize,
        /// Commanded value.
        value: f64,
    },
    /// Commanded velocity over the limit.
    VelocityLimit {
        /// Joint.
        joint: usize,
        /// Value.
        value: f64,
    },
    /// Commanded acceleration over the limit.
    AccelerationLimit {
        /// Joint.
        joint: usize,
        /// Value.
        value: f64,
    },
    /// Commanded jerk over the limit.
    JerkLimit {
        /// Joint.
        joint: usize,
        /// Value.
        value: f64,
    },
    /// A non-finite command.
    NonFinite {
        /// Joint.
        joint: usize,
    },
    /// 20 consecutive commands missing (`communication_constraints_violation`).
    CommunicationConstraints,
    /// The controller's watchdog stopped the robot (SUP-08): it brakes and
    /// follows no further command.
    Stopped,
}

impl Reflex {
    /// The reflex's code on the wire and in [`RobotState::fault_code`]
    /// (never 0, which means none).
    pub const fn code(self) -> u8 {
        match self {
            Self::StartPoseInvalid { .. } => 1,
            Self::PositionLimit { .. } => 2,
            Self::VelocityLimit { .. } => 3,
            Self::AccelerationLimit { .. } => 4,
            Self::JerkLimit { .. } => 5,
            Self::NonFinite { .. } => 6,
            Self::CommunicationConstraints => 7,
            Self::Stopped => 8,
        }
    }
}

impl std::fmt::Display for Reflex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::StartPoseInvalid { joint } => {
                write!(f, "start_pose_invalid: joint {} differs from the measured position", joint + 1)
            }
            Self::PositionLimit { joint, value } => {
                write!(f, "joint_position_limits_violation: joint {} at {value}", joint + 1)
            }
            Self::VelocityLimit { joint, value } => {
                write!(f, "joint_velocity_violation: joint {} at {value} rad/s", joint + 1)
            }
            Self::AccelerationLimit { joint, value } => {
                write!(f, "joint_acceleration_violation: joint {} at {value} rad/s^2", joint + 1)
            }
            Self::JerkLimit { joint, value } => {
                write!(f, "joint_jerk_violation: joint {} at {value} rad/s^3", joint + 1)
            }
            Self::NonFinite { joint } => write!(f, "non-finite command on joint {}", joint + 1),
            Self::CommunicationConstraints => write!(f, "communication_constraints_violation: 20 commands missed"),
            Self::Stopped => write!(f, "stopped: the controller's watchdog stopped the robot (SUP-08)"),
        }
    }
}

/// Consecutive missing commands that abort the motion (Franka's interface rule).
pub const MAX_MISSED_COMMANDS: u32 = 20;

const DELAY_CAP: usize = 64;

/// The simulated plant.
#[derive(Clone, Debug)]
pub struct SimPlant {
    cfg: PlantConfig,
    dof: usize,
    limits: [(f64, f64, f64, f64, f64); MAX_JOINTS],
    q: JointVector,
    qd: JointVector,
    // Received-command history for the reflex checks.
    c_prev: JointVector,
    v_prev: JointVector,
    a_prev: JointVector,
    received: u64,
    missed_in_a_row: u32,
    missed_total: u64,
    gap_pending: bool,
    reflex: Option<Reflex>,
    delay: [JointVector; DELAY_CAP],
    delay_head: usize,
    rng: SeedRng,
    time_ns: u64,
    gripper_closed: bool,
    gripper_width_m: f64,
}

impl SimPlant {
    /// A plant at rest at `q0`.
    pub fn new(model: &RobotModel, cfg: PlantConfig, q0: &JointVector) -> Self {
        let mut limits = [(0.0, 0.0, 0.0, 0.0, 0.0); MAX_JOINTS];
        for (i, j) in model.joints().iter().enumerate() {
            let l = &j.limits;
            limits[i] = (l.q_min, l.q_max, l.qd_max, l.qdd_max, l.jerk_max);
        }
        Self {
            cfg,
            dof: model.dof(),
            limits,
            q: *q0,
            qd: [0.0; MAX_JOINTS],
            c_prev: *q0,
            v_prev: [0.0; MAX_JOINTS],
            a_prev: [0.0; MAX_JOINTS],
            received: 0,
            missed_in_a_row: 0,
            missed_total: 0,
            gap_pending: false,
            reflex: None,
            delay: [*q0; DELAY_CAP],
            delay_head: 0,
            rng: SeedRng::new(cfg.seed),
            time_ns: 0,
            gripper_closed: false,
            gripper_width_m: 0.08,
        }
    }

    /// The reflex that stopped the plant, if any.
    pub fn reflex(&self) -> Option<Reflex> {
        self.reflex
    }

    /// Stop (the watchdog's request, SUP-08): the plant brakes and follows
    /// no further command, as after a reflex. Keeps an earlier reflex.
    pub fn stop(&mut self) {
        self.reflex.get_or_insert(Reflex::Stopped);
    }

    /// Commands missed so far.
    pub fn missed_total(&self) -> u64 {
        self.missed_total
    }

    /// Commands received so far.
    pub fn received(&self) -> u64 {
        self.received
    }

    /// The true joint positions (no noise).
    pub fn true_q(&self) -> &JointVector {
        &self.q
    }

    /// Toggle the gripper (closing stops at the block's width, if any).
    pub fn set_gripper(&mut self, closed: bool) {
        self.gripper_closed = closed;
    }

    /// Whether the gripper holds the block.
    pub fn holding_block(&self) -> bool {
        self.gripper_closed
            && self.cfg.block_width_m > 0.0
            && (self.gripper_width_m - self.cfg.block_width_m).abs() < 1e-6
    }

    fn check(&mut self, c: &JointVector) -> Option<Reflex> {
        let dt = self.cfg.dt_s;
        for j in 0..self.dof {
            let (lo, hi, vm, am, jm) = self.limits[j];
            if !c[j].is_finite() {
                return Some(Reflex::NonFinite { joint: j });
            }
            if self.received == 0 {
                if c[j] != self.q[j] && (c[j] - self.q[j]).abs() > 1e-9 {
                    return Some(Reflex::StartPoseInvalid { joint: j });
                }
                continue;
            }
            let v = (c[j] - self.c_prev[j]) / dt;
            let a = (v - self.v_prev[j]) / dt;
            let jerk = (a - self.a_prev[j]) / dt;
            if !(c[j] > lo && c[j] < hi) {
                return Some(Reflex::PositionLimit { joint: j, value: c[j] });
            }
            if v.abs() >= vm {
                return Some(Reflex::VelocityLimit { joint: j, value: v });
            }
            if a.abs() >= am {
                return Some(Reflex::AccelerationLimit { joint: j, value: a });
            }
            if jerk.abs() >= jm {
                return Some(Reflex::JerkLimit { joint: j, value: jerk });
            }
        }
        None
    }

    /// Over a link, `k` commands never arrived (a sequence gap): count them
    /// as missed and restart the derivative history at the next command (the
    /// robot cannot difference across samples it never saw). The abort rule
    /// counts them as consecutive misses.
    pub fn note_gap(&mut self, k: u64) {
        if self.received == 0 || self.reflex.is_some() || k == 0 {
            return;
        }
        self.missed_total += k;
        self.missed_in_a_row += k.min(u32::MAX as u64) as u32;
        if self.missed_in_a_row >= self.cfg.max_missed.max(1) {
            self.reflex = Some(Reflex::CommunicationConstraints);
        }
        self.gap_pending = true;
    }

    /// One period: `command` is the sample received this period (`None` if
    /// the packet was lost). Returns the measured state. No allocation.
    pub fn step(&mut self, command: Option<&JointVector>) -> RobotState {
        let dt = self.cfg.dt_s;
        self.time_ns += (dt * 1e9) as u64;
        let mut target =
            self.delay[(self.delay_head + DELAY_CAP - self.cfg.delay_cycles.min(DELAY_CAP - 1)) % DELAY_CAP];
        match (command, self.reflex) {
            (_, Some(_)) => {
                // After a reflex the robot brakes: hold still.
                target = self.q;
            }
            (Some(c), None) => {
                self.missed_in_a_row = 0;
                if self.gap_pending {
                    // Restart the differences at this sample (velocity from the gap-spanning step).
                    self.gap_pending = false;
                    for j in 0..self.dof {
                        self.a_prev[j] = 0.0;
                        self.v_prev[j] = 0.0;
                        self.c_prev[j] = c[j];
                    }
                }
                if self.cfg.reflex_checks {
                    if let Some(r) = self.check(c) {
                        self.reflex = Some(r);
                    }
                }
                if self.reflex.is_none() {
                    for j in 0..self.dof {
                        let v = (c[j] - self.c_prev[j]) / dt;
                        let a = (v - self.v_prev[j]) / dt;
                        self.a_prev[j] = if self.received == 0 { 0.0 } else { a };
                        self.v_prev[j] = if self.received == 0 { 0.0 } else { v };
                        self.c_prev[j] = c[j];
                    }
                    self.received += 1;
                    self.delay_head = (self.delay_head + 1) % DELAY_CAP;
                    self.delay[self.delay_head] = *c;
                    target = self.delay
                        [(self.delay_head + DELAY_CAP - self.cfg.delay_cycles.min(DELAY_CAP - 1)) % DELAY_CAP];
                } else {
                    target = self.q;
                }
            }
            // Before the first command nothing is missed: the robot waits.
            (None, None) if self.received == 0 => {}
            (None, None) => {
                self.missed_in_a_row += 1;
                self.missed_total += 1;
                if self.missed_in_a_row >= self.cfg.max_missed.max(1) {
                    self.reflex = Some(Reflex::CommunicationConstraints);
                }
            }
        }
        // Follow with a first-order lag.
        let alpha = if self.cfg.lag_s > 0.0 { 1.0 - (-dt / self.cfg.lag_s).exp() } else { 1.0 };
        for j in 0..self.dof {
            let q_new = self.q[j] + alpha * (target[j] - self.q[j]);
            self.qd[j] = (q_new - self.q[j]) / dt;
            self.q[j] = q_new;
        }
        // Gripper: 0.1 m/s, stops on the block.
        let goal = if self.gripper_closed { self.cfg.block_width_m.max(0.0) } else { 0.08 };
        let step = 0.1 * dt;
        self.gripper_width_m += (goal - self.gripper_width_m).clamp(-step, step);
        let mut measured = self.q;
        if self.cfg.noise_rad > 0.0 {
            for m in measured.iter_mut().take(self.dof) {
                // Sum of uniforms: an approximately normal deviate.
                let u: f64 = (0..4).map(|_| self.rng.next_f64() - 0.5).sum::<f64>() * (3.0f64).sqrt();
                *m += u * self.cfg.noise_rad;
            }
        }
        RobotState {
            stamp_ns: self.time_ns,
            q: measured,
            qd: self.qd,
            gripper_width_m: self.gripper_width_m,
            // The link that carries the commands knows their numbers.
            command_seq: 0,
            fault_code: self.reflex.map_or(0, |r| r.code() as u32),
            // The plant holds a missed command; it never extrapolates one.
            reference: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_description::robot_description::{load_builtin, BuiltinRobot, LoadOptions};

    fn fr3() -> RobotModel {
        load_builtin(BuiltinRobot::Fr3, &LoadOptions::kinematics("fr3_hand_tcp")).unwrap().model
    }

    fn ready() -> JointVector {
        let mut q = [0.0; MAX_JOINTS];
        q[..7].copy_from_slice(&rt_core::model::READY_Q);
        q
    }

    /// Hand-made violating sequences, one per reflex.
    #[test]
    fn reflexes_fire_on_hand_made_violations() {
        let m = fr3();
        let q0 = ready();
        // Start pose invalid.
        let mut p = SimPlant::new(&m, PlantConfig::default(), &q0);
        let mut c = q0;
        c[2] += 1e-3;
        p.step(Some(&c));
        assert_eq!(p.reflex(), Some(Reflex::StartPoseInvalid { joint: 2 }));
        // Velocity: a 3 mrad step in one period = 3 rad/s > 2.62.
        let mut p = SimPlant::new(&m, PlantConfig { reflex_checks: true, ..Default::default() }, &q0);
        p.step(Some(&q0));
        // A 3 mrad jump in one period: 3 rad/s > 2.62 (checked before acceleration and jerk).
        let mut c = q0;
        c[0] += 3e-3;
        p.step(Some(&c));
        assert!(matches!(p.reflex(), Some(Reflex::VelocityLimit { joint: 0, .. })), "{:?}", p.reflex());
        // Jerk alone: 6000 rad/s^3 for one period (acceleration 6, velocity 0.006).
        let mut p = SimPlant::new(&m, PlantConfig::default(), &q0);
        p.step(Some(&q0));
        let mut c = q0;
        c[1] += 6000.0 * 1e-9;
        p.step(Some(&c));
        assert!(matches!(p.reflex(), Some(Reflex::JerkLimit { joint: 1, .. })), "{:?}", p.reflex());
        // Acceleration with bounded jerk: jerk 4000 for 3 ms gives 12 rad/s^2 > 10.
        let mut p = SimPlant::new(&m, PlantConfig::default(), &q0);
        p.step(Some(&q0));
        let (mut q, mut v, mut a) = (q0[0], 0.0, 0.0);
        let mut hit = None;
        for _ in 0..10 {
            a += 4000.0 * 1e-3;
            v += a * 1e-3;
            q += v * 1e-3;
            let mut c = q0;
            c[0] = q;
            p.step(Some(&c));
            if let Some(r) = p.reflex() {
                hit = Some(r);
                break;
            }
        }
        assert!(matches!(hit, Some(Reflex::AccelerationLimit { joint: 0, .. })), "{hit:?}");
        // Velocity with bounded acceleration and jerk: accelerate at 9 rad/s^2 until 2.62 rad/s.
        let mut p = SimPlant::new(&m, PlantConfig::default(), &q0);
        p.step(Some(&q0));
        let (mut q, mut v, mut a): (f64, f64, f64) = (q0[0], 0.0, 0.0);
        let mut hit = None;
        for _ in 0..2000 {
            a = (a + 4000.0 * 1e-3).min(9.0);
            v += a * 1e-3;
            q += v * 1e-3;
            let mut c = q0;
            c[0] = q;
            p.step(Some(&c));
            if let Some(r) = p.reflex() {
                hit = Some(r);
                break;
            }
        }
        assert!(matches!(hit, Some(Reflex::VelocityLimit { joint: 0, .. })), "{hit:?}");
        // Position: creep joint 4 past its upper limit slowly.
        let mut p = SimPlant::new(&m, PlantConfig::default(), &q0);
        let mut c = q0;
        p.step(Some(&c));
        let mut hit = None;
        for k in 0..200_000 {
            // Smooth approach at 0.1 rad/s after a gentle start.
            let v = 0.1 * (k as f64 / 1000.0).min(1.0);
            c[3] += v * 1e-3;
            p.step(Some(&c));
            if let Some(r) = p.reflex() {
                hit = Some(r);
                break;
            }
        }
        assert!(matches!(hit, Some(Reflex::PositionLimit { joint: 3, .. })), "{hit:?}");
        // Non-finite.
        let mut p = SimPlant::new(&m, PlantConfig::default(), &q0);
        p.step(Some(&q0));
        let mut c = q0;
        c[6] = f64::NAN;
        p.step(Some(&c));
        assert_eq!(p.reflex(), Some(Reflex::NonFinite { joint: 6 }));
    }

    #[test]
    fn twenty_missed_commands_raise_a_communication_fault() {
        let m = fr3();
        let q0 = ready();
        let mut p = SimPlant::new(&m, PlantConfig::default(), &q0);
        p.step(Some(&q0));
        for k in 0..19 {
            p.step(None);
            assert_eq!(p.reflex(), None, "after {} misses", k + 1);
        }
        p.step(Some(&q0));
        for _ in 0..19 {
            p.step(None);
        }
        assert_eq!(p.reflex(), None, "the count restarts after a received command");
        p.step(None);
        assert_eq!(p.reflex(), Some(Reflex::CommunicationConstraints));
        assert_eq!(p.missed_total(), 39);
    }

    #[test]
    fn lag_delay_noise_and_gripper() {
        let m = fr3();
        let q0 = ready();
        let cfg =
            PlantConfig { lag_s: 0.01, delay_cycles: 3, noise_rad: 1e-4, block_width_m: 0.05, ..Default::default() };
        let mut p = SimPlant::new(&m, cfg, &q0);
        p.step(Some(&q0));
        // A smooth move of joint 0 by 0.01 rad over 200 ms.
        let mut last = q0;
        let mut c = q0;
        for k in 1..=400 {
            let s = (k as f64 / 200.0).min(1.0);
            c = q0;
            c[0] += 0.01 * (3.0 * s * s - 2.0 * s * s * s);
            let st = p.step(Some(&c));
            last = st.q;
            if k == 5 {
                assert!((p.true_q()[0] - q0[0]).abs() < 1e-6, "the delay holds the command back");
            }
        }
        assert!((p.true_q()[0] - (q0[0] + 0.01)).abs() < 1e-5, "follows with lag");
        assert!((last[0] - p.true_q()[0]).abs() < 1e-3 && last[0] != p.true_q()[0], "noisy measurement");
        p.set_gripper(true);
        for _ in 0..1000 {
            p.step(Some(&c));
        }
        assert!(p.holding_block(), "the gripper closes on the block");
    }
}
