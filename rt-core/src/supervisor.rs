//! The supervisor: a state machine with named states and requirements, each
//! with an ID and a bound in cycles (see `docs/safety-requirements.md`).
//!
//! | ID | stimulus | bound | response |
//! |---|---|---|---|
//! | SUP-01 | deadman released or clutch open while Tracking | 1 cycle | Hold: target frozen at the arm's pose, collision avoidance active |
//! | SUP-02 | VR input older than `vr_hold_timeout_ns` (100 ms) while Tracking | 1 cycle | Hold |
//! | SUP-03 | VR input older than `vr_safe_timeout_ns` (1 s) while Tracking or Hold | 1 cycle | SafePosture: move to `safe_q` within the limits, avoiding obstacles |
//! | SUP-04a | obstacle data older than `obstacle_slow_timeout_ns` (150 ms) | 1 cycle | speed scaled to `stale_speed_scale` |
//! | SUP-04b | obstacle data older than `obstacle_hold_timeout_ns` (500 ms) while Tracking | 1 cycle | Hold |
//! | SUP-05 | solver over its time budget or non-finite | 0 cycles (same cycle) | that cycle: limit-respecting stop from the last command |
//! | SUP-06 | robot state older than `state_timeout_ns`, non-finite, outside the limits, or farther than `state_tolerance_rad` from the last command | 1 cycle | Fault: stop |
//! | SUP-07 | re-engaging from Idle, Hold or SafePosture | - | only with deadman held, clutch closed, fresh input and the target within `reengage_position_m` / `reengage_rotation_rad` of the arm's pose |
//! | SUP-08 | watchdog: loop stalled for more than its bound | watchdog period | robot adapter stopped by the watchdog thread; Fault latched |
//! | SUP-09 | Fault | - | latched; commands stop until an explicit reset |
//! | SUP-10 | a required telemetry sink (the recording) fails | 1 cycle after the failure is seen | Hold; no engage for the rest of the session |
//!
//! The supervisor is pure: [`Supervisor::step`] maps the cycle's facts to a
//! decision. Wait-free, O(1), no allocation.

use crate::math::pose_error;
use crate::math::Transform;

/// The supervisor's states.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum SupervisorState {
    /// Started, never engaged: holds the start pose (collision avoidance active).
    Idle = 0,
    /// Following the operator's target.
    Tracking = 1,
    /// Target frozen at the arm's pose; collision avoidance active.
    Hold = 2,
    /// Moving to (or holding) the configured safe posture.
    SafePosture = 3,
    /// Latched fault: the command comes to rest and stays there.
    Fault = 4,
}

impl SupervisorState {
    /// The state of a wire code (`SupervisorState as u8`); `None` for any
    /// other value. Wait-free, O(1).
    pub const fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(Self::Idle),
            1 => Some(Self::Tracking),
            2 => Some(Self::Hold),
            3 => Some(Self::SafePosture),
            4 => Some(Self::Fault),
            _ => None,
        }
    }

    /// Name for logs and recordings.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Idle => "Idle",
            Self::Tracking => "Tracking",
            Self::Hold => "Hold",
            Self::SafePosture => "SafePosture",
            Self::Fault => "Fault",
        }
    }
}

/// Why a transition happened (the requirement that fired).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Reason {
    /// Operator engaged (deadman, clutch closed, pose close): SUP-07.
    Engaged = 0,
    /// SUP-01: deadman released.
    DeadmanReleased = 1,
    /// SUP-01: clutch opened.
    ClutchOpen = 2,
    /// SUP-02: VR input older than the hold timeout.
    InputTimeout = 3,
    /// SUP-03: VR input older than the safe-posture timeout.
    InputLost = 4,
    /// SUP-04b: obstacle data older than its hold timeout.
    PerceptionStale = 5,
    /// SUP-06: robot state missing.
    StateMissing = 6,
    /// SUP-06: robot state inconsistent.
    StateInconsistent = 7,
    /// SUP-08: the watchdog latched a fault.
    Watchdog = 8,
    /// An explicit reset left Fault.
    Reset = 9,
    /// SUP-06: the robot reports a reflex or error of its own (its state
    /// carries a non-zero fault code): the controller never drives a robot
    /// that has stopped itself.
    RobotFault = 10,
    /// SUP-10: a required telemetry sink (the recording) failed: the arm
    /// holds and does not follow again in this session.
    RecordingFailed = 11,
}

