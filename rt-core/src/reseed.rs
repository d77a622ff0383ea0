//! Re-seeding the controller from batched IK: the core asks a non-real-time
//! worker for a global IK answer when the local solver needs one, and treats
//! the answer as a suggestion it may blend in.
//!
//! # Protocol
//! * **Requests.** Each cycle [`Reseeder::step`] may emit one [`IkRequest`]
//!   (the runtime publishes it into a request slot): when the target jumped
//!   far from the tip ([`RequestReason::TargetJump`]), when the tip has stayed
//!   far from a still target while tracking ([`RequestReason::Stuck`]), or on
//!   entering the safe posture ([`RequestReason::SafePosture`]). At most one
//!   request is outstanding (until it is answered or `request_timeout_ns`
//!   passes) and a new one goes out at most every `min_interval_ns`; a target
//!   that was already asked about and answered is not asked about again.
//! * **Suggestions.** The cycle's input may carry an [`IkSuggestion`] (the
//!   runtime reads the suggestion slot wait-free, fresh values only). It is
//!   accepted only if it answers the outstanding request, is finite, lies
//!   within the joint limits, arrives within `suggestion_timeout_ns` of the
//!   request, reports a small pose error, and the request still applies (same
//!   supervisor state, target not moved on). Everything else is ignored and
//!   counted ([`ReseedStats`]).
//! * **Blending.** An accepted suggestion is blended into the warm start of
//!   whichever optimizer runs ([`Controller::blend_warm_start`]: the
//!   single-step solution, or every knot of the horizon plan) and, while
//!   tracking, becomes its posture reference with weight `guide_weight` (the *guide*) until
//!   the command is within `guide_release_rad` of it, the target moves on, the
//!   supervisor leaves Tracking or `guide_timeout_ns` passes; then the rest
//!   posture returns. The command itself is never touched: the solver's box,
//!   collision rows and velocity bounds and the shaper's limits apply as
//!   always. In SafePosture the posture term stays on `safe_q` (SUP-03); the
//!   suggestion only seeds the warm start.
//! * **Never waiting.** Nothing here blocks or waits for an answer; with no
//!   suggestion ever arriving the commands are exactly those of a core
//!   without re-seeding (requests change no state the command depends on).
//!
//! Wait-free, O(dof) per cycle, no allocation.

use crate::controller::Controller;
use crate::math::{so3_log, Transform};
use crate::model::{JointVector, RobotModel};
use crate::supervisor::SupervisorState;

/// Why the core asks for a batched IK answer.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RequestReason {
    /// The target is far from the tip (a jump the local solver may not follow).
    TargetJump,
    /// Tracking, the target still, but the tip has stayed far from it.
    Stuck,
    /// Entering the safe posture: a configuration at the safe pose.
    SafePosture,
}

impl RequestReason {
    /// `"TargetJump"`, `"Stuck"`, `"SafePosture"`. O(1).
    pub fn name(self) -> &'static str {
        match self {
            Self::TargetJump => "TargetJump",
            Self::Stuck => "Stuck",
            Self::SafePosture => "SafePosture",
        }
    }
    /// The inverse of [`RequestReason::name`]. O(1).
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "TargetJump" => Some(Self::TargetJump),
            "Stuck" => Some(Self::Stuck),
            "SafePosture" => Some(Self::SafePosture),
            _ => None,
        }
    }
}

/// Which backend produced a suggestion.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SuggestionSource {
    /// The GPU (wgpu) batched solver.
    Gpu,
    /// Its CPU fallback.
    Cpu,
}

impl SuggestionSource {
    /// `"gpu"` or `"cpu"`. O(1).
    pub fn name(self) -> &'static str {
        match self {
            Self::Gpu => "gpu",
            Self::Cpu => "cpu",
        }
    }
    /// The inverse of [`SuggestionSource::name`]. O(1).
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "gpu" => Some(Self::Gpu),
            "cpu" => Some(Self::Cpu),
            _ => None,
        }
    }
}

