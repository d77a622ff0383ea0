//! The operator link: every message from every endpoint (ZMQ, WebSocket)
//! goes through [`OperatorLink::handle`], which validates it, applies the
//! single-operator rule, maps it to a target and publishes it into the
//! core's operator slot. Nothing invalid reaches the slot; every rejection
//! is counted by kind.
//!
//! Order of checks: size -> parse -> finite -> unit quaternion ->
//! controller -> pairing token -> rate limit (per identity, after the token:
//! a sender without the token never touches an operator's bucket) -> single
//! operator -> sequence/stamp order -> sequence/stamp range -> speed (jump,
//! a displacement budget on the arrival clock) -> mapping -> workspace ->
//! publish.
//!
//! The bounds (docs/message-formats.md):
//! * `seq` at most [`MAX_SEQ`], and at most `burst + max_rate_hz * dt`
//!   above the last one (`dt`: arrival time since it), else
//!   `seq_out_of_range`: one wild number is refused, not adopted.
//! * `stamp_ns` at most [`MAX_STAMP_NS`]; the sender's epoch is its own (any
//!   offset), but from the first message of its control the stamps may run
//!   ahead of or behind our arrival clock by at most [`STAMP_TOLERANCE_NS`]
//!   plus [`STAMP_RATE_TOLERANCE`] of the arrival time, else
//!   `stamp_out_of_range`.
//! * The step between consecutive poses is bounded by a budget that accrues
//!   at `max_speed_m_per_s` (`max_angular_speed_rad_s`) per second of
//!   *arrival* time, capped at [`JUMP_BURST_S`] of it; the stamps play no
//!   part. A larger step is a `jump`.
//!
//! Not real-time: the endpoints' threads call it; a mutex serialises them.
//! The core reads the slot wait-free and never waits on this mutex.

use super::live::LiveView;
use super::mapping::{Mapper, MappingConfig};
use super::message::{parse, Hand, MessageError, VrMessage};
use super::rate::RateLimiter;
use rt_core::control_core::OperatorSample;
use rt_core::slot::SlotWriter;
use std::sync::{Arc, Mutex};

/// Largest sequence number accepted (2^53 - 1: the largest integer the
/// page's JavaScript counts exactly).
pub const MAX_SEQ: u64 = (1 << 53) - 1;

/// Largest stamp accepted, ns (2^62: the year 2116 as Unix-epoch nanoseconds;
/// every sender clock in use, `performance.now()`, `time.monotonic_ns()`,
/// Unix time, is far below).
pub const MAX_STAMP_NS: u64 = 1 << 62;

/// How far a sender's stamps may run ahead of or behind our arrival clock,
/// measured from the first message of its control: 1 s (covers a first
/// message that was itself delayed, and WiFi stalls; a stamp walking by 1 s
/// per message is refused on the second).
pub const STAMP_TOLERANCE_NS: u64 = 1_000_000_000;

/// How much faster or slower than our clock a sender's clock may run: 1 %
/// (crystal clocks differ by 1e-4 at most; 1 % of the session's time on top
/// of [`STAMP_TOLERANCE_NS`]).
pub const STAMP_RATE_TOLERANCE: f64 = 0.01;

/// The jump budget's cap, seconds of motion at the configured speeds: 50 ms
/// (0.15 m, 0.6 rad at the defaults). It lets arrival bunching through: an
/// honest 90 Hz sender at 1 m/s moves 11 mm per message while the budget
/// refills 33 mm per 11 ms, so the budget sits at its cap, and a network
/// stall of up to 150 ms followed by all its messages at once (0.15 m) still
/// fits. No single step may exceed the cap, whatever the stamps say.
pub const JUMP_BURST_S: f64 = 0.05;

/// Most identities whose rate-limit buckets the link keeps (the holder's is
/// never evicted; others, least recently used first). Bounded memory however
/// many names a flood invents.
pub const MAX_RATE_IDENTITIES: usize = 64;

/// Who sent a message.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum SourceId {
    /// A ZMQ publisher, told apart by the message's optional `operator` field.
    Zmq(String),
    /// A WebSocket connection, by connection number.
    WebSocket(u64),
    /// A Zenoh publisher, told apart by the message's optional `operator`
    /// field (as ZMQ's).
    Zenoh(String),
}

impl std::fmt::Display for SourceId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SourceId::Zmq(n) if n.is_empty() => write!(f, "zmq"),
            SourceId::Zmq(n) => write!(f, "zmq:{n}"),
            SourceId::WebSocket(c) => write!(f, "websocket#{c}"),
            SourceId::Zenoh(n) if n.is_empty() => write!(f, "zenoh"),
            SourceId::Zenoh(n) => write!(f, "zenoh:{n}"),
        }
    }
}

