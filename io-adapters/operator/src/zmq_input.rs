//! The ZMQ endpoint: a SUB socket bound to the configured endpoint (default
//! `tcp://127.0.0.1:5555`); VR publishers connect their PUB sockets to it.
//! A message is one frame (the JSON) or two (a topic, then the JSON).
//!
//! Not real-time: its own thread; it blocks in `zmq_poll` for at most 50 ms
//! at a time so it notices the stop flag.

use super::link::{OperatorLink, SourceId};
use super::message::MAX_MESSAGE_BYTES;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use teleop_runtime::timing::monotonic_ns;

/// Default endpoint (the paper's port).
pub const DEFAULT_ZMQ_ENDPOINT: &str = "tcp://127.0.0.1:5555";

/// Whether a ZMQ endpoint only accepts local peers: `ipc://`, `inproc://`,
/// or `tcp://` on a loopback host. Errors name the endpoint.
pub fn zmq_endpoint_is_local(endpoint: &str) -> Result<bool, String> {
    if endpoint.starts_with("ipc://") || endpoint.starts_with("inproc://") {
        return Ok(true);
    }
    let rest = endpoint
        .strip_prefix("tcp://")
        .ok_or_else(|| format!("'{endpoint}': expected tcp://HOST:PORT, ipc:// or inproc://"))?;
    let (host, port) = rest.rsplit_once(':').ok_or_else(|| format!("'{endpoint}': no port"))?;
    if port != "*" {
        port.parse::<u16>().map_err(|_| format!("'{endpoint}': port '{port}' is not a number or *"))?;
    }
    let host = host.trim_start_matches('[').trim_end_matches(']');
    Ok(match host {
        "localhost" => true,
        h => h.parse::<std::net::IpAddr>().map(|ip| ip.is_loopback()).unwrap_or(false),
    })
}

/// A running ZMQ endpoint.
pub struct ZmqInput {
    thread: Option<JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    /// The endpoint actually bound (resolves a `*` port).
    pub endpoint: String,
}

impl ZmqInput {
    /// Bind the SUB socket and start its thread. `token_required`: the
    /// endpoint is off loopback, so every message must carry the token.
    /// Not real-time.
    pub fn spawn(endpoint: &str, link: Arc<OperatorLink>, token_required: bool) -> Result<Self, String> {
        let ctx = zmq::Context::new();
        let sock = ctx.socket(zmq::SUB).map_err(|e| format!("zmq socket: {e}"))?;
        // libzmq drops a longer message itself (and the peer); ours are far shorter.
        sock.set_maxmsgsize(64 * 1024).map_err(|e| format!("zmq maxmsgsize: {e}"))?;
        sock.set_rcvhwm(1000).map_err(|e| format!("zmq rcvhwm: {e}"))?;
        sock.set_linger(0).map_err(|e| format!("zmq linger: {e}"))?;
        sock.set_subscribe(b"").map_err(|e| format!("zmq subscribe: {e}"))?;
        sock.bind(endpoint).map_err(|e| format!("zmq bind {endpoint}: {e}"))?;
        let bound = sock.get_last_endpoint().ok().and_then(|r| r.ok()).unwrap_or_else(|| endpoint.to_string());
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let thread = std::thread::Builder::new()
            .name("zmq-input".into())
            .spawn(move || {
                let _ctx = ctx;
                while !st.load(Ordering::Relaxed) {
                    match sock.poll(zmq::POLLIN, 50) {
                        Ok(n) if n > 0 => {}
                        _ => continue,
                    }
                    // Drain what is queued.
                    while let Ok(parts) = sock.recv_multipart(zmq::DONTWAIT) {
                        // The rate limit is the link's, per identity (the
                        // `operator` name), after the token check.
                        let arrival = monotonic_ns();
                        let payload = match parts.len() {
                            1 | 2 => parts.last().map(|p| p.as_slice()).unwrap_or_default(),
                            _ => {
                                // Too many frames: not our message.
                                let _ =
                                    link.handle(SourceId::Zmq(String::new()), b"multipart", arrival, token_required);
                                continue;
                            }
                        };
                        if payload.len() > MAX_MESSAGE_BYTES {
                            link.count_oversized();
                            continue;
                        }
                        let _ = link.handle(SourceId::Zmq(String::new()), payload, arrival, token_required);
                    }
                }
            })
            .map_err(|e| format!("zmq thread: {e}"))?;
        Ok(Self { thread: Some(thread), stop, endpoint: bound })
    }

    /// Stop the thread and close the socket. Not real-time (joins).
    pub fn stop(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ZmqInput {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classifies_endpoints() {
        assert_eq!(zmq_endpoint_is_local("tcp://127.0.0.1:5555"), Ok(true));
        assert_eq!(zmq_endpoint_is_local("tcp://localhost:5555"), Ok(true));
        assert_eq!(zmq_endpoint_is_local("tcp://[::1]:5555"), Ok(true));
        assert_eq!(zmq_endpoint_is_local("ipc:///tmp/vr"), Ok(true));
        assert_eq!(zmq_endpoint_is_local("tcp://0.0.0.0:5555"), Ok(false));
        assert_eq!(zmq_endpoint_is_local("tcp://*:5555"), Ok(false));
        assert_eq!(zmq_endpoint_is_local("tcp://192.168.1.5:5555"), Ok(false));
        assert!(zmq_endpoint_is_local("udp://x:1").unwrap_err().contains("udp://x:1"));
        assert!(zmq_endpoint_is_local("tcp://127.0.0.1:abc").unwrap_err().contains("abc"));
        assert_eq!(zmq_endpoint_is_local("tcp://127.0.0.1:*"), Ok(true));
    }
}