/// A request for a global IK answer, from the core to the worker. A plain
/// `Copy` value (it travels through a slot).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IkRequest {
    /// Request number (from 1, increasing); the suggestion names it.
    pub id: u64,
    /// Why.
    pub reason: RequestReason,
    /// Target tip position, world frame, metres.
    pub position: [f64; 3],
    /// Target tip orientation `[x, y, z, w]`, world frame.
    pub quaternion_xyzw: [f64; 4],
    /// The configuration to start from (the last command): a seed, and the
    /// reference the worker's choice prefers.
    pub q_from: JointVector,
    /// The cycle time the request was made, nanoseconds.
    pub stamp_ns: u64,
}

impl IkRequest {
    /// The target as a transform. O(1), no allocation.
    pub fn target(&self) -> Transform {
        Transform::from_position_quaternion(self.position, self.quaternion_xyzw)
    }
}

/// A configuration the worker suggests in answer to a request. A plain
/// `Copy` value (it travels through a slot and into the recording).
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IkSuggestion {
    /// The request answered.
    pub request_id: u64,
    /// The suggested configuration (chain order).
    pub q: JointVector,
    /// Which backend produced it.
    pub source: SuggestionSource,
    /// Its tip position error against the request's target (f64 FK), metres.
    pub position_error_m: f64,
    /// Its tip rotation error against the request's target (f64 FK), radians.
    pub rotation_error_rad: f64,
    /// When the worker published it, nanoseconds (same clock as the core's).
    pub stamp_ns: u64,
}

/// What the core did with the suggestion it saw this cycle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SuggestionVerdict {
    /// Blended into the warm start (and, while tracking, guiding the posture).
    Accepted,
    /// The same suggestion as an earlier cycle's: already handled, not counted again.
    Duplicate,
    /// No outstanding request has this id.
    WrongId,
    /// A joint or a reported error is NaN or infinite.
    NonFinite,
    /// A joint is outside the model's position limits.
    OutOfLimits,
    /// Older than the request, or later than `suggestion_timeout_ns` after it.
    Stale,
    /// Its reported pose error exceeds the configured bounds.
    PoorFit,
    /// The request no longer applies (the target moved on or the supervisor state changed).
    Obsolete,
}

impl SuggestionVerdict {
    /// All verdicts, by code (`as u8`).
    pub const ALL: [SuggestionVerdict; 8] = [
        Self::Accepted,
        Self::Duplicate,
        Self::WrongId,
        Self::NonFinite,
        Self::OutOfLimits,
        Self::Stale,
        Self::PoorFit,
        Self::Obsolete,
    ];
    /// The variant's name. O(1).
    pub fn name(self) -> &'static str {
        match self {
            Self::Accepted => "Accepted",
            Self::Duplicate => "Duplicate",
            Self::WrongId => "WrongId",
            Self::NonFinite => "NonFinite",
            Self::OutOfLimits => "OutOfLimits",
            Self::Stale => "Stale",
            Self::PoorFit => "PoorFit",
            Self::Obsolete => "Obsolete",
        }
    }
    /// The inverse of [`SuggestionVerdict::name`]. O(1).
    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|v| v.name() == s)
    }
}

/// When the core asks for re-seeding and what it accepts. Lengths in metres,
/// angles in radians, times in nanoseconds.
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, deny_unknown_fields))]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReseedConfig {
    /// Emit requests at all (suggestions are still validated when off; none is requested).
    pub enabled: bool,
    /// TargetJump: the target is farther than this from the tip...
    pub jump_position_m: f64,
    /// ...or rotated more than this from it.
    pub jump_rotation_rad: f64,
    /// Stuck: the tip is farther than this from the target...
    pub stuck_position_m: f64,
    /// ...or rotated more than this from it...
    pub stuck_rotation_rad: f64,
    /// ...for this long while the target is still.
    pub stuck_duration_ns: u64,
    /// The target is "still" (the same target) while within this distance...
    pub still_position_m: f64,
    /// ...and this rotation of where it was.
    pub still_rotation_rad: f64,
    /// At most one request per this interval.
    pub min_interval_ns: u64,
    /// An unanswered request is given up after this long (then a new one may go out).
    pub request_timeout_ns: u64,
    /// A suggestion later than this after its request is stale.
    pub suggestion_timeout_ns: u64,
    /// Largest reported position error of an accepted suggestion.
    pub max_position_error_m: f64,
    /// Largest reported rotation error of an accepted suggestion.
    pub max_rotation_error_rad: f64,
    /// Warm-start blend factor in `[0, 1]` (1: start the next solve at the suggestion, within the cycle's box).
    pub blend: f64,
    /// Posture weight towards the suggestion while it guides (1/rad^2; 0: warm start only).
    pub guide_weight: f64,
    /// The guide ends when every joint of the command is within this of the suggestion.
    pub guide_release_rad: f64,
    /// The guide ends after this long at the latest.
    pub guide_timeout_ns: u64,
}

