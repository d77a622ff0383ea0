//! How the demo gets its obstacles: from perception over simulated cameras
//! when that pipeline is available. Not real-time.

use crate::demo::PerceptionFactory;

/// A factory of per-scenario obstacle scripts backed by perception, or
/// `None` to use ground truth.
pub fn factory() -> Option<PerceptionFactory> {
    None
}
