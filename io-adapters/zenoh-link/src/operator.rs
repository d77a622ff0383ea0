//! The operator over Zenoh: a third input beside ZMQ and WebSocket. Each
//! sample on `teleop/<robot_id>/operator` is one VR message (the same JSON
//! as over ZMQ, `docs/message-formats.md`), validated by the same
//! [`OperatorLink`]: the same schema checks, rate limit, single-operator
//! rule and pairing token (required unless the Zenoh session is loopback
//! only). Not real-time.

use crate::ZenohConfig;
use rt_core::executor::monotonic_ns;
use std::sync::Arc;
use teleop_operator::link::{OperatorLink, SourceId};
use zenoh::Wait;

/// Largest operator message, bytes (as the ZMQ endpoint's limit: the link
/// refuses larger ones as oversized; Zenoh hands over the whole payload).
pub const MAX_OPERATOR_BYTES: usize = 64 * 1024;

/// The subscription; dropping it ends it. Not real-time.
pub struct ZenohOperator {
    _subscriber: zenoh::pubsub::Subscriber<()>,
    /// The key it listens on.
    pub key: String,
    /// Whether messages must carry the pairing token.
    pub token_required: bool,
}

/// Whether `cfg` needs the pairing token (its session reaches beyond
/// loopback) and `token` gives one: the check at start-up (`teleop serve
/// --check`) and at [`ZenohOperator::spawn`] alike.
pub fn check_token(cfg: &ZenohConfig, token: Option<&str>) -> Result<(), String> {
    if !cfg.loopback_only() && token.is_none() {
        return Err("operator.zenoh: the zenoh session reaches beyond loopback, so operator.token is required".into());
    }
    Ok(())
}

impl ZenohOperator {
    /// Subscribe on `session` for `cfg.robot_id`, feeding `link`. The token
    /// is required when the session reaches beyond loopback
    /// ([`ZenohConfig::loopback_only`]); then the link must have one.
    pub fn spawn(session: &zenoh::Session, cfg: &ZenohConfig, link: Arc<OperatorLink>) -> Result<Self, String> {
        check_token(cfg, link.config().token.as_deref())?;
        let token_required = !cfg.loopback_only();
        let key = cfg.key("operator");
        let subscriber = session
            .declare_subscriber(key.clone())
            .callback(move |sample: zenoh::sample::Sample| {
                let arrival = monotonic_ns();
                let bytes = sample.payload().to_bytes();
                if bytes.len() > MAX_OPERATOR_BYTES {
                    link.count_oversized();
                    return;
                }
                let _ = link.handle(SourceId::Zenoh(String::new()), &bytes, arrival, token_required);
            })
            .wait()
            .map_err(|e| format!("zenoh: cannot subscribe to {key}: {e}"))?;
        Ok(Self { _subscriber: subscriber, key, token_required })
    }
}