impl Default for ReseedConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            jump_position_m: 0.15,
            jump_rotation_rad: 0.8,
            stuck_position_m: 0.02,
            stuck_rotation_rad: 0.1,
            stuck_duration_ns: 300_000_000,
            still_position_m: 0.01,
            still_rotation_rad: 0.05,
            min_interval_ns: 100_000_000,
            request_timeout_ns: 1_000_000_000,
            suggestion_timeout_ns: 500_000_000,
            max_position_error_m: 0.002,
            max_rotation_error_rad: 0.01,
            blend: 1.0,
            guide_weight: 1.0e4,
            guide_release_rad: 0.05,
            guide_timeout_ns: 4_000_000_000,
        }
    }
}

impl ReseedConfig {
    /// Check every field; the error names the key (`reseed.<field>: requirement`).
    /// Not real-time (called when the core is built).
    pub fn validate(&self) -> Result<(), &'static str> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let checks: [(bool, &'static str); 16] = [
            (pos(self.jump_position_m), "reseed.jump_position_m: finite and > 0"),
            (pos(self.jump_rotation_rad), "reseed.jump_rotation_rad: finite and > 0"),
            (pos(self.stuck_position_m), "reseed.stuck_position_m: finite and > 0"),
            (pos(self.stuck_rotation_rad), "reseed.stuck_rotation_rad: finite and > 0"),
            (self.stuck_duration_ns > 0, "reseed.stuck_duration_ns: > 0"),
            (pos(self.still_position_m), "reseed.still_position_m: finite and > 0"),
            (pos(self.still_rotation_rad), "reseed.still_rotation_rad: finite and > 0"),
            (self.request_timeout_ns > 0, "reseed.request_timeout_ns: > 0"),
            (
                self.suggestion_timeout_ns > 0 && self.suggestion_timeout_ns <= self.request_timeout_ns,
                "reseed.suggestion_timeout_ns: > 0 and at most request_timeout_ns",
            ),
            (pos(self.max_position_error_m), "reseed.max_position_error_m: finite and > 0"),
            (pos(self.max_rotation_error_rad), "reseed.max_rotation_error_rad: finite and > 0"),
            (self.blend.is_finite() && (0.0..=1.0).contains(&self.blend), "reseed.blend: in [0, 1]"),
            (self.guide_weight.is_finite() && self.guide_weight >= 0.0, "reseed.guide_weight: finite and >= 0"),
            (pos(self.guide_release_rad), "reseed.guide_release_rad: finite and > 0"),
            (self.guide_timeout_ns > 0, "reseed.guide_timeout_ns: > 0"),
            (self.min_interval_ns <= 60_000_000_000, "reseed.min_interval_ns: at most 60 s"),
        ];
        for (ok, msg) in checks {
            if !ok {
                return Err(msg);
            }
        }
        Ok(())
    }
}

/// Counters of the re-seeding protocol since the core started.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReseedStats {
    /// Requests emitted.
    pub requests: u64,
    /// Requests given up unanswered.
    pub timeouts: u64,
    /// Suggestions seen (duplicates not counted).
    pub suggestions: u64,
    /// Suggestions accepted, from the GPU.
    pub accepted_gpu: u64,
    /// Suggestions accepted, from the CPU fallback.
    pub accepted_cpu: u64,
    /// Ignored: no outstanding request with that id.
    pub rejected_wrong_id: u64,
    /// Ignored: not finite.
    pub rejected_non_finite: u64,
    /// Ignored: outside the joint limits.
    pub rejected_out_of_limits: u64,
    /// Ignored: stale.
    pub rejected_stale: u64,
    /// Ignored: reported error too large.
    pub rejected_poor_fit: u64,
    /// Ignored: the request no longer applied.
    pub rejected_obsolete: u64,
}

