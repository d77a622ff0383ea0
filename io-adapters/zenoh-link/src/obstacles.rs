//! Obstacle buffers over Zenoh: the perception process publishes
//! (`ObstaclePublisher`), the controller subscribes and fills its obstacle
//! slot (`ObstacleSubscriber`), exactly as the in-process pipeline does, so
//! the supervisor's stale-obstacle rules (SUP-04a/b) apply unchanged when
//! the link drops. Not real-time.
//!
//! # Stamps across hosts
//!
//! A message's `stamp_unix_ns` is the capture time on the publisher's wall
//! clock. The controller's slot needs a stamp on its own monotonic clock,
//! never later than the message's arrival (the supervisor measures the age
//! of obstacle data from it, and a stamp in the future would read as fresh
//! for ever). [`StampClock`] says how it is mapped:
//!
//! - `Synchronized` (the default): the hosts' wall clocks agree (one host, or
//!   PTP / chrony across hosts). The age is `now_unix - stamp_unix_ns`, the
//!   slot stamp is `arrival - age`, so perception's own latency counts
//!   toward SUP-04a/b. A stamp more than `max_ahead_ns` in the future is
//!   refused (`future_stamp`): that sender's clock is wrong, and its data
//!   cannot be dated. A stamp far in the past makes the data stale at once.
//! - `Receipt`: the offset is unknown. Each message is stamped at its
//!   arrival; the stale rules then catch a lost link or a stopped
//!   perception process, but not a slow one. Use it only where the clocks
//!   cannot be synchronized, and say so in the cell's safety case.

use crate::codec::{decode_obstacles, encode_obstacles, DecodeError};
use crate::{unix_now_ns, ZenohConfig};
use rt_core::executor::monotonic_ns;
use rt_core::obstacles::ObstacleBuffer;
use rt_core::slot::SlotWriter;
use std::sync::{Arc, Mutex};
use teleop_runtime::AttachObstacles;
use zenoh::Wait;

/// How message stamps are mapped onto the controller's clock (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StampClock {
    /// Wall clocks synchronized; stamps more than `max_ahead_ns` ahead are refused.
    Synchronized {
        /// Largest accepted lead of a stamp over the controller's wall clock, ns.
        max_ahead_ns: u64,
    },
    /// Offset unknown: stamped at arrival.
    Receipt,
}

/// The default lead a synchronized stamp may have (clock error), ns: 5 ms,
/// far above PTP's or chrony's error on a LAN and far below SUP-04a's 150 ms.
pub const DEFAULT_MAX_AHEAD_NS: u64 = 5_000_000;

impl Default for StampClock {
    fn default() -> Self {
        StampClock::Synchronized { max_ahead_ns: DEFAULT_MAX_AHEAD_NS }
    }
}

/// What the subscriber did with the messages it got.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ObstacleLinkCounters {
    /// Messages received.
    pub received: u64,
    /// Messages written into the obstacle slot.
    pub accepted: u64,
    /// Not JSON or a field missing (or larger than the payload limit).
    pub malformed: u64,
    /// Another schema or version.
    pub schema: u64,
    /// Obstacles that failed validation (non-finite, another frame, too many).
    pub invalid: u64,
    /// For another robot.
    pub foreign_robot: u64,
    /// A sequence number not above the publisher's last one (late or repeated).
    pub out_of_order: u64,
    /// A stamp further ahead of this host's wall clock than allowed.
    pub future_stamp: u64,
    /// A new publisher run (a restarted perception process) was accepted.
    pub publisher_changes: u64,
}

/// What became of one message.
#[derive(Clone, Debug, PartialEq)]
pub enum Intake {
    /// Written into the slot with this local sequence number and stamp.
    Accepted {
        /// The slot's sequence number.
        seq: u64,
        /// The slot's stamp, controller clock, ns.
        stamp_ns: u64,
    },
    /// Refused; the reason (also counted).
    Refused(String),
}

struct Inner {
    writer: Option<SlotWriter<'static, ObstacleBuffer>>,
    to_telemetry: Option<crossbeam_channel::Sender<ObstacleBuffer>>,
    last: Option<(u64, u64)>,
    seq: u64,
    counters: ObstacleLinkCounters,
    latency_log: Option<Vec<(u64, u64)>>,
}

