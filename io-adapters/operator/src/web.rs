//! The operator's HTTP + WebSocket endpoint (default `127.0.0.1:8787`):
//! serves the WebXR operator page (`web/`), `/status.json`, and the
//! WebSocket `/ws` that carries VR messages in and the live state out
//! (docs/message-formats.md).
//!
//! Off loopback the WebSocket needs the pairing token (`/ws?token=...`).
//! Nobody can lock the page out:
//! * The token is checked on the request head, before a WebSocket slot is
//!   taken; at most `max_connections` WebSockets hold slots, a further one
//!   is refused at once (503), as is an unauthenticated one (401).
//! * A connection that has not sent its whole request head is *pending*: it
//!   gets `head_timeout_ns` to do so, and when `max_pending` are pending the
//!   oldest is dropped for a new one (a flood of silent connections cannot
//!   keep a real request out). Plain requests being answered are bounded by
//!   `max_pending` as well (503 beyond).
//! * A WebSocket that sends nothing for `ws_idle_timeout_ns` is closed (the
//!   page sends `{"type": "ping"}` every 2 s); one that does not read its
//!   state messages is closed by the 2 s write timeout.
//! * The accept thread does no I/O on a socket: it waits in `poll` and
//!   hands each connection to its own thread at once.
//!
//! Each WebSocket is its own identity for the link's rate limit, with a
//! 4 KiB frame/message cap; a connection that breaks the protocol is closed.
//!
//! Not real-time: an accept thread and a thread per connection.

use super::link::{Control, OperatorLink, Rejection, SourceId};
use super::live::{state_json, LiveView};
use super::message::MAX_MESSAGE_BYTES;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;
use teleop_runtime::timing::monotonic_ns;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

/// Default HTTP + WebSocket address.
pub const DEFAULT_HTTP_ADDR: &str = "127.0.0.1:8787";

/// Default time a connection has to send its request head: 2 s (a browser
/// sends it with the connection; a half-open or silent one is dropped).
pub const DEFAULT_HEAD_TIMEOUT_NS: u64 = 2_000_000_000;

/// Default time a WebSocket may stay silent: 10 s (the page pings every 2 s).
pub const DEFAULT_WS_IDLE_TIMEOUT_NS: u64 = 10_000_000_000;

/// Default most connections still sending their head (the oldest is dropped
/// beyond), and most plain requests being answered at once.
pub const DEFAULT_MAX_PENDING: usize = 64;

/// The endpoint's settings.
#[derive(Clone, Debug)]
pub struct WebConfig {
    /// Where to listen.
    pub addr: SocketAddr,
    /// The page's files (`web/`); `None`: no page, only `/ws` and `/status.json`.
    pub web_root: Option<PathBuf>,
    /// The WebSocket needs `?token=` (the endpoint is off loopback).
    pub token_required: bool,
    /// State messages per second to each connection.
    pub state_hz: f64,
    /// Most simultaneous WebSockets (authenticated ones only take a slot).
    pub max_connections: usize,
    /// Robot name for the hello message.
    pub robot_name: String,
    /// Time a connection has to send its whole request head, ns.
    pub head_timeout_ns: u64,
    /// A WebSocket silent this long is closed, ns.
    pub ws_idle_timeout_ns: u64,
    /// Most connections still sending their head (the oldest is dropped for
    /// a new one), and most plain requests answered at once (503 beyond).
    pub max_pending: usize,
}

impl WebConfig {
    /// The defaults at `addr`: no page, no token, 30 Hz state, 8 WebSockets.
    pub fn new(addr: SocketAddr) -> Self {
        Self {
            addr,
            web_root: None,
            token_required: false,
            state_hz: 30.0,
            max_connections: 8,
            robot_name: String::new(),
            head_timeout_ns: DEFAULT_HEAD_TIMEOUT_NS,
            ws_idle_timeout_ns: DEFAULT_WS_IDLE_TIMEOUT_NS,
            max_pending: DEFAULT_MAX_PENDING,
        }
    }
}

/// A running endpoint.
pub struct WebServer {
    thread: Option<JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    /// The address bound (resolves port 0).
    pub local_addr: SocketAddr,
}

struct Shared {
    cfg: WebConfig,
    link: Arc<OperatorLink>,
    live: Option<Arc<LiveView>>,
    stop: Arc<AtomicBool>,
    active: AtomicUsize,
    serving: AtomicUsize,
    next_id: AtomicU64,
    /// Connections still sending their head, oldest first (a clone to shut
    /// it down when evicted).
    pending: Mutex<VecDeque<(u64, TcpStream)>>,
}