/// The link's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct LinkConfig {
    /// The mapping.
    pub mapping: MappingConfig,
    /// Which controller drives the arm.
    pub hand: Hand,
    /// The pairing token; endpoints bound off loopback require it.
    pub token: Option<String>,
    /// Control passes to another operator after this long without a valid
    /// message from the holder, nanoseconds.
    pub control_timeout_ns: u64,
    /// Largest controller speed, m/s (robot frame): the jump budget accrues
    /// at it per second of arrival time, capped at [`JUMP_BURST_S`] of it.
    pub max_speed_m_per_s: f64,
    /// Largest controller angular speed, rad/s (the rotation budget, likewise).
    pub max_angular_speed_rad_s: f64,
    /// Target workspace, robot base frame: lower corner, metres.
    pub workspace_min_m: [f64; 3],
    /// Target workspace: upper corner, metres.
    pub workspace_max_m: [f64; 3],
    /// Messages per second one identity may send (sustained): a ZMQ
    /// `operator` name, a WebSocket connection; checked after the token.
    pub max_rate_hz: f64,
    /// Messages one identity may send in a burst above the rate.
    pub burst: f64,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            mapping: MappingConfig::default(),
            hand: Hand::Right,
            token: None,
            control_timeout_ns: 500_000_000,
            max_speed_m_per_s: 3.0,
            max_angular_speed_rad_s: 12.0,
            workspace_min_m: [-0.9, -0.9, -0.05],
            workspace_max_m: [0.9, 0.9, 1.2],
            max_rate_hz: 500.0,
            burst: 100.0,
        }
    }
}

impl LinkConfig {
    /// Check the values; the error names the key (`operator.<key>`).
    pub fn validate(&self) -> Result<(), String> {
        let pos =
            |k: &str, v: f64| if v > 0.0 && v.is_finite() { Ok(()) } else { Err(format!("{k}: {v} must be > 0")) };
        pos("motion_scale", self.mapping.motion_scale)?;
        pos("max_speed_m_per_s", self.max_speed_m_per_s)?;
        pos("max_angular_speed_rad_s", self.max_angular_speed_rad_s)?;
        pos("max_rate_hz", self.max_rate_hz)?;
        pos("burst", self.burst)?;
        if self.control_timeout_ns == 0 {
            return Err("control_timeout_ms: must be > 0".into());
        }
        for i in 0..3 {
            let (lo, hi) = (self.workspace_min_m[i], self.workspace_max_m[i]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(format!("workspace_min_m/workspace_max_m: axis {i}: {lo} .. {hi} is empty"));
            }
        }
        if let Some(t) = &self.token {
            if t.len() < 16 {
                return Err("token: at least 16 characters".into());
            }
        }
        Ok(())
    }
}

/// Per-kind counters (the `counters` object of the page and of the logs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkCounters {
    /// Messages that reached the slot.
    pub accepted: u64,
    /// Longer than the message limit.
    pub oversized: u64,
    /// Not JSON of the schema.
    pub malformed: u64,
    /// NaN or infinite numbers.
    pub non_finite: u64,
    /// Non-unit quaternion.
    pub non_unit_quaternion: u64,
    /// Unknown or unused controller.
    pub wrong_controller: u64,
    /// Missing or wrong pairing token.
    pub unauthorized: u64,
    /// From an operator other than the one holding control.
    pub refused_operator: u64,
    /// Sequence number not above the last one, or a stamp going back.
    pub out_of_order: u64,
    /// Sequence number beyond [`MAX_SEQ`] or too far above the last one.
    pub seq_out_of_range: u64,
    /// Stamp beyond [`MAX_STAMP_NS`], or running implausibly ahead of or
    /// behind our arrival clock.
    pub stamp_out_of_range: u64,
    /// The controller moved faster than the configured speeds.
    pub jump: u64,
    /// Target outside the configured workspace.
    pub outside_workspace: u64,
    /// Dropped by the rate limit (flooding).
    pub flood: u64,
    /// Valid but no target could be formed yet (no arm pose to latch to).
    pub not_ready: u64,
    /// Times control was granted to an operator.
    pub control_granted: u64,
    /// Times control was released on purpose (release message, disconnect).
    pub control_released: u64,
    /// Times control lapsed because the holder went silent.
    pub control_timed_out: u64,
    /// Connections refused at once by the endpoint (all slots taken, or
    /// evicted while still sending their request head).
    pub connections_refused: u64,
    /// Connections closed for silence (idle WebSocket, half-open request).
    pub connections_timed_out: u64,
}