impl Reason {
    /// The reason of a wire code (`Reason as u8`); `None` for any other
    /// value. Wait-free, O(1).
    pub const fn from_code(code: u8) -> Option<Self> {
        use Reason::*;
        match code {
            0 => Some(Engaged),
            1 => Some(DeadmanReleased),
            2 => Some(ClutchOpen),
            3 => Some(InputTimeout),
            4 => Some(InputLost),
            5 => Some(PerceptionStale),
            6 => Some(StateMissing),
            7 => Some(StateInconsistent),
            8 => Some(Watchdog),
            9 => Some(Reset),
            10 => Some(RobotFault),
            11 => Some(RecordingFailed),
            _ => None,
        }
    }

    /// The requirement ID.
    pub const fn requirement(self) -> &'static str {
        match self {
            Self::Engaged => "SUP-07",
            Self::DeadmanReleased | Self::ClutchOpen => "SUP-01",
            Self::InputTimeout => "SUP-02",
            Self::InputLost => "SUP-03",
            Self::PerceptionStale => "SUP-04b",
            Self::StateMissing | Self::StateInconsistent | Self::RobotFault => "SUP-06",
            Self::Watchdog => "SUP-08",
            Self::Reset => "SUP-09",
            Self::RecordingFailed => "SUP-10",
        }
    }
    /// The requirement ID of a reason's wire code (`Reason as u8`).
    pub const fn requirement_of(code: u8) -> &'static str {
        match Self::from_code(code) {
            Some(r) => r.requirement(),
            None => "unknown",
        }
    }

    /// Name for logs and recordings.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Engaged => "Engaged",
            Self::DeadmanReleased => "DeadmanReleased",
            Self::ClutchOpen => "ClutchOpen",
            Self::InputTimeout => "InputTimeout",
            Self::InputLost => "InputLost",
            Self::PerceptionStale => "PerceptionStale",
            Self::StateMissing => "StateMissing",
            Self::StateInconsistent => "StateInconsistent",
            Self::Watchdog => "Watchdog",
            Self::Reset => "Reset",
            Self::RobotFault => "RobotFault",
            Self::RecordingFailed => "RecordingFailed",
        }
    }
}

/// One state change.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Transition {
    /// From.
    pub from: SupervisorState,
    /// To.
    pub to: SupervisorState,
    /// Why.
    pub reason: Reason,
}

/// Timeouts and thresholds (nanoseconds, metres, radians).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, deny_unknown_fields))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SupervisorConfig {
    /// SUP-02.
    pub vr_hold_timeout_ns: u64,
    /// SUP-03.
    pub vr_safe_timeout_ns: u64,
    /// SUP-04a.
    pub obstacle_slow_timeout_ns: u64,
    /// SUP-04b.
    pub obstacle_hold_timeout_ns: u64,
    /// Speed scale while obstacle data is stale (SUP-04a).
    pub stale_speed_scale: f64,
    /// Speed scale while moving to the safe posture.
    pub safe_posture_speed_scale: f64,
    /// Whether obstacle data is required at all (false: no perception configured).
    pub perception_required: bool,
    /// SUP-06: robot state age limit.
    pub state_timeout_ns: u64,
    /// SUP-06: largest accepted |measured - last command| per joint.
    pub state_tolerance_rad: f64,
    /// SUP-07: re-engage position tolerance.
    pub reengage_position_m: f64,
    /// SUP-07: re-engage rotation tolerance.
    pub reengage_rotation_rad: f64,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        Self {
            vr_hold_timeout_ns: 100_000_000,
            vr_safe_timeout_ns: 1_000_000_000,
            obstacle_slow_timeout_ns: 150_000_000,
            obstacle_hold_timeout_ns: 500_000_000,
            stale_speed_scale: 0.25,
            safe_posture_speed_scale: 0.5,
            perception_required: true,
            state_timeout_ns: 3_000_000,
            state_tolerance_rad: 0.05,
            reengage_position_m: 0.02,
            reengage_rotation_rad: 0.1,
        }
    }
}