impl ReseedStats {
    /// Suggestions accepted from either source. O(1).
    pub fn accepted(&self) -> u64 {
        self.accepted_gpu + self.accepted_cpu
    }
    /// Suggestions ignored for any reason. O(1).
    pub fn rejected(&self) -> u64 {
        self.rejected_wrong_id
            + self.rejected_non_finite
            + self.rejected_out_of_limits
            + self.rejected_stale
            + self.rejected_poor_fit
            + self.rejected_obsolete
    }
}

/// What one cycle of the protocol needs from the core.
#[derive(Clone, Copy, Debug)]
pub struct ReseedInput<'a> {
    /// Now, nanoseconds.
    pub now_ns: u64,
    /// The supervisor's state after this cycle's decision.
    pub state: SupervisorState,
    /// The supervisor entered SafePosture this cycle.
    pub entered_safe_posture: bool,
    /// The target the controller uses this cycle.
    pub target: &'a Transform,
    /// The tip at the last command.
    pub tip: &'a Transform,
    /// The last command.
    pub q_cmd: &'a JointVector,
    /// The suggestion in the slot this cycle, if any.
    pub suggestion: Option<&'a IkSuggestion>,
    /// The rest posture and its weight (restored when a guide ends).
    pub rest_q: &'a JointVector,
    /// See `rest_q`.
    pub w_posture: f64,
}

/// What the protocol did this cycle.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ReseedOutput {
    /// The request emitted this cycle (publish it).
    pub request: Option<IkRequest>,
    /// The verdict on the suggestion seen this cycle.
    pub verdict: Option<SuggestionVerdict>,
    /// A guide towards an accepted suggestion is active after this cycle.
    pub guiding: bool,
}

#[derive(Clone, Copy, Debug)]
struct Guide {
    q: JointVector,
    target: Transform,
    since_ns: u64,
}

/// The core's side of the protocol: request decisions, suggestion
/// validation, blending. A plain fixed-size value.
#[derive(Clone, Debug)]
pub struct Reseeder {
    cfg: ReseedConfig,
    next_id: u64,
    outstanding: Option<IkRequest>,
    last_request_ns: Option<u64>,
    /// The target of the last answered request (not asked about again).
    answered: Option<(RequestReason, Transform)>,
    stuck_since: Option<(u64, Transform)>,
    safe_pending: bool,
    guide: Option<Guide>,
    last_seen: Option<(u64, u64)>,
    stats: ReseedStats,
}

/// Distance and rotation between two poses. O(1).
fn separation(a: &Transform, b: &Transform) -> (f64, f64) {
    ((a.pos - b.pos).norm(), so3_log(&(a.rot * b.rot.transpose())).norm())
}

