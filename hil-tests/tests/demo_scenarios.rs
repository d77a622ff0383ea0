//! The demo's scenarios A, B, C as tests with pass criteria, in real time at
//! 1 kHz against the simulated plant: no collision, clearance at or above the
//! margin, tracking within bounds when unobstructed, every placement reached,
//! and every emitted sample within the limits (the independent checker on
//! the recorded commands, and the plant's own reflex checks). B and C send
//! the operator through the live operator link (ZMQ, WebSocket). Then A
//! with a 300 ms input dropout on the WebSocket link (hold, re-engagement
//! without a pose jump, placement), then a stress run with the other core
//! loaded.

use hil_tests::limit_check::check;
use rt_core::model::READY_Q;
use rt_core::optimizer::SolverConfig;
use teleop::demo::{demo_model, run_scenario, DemoConfig, Scenario};
use teleop_recording::{read_file, replay_inputs};

fn run(sc: Scenario, dir: &str) -> teleop::demo::ScenarioResult {
    run_via(sc, dir, None, None)
}

/// `link`: the operator goes through the live operator link (`zmq`,
/// `websocket`); `dropout`: its messages are lost for a while.
fn run_via(sc: Scenario, dir: &str, link: Option<&str>, dropout: Option<(f64, f64)>) -> teleop::demo::ScenarioResult {
    let model = demo_model().unwrap();
    let out = std::env::temp_dir().join(format!("teleop-demo-{dir}-{}", std::process::id()));
    let cfg = DemoConfig {
        out,
        duration_s: None,
        perception: teleop::demo_perception::factory(),
        progress: false,
        operator_link: link.map(str::to_string),
        horizon_knots: None,
        reseed: None,
        operator_dropout: dropout,
        fci: None,
        zenoh: None,
    };
    let r = run_scenario(sc, &model, &cfg).unwrap();
    eprintln!("{}", serde_json::to_string(&r).unwrap());
    // Independent limit check of every recorded command.
    let bytes = read_file(std::path::Path::new(&r.recording)).unwrap();
    let inp = replay_inputs(&bytes).unwrap();
    // The recording replays bit for bit, perception's fitted (rotated) boxes included.
    let replayed = teleop_recording::replay(&bytes).unwrap();
    assert_eq!(replayed.first_divergence, None, "{}: replay diverged", r.name);
    let cmds: Vec<Vec<f64>> = inp.cycles.iter().map(|c| c.q_cmd[..7].to_vec()).collect();
    check(&model, &cmds, 0.001, Some(&READY_Q)).unwrap_or_else(|v| panic!("{}: limit violated {v:?}", r.name));
    r
}

fn assert_criteria(r: &teleop::demo::ScenarioResult) {
    let margin = SolverConfig::default().collision_margin_m;
    assert_eq!(r.collisions, 0, "{}: collisions", r.name);
    assert!(r.min_clearance_m >= margin - 0.001, "{}: clearance {}", r.name, r.min_clearance_m);
    // 30 mm: this debug build on the 2-core shared VM measured 14.0 / 15.5 /
    // 5.7 mm (A / B / C) run alone and 20.4 and 21.8 mm for A in two
    // fresh-clone CI runs (the release demo tracks within 3-4 mm,
    // docs/results.md); a controller that does not track is far above it
    // (52 mm for an arm that fell behind its operator).
    assert!(r.tracking_rmse_m < 0.03, "{}: tracking rmse {}", r.name, r.tracking_rmse_m);
    assert!(r.placement_reached, "{}: placement error {}", r.name, r.placement_error_m);
    assert_eq!(r.plant_reflex, 0, "{}: the plant raised a reflex", r.name);
    assert_eq!(r.telemetry_dropped, 0);
    // Generous timing gates only (this shared VM stalls now and then).
    assert!(r.latency_us.p99 < 500.0, "{}: p99 {}", r.name, r.latency_us.p99);
    assert!((r.deadline_misses as f64) < r.cycles as f64 * 0.2, "{}: {} misses", r.name, r.deadline_misses);
}

#[test]
fn scenarios_a_b_c_meet_their_criteria_then_a_under_load() {
    // B and C with the operator going through the live link over loopback ZMQ and WebSocket.
    for (sc, d, link) in
        [(Scenario::A, "a", None), (Scenario::B, "b", Some("zmq")), (Scenario::C, "c", Some("websocket"))]
    {
        let r = run_via(sc, d, link, None);
        assert_criteria(&r);
        if link.is_some() {
            let c = r.operator_link.expect("link counters");
            assert!(c.accepted > 1000, "{}: {c:?}", r.name);
            assert_eq!(c.control_granted, 1, "{}: {c:?}", r.name);
            assert_eq!(c.jump + c.out_of_order + c.outside_workspace + c.malformed + c.flood, 0, "{}: {c:?}", r.name);
        }
    }
    // An input dropout of 300 ms during the approach, through the live link
    // (as a stalled sender is): the supervisor holds (SUP-02), the simulated
    // operator's hand reaches the arm without a jump, it re-engages there
    // (SUP-07) and the pick-and-place still succeeds.
    let r = run_via(Scenario::A, "dropout", Some("websocket"), Some((2.0, 0.3)));
    assert_criteria(&r);
    let c = r.operator_link.expect("link counters");
    assert_eq!(c.jump + c.out_of_order + c.outside_workspace + c.malformed + c.flood, 0, "dropout: {c:?}");
    let hold = r.transitions.iter().position(|t| t.contains("Tracking->Hold (SUP-02)"));
    let hold = hold.unwrap_or_else(|| panic!("no SUP-02 hold: {:?}", r.transitions));
    let at = |t: &str| t.split('s').next().and_then(|v| v.parse::<f64>().ok()).unwrap();
    assert!((2.0..2.6).contains(&at(&r.transitions[hold])), "{:?}", r.transitions);
    let back = &r.transitions[hold + 1];
    assert!(back.contains("Hold->Tracking (SUP-07)"), "{:?}", r.transitions);
    assert!(at(back) - at(&r.transitions[hold]) < 1.5, "re-engaged late: {:?}", r.transitions);
    assert!(r.operator_recoveries >= 1, "{}", r.operator_recoveries);
    // Stress: load the other core with a busy thread for the run.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s = stop.clone();
    let hog = std::thread::spawn(move || {
        let mut x = 0u64;
        while !s.load(std::sync::atomic::Ordering::Relaxed) {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
            std::hint::black_box(x);
        }
    });
    let r = run(Scenario::C, "stress");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    hog.join().unwrap();
    assert_criteria(&r);
}