impl Shared {
    fn pending(&self) -> std::sync::MutexGuard<'_, VecDeque<(u64, TcpStream)>> {
        self.pending.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// `id` is no longer pending; false: it was evicted meanwhile.
    fn leave_pending(&self, id: u64) -> bool {
        let mut p = self.pending();
        match p.iter().position(|(i, _)| *i == id) {
            Some(k) => {
                p.remove(k);
                true
            }
            None => false,
        }
    }

    /// Register a new connection as pending, dropping the oldest pending one
    /// when `max_pending` are; spawn its thread. No I/O on the socket here.
    fn admit(self: &Arc<Self>, stream: TcpStream) {
        let _ = stream.set_nonblocking(false);
        let _ = stream.set_nodelay(true);
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let Ok(clone) = stream.try_clone() else { return };
        {
            let mut p = self.pending();
            while p.len() >= self.cfg.max_pending.max(1) {
                if let Some((_, old)) = p.pop_front() {
                    let _ = old.shutdown(std::net::Shutdown::Both);
                    self.link.count_connection_refused();
                }
            }
            p.push_back((id, clone));
        }
        let sh = self.clone();
        let spawned = std::thread::Builder::new().name("operator-conn".into()).spawn(move || {
            connection(&sh, stream, id);
            sh.leave_pending(id);
        });
        if spawned.is_err() {
            self.leave_pending(id);
            self.link.count_connection_refused();
        }
    }
}

/// The page endpoint's accept queue (connections the kernel holds until
/// the accept thread takes them).
pub const ACCEPT_BACKLOG: libc::c_int = 4096;

impl WebServer {
    /// Bind and start the accept thread. Not real-time.
    pub fn spawn(cfg: WebConfig, link: Arc<OperatorLink>, live: Option<Arc<LiveView>>) -> Result<Self, String> {
        let listener = TcpListener::bind(cfg.addr).map_err(|e| format!("http {}: {e}", cfg.addr))?;
        let local_addr = listener.local_addr().map_err(|e| format!("http {}: {e}", cfg.addr))?;
        listener.set_nonblocking(true).map_err(|e| format!("http {}: {e}", cfg.addr))?;
        // A deep accept queue (std listens with 128): under a connection
        // flood a full queue drops the operator's SYN, which the client
        // retries only after 1 s (measured: a page fetch took 1027 ms with
        // 200 silent connections renewed every 0.5 s). Linux takes a second
        // listen() on a listening socket as a new backlog (capped at
        // net.core.somaxconn).
        // SAFETY: the listener's own descriptor, which it keeps open.
        unsafe { libc::listen(listener.as_raw_fd(), ACCEPT_BACKLOG) };
        let stop = Arc::new(AtomicBool::new(false));
        let shared = Arc::new(Shared {
            cfg,
            link,
            live,
            stop: stop.clone(),
            active: AtomicUsize::new(0),
            serving: AtomicUsize::new(0),
            next_id: AtomicU64::new(1),
            pending: Mutex::new(VecDeque::new()),
        });
        let thread = std::thread::Builder::new()
            .name("operator-http".into())
            .spawn(move || {
                let mut pfd = libc::pollfd { fd: listener.as_raw_fd(), events: libc::POLLIN, revents: 0 };
                while !shared.stop.load(Ordering::Relaxed) {
                    // SAFETY: one valid pollfd for the listener we own, for the call's duration.
                    unsafe { libc::poll(&mut pfd, 1, 50) };
                    // Take every queued connection; none waits on another's I/O.
                    loop {
                        match listener.accept() {
                            Ok((stream, _)) => shared.admit(stream),
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                            Err(_) => break,
                        }
                    }
                }
                // End the connections still pending.
                for (_, s) in shared.pending().drain(..) {
                    let _ = s.shutdown(std::net::Shutdown::Both);
                }
            })
            .map_err(|e| format!("http thread: {e}"))?;
        Ok(Self { thread: Some(thread), stop, local_addr })
    }

