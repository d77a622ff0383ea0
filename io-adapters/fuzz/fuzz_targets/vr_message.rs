//! The VR message parser never panics, and what it accepts is valid.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = teleop_operator::message::parse(data) {
        assert!(data.len() <= teleop_operator::message::MAX_MESSAGE_BYTES);
        assert!(m.vr_t_controller.is_finite());
        // The rotation is proper: the renormalised quaternion gave an orthonormal matrix.
        let r = m.vr_t_controller.rot;
        assert!((r.determinant() - 1.0).abs() < 1e-6, "{r:?}");
    }
});