/// The controller's side: validates each message, maps its stamp
/// ([`StampClock`]) and writes it into the obstacle slot. Not real-time.
pub struct ObstacleIntake {
    robot_id: String,
    clock: StampClock,
    inner: Mutex<Inner>,
}

impl ObstacleIntake {
    /// An intake for `robot_id`'s obstacles.
    pub fn new(robot_id: &str, clock: StampClock) -> Self {
        Self {
            robot_id: robot_id.to_string(),
            clock,
            inner: Mutex::new(Inner {
                writer: None,
                to_telemetry: None,
                last: None,
                seq: 0,
                counters: ObstacleLinkCounters::default(),
                latency_log: None,
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The counters so far.
    pub fn counters(&self) -> ObstacleLinkCounters {
        self.lock().counters
    }

    /// Keep (publisher seq, monotonic ns after the slot write) of each
    /// accepted message, up to `capacity` (for `teleop bench zenoh`).
    pub fn enable_latency_log(&self, capacity: usize) {
        self.lock().latency_log = Some(Vec::with_capacity(capacity));
    }

    /// Take the latency log.
    pub fn take_latency_log(&self) -> Vec<(u64, u64)> {
        self.lock().latency_log.take().unwrap_or_default()
    }

    /// Handle one payload that arrived at `arrival_ns` (monotonic) when this
    /// host's wall clock read `now_unix_ns`.
    pub fn handle(&self, bytes: &[u8], arrival_ns: u64, now_unix_ns: u64) -> Intake {
        let mut st = self.lock();
        st.counters.received += 1;
        let m = match decode_obstacles(bytes) {
            Ok(m) => m,
            Err(e) => {
                match e {
                    DecodeError::Oversized(_) | DecodeError::Malformed(_) => st.counters.malformed += 1,
                    DecodeError::Schema(_) => st.counters.schema += 1,
                    DecodeError::Invalid(_) => st.counters.invalid += 1,
                }
                return Intake::Refused(e.to_string());
            }
        };
        if m.robot_id != self.robot_id {
            st.counters.foreign_robot += 1;
            return Intake::Refused(format!("robot_id: \"{}\" is not this robot (\"{}\")", m.robot_id, self.robot_id));
        }
        let stamp_ns = match self.clock {
            StampClock::Receipt => arrival_ns,
            StampClock::Synchronized { max_ahead_ns } => {
                let ahead = m.stamp_unix_ns.saturating_sub(now_unix_ns);
                if ahead > max_ahead_ns {
                    st.counters.future_stamp += 1;
                    return Intake::Refused(format!(
                        "stamp_unix_ns: {} ms ahead of this host's clock (at most {} ms)",
                        ahead as f64 / 1e6,
                        max_ahead_ns as f64 / 1e6
                    ));
                }
                let age = now_unix_ns.saturating_sub(m.stamp_unix_ns);
                arrival_ns.saturating_sub(age)
            }
        }
        .max(1);
        match st.last {
            Some((p, s)) if p == m.publisher && m.seq <= s => {
                st.counters.out_of_order += 1;
                return Intake::Refused(format!("seq: {} after {s} from the same publisher", m.seq));
            }
            Some((p, _)) if p != m.publisher => st.counters.publisher_changes += 1,
            _ => {}
        }
        st.last = Some((m.publisher, m.seq));
        st.seq += 1;
        let mut b = m.buffer;
        b.seq = st.seq;
        b.stamp_ns = stamp_ns;
        if let Some(tx) = &st.to_telemetry {
            // Recorded before any cycle can see it (as the in-process path).
            let _ = tx.send(b);
        }
        if let Some(w) = st.writer.as_mut() {
            w.write_in_place(arrival_ns, |slot| *slot = b);
        }
        st.counters.accepted += 1;
        let seq = st.seq;
        if let Some(log) = st.latency_log.as_mut() {
            if log.len() < log.capacity() {
                log.push((m.seq, monotonic_ns()));
            }
        }
        Intake::Accepted { seq, stamp_ns }
    }
}

/// The Zenoh subscriber on `teleop/<robot_id>/obstacles` feeding an
/// [`ObstacleIntake`]: the session's obstacle source
/// (`[perception] source = "zenoh"`). Not real-time.
pub struct ObstacleSubscriber {
    session: zenoh::Session,
    key: String,
    intake: Arc<ObstacleIntake>,
    subscriber: Mutex<Option<zenoh::pubsub::Subscriber<()>>>,
}

impl ObstacleSubscriber {
    /// Open a session from `cfg` (it stays open while this lives). The
    /// subscription starts at [`AttachObstacles::attach`].
    pub fn open(cfg: &ZenohConfig, clock: StampClock) -> Result<Self, String> {
        let session = cfg.open()?;
        Ok(Self::with_session(session, cfg, clock))
    }

    /// On an open session.
    pub fn with_session(session: zenoh::Session, cfg: &ZenohConfig, clock: StampClock) -> Self {
        Self {
            session,
            key: cfg.key("obstacles"),
            intake: Arc::new(ObstacleIntake::new(&cfg.robot_id, clock)),
            subscriber: Mutex::new(None),
        }
    }

    /// The intake (its counters, its latency log).
    pub fn intake(&self) -> &Arc<ObstacleIntake> {
        &self.intake
    }

    /// The session (to share it with the other links of this process).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }
}

impl AttachObstacles for ObstacleSubscriber {
    fn attach(
        &self,
        writer: SlotWriter<'static, ObstacleBuffer>,
        to_telemetry: crossbeam_channel::Sender<ObstacleBuffer>,
    ) {
        {
            let mut st = self.intake.lock();
            st.writer = Some(writer);
            st.to_telemetry = Some(to_telemetry);
        }
        let intake = self.intake.clone();
        let sub = self
            .session
            .declare_subscriber(self.key.clone())
            .callback(move |sample: zenoh::sample::Sample| {
                let (arrival, now_unix) = (monotonic_ns(), unix_now_ns());
                let bytes = sample.payload().to_bytes();
                if let Intake::Refused(why) = intake.handle(&bytes, arrival, now_unix) {
                    // Rate-limited to the first few: a hostile peer cannot flood the log.
                    let c = intake.counters();
                    if c.received - c.accepted <= 5 {
                        eprintln!("teleop: zenoh obstacles: refused: {why}");
                    }
                }
            })
            .wait();
        match sub {
            Ok(s) => *self.subscriber.lock().unwrap_or_else(|p| p.into_inner()) = Some(s),
            // No subscription: no obstacles arrive, and SUP-04a/b hold the arm.
            Err(e) => eprintln!("teleop: zenoh obstacles: cannot subscribe to {}: {e}", self.key),
        }
    }
}

/// The perception process's side: publishes each buffer on
/// `teleop/<robot_id>/obstacles`, newest wins (a message the network cannot
/// take now is dropped, not queued). Not real-time.
pub struct ObstaclePublisher {
    publisher: zenoh::pubsub::Publisher<'static>,
    robot_id: String,
    run: u64,
    seq: u64,
}

impl ObstaclePublisher {
    /// Declare the publisher on `session` for `cfg.robot_id`.
    pub fn new(session: &zenoh::Session, cfg: &ZenohConfig) -> Result<Self, String> {
        let publisher = session
            .declare_publisher(cfg.key("obstacles"))
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .priority(zenoh::qos::Priority::InteractiveHigh)
            .express(true)
            .wait()
            .map_err(|e| format!("zenoh: cannot declare the obstacle publisher: {e}"))?;
        // One run from the next: wall clock and process id.
        let run = unix_now_ns() ^ ((std::process::id() as u64) << 40);
        Ok(Self { publisher, robot_id: cfg.robot_id.clone(), run, seq: 0 })
    }

    /// Publish `buf` captured at `stamp_unix_ns`; returns its sequence number.
    pub fn publish(&mut self, buf: &ObstacleBuffer, stamp_unix_ns: u64) -> Result<u64, String> {
        self.seq += 1;
        let bytes = encode_obstacles(&self.robot_id, self.run, self.seq, stamp_unix_ns, buf);
        self.publisher.put(bytes).wait().map_err(|e| format!("zenoh: publish: {e}"))?;
        Ok(self.seq)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt_core::geometry::{Primitive, Sphere};
    use rt_core::math::Vec3;
    use rt_core::obstacles::Obstacle;
    use rt_core::slot::Slot;

    fn payload(robot: &str, run: u64, seq: u64, stamp: u64) -> Vec<u8> {
        let mut b = ObstacleBuffer::new();
        let s = Primitive::Sphere(Sphere { center: Vec3::new(0.4, 0.1, 0.3), radius: 0.05 });
        b.push(Obstacle { id: 1, primitive: s, velocity: Vec3::zeros() }).unwrap();
        encode_obstacles(robot, run, seq, stamp, &b)
    }

    #[test]
    fn stamps_map_onto_the_controller_clock_and_a_lying_clock_is_refused() {
        let slot: &'static Slot<ObstacleBuffer> = Box::leak(Box::new(Slot::new(ObstacleBuffer::new())));
        let mut reader = slot.reader().unwrap();
        let intake = ObstacleIntake::new("r1", StampClock::default());
        let (tx, rx) = crossbeam_channel::unbounded();
        {
            let mut st = intake.lock();
            st.writer = slot.writer();
            st.to_telemetry = Some(tx);
        }
        let unix = 1_800_000_000_000_000_000u64;
        let arrival = 50_000_000_000u64;
        // 20 ms old at arrival: the slot's stamp is 20 ms before arrival.
        let r = intake.handle(&payload("r1", 7, 1, unix - 20_000_000), arrival, unix);
        assert_eq!(r, Intake::Accepted { seq: 1, stamp_ns: arrival - 20_000_000 });
        let b = reader.latest().0.value;
        assert_eq!((b.seq, b.stamp_ns, b.len()), (1, arrival - 20_000_000, 1));
        assert_eq!(rx.try_recv().unwrap().seq, 1, "recorded before the slot");
        // A clock that lies ahead by 1 s: refused, the slot keeps the old data (which then ages).
        let r = intake.handle(&payload("r1", 7, 2, unix + 1_000_000_000), arrival + 1, unix);
        assert!(matches!(r, Intake::Refused(ref m) if m.starts_with("stamp_unix_ns: 1000 ms ahead")), "{r:?}");
        assert_eq!(reader.latest().0.value.seq, 1);
        // Within the allowed lead (2 ms): dated at its arrival, never later.
        let r = intake.handle(&payload("r1", 7, 3, unix + 2_000_000), arrival + 2, unix);
        assert_eq!(r, Intake::Accepted { seq: 2, stamp_ns: arrival + 2 });
        // A clock that lies behind by an hour: accepted but already stale (stamp 1).
        let r = intake.handle(&payload("r1", 7, 4, unix - 3_600_000_000_000), arrival + 3, unix);
        assert_eq!(r, Intake::Accepted { seq: 3, stamp_ns: 1 });
        // Late and repeated messages of the same run are dropped; a new run is taken.
        assert!(matches!(intake.handle(&payload("r1", 7, 4, unix), arrival + 4, unix), Intake::Refused(_)));
        assert!(matches!(intake.handle(&payload("r1", 7, 2, unix), arrival + 5, unix), Intake::Refused(_)));
        assert!(matches!(
            intake.handle(&payload("r1", 8, 1, unix), arrival + 6, unix),
            Intake::Accepted { seq: 4, .. }
        ));
        // Another robot's obstacles and garbage never reach the slot.
        assert!(matches!(intake.handle(&payload("r2", 8, 2, unix), arrival + 7, unix), Intake::Refused(_)));
        assert!(matches!(intake.handle(b"{\"schema\":1}", arrival + 8, unix), Intake::Refused(_)));
        assert_eq!(reader.latest().0.value.seq, 4);
        let c = intake.counters();
        assert_eq!(
            (c.received, c.accepted, c.future_stamp, c.out_of_order, c.publisher_changes, c.foreign_robot, c.schema),
            (9, 4, 1, 2, 1, 1, 1)
        );
    }

    #[test]
    fn receipt_clock_stamps_at_arrival() {
        let intake = ObstacleIntake::new("r1", StampClock::Receipt);
        let r = intake.handle(&payload("r1", 1, 1, 5), 123_456, 1_800_000_000_000_000_000);
        assert_eq!(r, Intake::Accepted { seq: 1, stamp_ns: 123_456 });
    }
}