    /// Stop accepting and end the connections. Not real-time (joins the accept thread).
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for WebServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Read and discard what the peer sent (up to 64 KiB, 50 ms), so closing
/// the socket does not reset the connection before the answer is read.
fn drain(s: &mut TcpStream) {
    let _ = s.set_read_timeout(Some(Duration::from_millis(50)));
    let mut buf = [0u8; 4096];
    for _ in 0..16 {
        match s.read(&mut buf) {
            Ok(n) if n > 0 => {}
            _ => break,
        }
    }
}

fn respond(mut s: TcpStream, code: u16, ctype: &str, body: &[u8]) -> std::io::Result<()> {
    let reason = match code {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        408 => "Request Timeout",
        404 => "Not Found",
        405 => "Method Not Allowed",
        431 => "Request Header Fields Too Large",
        _ => "Service Unavailable",
    };
    let head = format!(
        "HTTP/1.1 {code} {reason}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes())?;
    s.write_all(body)?;
    s.flush()?;
    if code != 200 {
        drain(&mut s);
    }
    let _ = s.shutdown(std::net::Shutdown::Write);
    Ok(())
}

/// The request head, peeked (left in the socket for the WebSocket handshake).
enum Head {
    /// Complete: its length and text.
    Complete(usize, String),
    /// Longer than 8 KiB.
    TooLarge,
    /// Not complete within the deadline (silent or half-open).
    TimedOut,
    /// The peer closed (or the connection was evicted).
    Closed,
}

/// Peek until the request head is complete, at most `timeout_ns`.
fn peek_head(s: &TcpStream, timeout_ns: u64) -> Head {
    let mut buf = [0u8; 8192];
    let deadline = std::time::Instant::now() + Duration::from_nanos(timeout_ns);
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        if left.is_zero() {
            return Head::TimedOut;
        }
        let _ = s.set_read_timeout(Some(left));
        let n = match s.peek(&mut buf) {
            Ok(n) => n,
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                return Head::TimedOut
            }
            Err(_) => return Head::Closed,
        };
        if n == 0 {
            return Head::Closed;
        }
        if let Some(end) = buf[..n].windows(4).position(|w| w == b"\r\n\r\n") {
            return Head::Complete(end + 4, String::from_utf8_lossy(&buf[..end]).into_owned());
        }
        if n == buf.len() {
            return Head::TooLarge;
        }
        // Part of the head: wait for more (peek returns at once while data is queued).
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn content_type(path: &Path) -> Option<&'static str> {
    Some(match path.extension()?.to_str()? {
        "html" => "text/html; charset=utf-8",
        "js" | "mjs" => "text/javascript; charset=utf-8",
        "css" => "text/css; charset=utf-8",
        "json" => "application/json",
        "png" => "image/png",
        "svg" => "image/svg+xml",
        _ => return None,
    })
}

/// Map a request path to a file under the web root, or `None`. Only plain
/// segments (no `..`, no hidden files), only the allowed extensions.
pub fn resolve_static(root: &Path, path: &str) -> Option<PathBuf> {
    let path = path.split(['?', '#']).next().unwrap_or("");
    let (base, rest, vendor) = if path == "/" || path.is_empty() {
        (root.to_path_buf(), "index.html", false)
    } else if let Some(r) = path.strip_prefix("/vendor/") {
        (root.join("node_modules"), r, true)
    } else {
        (root.to_path_buf(), path.trim_start_matches('/'), false)
    };
    let segs: Vec<&str> = rest.split('/').collect();
    if !vendor && segs.len() > 2 || (segs.len() == 2 && !vendor && segs[0] != "src") {
        return None;
    }
    let ok_seg = |s: &&str| {
        !s.is_empty()
            && !s.starts_with('.')
            && s.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-' | '@' | '+'))
    };
    if !segs.iter().all(ok_seg) {
        return None;
    }
    let full = segs.iter().fold(base, |p, s| p.join(s));
    let ext = full.extension().and_then(|e| e.to_str()).unwrap_or("");
    let allowed = if vendor { matches!(ext, "js" | "mjs" | "json") } else { content_type(&full).is_some() };
    (allowed && full.is_file()).then_some(full)
}

fn query_param<'a>(target: &'a str, key: &str) -> Option<&'a str> {
    let q = target.split_once('?')?.1;
    q.split('&').find_map(|kv| kv.split_once('=').filter(|(k, _)| *k == key).map(|(_, v)| v))
}

