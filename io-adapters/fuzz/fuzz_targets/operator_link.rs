//! Messages (the input split at 0xFF bytes) through the whole link: it
//! never panics, and every value it writes into the core's slot is finite,
//! inside the workspace and a proper rotation.
#![no_main]
use teleop_operator::link::{LinkConfig, OperatorLink, SourceId};
use libfuzzer_sys::fuzz_target;
use rt_core::control_core::OperatorSample;
use rt_core::slot::Slot;

static SLOT: std::sync::OnceLock<Slot<OperatorSample>> = std::sync::OnceLock::new();

fuzz_target!(|data: &[u8]| {
    // One slot for the process (the link needs a 'static writer); each run
    // takes its writer and reader and gives them back when it ends.
    let slot: &'static Slot<OperatorSample> = SLOT.get_or_init(|| Slot::new(OperatorSample::EMPTY));
    let cfg = LinkConfig::default();
    let (lo, hi) = (cfg.workspace_min_m, cfg.workspace_max_m);
    let link = OperatorLink::new(cfg, None);
    link.attach(slot.writer().unwrap());
    let mut reader = slot.reader().unwrap();
    // Values from earlier runs are not this run's.
    let first_seq = reader.latest().0.seq;
    let mut now = 1_000_000_000u64;
    for (i, chunk) in data.split(|&b| b == 0xFF).enumerate() {
        now += 3_000_000;
        let source = if i % 5 == 4 { SourceId::WebSocket(1) } else { SourceId::Zmq(String::new()) };
        let _ = link.handle(source, chunk, now, i % 7 == 6);
        let (stamped, _) = reader.latest();
        let v = stamped.value;
        if stamped.seq != first_seq {
            assert!(v.position.iter().chain(v.quaternion_xyzw.iter()).all(|x| x.is_finite()));
            assert!((0..3).all(|k| v.position[k] >= lo[k] && v.position[k] <= hi[k]), "{v:?}");
            let q = v.quaternion_xyzw;
            assert!(((q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt() - 1.0).abs() < 1e-6);
        }
    }
});
