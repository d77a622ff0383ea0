//! The Zenoh links of teleop-rt: perception in another process (on any
//! host) publishes obstacle buffers that fill the core's obstacle slot; the
//! operator's VR messages arrive as a third input beside ZMQ and WebSocket;
//! the robot state, commands, targets, supervisor state and obstacles go
//! out as telemetry from the recorder's side of the telemetry queue.
//!
//! Nothing here runs on the real-time path. The obstacle subscriber and the
//! operator subscriber run on Zenoh's own threads and only write into
//! slots (wait-free for the reader); the telemetry publisher runs on the
//! runtime's telemetry thread.
//!
//! Key expressions, one prefix per robot (`docs/message-formats.md`, "Zenoh"):
//!
//! | key | payload | direction |
//! |---|---|---|
//! | `teleop/<robot_id>/obstacles` | `teleop.obstacles` v1 | perception -> controller |
//! | `teleop/<robot_id>/operator` | the VR message (as over ZMQ) | operator -> controller |
//! | `teleop/<robot_id>/state` | `teleop.state` v1 | controller -> anyone |
//! | `teleop/<robot_id>/scene` | `teleop.obstacles` v1 | controller -> anyone (the buffers it uses) |
//!
//! Every payload is JSON with a `schema` and a `version`: a peer speaking
//! another schema or version is refused with an error naming both.

pub mod codec;
pub mod obstacles;
pub mod operator;
pub mod telemetry;

use std::net::{IpAddr, ToSocketAddrs};
use zenoh::Wait;

/// The default endpoint a controller listens on (loopback only).
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// Peer or client mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ZenohMode {
    /// Peer-to-peer (the default): sessions connect to each other directly.
    Peer,
    /// Through a Zenoh router given in `connect`.
    Client,
}

/// How one process joins the Zenoh network. Not real-time.
#[derive(Clone, Debug, PartialEq)]
pub struct ZenohConfig {
    /// The robot this process serves or feeds: the keys' prefix
    /// (`teleop/<robot_id>/...`). Letters, digits, `-` and `_`, 1-64 characters.
    pub robot_id: String,
    /// Peer (default) or client.
    pub mode: ZenohMode,
    /// Endpoints to connect to (`tcp/HOST:PORT`).
    pub connect: Vec<String>,
    /// Endpoints to listen on (`tcp/HOST:PORT`).
    pub listen: Vec<String>,
    /// Zenoh's multicast scouting (off by default: nothing leaves the
    /// machine unless configured).
    pub multicast_scouting: bool,
    /// Zenoh's low-latency transport (`transport/unicast/lowlatency`, with
    /// QoS off, as Zenoh requires): no batching and no priority queues, one
    /// message per write. Set it in every process of the network: a peer
    /// that does not still connects and exchanges messages (Zenoh negotiates
    /// each link; tried with eclipse-zenoh 1.10.2), without the gain. Off by
    /// default, as in other Zenoh tools.
    pub lowlatency: bool,
}

impl ZenohConfig {
    /// A loopback-only peer for `robot_id` with no endpoints.
    pub fn loopback(robot_id: &str) -> Self {
        Self {
            robot_id: robot_id.to_string(),
            mode: ZenohMode::Peer,
            connect: Vec::new(),
            listen: Vec::new(),
            multicast_scouting: false,
            lowlatency: false,
        }
    }

    /// Check the values; errors name the key (`zenoh.<key>`).
    pub fn validate(&self) -> Result<(), String> {
        check_robot_id(&self.robot_id).map_err(|e| format!("robot_id: {e}"))?;
        for (key, list) in [("connect", &self.connect), ("listen", &self.listen)] {
            for (i, ep) in list.iter().enumerate() {
                parse_endpoint(ep).map_err(|e| format!("{key}[{i}]: {e}"))?;
            }
        }
        if self.mode == ZenohMode::Client && self.connect.is_empty() {
            return Err("connect: client mode needs at least one router endpoint".into());
        }
        Ok(())
    }