fn connection(sh: &Shared, stream: TcpStream, id: u64) {
    let _ = stream.set_write_timeout(Some(Duration::from_secs(2)));
    let (len, head) = match peek_head(&stream, sh.cfg.head_timeout_ns) {
        Head::Complete(len, head) => (len, head),
        Head::TooLarge => {
            sh.leave_pending(id);
            let _ = respond(stream, 431, "text/plain", b"request head too large\n");
            return;
        }
        Head::TimedOut => {
            if sh.leave_pending(id) {
                sh.link.count_connection_timed_out();
                let _ = respond(stream, 408, "text/plain", b"request head incomplete\n");
            }
            return;
        }
        Head::Closed => return,
    };
    // The head is in: no longer pending (false: evicted meanwhile, closed).
    if !sh.leave_pending(id) {
        return;
    }
    let _ = stream.set_read_timeout(Some(Duration::from_nanos(sh.cfg.head_timeout_ns)));
    let mut words = head.lines().next().unwrap_or("").split_whitespace();
    let (method, target) = (words.next().unwrap_or(""), words.next().unwrap_or("").to_string());
    let path = target.split('?').next().unwrap_or("");
    if method != "GET" {
        let _ = respond(stream, 405, "text/plain", b"only GET\n");
        return;
    }
    if path == "/ws" {
        websocket(sh, stream, &target);
        return;
    }
    // A plain request: consume its head, answer, close; at most max_pending at once.
    if sh.serving.fetch_add(1, Ordering::AcqRel) >= sh.cfg.max_pending.max(1) {
        sh.serving.fetch_sub(1, Ordering::AcqRel);
        sh.link.count_connection_refused();
        let _ = respond(stream, 503, "text/plain", b"too many requests\n");
        return;
    }
    plain(sh, stream, len, path);
    sh.serving.fetch_sub(1, Ordering::AcqRel);
}

fn plain(sh: &Shared, stream: TcpStream, len: usize, path: &str) {
    let mut s = stream;
    let mut sink = vec![0u8; len];
    if s.read_exact(&mut sink).is_err() {
        return;
    }
    if path == "/status.json" {
        let body = serde_json::json!({
            "control": sh.link.control(&SourceId::WebSocket(0), monotonic_ns()).name(),
            "counters": sh.link.counters(),
        })
        .to_string();
        let _ = respond(s, 200, "application/json", body.as_bytes());
        return;
    }
    let file = sh.cfg.web_root.as_deref().and_then(|r| resolve_static(r, path));
    match file.and_then(|f| std::fs::read(&f).ok().map(|b| (f, b))) {
        Some((f, body)) => {
            let _ = respond(s, 200, content_type(&f).unwrap_or("text/javascript; charset=utf-8"), &body);
        }
        None => {
            let _ = respond(s, 404, "text/plain", b"not found\n");
        }
    }
}

fn websocket(sh: &Shared, stream: TcpStream, target: &str) {
    let link = &sh.link;
    if sh.cfg.token_required {
        let ok = match (link.config().token.as_deref(), query_param(target, "token")) {
            (Some(t), Some(g)) => {
                t.len() == g.len() && t.bytes().zip(g.bytes()).fold(0u8, |d, (a, b)| d | (a ^ b)) == 0
            }
            _ => false,
        };
        if !ok {
            link.count_unauthorized();
            let _ = respond(stream, 401, "text/plain", b"pairing token required\n");
            return;
        }
    }
    // Authenticated: now it may take a slot.
    if sh.active.fetch_add(1, Ordering::AcqRel) >= sh.cfg.max_connections {
        sh.active.fetch_sub(1, Ordering::AcqRel);
        link.count_connection_refused();
        let _ = respond(stream, 503, "text/plain", b"too many connections\n");
        return;
    }
    session(sh, stream);
    sh.active.fetch_sub(1, Ordering::AcqRel);
}

