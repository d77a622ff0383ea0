//! Closed loop through the operator link: a ZMQ publisher drives the
//! simulated arm in clutch mode; re-gripping (clutch held, hand moved back,
//! clutch released) does not move the arm, and motion continues from there.

use rt_core::control_core::{CoreConfig, RobotState};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::Vec3;
use rt_core::model::MAX_JOINTS;
use rt_core::model::READY_Q;
use std::sync::Arc;
use std::time::{Duration, Instant};
use teleop_operator::link::LinkConfig;
use teleop_operator::live::{LiveSink, LiveView};
use teleop_operator::message::{to_json, Buttons};
use teleop_operator::EndpointConfig;
use teleop_robot_link::plant::PlantConfig;
use teleop_robot_link::PlantLink;
use teleop_runtime::timing::monotonic_ns;
use teleop_runtime::{run_session, OperatorSource, SessionConfig};

/// The operator's hand (VR = robot frame here) and buttons at `t` seconds.
fn hand(t: f64) -> ([f64; 3], Buttons) {
    let h0 = [0.0, 0.0, 1.0];
    let b = |deadman, clutch| Buttons { deadman, clutch, gripper: false };
    let y = |dy: f64| [h0[0], h0[1] + dy, h0[2]];
    match t {
        t if t < 0.3 => (h0, b(false, false)),                 // arming: deadman released
        t if t < 0.6 => (h0, b(true, false)),                  // engage at the arm's pose
        t if t < 1.6 => (y(0.06 * (t - 0.6)), b(true, false)), // +6 cm in y
        t if t < 2.1 => (y(0.06), b(true, false)),             // still
        t if t < 2.3 => (y(0.06), b(true, true)),              // clutch held
        t if t < 2.9 => (y(0.06 - 0.1 * (t - 2.3)), b(true, true)), // hand back to the start
        t if t < 3.3 => (h0, b(true, true)),
        t if t < 4.3 => (h0, b(true, false)), // clutch released: re-latched
        t if t < 4.8 => (y(0.06 * (t - 4.3)), b(true, false)), // +3 cm more
        _ => (y(0.03), b(true, false)),
    }
}

#[test]
fn clutch_regrip_does_not_move_the_arm() {
    let model = teleop::demo::demo_model().unwrap();
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    let live = Arc::new(LiveView::new(model.clone()));
    let ep = EndpointConfig {
        zmq: Some("tcp://127.0.0.1:*".into()),
        http: None,
        web_root: None,
        allow_remote: false,
        robot_name: "fr3".into(),
    };
    let endpoints = teleop_operator::start(&ep, LinkConfig::default(), Some(live.clone())).unwrap();
    let endpoint = endpoints.zmq.as_ref().unwrap().endpoint.clone();
    let mut core = CoreConfig::default();
    core.supervisor.state_timeout_ns = 200_000_000;
    core.supervisor.perception_required = false;
    let duration = 5.5;
    let robot = PlantLink::InProcess(PlantConfig::default()).open(&model, &q0).unwrap();
    let mut cfg = SessionConfig {
        duration_s: duration,
        watchdog_stall_periods: 1000,
        keep_commands: true,
        ..SessionConfig::new(&model, core, robot)
    };
    cfg.telemetry.push(Box::new(LiveSink(live.clone())));
    // The publisher: 100 Hz, timed from the session's start.
    let publisher = std::thread::spawn(move || {
        let ctx = zmq::Context::new();
        let s = ctx.socket(zmq::PUB).unwrap();
        s.connect(&endpoint).unwrap();
        // Start once the session runs (the recorder has published a state).
        let w0 = Instant::now();
        while live.snapshot().stamp_ns == 0 && w0.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(1));
        }
        let t0 = Instant::now();
        let t0_ns = monotonic_ns();
        let mut seq = 0;
        while t0.elapsed().as_secs_f64() < duration {
            let t = t0.elapsed().as_secs_f64();
            let (p, b) = hand(t);
            seq += 1;
            s.send(to_json(seq, monotonic_ns(), p, [0.0, 0.0, 0.0, 1.0], b).as_str(), 0).unwrap();
            std::thread::sleep(Duration::from_millis(10));
        }
        t0_ns
    });
    let link = OperatorSource::Attached(endpoints.link.clone());
    let rep = run_session(cfg, link, Box::new(|_, _: &RobotState| None)).unwrap();
    let t0_ns = publisher.join().unwrap();
    let counters = endpoints.link.counters();
    eprintln!("link counters: {counters:?}");
    assert!(counters.accepted > 400, "{counters:?}");
    assert_eq!(counters.jump + counters.out_of_order + counters.outside_workspace + counters.malformed, 0);
    // The tip along the commands (one per 1 ms cycle; the session started ~0.3 s before the hand script).
    let mut kin = Kinematics::new();
    let tip = |i: usize, kin: &mut Kinematics| {
        let mut q = [0.0; MAX_JOINTS];
        q[..7].copy_from_slice(&rep.commands[i.min(rep.commands.len() - 1)][..7]);
        forward_kinematics(&model, &q, kin);
        kin.world_t_tip.pos
    };
    let start = tip(0, &mut kin);
    // The command in force at script time t.
    let at = |t: f64, kin: &mut Kinematics| {
        let when = t0_ns + (t * 1e9) as u64;
        tip(rep.command_stamps_ns.partition_point(|&s| s < when), kin)
    };
    let moved = at(2.1, &mut kin) - start;
    eprintln!("after the first stroke: {:.1} mm in y", moved.y * 1e3);
    assert!((moved - Vec3::new(0.0, 0.06, 0.0)).norm() < 0.006, "{moved:?}");
    let before = at(2.1, &mut kin);
    let mut worst = 0.0f64;
    let mut t = 2.1;
    while t < 4.3 {
        worst = worst.max((at(t, &mut kin) - before).norm());
        t += 0.01;
    }
    eprintln!("largest arm motion while re-gripping: {:.2} mm", worst * 1e3);
    assert!(worst < 0.004, "re-gripping moved the arm by {worst} m");
    let end = at(5.2, &mut kin) - start;
    eprintln!("after the second stroke: {:.1} mm in y", end.y * 1e3);
    assert!((end - Vec3::new(0.0, 0.09, 0.0)).norm() < 0.008, "{end:?}");
    assert_eq!(rep.cycles_per_state[4], 0, "no fault");
}
