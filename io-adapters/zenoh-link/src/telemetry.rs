//! Telemetry out over Zenoh, from the recorder's side of the telemetry
//! queue (the runtime's telemetry thread), never from the control thread:
//! `teleop/<robot_id>/state` (robot state, command, target, supervisor) at
//! a configurable rate, and `teleop/<robot_id>/scene` (each obstacle buffer
//! the core is given). A live view, not required: a publish that fails is
//! counted and the session goes on. Not real-time.

use crate::codec::{encode_obstacles, encode_state};
use crate::{unix_now_ns, ZenohConfig};
use rt_core::model::JointVector;
use rt_core::obstacles::ObstacleBuffer;
use rt_core::telemetry::CycleRecord;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use teleop_runtime::TelemetrySink;
use zenoh::Wait;

/// The default state rate, Hz.
pub const DEFAULT_STATE_HZ: f64 = 100.0;

/// What the telemetry publisher sent.
#[derive(Debug, Default)]
pub struct TelemetryCounters {
    /// State messages published.
    pub states: AtomicU64,
    /// Scene (obstacle) messages published.
    pub scenes: AtomicU64,
    /// Publishes that failed.
    pub errors: AtomicU64,
}

/// The Zenoh telemetry sink. Not real-time (runs on the telemetry thread).
pub struct ZenohTelemetry {
    session: zenoh::Session,
    cfg: ZenohConfig,
    dof: usize,
    period_ns: u64,
    state: Option<zenoh::pubsub::Publisher<'static>>,
    scene: Option<zenoh::pubsub::Publisher<'static>>,
    first_ns: Option<u64>,
    last_ns: Option<u64>,
    run: u64,
    counters: Arc<TelemetryCounters>,
}

impl ZenohTelemetry {
    /// A sink publishing `dof`-joint states at `state_hz` on `session`.
    pub fn new(session: zenoh::Session, cfg: &ZenohConfig, dof: usize, state_hz: f64) -> Result<Self, String> {
        if !(state_hz.is_finite() && state_hz > 0.0 && state_hz <= 1000.0) {
            return Err(format!("telemetry_hz: {state_hz} (expected 0 < hz <= 1000)"));
        }
        Ok(Self {
            session,
            cfg: cfg.clone(),
            dof,
            period_ns: (1e9 / state_hz) as u64,
            state: None,
            scene: None,
            first_ns: None,
            last_ns: None,
            run: unix_now_ns() ^ ((std::process::id() as u64) << 40),
            counters: Arc::new(TelemetryCounters::default()),
        })
    }

    /// The counters (shared: readable while the session runs).
    pub fn counters(&self) -> Arc<TelemetryCounters> {
        self.counters.clone()
    }

    fn put(&self, publisher: &Option<zenoh::pubsub::Publisher<'static>>, bytes: Vec<u8>, ok: &AtomicU64) {
        match publisher.as_ref().map(|p| p.put(bytes).wait()) {
            Some(Ok(())) => ok.fetch_add(1, Ordering::Relaxed),
            _ => self.counters.errors.fetch_add(1, Ordering::Relaxed),
        };
    }
}

impl TelemetrySink for ZenohTelemetry {
    fn start(&mut self, _q_start: &JointVector) -> Result<(), String> {
        let declare = |topic: &str| {
            self.session
                .declare_publisher(self.cfg.key(topic))
                .congestion_control(zenoh::qos::CongestionControl::Drop)
                .wait()
                .map_err(|e| format!("zenoh telemetry: cannot declare {}: {e}", self.cfg.key(topic)))
        };
        self.state = Some(declare("state")?);
        self.scene = Some(declare("scene")?);
        Ok(())
    }

    fn required(&self) -> bool {
        false
    }

    fn obstacles(&mut self, buffer: &ObstacleBuffer) -> Result<(), String> {
        let bytes = encode_obstacles(&self.cfg.robot_id, self.run, buffer.seq, unix_now_ns(), buffer);
        self.put(&self.scene, bytes, &self.counters.scenes);
        Ok(())
    }

    fn cycle(&mut self, r: &CycleRecord) -> Result<(), String> {
        let first = *self.first_ns.get_or_insert(r.now_ns);
        if self.last_ns.is_some_and(|l| r.now_ns.saturating_sub(l) < self.period_ns) {
            return Ok(());
        }
        self.last_ns = Some(r.now_ns);
        let t_s = r.now_ns.saturating_sub(first) as f64 * 1e-9;
        let bytes = encode_state(&self.cfg.robot_id, self.dof, t_s, unix_now_ns(), r);
        self.put(&self.state, bytes, &self.counters.states);
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<u64, String> {
        Ok(self.counters.states.load(Ordering::Relaxed) + self.counters.scenes.load(Ordering::Relaxed))
    }
}