impl SupervisorConfig {
    /// Check every field; the error names it. Not real-time.
    pub fn validate(&self) -> Result<(), &'static str> {
        if self.vr_hold_timeout_ns == 0 || self.vr_safe_timeout_ns <= self.vr_hold_timeout_ns {
            return Err("supervisor.vr_safe_timeout_ns must exceed supervisor.vr_hold_timeout_ns > 0");
        }
        if self.obstacle_slow_timeout_ns == 0 || self.obstacle_hold_timeout_ns <= self.obstacle_slow_timeout_ns {
            return Err("supervisor.obstacle_hold_timeout_ns must exceed supervisor.obstacle_slow_timeout_ns > 0");
        }
        if !(self.stale_speed_scale > 0.0 && self.stale_speed_scale <= 1.0) {
            return Err("supervisor.stale_speed_scale must be in (0, 1]");
        }
        if !(self.safe_posture_speed_scale > 0.0 && self.safe_posture_speed_scale <= 1.0) {
            return Err("supervisor.safe_posture_speed_scale must be in (0, 1]");
        }
        if self.state_timeout_ns == 0 {
            return Err("supervisor.state_timeout_ns must be > 0");
        }
        if !(self.state_tolerance_rad > 0.0 && self.state_tolerance_rad < 1.0) {
            return Err("supervisor.state_tolerance_rad must be in (0, 1)");
        }
        if !(self.reengage_position_m > 0.0 && self.reengage_position_m.is_finite()) {
            return Err("supervisor.reengage_position_m must be > 0");
        }
        if !(self.reengage_rotation_rad > 0.0 && self.reengage_rotation_rad.is_finite()) {
            return Err("supervisor.reengage_rotation_rad must be > 0");
        }
        Ok(())
    }
}

/// The newest valid operator sample, as the supervisor judges it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OperatorInput {
    /// When it was sent (the sample's stamp), nanoseconds (monotonic).
    pub stamp_ns: u64,
    /// The deadman button is held.
    pub deadman: bool,
    /// The clutch button is held (open).
    pub clutch: bool,
    /// The validated target, robot base frame.
    pub world_t_target: Transform,
}

/// The facts of one cycle, already validated by the core.
#[derive(Clone, Copy, Debug)]
pub struct Facts<'a> {
    /// Now, nanoseconds (monotonic).
    pub now_ns: u64,
    /// Newest valid operator sample.
    pub operator: Option<OperatorInput>,
    /// Stamp of the newest obstacle data, if any.
    pub obstacles_stamp_ns: Option<u64>,
    /// Robot state: `None` missing; `Some(false)` inconsistent; `Some(true)` fine.
    /// Staleness is judged from `state_stamp_ns`.
    pub state_ok: Option<bool>,
    /// Stamp of the newest robot state.
    pub state_stamp_ns: u64,
    /// The robot reports a reflex or error of its own (non-zero fault code).
    pub robot_fault: bool,
    /// A required telemetry sink (the recording) has failed (SUP-10).
    pub recording_failed: bool,
    /// The arm's current tip pose (of the last command).
    pub arm_pose: &'a Transform,
    /// The watchdog has latched a fault.
    pub watchdog_fault: bool,
}

/// What the core must do this cycle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decision {
    /// The state after this cycle's transition.
    pub state: SupervisorState,
    /// Follow the operator target (Tracking) or a frozen/safe target.
    pub follow_operator: bool,
    /// Speed scale in `[0, 1]`.
    pub speed_scale: f64,
    /// Stop (Fault).
    pub stop: bool,
    /// The transition taken this cycle, if any.
    pub transition: Option<Transition>,
    /// SUP-04a is active (obstacle data stale, speed reduced).
    pub perception_slow: bool,
}

/// The state machine.
#[derive(Clone, Copy, Debug)]
pub struct Supervisor {
    cfg: SupervisorConfig,
    state: SupervisorState,
    /// SUP-07: the deadman has been seen released in fresh input since the
    /// start, since the operator's input last stopped (timeout or loss, in
    /// any state) and since the last fault. An engage counts only while
    /// armed; input that resumes with the deadman still held does not
    /// re-engage.
    armed: bool,
}