fn session(sh: &Shared, stream: TcpStream) {
    let link = &sh.link;
    let mut cfg = WebSocketConfig::default();
    cfg.max_message_size = Some(MAX_MESSAGE_BYTES * 2);
    cfg.max_frame_size = Some(MAX_MESSAGE_BYTES * 2);
    let mut ws: WebSocket<TcpStream> = match tungstenite::accept_with_config(stream, Some(cfg)) {
        Ok(ws) => ws,
        Err(_) => return,
    };
    let id = sh.next_id.fetch_add(1, Ordering::Relaxed);
    let source = SourceId::WebSocket(id);
    let _ = ws.get_ref().set_read_timeout(Some(Duration::from_millis(5)));
    let hello = {
        let m = link.config().mapping;
        let q = m.robot_t_vr.quaternion_xyzw();
        serde_json::json!({
            "type": "hello",
            "robot": sh.cfg.robot_name,
            "mapping": match m.mode { super::mapping::MappingMode::Absolute => "absolute", super::mapping::MappingMode::Clutch => "clutch" },
            "control": if link.control(&source, monotonic_ns()) == Control::Taken { "taken" } else { "yours" },
            "robot_T_vr": {"position": [m.robot_t_vr.pos.x, m.robot_t_vr.pos.y, m.robot_t_vr.pos.z], "quaternion_xyzw": q},
            "vr_scale": m.vr_scale,
            "motion_scale": m.motion_scale,
        })
    };
    if ws.send(Message::text(hello.to_string())).is_err() {
        return;
    }
    let state_period = (1e9 / sh.cfg.state_hz.max(1.0)) as u64;
    let mut next_state = monotonic_ns();
    let mut last_rx = next_state;
    let (mut last_refused, mut last_rejected) = (0u64, 0u64);
    while !sh.stop.load(Ordering::Relaxed) {
        let read = ws.read();
        if !matches!(&read, Err(tungstenite::Error::Io(_))) {
            last_rx = monotonic_ns();
        }
        match read {
            Ok(Message::Text(t)) => {
                // The rate limit is the link's, per connection.
                let now = monotonic_ns();
                let bytes = t.as_bytes();
                if bytes.len() < 64 && bytes.windows(9).any(|w| w == b"\"release\"") {
                    link.release(&source);
                    continue;
                }
                if bytes.len() < 64 && bytes.windows(6).any(|w| w == b"\"ping\"") {
                    // Keep-alive: nothing but the idle clock.
                    continue;
                }
                match link.handle(source.clone(), bytes, now, false) {
                    Ok(_) => {}
                    Err(r @ Rejection::Refused { .. }) => {
                        if now.saturating_sub(last_refused) > 1_000_000_000 {
                            last_refused = now;
                            let m = serde_json::json!({"type": "refused", "reason": r.to_string()});
                            if ws.send(Message::text(m.to_string())).is_err() {
                                break;
                            }
                        }
                    }
                    Err(r) => {
                        if now.saturating_sub(last_rejected) > 100_000_000 {
                            last_rejected = now;
                            let m = serde_json::json!({"type": "rejected", "reason": r.to_string()});
                            if ws.send(Message::text(m.to_string())).is_err() {
                                break;
                            }
                        }
                    }
                }
            }
            Ok(Message::Binary(b)) => {
                let _ = link.handle(source.clone(), &b, monotonic_ns(), false);
            }
            Ok(Message::Close(_)) => break,
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(tungstenite::Error::Capacity(_)) => {
                link.count_oversized();
                break;
            }
            Err(tungstenite::Error::Protocol(_)) | Err(tungstenite::Error::Utf8(_)) => {
                link.count_malformed();
                break;
            }
            Err(_) => break,
        }
        let now = monotonic_ns();
        if now.saturating_sub(last_rx) > sh.cfg.ws_idle_timeout_ns {
            link.count_connection_timed_out();
            break;
        }
        if now >= next_state {
            next_state = now + state_period;
            if let Some(live) = &sh.live {
                let snap = live.snapshot();
                let control = link.control(&source, now).name();
                let counters = serde_json::to_value(link.counters()).unwrap_or_default();
                if ws.send(Message::text(state_json(&snap, control, counters).to_string())).is_err() {
                    break;
                }
            }
        }
    }
    let _ = ws.close(None);
    let _ = ws.flush();
    link.release(&source);
    link.forget(&source);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn static_paths_stay_inside_the_root() {
        let dir = std::env::temp_dir().join(format!("teleop-web-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("src")).unwrap();
        std::fs::create_dir_all(dir.join("node_modules/three/build")).unwrap();
        std::fs::write(dir.join("index.html"), "<html>").unwrap();
        std::fs::write(dir.join("src/app.js"), "x").unwrap();
        std::fs::write(dir.join("secret.txt"), "x").unwrap();
        std::fs::write(dir.join("node_modules/three/build/three.module.js"), "x").unwrap();
        std::fs::write(dir.join("node_modules/three/package.sh"), "x").unwrap();
        assert_eq!(resolve_static(&dir, "/"), Some(dir.join("index.html")));
        assert_eq!(resolve_static(&dir, "/index.html?x=1"), Some(dir.join("index.html")));
        assert_eq!(resolve_static(&dir, "/src/app.js"), Some(dir.join("src/app.js")));
        assert_eq!(
            resolve_static(&dir, "/vendor/three/build/three.module.js"),
            Some(dir.join("node_modules/three/build/three.module.js"))
        );
        for bad in [
            "/secret.txt",
            "/../index.html",
            "/src/../index.html",
            "/vendor/../index.html",
            "/vendor/three/package.sh",
            "/node_modules/three/build/three.module.js",
            "/.git/config",
            "/src//app.js",
            "/missing.html",
        ] {
            assert_eq!(resolve_static(&dir, bad), None, "{bad}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn finds_query_parameters() {
        assert_eq!(query_param("/ws?token=abc&x=1", "token"), Some("abc"));
        assert_eq!(query_param("/ws?x=1", "token"), None);
        assert_eq!(query_param("/ws", "token"), None);
    }
}
