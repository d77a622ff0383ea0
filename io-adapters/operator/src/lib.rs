//! The operator link: VR controller poses and buttons over ZMQ and
//! WebSocket -> validated, single-operator, mapped target poses in the
//! core's operator slot; the WebXR operator page.
//!
//! * [`message`]: the wire message and its validation.
//! * [`mapping`]: absolute and clutch mapping, the gripper toggle.
//! * [`link`]: the checks, the single-operator rule, the counters, the slot.
//! * [`zmq_input`]: the ZMQ SUB endpoint.
//! * [`web`]: HTTP (the page) and the WebSocket endpoint.
//! * [`live`]: the live state the page shows and the clutch latches to.
//! * [`rate`]: the token bucket of the link's per-identity rate limit.
//!
//! Not real-time: every function here runs on the adapter's own threads.
//! The core only reads the operator slot (wait-free).
#![deny(missing_docs)]
#![allow(clippy::needless_range_loop)]

pub mod link;
pub mod live;
pub mod mapping;
pub mod message;
pub mod rate;
pub mod web;
pub mod zmq_input;

use link::{LinkConfig, OperatorLink};
use live::LiveView;
use std::sync::Arc;

/// The running endpoints of one link.
pub struct Endpoints {
    /// The link they feed.
    pub link: Arc<OperatorLink>,
    /// The ZMQ endpoint, if configured.
    pub zmq: Option<zmq_input::ZmqInput>,
    /// The HTTP + WebSocket endpoint, if configured.
    pub web: Option<web::WebServer>,
}

/// Where the endpoints listen.
#[derive(Clone, Debug)]
pub struct EndpointConfig {
    /// ZMQ SUB endpoint (bound); `None`: no ZMQ.
    pub zmq: Option<String>,
    /// HTTP + WebSocket address; `None`: no page, no WebSocket.
    pub http: Option<std::net::SocketAddr>,
    /// The page's files.
    pub web_root: Option<std::path::PathBuf>,
    /// Endpoints may bind off loopback (then the token is required).
    pub allow_remote: bool,
    /// Robot name for the page.
    pub robot_name: String,
}

/// Check the bind addresses against the security rules: loopback unless
/// `allow_remote` is set, and then only with a pairing token. The error
/// names the key (`operator.zmq`, `operator.http`).
pub fn check_security(ep: &EndpointConfig, link: &LinkConfig) -> Result<(bool, bool), String> {
    let zmq_remote = match &ep.zmq {
        Some(z) => !zmq_input::zmq_endpoint_is_local(z).map_err(|e| format!("zmq: {e}"))?,
        None => false,
    };
    let http_remote = ep.http.is_some_and(|a| !a.ip().is_loopback());
    for (key, remote) in [("zmq", zmq_remote), ("http", http_remote)] {
        if remote && !ep.allow_remote {
            return Err(format!("{key}: binding off loopback needs allow_remote = true and a pairing token"));
        }
        if remote && link.token.is_none() {
            return Err(format!("{key}: binding off loopback needs a pairing token (token = \"...\")"));
        }
    }
    Ok((zmq_remote, http_remote))
}

/// Start the link's endpoints. Not real-time.
pub fn start(ep: &EndpointConfig, link_cfg: LinkConfig, live: Option<Arc<LiveView>>) -> Result<Endpoints, String> {
    link_cfg.validate()?;
    let (zmq_remote, http_remote) = check_security(ep, &link_cfg)?;
    let link = Arc::new(OperatorLink::new(link_cfg, live.clone()));
    let zmq = match &ep.zmq {
        Some(z) => Some(zmq_input::ZmqInput::spawn(z, link.clone(), zmq_remote)?),
        None => None,
    };
    let web = match ep.http {
        Some(addr) => Some(web::WebServer::spawn(
            web::WebConfig {
                web_root: ep.web_root.clone(),
                token_required: http_remote,
                robot_name: ep.robot_name.clone(),
                ..web::WebConfig::new(addr)
            },
            link.clone(),
            live,
        )?),
        None => None,
    };
    Ok(Endpoints { link, zmq, web })
}
