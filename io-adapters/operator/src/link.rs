//! The operator link: every message from every endpoint (ZMQ, WebSocket)
//! goes through [`OperatorLink::handle`], which validates it, applies the
//! single-operator rule, maps it to a target and publishes it into the
//! core's operator slot. Nothing invalid reaches the slot; every rejection
//! is counted by kind.
//!
//! Order of checks: size -> parse -> finite -> unit quaternion ->
//! controller -> pairing token -> single operator -> sequence/stamp order ->
//! speed (jump) -> mapping -> workspace -> publish.
//!
//! Not real-time: the endpoints' threads call it; a mutex serialises them.
//! The core reads the slot wait-free and never waits on this mutex.

use super::live::LiveView;
use super::mapping::{Mapper, MappingConfig};
use super::message::{parse, Hand, MessageError, VrMessage};
use rt_core::control_core::OperatorSample;
use rt_core::slot::SlotWriter;
use std::sync::{Arc, Mutex};

/// Who sent a message.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum SourceId {
    /// A ZMQ publisher, told apart by the message's optional `operator` field.
    Zmq(String),
    /// A WebSocket connection, by connection number.
    WebSocket(u64),
}

impl std::fmt::Display for SourceId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SourceId::Zmq(n) if n.is_empty() => write!(f, "zmq"),
            SourceId::Zmq(n) => write!(f, "zmq:{n}"),
            SourceId::WebSocket(c) => write!(f, "websocket#{c}"),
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
    /// Largest controller speed between two messages, m/s (robot frame).
    pub max_speed_m_per_s: f64,
    /// Largest controller angular speed between two messages, rad/s.
    pub max_angular_speed_rad_s: f64,
    /// Target workspace, robot base frame: lower corner, metres.
    pub workspace_min_m: [f64; 3],
    /// Target workspace: upper corner, metres.
    pub workspace_max_m: [f64; 3],
    /// Messages per second one endpoint connection may send (sustained).
    pub max_rate_hz: f64,
    /// Messages one connection may send in a burst above the rate.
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
    /// Faster than the configured speed: the link holds the arm until the
    /// deadman is released.
    Jump {
        /// Speed found, m/s.
        speed_m_per_s: f64,
        /// Angular speed found, rad/s.
        angular_rad_s: f64,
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
            Rejection::Jump { speed_m_per_s, angular_rad_s } => {
                write!(
                    f,
                    "pose: jump of {speed_m_per_s:.2} m/s, {angular_rad_s:.2} rad/s; release the deadman to resume"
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
        // Speed between consecutive messages (robot frame).
        let robot_t_controller = st.mapper.robot_t_controller(&msg.vr_t_controller);
        if let Some(p) = &st.prev {
            let dt_sender = msg.stamp_ns.saturating_sub(p.stamp_ns) as f64 * 1e-9;
            let dt_arrival = arrival_ns.saturating_sub(p.arrival_ns) as f64 * 1e-9;
            let dt = dt_sender.max(dt_arrival).max(1e-4);
            let speed = (robot_t_controller.pos - p.robot_t_controller.pos).norm() / dt;
            let dr = robot_t_controller.rot * p.robot_t_controller.rot.transpose();
            let angular = rt_core::math::so3_log(&dr).norm() / dt;
            if speed > self.cfg.max_speed_m_per_s || angular > self.cfg.max_angular_speed_rad_s {
                st.counters.jump += 1;
                st.jump_hold = true;
                st.prev = Some(Prev { seq: msg.seq, stamp_ns: msg.stamp_ns, arrival_ns, robot_t_controller });
                st.holder = Some((source, arrival_ns));
                self.withdraw(&mut st);
                return Err(Rejection::Jump { speed_m_per_s: speed, angular_rad_s: angular });
            }
        }
        st.prev = Some(Prev { seq: msg.seq, stamp_ns: msg.stamp_ns, arrival_ns, robot_t_controller });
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