    /// Whether every endpoint is on loopback and scouting is off: then no
    /// message can come from another host, and the operator's pairing token
    /// is not required (as for the ZMQ and WebSocket endpoints).
    pub fn loopback_only(&self) -> bool {
        !self.multicast_scouting
            && self
                .connect
                .iter()
                .chain(&self.listen)
                .all(|ep| parse_endpoint(ep).map(|ip| ip.is_loopback()).unwrap_or(false))
    }

    /// The key of `topic` for this robot: `teleop/<robot_id>/<topic>`.
    pub fn key(&self, topic: &str) -> String {
        format!("teleop/{}/{topic}", self.robot_id)
    }

    /// Open the Zenoh session. Not real-time (blocks until the listeners are up).
    pub fn open(&self) -> Result<zenoh::Session, String> {
        self.validate()?;
        let mut c = zenoh::Config::default();
        let list = |v: &[String]| serde_json::to_string(v).expect("strings serialize");
        let set = |c: &mut zenoh::Config, k: &str, v: String| {
            c.insert_json5(k, &v).map_err(|e| format!("zenoh config {k} = {v}: {e}"))
        };
        set(&mut c, "mode", if self.mode == ZenohMode::Peer { "\"peer\"".into() } else { "\"client\"".into() })?;
        set(&mut c, "connect/endpoints", list(&self.connect))?;
        set(&mut c, "listen/endpoints", list(&self.listen))?;
        set(&mut c, "scouting/multicast/enabled", self.multicast_scouting.to_string())?;
        // Keep trying the connect endpoints for ever (a perception process may
        // start before the controller, and either may restart).
        set(&mut c, "connect/timeout_ms", "-1".into())?;
        set(&mut c, "connect/exit_on_failure", "false".into())?;
        if self.lowlatency {
            set(&mut c, "transport/unicast/lowlatency", "true".into())?;
            set(&mut c, "transport/unicast/qos/enabled", "false".into())?;
        }
        zenoh::open(c).wait().map_err(|e| format!("zenoh: cannot open the session: {e}"))
    }
}

/// Check a robot id: 1-64 of `[A-Za-z0-9_-]` (it becomes one key chunk).
pub fn check_robot_id(id: &str) -> Result<(), String> {
    if id.is_empty() || id.len() > 64 || !id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') {
        return Err(format!("'{id}': 1-64 letters, digits, '-' or '_'"));
    }
    Ok(())
}

/// Parse a `tcp/HOST:PORT` endpoint; returns its address (the first the host resolves to).
pub fn parse_endpoint(ep: &str) -> Result<IpAddr, String> {
    let rest =
        ep.strip_prefix("tcp/").ok_or_else(|| format!("'{ep}': expected tcp/HOST:PORT (only TCP is built in)"))?;
    let addr = rest
        .to_socket_addrs()
        .map_err(|e| format!("'{ep}': {e}"))?
        .next()
        .ok_or_else(|| format!("'{ep}': the host resolves to no address"))?;
    Ok(addr.ip())
}

/// Wall-clock time (CLOCK_REALTIME), nanoseconds since the Unix epoch: the
/// clock of every `stamp_unix_ns` on the wire. Not real-time.
pub fn unix_now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_errors_name_the_key_and_loopback_is_recognised() {
        let mut c = ZenohConfig::loopback("fr3-1");
        c.listen.push(DEFAULT_LISTEN.into());
        assert!(c.validate().is_ok());
        assert!(c.loopback_only());
        assert_eq!(c.key("obstacles"), "teleop/fr3-1/obstacles");
        c.connect.push("tcp/10.0.0.2:7447".into());
        assert!(!c.loopback_only());
        c.connect[0] = "udp/10.0.0.2:7447".into();
        assert!(c.validate().unwrap_err().starts_with("connect[0]: 'udp/"));
        let bad = ZenohConfig { robot_id: "a/b".into(), ..ZenohConfig::loopback("x") };
        assert!(bad.validate().unwrap_err().starts_with("robot_id:"));
        let client = ZenohConfig { mode: ZenohMode::Client, ..ZenohConfig::loopback("x") };
        assert!(client.validate().unwrap_err().starts_with("connect:"));
        let scouting = ZenohConfig { multicast_scouting: true, ..ZenohConfig::loopback("x") };
        assert!(!scouting.loopback_only());
    }
}