/// Why [`OperatorLink::handle`] did not publish a message.
#[derive(Clone, Debug, PartialEq)]
pub enum Rejection {
    /// The message itself is invalid.
    Message(MessageError),
    /// The message is for the other controller.
    WrongController,
    /// Missing or wrong pairing token.
    Unauthorized,
    /// Another operator holds control.
    Refused {
        /// Who holds it.
        holder: String,
    },
    /// Sequence number or stamp not increasing.
    OutOfOrder {
        /// The message's sequence number.
        seq: u64,
        /// The last accepted one.
        last: u64,
    },
    /// The sequence number is beyond [`MAX_SEQ`] or too far above the last.
    SeqOutOfRange {
        /// The message's sequence number.
        seq: u64,
        /// The largest one accepted now.
        max: u64,
    },
    /// The stamp is beyond [`MAX_STAMP_NS`] or implausible against our clock.
    StampOutOfRange {
        /// The message's stamp, ns.
        stamp_ns: u64,
        /// How far it runs ahead (+) of or behind (-) our arrival clock
        /// since the first message of this control, ns (0: beyond the bound).
        drift_ns: i64,
        /// How far it may, ns.
        tolerance_ns: u64,
    },
    /// The identity's rate limit dropped the message.
    Flood,
    /// The step exceeds the displacement budget (the configured speeds on
    /// the arrival clock): the link holds the arm until the deadman is
    /// released.
    Jump {
        /// Step over the arrival interval, m/s.
        speed_m_per_s: f64,
        /// Rotation over the arrival interval, rad/s.
        angular_rad_s: f64,
        /// The step, m.
        step_m: f64,
        /// The position budget it exceeded (or not), m.
        budget_m: f64,
        /// The rotation, rad.
        step_rad: f64,
        /// The rotation budget, rad.
        budget_rad: f64,
    },
    /// The target is outside the workspace.
    OutsideWorkspace {
        /// The target position, metres.
        position_m: [f64; 3],
    },
    /// No target yet (clutch mode before the arm's pose is known).
    NotReady,
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rejection::Message(e) => write!(f, "{e}"),
            Rejection::WrongController => write!(f, "controller: this link follows the other hand"),
            Rejection::Unauthorized => write!(f, "token: missing or wrong pairing token"),
            Rejection::Refused { holder } => write!(
                f,
                "refused: operator {holder} holds control; it passes on release or after the holder's timeout"
            ),
            Rejection::OutOfOrder { seq, last } => write!(f, "seq: {seq} is not above the last accepted {last}"),
            Rejection::SeqOutOfRange { seq, max } => {
                write!(f, "seq: {seq} is out of range (at most {max} now); refused, not adopted")
            }
            Rejection::StampOutOfRange { stamp_ns, drift_ns, tolerance_ns } => write!(
                f,
                "stamp_ns: {stamp_ns} is out of range ({:.3} s off the arrival clock, at most {:.3} s); refused, not adopted",
                *drift_ns as f64 * 1e-9,
                *tolerance_ns as f64 * 1e-9
            ),
            Rejection::Flood => write!(f, "rate: over this sender's rate limit (max_rate_hz, burst)"),
            Rejection::Jump { speed_m_per_s, angular_rad_s, step_m, budget_m, step_rad, budget_rad } => {
                write!(
                    f,
                    "pose: jump of {step_m:.3} m (budget {budget_m:.3} m), {step_rad:.3} rad (budget {budget_rad:.3} rad): {speed_m_per_s:.2} m/s, {angular_rad_s:.2} rad/s on arrival; release the deadman to resume"
                )
            }
            Rejection::OutsideWorkspace { position_m: p } => {
                write!(f, "pose: target [{:.3}, {:.3}, {:.3}] m is outside the workspace", p[0], p[1], p[2])
            }
            Rejection::NotReady => write!(f, "not ready: the arm's pose is not known yet"),
        }
    }
}

/// What [`OperatorLink::handle`] did with an accepted message.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Published {
    /// The sample written into the slot.
    pub sample: OperatorSample,
    /// True when this message took control.
    pub granted: bool,
}

struct Prev {
    seq: u64,
    stamp_ns: u64,
    arrival_ns: u64,
    robot_t_controller: rt_core::math::Transform,
    /// The first message of this control: the sender's clock offset.
    ref_stamp_ns: u64,
    ref_arrival_ns: u64,
    /// The jump budget left, m and rad.
    budget_m: f64,
    budget_rad: f64,
}

/// One identity's rate-limit bucket and when it was last used.
struct Bucket {
    source: SourceId,
    limiter: RateLimiter,
    last_ns: u64,
}

struct State {
    holder: Option<(SourceId, u64)>,
    mapper: Mapper,
    prev: Option<Prev>,
    jump_hold: bool,
    counters: LinkCounters,
    writer: Option<SlotWriter<'static, OperatorSample>>,
    published: u64,
    last_published: Option<OperatorSample>,
    latency_log: Option<Vec<u64>>,
    buckets: Vec<Bucket>,
}

/// The operator link (see the module docs). Not real-time.
pub struct OperatorLink {
    cfg: LinkConfig,
    live: Option<Arc<LiveView>>,
    state: Mutex<State>,
}

/// Whether control is held: by the asking source, by another, or nobody.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Control {
    /// The asking source holds control.
    Yours,
    /// Nobody holds control.
    Free,
    /// Another operator holds control.
    Taken,
}

impl Control {
    /// The protocol name.
    pub fn name(self) -> &'static str {
        match self {
            Control::Yours => "yours",
            Control::Free => "free",
            Control::Taken => "taken",
        }
    }
}

fn token_matches(given: Option<&str>, expected: &str) -> bool {
    // Constant time in the expected token's length.
    let g = given.unwrap_or("").as_bytes();
    let e = expected.as_bytes();
    let mut diff = (g.len() != e.len()) as u8;
    for (i, &b) in e.iter().enumerate() {
        diff |= b ^ g.get(i).copied().unwrap_or(0);
    }
    diff == 0
}

