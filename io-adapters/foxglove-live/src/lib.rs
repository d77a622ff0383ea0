//! The live session in Foxglove: a Foxglove WebSocket server (the Foxglove
//! SDK's) that streams the same channels and schemas as the MCAP recording
//! (`teleop_recording::CHANNELS`: robot frames as `foxglove.FrameTransform`,
//! collision spheres and obstacles as `foxglove.SceneUpdate`, the target as
//! `foxglove.PoseInFrame`, commands and timing as plottable JSON).
//!
//! Not real-time. The sink runs on the runtime's telemetry thread and builds
//! a message only for a channel a client subscribes to; the SDK's threads
//! send them, dropping the oldest for a slow client. The every-cycle
//! channels are decimated (every `decimation`-th cycle); transitions, state
//! changes and obstacle buffers always go out. Loopback by default.
//!
//! A layout that opens with the arm, the obstacles, the target and a latency
//! plot: `docs/foxglove-layout.json`.

use foxglove::{ChannelBuilder, Context, RawChannel, Schema, WebSocketServer, WebSocketServerHandle};
use rt_core::model::{JointVector, RobotModel};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::telemetry::CycleRecord;
use std::sync::Arc;
use teleop_recording::{foxglove_schema, obstacle_messages, CycleMessages, CHANNELS};
use teleop_runtime::TelemetrySink;

/// The Foxglove app's default port.
pub const DEFAULT_PORT: u16 = 8765;
/// The every-cycle channels are sent every this many cycles by default (100 Hz at 1 kHz).
pub const DEFAULT_DECIMATION: u32 = 10;

/// Channels sent every cycle by the recorder, decimated here: `/teleop/cycle`,
/// `/command`, `/robot/state`, `/target_pose`, `/timing`, `/robot/fci`.
const EVERY_CYCLE: [usize; 6] = [1, 2, 3, 5, 12, 13];

/// The server and its channels, shared by the sessions of one process (the
/// demo's scenarios). Not real-time.
pub struct FoxgloveLive {
    _ctx: Arc<Context>,
    server: Option<WebSocketServerHandle>,
    channels: Arc<Vec<Arc<RawChannel>>>,
    port: u16,
}

impl FoxgloveLive {
    /// Start a server on `host:port` (port 0: any free one) named `name`,
    /// with every channel of the recording advertised. Errors name the address.
    pub fn start(host: &str, port: u16, name: &str) -> Result<Self, String> {
        let ctx = Context::new();
        let mut channels = Vec::with_capacity(CHANNELS.len());
        for (topic, schema) in CHANNELS {
            let ch = ChannelBuilder::new(topic)
                .message_encoding("json")
                .schema(Schema::new(schema, "jsonschema", foxglove_schema(schema).into_bytes()))
                .context(&ctx)
                .build_raw()
                .map_err(|e| format!("foxglove: channel {topic}: {e}"))?;
            channels.push(ch);
        }
        let server = WebSocketServer::new()
            .name(name)
            .bind(host, port)
            .context(&ctx)
            .start_blocking()
            .map_err(|e| format!("foxglove: cannot start the server on {host}:{port}: {e}"))?;
        let port = server.port();
        Ok(Self { _ctx: ctx, server: Some(server), channels: Arc::new(channels), port })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// Connected clients.
    pub fn clients(&self) -> usize {
        self.server.as_ref().map_or(0, |s| s.client_count())
    }

    /// A telemetry sink for one session of `model` (`robot` names it in `/meta`).
    pub fn sink(&self, model: &RobotModel, robot: &str, decimation: u32) -> FoxgloveSink {
        FoxgloveSink {
            channels: self.channels.clone(),
            gen: CycleMessages::new(model),
            robot: robot.to_string(),
            every: decimation.max(1) as u64,
            sent: 0,
        }
    }
}

impl Drop for FoxgloveLive {
    fn drop(&mut self) {
        if let Some(s) = self.server.take() {
            let _ = s.stop();
        }
    }
}

/// One session's feed of a [`FoxgloveLive`] server: a telemetry sink the
/// session does not require. Not real-time (the telemetry thread).
pub struct FoxgloveSink {
    channels: Arc<Vec<Arc<RawChannel>>>,
    gen: CycleMessages,
    robot: String,
    every: u64,
    sent: u64,
}

impl FoxgloveSink {
    fn log(channels: &[Arc<RawChannel>], sent: &mut u64, ch: usize, v: &serde_json::Value) -> Result<(), String> {
        let bytes = serde_json::to_vec(v).map_err(|e| e.to_string())?;
        channels[ch].log(&bytes);
        *sent += 1;
        Ok(())
    }
}

impl TelemetrySink for FoxgloveSink {
    fn start(&mut self, q_start: &JointVector) -> Result<(), String> {
        let meta = serde_json::json!({"robot": self.robot, "q0": q_start, "live": true});
        Self::log(&self.channels, &mut self.sent, 0, &meta)
    }

    fn required(&self) -> bool {
        false
    }

    fn obstacles(&mut self, buffer: &ObstacleBuffer) -> Result<(), String> {
        // `/obstacles/raw` (8) and `/obstacles` (7): nothing is built when no client watches either.
        let (channels, sent) = (&self.channels, &mut self.sent);
        if !channels[7].has_sinks() && !channels[8].has_sinks() {
            return Ok(());
        }
        obstacle_messages(buffer, &mut |ch, _, v| {
            if channels[ch].has_sinks() {
                Self::log(channels, sent, ch, v)
            } else {
                Ok(())
            }
        })
    }

    fn cycle(&mut self, r: &CycleRecord) -> Result<(), String> {
        let (channels, sent, every) = (&self.channels, &mut self.sent, self.every);
        let decimated = !r.cycle.is_multiple_of(every);
        let want = |ch: usize| channels[ch].has_sinks() && !(decimated && EVERY_CYCLE.contains(&ch));
        self.gen.cycle(r, &want, &mut |ch, _, v| Self::log(channels, sent, ch, v))
    }

    fn finish(self: Box<Self>) -> Result<u64, String> {
        Ok(self.sent)
    }
}