impl Reseeder {
    /// A reseeder with `cfg` (validated). Not real-time.
    pub fn new(cfg: ReseedConfig) -> Result<Self, &'static str> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            next_id: 1,
            outstanding: None,
            last_request_ns: None,
            answered: None,
            stuck_since: None,
            safe_pending: false,
            guide: None,
            last_seen: None,
            stats: ReseedStats::default(),
        })
    }

    /// The counters. O(1).
    pub fn stats(&self) -> &ReseedStats {
        &self.stats
    }

    /// The outstanding request, if any. O(1).
    pub fn outstanding(&self) -> Option<&IkRequest> {
        self.outstanding.as_ref()
    }

    /// Whether a guide is active. O(1).
    pub fn guiding(&self) -> bool {
        self.guide.is_some()
    }

    /// Forget the outstanding request, the guide and the stuck timer (the
    /// counters and the id sequence continue). The caller restores the
    /// solver's posture. Wait-free, O(1).
    pub fn reset(&mut self) {
        self.outstanding = None;
        self.answered = None;
        self.stuck_since = None;
        self.safe_pending = false;
        self.guide = None;
    }

    fn still(&self, a: &Transform, b: &Transform) -> bool {
        let (p, r) = separation(a, b);
        p <= self.cfg.still_position_m && r <= self.cfg.still_rotation_rad
    }

    fn judge(&self, model: &RobotModel, input: &ReseedInput<'_>, s: &IkSuggestion) -> SuggestionVerdict {
        let req = match &self.outstanding {
            Some(r) if r.id == s.request_id => r,
            _ => return SuggestionVerdict::WrongId,
        };
        let n = model.dof();
        if !s.q[..n].iter().all(|v| v.is_finite())
            || !s.position_error_m.is_finite()
            || !s.rotation_error_rad.is_finite()
        {
            return SuggestionVerdict::NonFinite;
        }
        if !model.joints().iter().zip(&s.q).all(|(j, v)| *v >= j.limits.q_min && *v <= j.limits.q_max) {
            return SuggestionVerdict::OutOfLimits;
        }
        if s.stamp_ns < req.stamp_ns
            || s.stamp_ns > input.now_ns
            || input.now_ns - req.stamp_ns > self.cfg.suggestion_timeout_ns
        {
            return SuggestionVerdict::Stale;
        }
        if s.position_error_m > self.cfg.max_position_error_m || s.rotation_error_rad > self.cfg.max_rotation_error_rad
        {
            return SuggestionVerdict::PoorFit;
        }
        let state_ok = match req.reason {
            RequestReason::SafePosture => input.state == SupervisorState::SafePosture,
            _ => input.state == SupervisorState::Tracking,
        };
        if !state_ok || !self.still(&req.target(), input.target) {
            return SuggestionVerdict::Obsolete;
        }
        SuggestionVerdict::Accepted
    }

    fn end_guide(&mut self, input: &ReseedInput<'_>, solver: &mut Controller) {
        if self.guide.take().is_some() && input.state != SupervisorState::SafePosture {
            // In SafePosture the core has already set the safe posture.
            solver.set_posture(input.rest_q, input.w_posture);
        }
    }

    /// One cycle: judge the suggestion (blend it in when accepted), keep or
    /// end the guide, decide whether to request. Call after the supervisor's
    /// decision and before the solver runs. Wait-free, O(dof), no allocation.
    pub fn step(&mut self, model: &RobotModel, input: &ReseedInput<'_>, solver: &mut Controller) -> ReseedOutput {
        let mut out = ReseedOutput::default();
        let now = input.now_ns;

        // 1. The suggestion.
        if let Some(s) = input.suggestion {
            let v = if self.last_seen == Some((s.request_id, s.stamp_ns)) {
                SuggestionVerdict::Duplicate
            } else {
                self.last_seen = Some((s.request_id, s.stamp_ns));
                self.stats.suggestions += 1;
                self.judge(model, input, s)
            };
            match v {
                SuggestionVerdict::Duplicate => {}
                SuggestionVerdict::WrongId => self.stats.rejected_wrong_id += 1,
                SuggestionVerdict::NonFinite => self.stats.rejected_non_finite += 1,
                SuggestionVerdict::OutOfLimits => self.stats.rejected_out_of_limits += 1,
                SuggestionVerdict::Stale => self.stats.rejected_stale += 1,
                SuggestionVerdict::PoorFit => self.stats.rejected_poor_fit += 1,
                SuggestionVerdict::Obsolete => self.stats.rejected_obsolete += 1,
                SuggestionVerdict::Accepted => match s.source {
                    SuggestionSource::Gpu => self.stats.accepted_gpu += 1,
                    SuggestionSource::Cpu => self.stats.accepted_cpu += 1,
                },
            }
            if !matches!(v, SuggestionVerdict::Duplicate | SuggestionVerdict::WrongId) {
                // The outstanding request is answered, well or not.
                if let Some(r) = self.outstanding.take() {
                    self.answered = Some((r.reason, r.target()));
                }
            }
            if v == SuggestionVerdict::Accepted {
                let mut q = *solver.solution();
                q[..model.dof()].copy_from_slice(&s.q[..model.dof()]);
                solver.blend_warm_start(&q, self.cfg.blend);
                if input.state == SupervisorState::Tracking && self.cfg.guide_weight > 0.0 {
                    solver.set_posture(&q, self.cfg.guide_weight);
                    self.guide = Some(Guide { q, target: *input.target, since_ns: now });
                }
            }
            out.verdict = Some(v);
        }

        // 2. The guide.
        if let Some(g) = self.guide {
            let arrived = (0..model.dof()).all(|i| (input.q_cmd[i] - g.q[i]).abs() <= self.cfg.guide_release_rad);
            if input.state != SupervisorState::Tracking
                || arrived
                || !self.still(&g.target, input.target)
                || now.saturating_sub(g.since_ns) > self.cfg.guide_timeout_ns
            {
                self.end_guide(input, solver);
            }
        }
        out.guiding = self.guide.is_some();

        // 3. A request?
        if input.entered_safe_posture {
            self.safe_pending = true;
        }
        if input.state != SupervisorState::SafePosture {
            self.safe_pending = false;
        }
        let (pe, re) = separation(input.tip, input.target);
        let far = pe > self.cfg.stuck_position_m || re > self.cfg.stuck_rotation_rad;
        if input.state == SupervisorState::Tracking && far && self.guide.is_none() {
            match self.stuck_since {
                Some((_, t)) if self.still(&t, input.target) => {}
                _ => self.stuck_since = Some((now, *input.target)),
            }
        } else {
            self.stuck_since = None;
        }
        if let Some(r) = self.outstanding {
            if now.saturating_sub(r.stamp_ns) > self.cfg.request_timeout_ns {
                self.outstanding = None;
                self.stats.timeouts += 1;
            }
        }
        if !self.cfg.enabled
            || self.outstanding.is_some()
            || self.last_request_ns.is_some_and(|t| now.saturating_sub(t) < self.cfg.min_interval_ns)
        {
            return out;
        }
        let asked = |reason: RequestReason| matches!(&self.answered, Some((r, t)) if *r == reason && self.still(t, input.target));
        let reason = if self.safe_pending {
            Some(RequestReason::SafePosture)
        } else if input.state == SupervisorState::Tracking && self.guide.is_none() {
            let jump = pe > self.cfg.jump_position_m || re > self.cfg.jump_rotation_rad;
            let stuck = self.stuck_since.is_some_and(|(t, _)| now.saturating_sub(t) >= self.cfg.stuck_duration_ns);
            if jump && !asked(RequestReason::TargetJump) && !asked(RequestReason::Stuck) {
                Some(RequestReason::TargetJump)
            } else if stuck && !asked(RequestReason::Stuck) {
                Some(RequestReason::Stuck)
            } else {
                None
            }
        } else {
            None
        };
        if let Some(reason) = reason {
            let req = IkRequest {
                id: self.next_id,
                reason,
                position: [input.target.pos.x, input.target.pos.y, input.target.pos.z],
                quaternion_xyzw: input.target.quaternion_xyzw(),
                q_from: *input.q_cmd,
                stamp_ns: now,
            };
            self.next_id += 1;
            self.outstanding = Some(req);
            self.last_request_ns = Some(now);
            self.safe_pending = false;
            self.stats.requests += 1;
            out.request = Some(req);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_values_name_their_key() {
        assert!(ReseedConfig::default().validate().is_ok());
        let mut c = ReseedConfig { jump_position_m: f64::NAN, ..ReseedConfig::default() };
        assert!(c.validate().unwrap_err().starts_with("reseed.jump_position_m:"));
        c = ReseedConfig { blend: 1.5, ..ReseedConfig::default() };
        assert!(c.validate().unwrap_err().starts_with("reseed.blend:"));
        c = ReseedConfig { suggestion_timeout_ns: 2_000_000_000, ..ReseedConfig::default() };
        assert!(c.validate().unwrap_err().starts_with("reseed.suggestion_timeout_ns:"));
        c = ReseedConfig { guide_weight: -1.0, ..ReseedConfig::default() };
        assert!(c.validate().unwrap_err().starts_with("reseed.guide_weight:"));
        assert!(Reseeder::new(c).is_err());
    }

    #[test]
    fn names_round_trip() {
        for v in SuggestionVerdict::ALL {
            assert_eq!(SuggestionVerdict::from_name(v.name()), Some(v));
        }
        for r in [RequestReason::TargetJump, RequestReason::Stuck, RequestReason::SafePosture] {
            assert_eq!(RequestReason::from_name(r.name()), Some(r));
        }
        for s in [SuggestionSource::Gpu, SuggestionSource::Cpu] {
            assert_eq!(SuggestionSource::from_name(s.name()), Some(s));
        }
        assert_eq!(SuggestionVerdict::from_name("nope"), None);
    }
}