impl OperatorLink {
    /// A link; `live` provides the arm's pose for the clutch latch.
    pub fn new(cfg: LinkConfig, live: Option<Arc<LiveView>>) -> Self {
        let mapper = Mapper::new(cfg.mapping);
        Self {
            cfg,
            live,
            state: Mutex::new(State {
                holder: None,
                mapper,
                prev: None,
                jump_hold: false,
                counters: LinkCounters::default(),
                writer: None,
                published: 0,
                last_published: None,
                latency_log: None,
                buckets: Vec::with_capacity(MAX_RATE_IDENTITIES),
            }),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &LinkConfig {
        &self.cfg
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Give the link the core's operator slot writer. Until then accepted
    /// messages are validated and counted but go nowhere.
    pub fn attach(&self, writer: SlotWriter<'static, OperatorSample>) {
        self.lock().writer = Some(writer);
    }

    /// Record, per accepted message, the time from its arrival to its
    /// publication in the slot (for `teleop bench operator-link`).
    pub fn enable_latency_log(&self, capacity: usize) {
        self.lock().latency_log = Some(Vec::with_capacity(capacity));
    }

    /// The recorded latencies, nanoseconds (empties the log).
    pub fn take_latency_log(&self) -> Vec<u64> {
        self.lock().latency_log.as_mut().map(std::mem::take).unwrap_or_default()
    }

    /// The counters.
    pub fn counters(&self) -> LinkCounters {
        self.lock().counters
    }

    /// How many identities' rate-limit buckets the link keeps now (at most
    /// [`MAX_RATE_IDENTITIES`]).
    pub fn rate_identities(&self) -> usize {
        self.lock().buckets.len()
    }

    /// Forget `source`'s rate-limit bucket (its connection closed).
    pub fn forget(&self, source: &SourceId) {
        self.lock().buckets.retain(|b| &b.source != source);
    }

    /// Count a connection the endpoint refused at once.
    pub fn count_connection_refused(&self) {
        self.lock().counters.connections_refused += 1;
    }

    /// Count a connection the endpoint closed for silence.
    pub fn count_connection_timed_out(&self) {
        self.lock().counters.connections_timed_out += 1;
    }

    /// Take one token from `source`'s bucket at `now_ns` (a full bucket for
    /// a new identity; when [`MAX_RATE_IDENTITIES`] are kept, the least
    /// recently used one that does not hold control makes room).
    fn rate_allow(&self, st: &mut State, source: &SourceId, now_ns: u64) -> bool {
        if let Some(b) = st.buckets.iter_mut().find(|b| &b.source == source) {
            b.last_ns = now_ns;
            return b.limiter.allow(now_ns);
        }
        let bucket = Bucket {
            source: source.clone(),
            limiter: RateLimiter::new(self.cfg.max_rate_hz, self.cfg.burst),
            last_ns: now_ns,
        };
        if st.buckets.len() >= MAX_RATE_IDENTITIES {
            let holder = st.holder.as_ref().map(|(h, _)| h.clone());
            let victim = st
                .buckets
                .iter()
                .enumerate()
                .filter(|(_, b)| Some(&b.source) != holder.as_ref())
                .min_by_key(|(_, b)| b.last_ns)
                .map(|(i, _)| i);
            match victim {
                Some(i) => st.buckets[i] = bucket,
                None => return false,
            }
        } else {
            st.buckets.push(bucket);
        }
        st.buckets.iter_mut().find(|b| &b.source == source).is_some_and(|b| b.limiter.allow(now_ns))
    }

    /// Count a message the endpoint's rate limit dropped.
    pub fn count_flood(&self) {
        self.lock().counters.flood += 1;
    }

    /// Count a connection refused for a missing or wrong pairing token.
    pub fn count_unauthorized(&self) {
        self.lock().counters.unauthorized += 1;
    }

    /// Count a frame that broke the transport's protocol.
    pub fn count_malformed(&self) {
        self.lock().counters.malformed += 1;
    }

    /// Count a message the endpoint dropped as oversized before reading it.
    pub fn count_oversized(&self) {
        self.lock().counters.oversized += 1;
    }

    /// Whether `source` holds control at `now_ns`.
    pub fn control(&self, source: &SourceId, now_ns: u64) -> Control {
        let st = self.lock();
        match &st.holder {
            Some((h, last)) if now_ns.saturating_sub(*last) <= self.cfg.control_timeout_ns => {
                if h == source {
                    Control::Yours
                } else {
                    Control::Taken
                }
            }
            _ => Control::Free,
        }
    }

    /// `source` gives up control (a release message or a disconnect). True
    /// when it held it.
    pub fn release(&self, source: &SourceId) -> bool {
        let mut st = self.lock();
        if st.holder.as_ref().is_some_and(|(h, _)| h == source) {
            st.holder = None;
            st.counters.control_released += 1;
            self.withdraw(&mut st);
            true
        } else {
            false
        }
    }

    /// Publish a deadman-released copy of the last sample: the arm holds at
    /// once instead of waiting for the input timeout.
    fn withdraw(&self, st: &mut State) {
        if let (Some(w), Some(last)) = (st.writer.as_mut(), st.last_published) {
            st.published += 1;
            let now = teleop_runtime::timing::monotonic_ns();
            let sample = OperatorSample { seq: st.published, stamp_ns: now, deadman: false, clutch: false, ..last };
            w.publish(now, sample);
            st.last_published = Some(sample);
        }
    }

    /// Validate one raw message from `source` that arrived at `arrival_ns`
    /// (monotonic) and publish it. `token_required`: the endpoint is bound
    /// off loopback and its messages must carry the pairing token (the
    /// WebSocket endpoint checks it at the handshake instead and passes
    /// false). Not real-time.
    pub fn handle(
        &self,
        source: SourceId,
        bytes: &[u8],
        arrival_ns: u64,
        token_required: bool,
    ) -> Result<Published, Rejection> {
        let msg = match parse(bytes) {
            Ok(m) => m,
            Err(e) => {
                let mut st = self.lock();
                let c = &mut st.counters;
                match &e {
                    MessageError::Oversized { .. } => c.oversized += 1,
                    MessageError::Malformed(_) => c.malformed += 1,
                    MessageError::NonFinite => c.non_finite += 1,
                    MessageError::NonUnitQuaternion { .. } => c.non_unit_quaternion += 1,
                    MessageError::UnknownController(_) => c.wrong_controller += 1,
                }
                return Err(Rejection::Message(e));
            }
        };
        let source = match source {
            SourceId::Zmq(_) => SourceId::Zmq(msg.operator.clone().unwrap_or_default()),
            SourceId::Zenoh(_) => SourceId::Zenoh(msg.operator.clone().unwrap_or_default()),
            s => s,
        };
        self.handle_message(source, &msg, arrival_ns, token_required)
    }

    fn handle_message(
        &self,
        source: SourceId,
        msg: &VrMessage,
        arrival_ns: u64,
        token_required: bool,
    ) -> Result<Published, Rejection> {
        let arm_tip = self.live.as_ref().and_then(|l| l.world_t_tip());
        // Not Tracking (Idle, Hold, SafePosture, Fault): the clutch re-latches at the arm.
        let following = self.live.as_ref().map(|l| l.supervisor() == Some(1)).unwrap_or(true);
        let mut st = self.lock();
        if msg.controller != self.cfg.hand {
            st.counters.wrong_controller += 1;
            return Err(Rejection::WrongController);
        }
        if token_required {
            let ok = self.cfg.token.as_deref().is_some_and(|t| token_matches(msg.token.as_deref(), t));
            if !ok {
                st.counters.unauthorized += 1;
                return Err(Rejection::Unauthorized);
            }
        }
        // The rate limit, per identity, after the token: a flood from another
        // sender (refused, or without the token) never drains the holder's bucket.
        if !self.rate_allow(&mut st, &source, arrival_ns) {
            st.counters.flood += 1;
            return Err(Rejection::Flood);
        }
        // The single-operator rule.
        let mut granted = false;
        let holder = st.holder.clone();
        match holder {
            Some((h, last)) if h != source => {
                if arrival_ns.saturating_sub(last) > self.cfg.control_timeout_ns {
                    st.counters.control_timed_out += 1;
                    st.holder = None;
                } else {
                    st.counters.refused_operator += 1;
                    return Err(Rejection::Refused { holder: h.to_string() });
                }
            }
            Some((_, last)) if arrival_ns.saturating_sub(last) > self.cfg.control_timeout_ns => {
                // The holder itself went silent: it starts afresh.
                st.counters.control_timed_out += 1;
                st.holder = None;
            }
            _ => {}
        }
        if st.holder.is_none() {
            st.mapper.reset();
            st.prev = None;
            st.jump_hold = false;
            granted = true;
        }
        // Order.
        if let Some(p) = &st.prev {
            if msg.seq <= p.seq || msg.stamp_ns < p.stamp_ns {
                let last = p.seq;
                st.counters.out_of_order += 1;
                return Err(Rejection::OutOfOrder { seq: msg.seq, last });
            }
        }
        // Range: a wild sequence number or stamp is refused, never adopted
        // (adopted, it would make every later message out of order).
        let max_seq = match &st.prev {
            Some(p) => {
                let dt_s = arrival_ns.saturating_sub(p.arrival_ns) as f64 * 1e-9;
                let step = (self.cfg.burst + self.cfg.max_rate_hz * dt_s).ceil().max(1.0);
                MAX_SEQ.min(p.seq.saturating_add(step.min(MAX_SEQ as f64) as u64))
            }
            None => MAX_SEQ,
        };
        if msg.seq > max_seq {
            st.counters.seq_out_of_range += 1;
            return Err(Rejection::SeqOutOfRange { seq: msg.seq, max: max_seq });
        }
        if msg.stamp_ns > MAX_STAMP_NS {
            st.counters.stamp_out_of_range += 1;
            return Err(Rejection::StampOutOfRange { stamp_ns: msg.stamp_ns, drift_ns: 0, tolerance_ns: 0 });
        }
        if let Some(p) = &st.prev {
            let arrived = arrival_ns.saturating_sub(p.ref_arrival_ns);
            let drift = (msg.stamp_ns as i128 - p.ref_stamp_ns as i128) - arrived as i128;
            let tolerance_ns = STAMP_TOLERANCE_NS + (arrived as f64 * STAMP_RATE_TOLERANCE) as u64;
            if drift.unsigned_abs() > tolerance_ns as u128 {
                st.counters.stamp_out_of_range += 1;
                let drift_ns = drift.clamp(i64::MIN as i128, i64::MAX as i128) as i64;
                return Err(Rejection::StampOutOfRange { stamp_ns: msg.stamp_ns, drift_ns, tolerance_ns });
            }
        }
        // The step between consecutive messages (robot frame) against the
        // displacement budget, which accrues on the arrival clock only.
        let robot_t_controller = st.mapper.robot_t_controller(&msg.vr_t_controller);
        let cap_m = self.cfg.max_speed_m_per_s * JUMP_BURST_S;
        let cap_rad = self.cfg.max_angular_speed_rad_s * JUMP_BURST_S;
        let mut next = Prev {
            seq: msg.seq,
            stamp_ns: msg.stamp_ns,
            arrival_ns,
            robot_t_controller,
            ref_stamp_ns: msg.stamp_ns,
            ref_arrival_ns: arrival_ns,
            budget_m: cap_m,
            budget_rad: cap_rad,
        };
        if let Some(p) = &st.prev {
            let dt_arrival = arrival_ns.saturating_sub(p.arrival_ns) as f64 * 1e-9;
            let budget_m = (p.budget_m + self.cfg.max_speed_m_per_s * dt_arrival).min(cap_m);
            let budget_rad = (p.budget_rad + self.cfg.max_angular_speed_rad_s * dt_arrival).min(cap_rad);
            let step_m = (robot_t_controller.pos - p.robot_t_controller.pos).norm();
            let dr = robot_t_controller.rot * p.robot_t_controller.rot.transpose();
            let step_rad = rt_core::math::so3_log(&dr).norm();
            next.ref_stamp_ns = p.ref_stamp_ns;
            next.ref_arrival_ns = p.ref_arrival_ns;
            if step_m > budget_m || step_rad > budget_rad {
                let dt = dt_arrival.max(1e-6);
                st.counters.jump += 1;
                st.jump_hold = true;
                // The unspent budget stays; the new pose is the reference.
                next.budget_m = budget_m;
                next.budget_rad = budget_rad;
                st.prev = Some(next);
                st.holder = Some((source, arrival_ns));
                self.withdraw(&mut st);
                return Err(Rejection::Jump {
                    speed_m_per_s: step_m / dt,
                    angular_rad_s: step_rad / dt,
                    step_m,
                    budget_m,
                    step_rad,
                    budget_rad,
                });
            }
            next.budget_m = budget_m - step_m;
            next.budget_rad = budget_rad - step_rad;
        }
        st.prev = Some(next);
        st.holder = Some((source, arrival_ns));
        if granted {
            st.counters.control_granted += 1;
        }
        if st.jump_hold && !msg.buttons.deadman {
            st.jump_hold = false;
        }
        let b = msg.buttons;
        // After a jump the operator must release the deadman before the arm follows again.
        let deadman = b.deadman && !st.jump_hold;
        let mapped = st.mapper.map(&msg.vr_t_controller, deadman, b.clutch, b.gripper, arm_tip.as_ref(), !following);
        let Some(target) = mapped.world_t_ee else {
            st.counters.not_ready += 1;
            return Err(Rejection::NotReady);
        };
        let p = [target.pos.x, target.pos.y, target.pos.z];
        if (0..3).any(|i| p[i] < self.cfg.workspace_min_m[i] || p[i] > self.cfg.workspace_max_m[i]) {
            st.counters.outside_workspace += 1;
            return Err(Rejection::OutsideWorkspace { position_m: p });
        }
        st.published += 1;
        let sample = OperatorSample {
            seq: st.published,
            stamp_ns: arrival_ns,
            // Engaged only when the mapping could latch (clutch mode).
            deadman: deadman && (mapped.engaged || b.clutch),
            clutch: b.clutch,
            gripper: mapped.gripper_closed,
            position: p,
            quaternion_xyzw: target.quaternion_xyzw(),
        };
        if let Some(w) = st.writer.as_mut() {
            w.publish(arrival_ns, sample);
        }
        st.last_published = Some(sample);
        if let Some(log) = st.latency_log.as_mut() {
            // Arrival -> published (visible to the core's next read).
            log.push(teleop_runtime::timing::monotonic_ns().saturating_sub(arrival_ns));
        }
        st.counters.accepted += 1;
        Ok(Published { sample, granted })
    }
}

impl teleop_runtime::AttachOperator for OperatorLink {
    fn attach(&self, writer: SlotWriter<'static, OperatorSample>) {
        OperatorLink::attach(self, writer);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::MappingMode;
    use crate::message::{to_json, Buttons};

    const HELD: Buttons = Buttons { deadman: true, clutch: false, gripper: false };
    const MS: u64 = 1_000_000;
    /// Our arrival clock starts here (any monotonic value).
    const T0: u64 = 1_000_000_000_000;

    fn absolute() -> OperatorLink {
        let cfg = LinkConfig {
            mapping: MappingConfig { mode: MappingMode::Absolute, ..Default::default() },
            ..Default::default()
        };
        OperatorLink::new(cfg, None)
    }

    fn send(
        l: &OperatorLink,
        who: &str,
        seq: u64,
        stamp_ns: u64,
        x: f64,
        arrival_ns: u64,
    ) -> Result<Published, Rejection> {
        let mut m: serde_json::Value =
            serde_json::from_str(&to_json(seq, stamp_ns, [x, 0.0, 0.4], [0.0, 0.0, 0.0, 1.0], HELD)).unwrap();
        m["operator"] = serde_json::Value::from(who);
        l.handle(SourceId::Zmq(String::new()), m.to_string().as_bytes(), arrival_ns, false)
    }

    #[test]
    fn stamp_walking_cannot_pass_the_pose_jump_check() {
        // The sender's stamps advance 0.9 s per message (inside the stamp
        // tolerance), its messages arrive 11 ms apart, each 0.5 m further:
        // 0.55 m/s by the stamps, 45 m/s by the arrival clock.
        let l = absolute();
        assert!(send(&l, "a", 1, 0, -0.3, T0).is_ok());
        let r = send(&l, "a", 2, 900 * MS, 0.2, T0 + 11 * MS);
        match r {
            Err(Rejection::Jump { step_m, budget_m, .. }) => {
                assert!((step_m - 0.5).abs() < 1e-9);
                assert!(budget_m <= 3.0 * JUMP_BURST_S + 1e-12, "{budget_m}");
            }
            other => panic!("a 0.5 m step in 11 ms passed: {other:?}"),
        }
        assert_eq!(l.counters().jump, 1);
        // Many small steps cannot add up past the budget either: 20 mm each
        // 1 ms (20 m/s on arrival) is a jump within the burst.
        let l = absolute();
        let mut first_jump = None;
        for i in 0..40u64 {
            if let Err(Rejection::Jump { .. }) = send(&l, "a", i + 1, i * 20 * MS, -0.4 + 0.02 * i as f64, T0 + i * MS)
            {
                first_jump.get_or_insert(i);
            }
        }
        // Budget 0.15 m + 3 mm/ms refill against 20 mm/ms: jump at about step 9.
        assert!(matches!(first_jump, Some(5..=12)), "{first_jump:?}");
    }

    #[test]
    fn arrival_bunching_does_not_make_an_honest_sender_jump() {
        // An honest 90 Hz sender moving at 1 m/s (the limit is 3 m/s), its
        // messages bunched by the network: every other one 11 ms late (it
        // arrives 50 us before the next), and a 120 ms stall after which 11
        // messages arrive 50 us apart.
        let l = absolute();
        let period_ns = 1_000_000_000 / 90;
        let mut jumps = 0;
        for i in 0..360u64 {
            let t = i * period_ns;
            // 1 m/s back and forth across 1 m.
            let ph = (t as f64 * 1e-9) % 2.0;
            let x = -0.5 + if ph < 1.0 { ph } else { 2.0 - ph };
            let sent = T0 + t;
            let arrival = if (200..211).contains(&i) {
                T0 + 211 * period_ns + (i - 200) * 50_000 // the stall: all at once
            } else if i % 2 == 1 {
                sent + period_ns - 50_000 // late: just before the next
            } else {
                sent
            };
            match send(&l, "a", i + 1, t, x, arrival) {
                Ok(_) => {}
                Err(Rejection::Jump { .. }) => jumps += 1,
                Err(e) => panic!("message {i}: {e}"),
            }
        }
        assert_eq!(jumps, 0);
        assert_eq!(l.counters().accepted, 360);
    }

    #[test]
    fn a_huge_sequence_number_is_refused_not_adopted() {
        let l = absolute();
        assert!(send(&l, "a", 1, 0, 0.3, T0).is_ok());
        for (k, wild) in [u64::MAX, MAX_SEQ + 1, 1_000_000].into_iter().enumerate() {
            let r = send(&l, "a", wild, (k as u64 + 1) * MS, 0.3, T0 + (k as u64 + 1) * MS);
            assert!(matches!(r, Err(Rejection::SeqOutOfRange { .. })), "{wild}: {r:?}");
            assert!(r.unwrap_err().to_string().contains("seq"));
        }
        // The next honest message is accepted: nothing was adopted.
        assert!(send(&l, "a", 2, 11 * MS, 0.3, T0 + 11 * MS).is_ok());
        // A gap the sender's rate could make is fine (burst + rate x time).
        assert!(send(&l, "a", 2 + 100, 22 * MS, 0.3, T0 + 22 * MS).is_ok());
        let c = l.counters();
        assert_eq!((c.seq_out_of_range, c.out_of_order, c.accepted), (3, 0, 3), "{c:?}");
        // Nor as the first message of a control.
        let l = absolute();
        assert!(matches!(send(&l, "a", u64::MAX, 0, 0.3, T0), Err(Rejection::SeqOutOfRange { .. })));
    }

    #[test]
    fn a_far_future_stamp_is_refused_not_adopted() {
        let l = absolute();
        assert!(send(&l, "a", 1, 5 * MS, 0.3, T0).is_ok());
        // 2^64 - 1, beyond MAX_STAMP_NS, and 10 s ahead of our clock.
        for (k, wild) in [u64::MAX, MAX_STAMP_NS + 1, 5 * MS + 10_000 * MS].into_iter().enumerate() {
            let r = send(&l, "a", 2 + k as u64, wild, 0.3, T0 + (k as u64 + 1) * MS);
            assert!(matches!(r, Err(Rejection::StampOutOfRange { .. })), "{wild}: {r:?}");
            assert!(r.unwrap_err().to_string().contains("stamp_ns"));
        }
        // The next honest messages are accepted (11 ms, no Hold).
        for i in 0..50u64 {
            let r = send(&l, "a", 10 + i, 5 * MS + 11 * MS * (i + 1), 0.3, T0 + 11 * MS * (i + 1));
            assert!(r.is_ok(), "{i}: {r:?}");
        }
        // A sender clock at half our rate falls behind by more than the
        // tolerance (1 s + 1 %) after about 2.1 s of arrival time.
        let (s0, a0) = (5 * MS + 11 * MS * 50, T0 + 11 * MS * 50);
        let mut refused_at = None;
        for i in 1..400u64 {
            match send(&l, "a", 100 + i, s0 + 11 * MS / 2 * i, 0.3, a0 + 11 * MS * i) {
                Ok(_) => {}
                Err(Rejection::StampOutOfRange { drift_ns, .. }) => {
                    assert!(drift_ns < 0);
                    refused_at = Some(i);
                    break;
                }
                Err(e) => panic!("{i}: {e}"),
            }
        }
        assert!(matches!(refused_at, Some(180..=200)), "{refused_at:?}");
        let c = l.counters();
        assert_eq!((c.stamp_out_of_range, c.out_of_order, c.jump), (4, 0, 0), "{c:?}");
    }

    #[test]
    fn senders_with_their_own_epoch_and_clock_rate_are_accepted() {
        // Unix-epoch nanoseconds, performance.now() since page load, and a
        // clock 100 ppm fast over 10 minutes of 90 Hz messages.
        for (epoch, ppm) in [(1_750_000_000_000_000_000u64, 0.0), (81_234_567_890, -100.0), (0, 100.0)] {
            let l = absolute();
            let period_ns = 1_000_000_000 / 90;
            for i in 0..54_000u64 {
                let t = i * period_ns;
                let stamp = epoch + (t as f64 * (1.0 + ppm * 1e-6)) as u64;
                let r = send(&l, "a", i + 1, stamp, 0.3, T0 + t);
                assert!(r.is_ok(), "epoch {epoch}, {ppm} ppm, message {i}: {r:?}");
            }
        }
    }

    #[test]
    fn a_refused_flood_does_not_drain_the_holders_rate_limit() {
        // Alice holds control at 90 Hz; Mallory floods 20 000 valid messages
        // per second under another name (refused), and 200 invented names.
        let l = absolute();
        let mut accepted = 0;
        let mut mallory_seq = 0;
        for i in 0..180u64 {
            let now = T0 + i * 11 * MS;
            accepted += send(&l, "alice", i + 1, i * 11 * MS, 0.3, now).is_ok() as u32;
            for k in 1..=220u64 {
                mallory_seq += 1;
                let who = if k <= 20 { "mallory".to_string() } else { format!("m{}", mallory_seq % 200) };
                let _ = send(&l, &who, mallory_seq, now, 0.3, now + k * 50_000);
            }
        }
        assert_eq!(accepted, 180, "{:?}", l.counters());
        let c = l.counters();
        // Mallory's messages are refused (or flooded: the invented names
        // evict its bucket, which only resets its own limit).
        assert_eq!(c.refused_operator + c.flood, 180 * 220, "{c:?}");
        assert!(l.rate_identities() <= MAX_RATE_IDENTITIES, "{}", l.rate_identities());
    }

    #[test]
    fn an_unauthenticated_flood_costs_the_holder_nothing() {
        let cfg = LinkConfig {
            mapping: MappingConfig { mode: MappingMode::Absolute, ..Default::default() },
            token: Some("a-long-pairing-token-0123".into()),
            ..Default::default()
        };
        let l = OperatorLink::new(cfg, None);
        let msg = |seq: u64, token: &str, now: u64| {
            let mut m: serde_json::Value =
                serde_json::from_str(&to_json(seq, now - T0, [0.3, 0.0, 0.4], [0.0, 0.0, 0.0, 1.0], HELD)).unwrap();
            if !token.is_empty() {
                m["token"] = serde_json::Value::from(token);
            }
            m.to_string()
        };
        let mut accepted = 0;
        for i in 0..180u64 {
            let now = T0 + i * 11 * MS;
            // No token, the same (empty) operator name as the holder.
            for k in 0..200u64 {
                let _ = l.handle(
                    SourceId::Zmq(String::new()),
                    msg(i * 1000 + k, "", now).as_bytes(),
                    now + k * 50_000,
                    true,
                );
            }
            let m = msg(i + 1, "a-long-pairing-token-0123", now + 11 * MS / 2);
            accepted += l.handle(SourceId::Zmq(String::new()), m.as_bytes(), now + 11 * MS / 2, true).is_ok() as u32;
        }
        let c = l.counters();
        assert_eq!(accepted, 180, "{c:?}");
        assert_eq!((c.unauthorized, c.flood), (36_000, 0), "{c:?}");
    }
}