impl Supervisor {
    /// Start in Idle. Not real-time (validates).
    pub fn new(cfg: SupervisorConfig) -> Result<Self, &'static str> {
        cfg.validate()?;
        Ok(Self { cfg, state: SupervisorState::Idle, armed: false })
    }

    /// The current state.
    pub fn state(&self) -> SupervisorState {
        self.state
    }

    /// The configuration.
    pub fn config(&self) -> &SupervisorConfig {
        &self.cfg
    }

    /// Leave Fault after an explicit operator/service reset (SUP-09). Wait-free.
    pub fn reset(&mut self) -> Option<Transition> {
        if self.state == SupervisorState::Fault {
            self.state = SupervisorState::Idle;
            self.armed = false;
            return Some(Transition { from: SupervisorState::Fault, to: SupervisorState::Idle, reason: Reason::Reset });
        }
        None
    }

    fn go(&mut self, to: SupervisorState, reason: Reason) -> Option<Transition> {
        if self.state == to {
            return None;
        }
        let t = Transition { from: self.state, to, reason };
        self.state = to;
        Some(t)
    }

    /// Decide this cycle. Wait-free, O(1), no allocation.
    pub fn step(&mut self, f: &Facts<'_>) -> Decision {
        use SupervisorState::*;
        let cfg = self.cfg;
        let mut transition = None;
        // SUP-08, SUP-06: faults first; Fault is latched (SUP-09).
        if self.state != Fault {
            let state_age = f.now_ns.saturating_sub(f.state_stamp_ns);
            let fault = if f.watchdog_fault {
                Some(Reason::Watchdog)
            } else if f.robot_fault {
                Some(Reason::RobotFault)
            } else {
                match f.state_ok {
                    None => Some(Reason::StateMissing),
                    Some(_) if state_age > cfg.state_timeout_ns => Some(Reason::StateMissing),
                    Some(false) => Some(Reason::StateInconsistent),
                    Some(true) => None,
                }
            };
            if let Some(r) = fault {
                transition = self.go(Fault, r);
                self.armed = false;
            }
        }
        if self.state == Fault {
            return Decision {
                state: Fault,
                follow_operator: false,
                speed_scale: 0.0,
                stop: true,
                transition,
                perception_slow: false,
            };
        }
        let input_age = f.operator.map(|o| f.now_ns.saturating_sub(o.stamp_ns));
        let obstacle_age = match f.obstacles_stamp_ns {
            Some(s) => f.now_ns.saturating_sub(s),
            None if cfg.perception_required => u64::MAX,
            None => 0,
        };
        let obstacles_slow = cfg.perception_required && obstacle_age > cfg.obstacle_slow_timeout_ns;
        let obstacles_hold = cfg.perception_required && obstacle_age > cfg.obstacle_hold_timeout_ns;
        let (deadman, clutch_closed) = match f.operator {
            Some(o) => (o.deadman, !o.clutch),
            None => (false, false),
        };
        let fresh_input = input_age.is_some_and(|a| a <= cfg.vr_hold_timeout_ns);
        if !fresh_input {
            // SUP-07: input that stopped (or never came) must show a release
            // when it resumes, whatever state the arm is in.
            self.armed = false;
        } else if !deadman {
            self.armed = true;
        }
        match self.state {
            Tracking => {
                let age = input_age.unwrap_or(u64::MAX);
                transition = if age > cfg.vr_safe_timeout_ns {
                    self.go(SafePosture, Reason::InputLost)
                } else if age > cfg.vr_hold_timeout_ns {
                    self.go(Hold, Reason::InputTimeout)
                } else if !deadman {
                    self.go(Hold, Reason::DeadmanReleased)
                } else if !clutch_closed {
                    self.go(Hold, Reason::ClutchOpen)
                } else if obstacles_hold {
                    self.go(Hold, Reason::PerceptionStale)
                } else if f.recording_failed {
                    self.go(Hold, Reason::RecordingFailed)
                } else {
                    None
                };
                // SUP-07: a stop because the operator's input stopped asks
                // for a fresh release before the arm follows again (a
                // released deadman or an open clutch is the operator's own
                // stop; stale perception leaves the operator's live input
                // and hold untouched, so the arm resumes when perception is
                // fresh again and the hand is still at the arm).
                if transition.is_some_and(|t| matches!(t.reason, Reason::InputTimeout | Reason::InputLost)) {
                    self.armed = false;
                }
            }
            Idle | Hold | SafePosture => {
                let age = input_age.unwrap_or(u64::MAX);
                if self.state == Hold && age > cfg.vr_safe_timeout_ns {
                    transition = self.go(SafePosture, Reason::InputLost);
                } else if let Some(OperatorInput { world_t_target: target, .. }) = &f.operator {
                    let fresh = age <= cfg.vr_hold_timeout_ns;
                    let (pe, re) = pose_error(f.arm_pose, target);
                    let close = pe <= cfg.reengage_position_m && re <= cfg.reengage_rotation_rad;
                    if self.armed
                        && deadman
                        && clutch_closed
                        && fresh
                        && close
                        && !obstacles_hold
                        && !f.recording_failed
                    {
                        transition = self.go(Tracking, Reason::Engaged);
                    }
                }
            }
            Fault => {}
        }
        let mut speed = 1.0;
        if obstacles_slow {
            speed = cfg.stale_speed_scale;
        }
        if self.state == SafePosture {
            speed = speed.min(cfg.safe_posture_speed_scale);
        }
        Decision {
            state: self.state,
            follow_operator: self.state == Tracking,
            speed_scale: speed,
            stop: false,
            transition,
            perception_slow: obstacles_slow,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vec3;

    #[test]
    fn reason_codes_round_trip() {
        for c in 0..=11u8 {
            assert_eq!(Reason::from_code(c).map(|r| r as u8), Some(c));
        }
        assert_eq!(Reason::from_code(12), None);
        assert_eq!(Reason::requirement_of(10), "SUP-06");
        assert_eq!(Reason::requirement_of(200), "unknown");
    }

    #[test]
    fn state_codes_round_trip() {
        use SupervisorState::*;
        for s in [Idle, Tracking, Hold, SafePosture, Fault] {
            assert_eq!(SupervisorState::from_code(s as u8), Some(s));
        }
        assert_eq!(SupervisorState::from_code(5), None);
    }

    const MS: u64 = 1_000_000;

    /// A cycle's facts: robot state fine and fresh, no perception needed,
    /// the operator's sample stamped `op_stamp_ns` at `target`.
    fn facts<'a>(now_ns: u64, op: Option<(u64, bool, bool, &'a Transform)>, arm: &'a Transform) -> Facts<'a> {
        Facts {
            now_ns,
            operator: op.map(|(stamp_ns, deadman, clutch, t)| OperatorInput {
                stamp_ns,
                deadman,
                clutch,
                world_t_target: *t,
            }),
            obstacles_stamp_ns: None,
            state_ok: Some(true),
            state_stamp_ns: now_ns,
            robot_fault: false,
            recording_failed: false,
            arm_pose: arm,
            watchdog_fault: false,
        }
    }

    fn supervisor() -> Supervisor {
        Supervisor::new(SupervisorConfig { perception_required: false, ..Default::default() }).unwrap()
    }

    #[test]
    fn a_deadman_held_from_the_start_must_be_released_before_it_engages() {
        let arm = Transform::IDENTITY;
        let mut s = supervisor();
        for c in 0..5u64 {
            let d = s.step(&facts(c * MS, Some((c * MS, true, false, &arm)), &arm));
            assert_eq!(d.state, SupervisorState::Idle, "cycle {c}: engaged on a button held at start");
        }
        s.step(&facts(5 * MS, Some((5 * MS, false, false, &arm)), &arm));
        let d = s.step(&facts(6 * MS, Some((6 * MS, true, false, &arm)), &arm));
        assert_eq!(d.state, SupervisorState::Tracking);
        assert_eq!(d.transition.map(|t| t.reason), Some(Reason::Engaged));
        assert!(d.follow_operator && !d.stop);
    }

    #[test]
    fn a_target_away_from_the_arm_does_not_engage() {
        let arm = Transform::IDENTITY;
        let far = Transform::new(arm.rot, Vec3::new(0.05, 0.0, 0.0));
        let mut s = supervisor();
        s.step(&facts(0, Some((0, false, false, &far)), &arm));
        let d = s.step(&facts(MS, Some((MS, true, false, &far)), &arm));
        assert_eq!(d.state, SupervisorState::Idle);
    }

    #[test]
    fn stale_input_holds_then_goes_to_the_safe_posture() {
        let arm = Transform::IDENTITY;
        let cfg = SupervisorConfig { perception_required: false, ..Default::default() };
        let mut s = supervisor();
        s.step(&facts(0, Some((0, false, false, &arm)), &arm));
        assert_eq!(s.step(&facts(MS, Some((MS, true, false, &arm)), &arm)).state, SupervisorState::Tracking);
        // The last sample stays at 1 ms; just within the hold timeout: still tracking.
        let d = s.step(&facts(MS + cfg.vr_hold_timeout_ns, Some((MS, true, false, &arm)), &arm));
        assert_eq!(d.state, SupervisorState::Tracking);
        let d = s.step(&facts(MS + cfg.vr_hold_timeout_ns + 1, Some((MS, true, false, &arm)), &arm));
        assert_eq!(d.state, SupervisorState::Hold);
        assert_eq!(d.transition.map(|t| (t.reason, t.reason.requirement())), Some((Reason::InputTimeout, "SUP-02")));
        let d = s.step(&facts(MS + cfg.vr_safe_timeout_ns + 1, Some((MS, true, false, &arm)), &arm));
        assert_eq!(d.state, SupervisorState::SafePosture);
        assert_eq!(d.speed_scale, cfg.safe_posture_speed_scale);
    }

    #[test]
    fn a_missing_robot_state_latches_a_fault_until_reset() {
        let arm = Transform::IDENTITY;
        let mut s = supervisor();
        let mut f = facts(0, None, &arm);
        f.state_ok = None;
        let d = s.step(&f);
        assert_eq!((d.state, d.stop), (SupervisorState::Fault, true));
        // Latched: a good state does not clear it, a reset does.
        assert_eq!(s.step(&facts(MS, None, &arm)).state, SupervisorState::Fault);
        assert_eq!(s.reset().map(|t| t.to), Some(SupervisorState::Idle));
        assert_eq!(s.step(&facts(2 * MS, None, &arm)).state, SupervisorState::Idle);
    }

    /// Engage: a release, then a press at the arm.
    fn engaged(s: &mut Supervisor, arm: &Transform, t: u64) {
        s.step(&facts(t, Some((t, false, false, arm)), arm));
        assert_eq!(s.step(&facts(t + MS, Some((t + MS, true, false, arm)), arm)).state, SupervisorState::Tracking);
    }

    #[test]
    fn sup07_input_resuming_with_the_deadman_held_does_not_re_engage() {
        let arm = Transform::IDENTITY;
        let cfg = SupervisorConfig { perception_required: false, ..Default::default() };
        for gap_ns in [cfg.vr_hold_timeout_ns + 2 * MS, cfg.vr_safe_timeout_ns + 2 * MS] {
            let mut s = supervisor();
            engaged(&mut s, &arm, 0);
            // The input stops (the deadman was held) ...
            let t_gap = MS + gap_ns;
            let d = s.step(&facts(t_gap, Some((MS, true, false, &arm)), &arm));
            assert!(matches!(d.state, SupervisorState::Hold | SupervisorState::SafePosture), "{d:?}");
            // ... and resumes with the deadman still held, the hand at the arm.
            for k in 1..=200u64 {
                let now = t_gap + k * MS;
                let d = s.step(&facts(now, Some((now, true, false, &arm)), &arm));
                assert_ne!(
                    d.state,
                    SupervisorState::Tracking,
                    "gap {gap_ns} ns: re-engaged at {k} ms without a release"
                );
            }
            // A release, then a press, engages.
            let now = t_gap + 201 * MS;
            s.step(&facts(now, Some((now, false, false, &arm)), &arm));
            let d = s.step(&facts(now + MS, Some((now + MS, true, false, &arm)), &arm));
            assert_eq!(d.transition.map(|t| t.reason), Some(Reason::Engaged), "gap {gap_ns} ns");
        }
    }

    #[test]
    fn sup07_a_release_seen_only_in_stale_input_does_not_arm() {
        // Released in a sample that is already stale, then fresh input with
        // the deadman held: the release was never seen live.
        let arm = Transform::IDENTITY;
        let cfg = SupervisorConfig { perception_required: false, ..Default::default() };
        let mut s = supervisor();
        engaged(&mut s, &arm, 0);
        let late = 2 * MS + cfg.vr_hold_timeout_ns + MS;
        assert_eq!(s.step(&facts(late, Some((2 * MS, false, false, &arm)), &arm)).state, SupervisorState::Hold);
        let d = s.step(&facts(late + MS, Some((late + MS, true, false, &arm)), &arm));
        assert_eq!(d.state, SupervisorState::Hold);
    }

    #[test]
    fn sup07_a_clutch_regrip_and_stale_perception_keep_a_live_hold() {
        // The operator's input stays live and the deadman held throughout:
        // an open clutch (re-gripping) and stale perception resume at the
        // arm without a release; an input timeout does not.
        let arm = Transform::IDENTITY;
        let cfg = SupervisorConfig::default();
        let mut s = Supervisor::new(cfg).unwrap();
        let f = |now: u64, deadman: bool, clutch: bool, obs: u64| {
            let mut x = facts(now, Some((now, deadman, clutch, &arm)), &arm);
            x.obstacles_stamp_ns = Some(obs);
            x
        };
        s.step(&f(0, false, false, 0));
        assert_eq!(s.step(&f(MS, true, false, MS)).state, SupervisorState::Tracking);
        assert_eq!(s.step(&f(2 * MS, true, true, 2 * MS)).state, SupervisorState::Hold);
        assert_eq!(s.step(&f(3 * MS, true, false, 3 * MS)).state, SupervisorState::Tracking);
        let late = 3 * MS + cfg.obstacle_hold_timeout_ns + MS;
        assert_eq!(s.step(&f(late, true, false, 3 * MS)).transition.map(|t| t.reason), Some(Reason::PerceptionStale));
        assert_eq!(s.step(&f(late + MS, true, false, late + MS)).state, SupervisorState::Tracking);
    }

    #[test]
    fn sup06_a_robot_reporting_a_reflex_is_a_fault_at_once() {
        let arm = Transform::IDENTITY;
        for engaged_first in [false, true] {
            let mut s = supervisor();
            if engaged_first {
                engaged(&mut s, &arm, 0);
            }
            let mut f = facts(5 * MS, Some((5 * MS, true, false, &arm)), &arm);
            f.robot_fault = true;
            let d = s.step(&f);
            assert_eq!((d.state, d.stop), (SupervisorState::Fault, true));
            assert_eq!(d.transition.map(|t| (t.reason, t.reason.requirement())), Some((Reason::RobotFault, "SUP-06")));
        }
        // Idle with a plant already in reflex: the operator cannot engage it.
        let mut s = supervisor();
        let mut f = facts(0, Some((0, false, false, &arm)), &arm);
        f.robot_fault = true;
        assert_eq!(s.step(&f).state, SupervisorState::Fault);
        let mut f = facts(MS, Some((MS, true, false, &arm)), &arm);
        f.robot_fault = true;
        assert_eq!(s.step(&f).state, SupervisorState::Fault);
    }

    #[test]
    fn sup10_a_failed_recording_holds_and_blocks_engaging() {
        let arm = Transform::IDENTITY;
        let mut s = supervisor();
        engaged(&mut s, &arm, 0);
        let mut f = facts(5 * MS, Some((5 * MS, true, false, &arm)), &arm);
        f.recording_failed = true;
        let d = s.step(&f);
        assert_eq!(d.transition.map(|t| (t.to, t.reason.requirement())), Some((SupervisorState::Hold, "SUP-10")));
        for k in 6..10u64 {
            let mut f = facts(k * MS, Some((k * MS, k % 2 == 1, false, &arm)), &arm);
            f.recording_failed = true;
            assert_eq!(s.step(&f).state, SupervisorState::Hold, "engaged with the recording failed");
        }
    }
}
