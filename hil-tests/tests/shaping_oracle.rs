//! The command shaper against the independent limit checker: random jumps,
//! reversals, targets beyond the limits, non-finite targets and stops, for
//! both the FR3 and the Panda.

use hil_tests::limit_check::check;
use proptest::prelude::*;
use rt_core::model::READY_Q;
use rt_core::model::{RobotModel, MAX_JOINTS};
use rt_core::shaping::{CommandShaper, ShapeMode, ShapingConfig};
use teleop_description::robot_description::{load_builtin, BuiltinRobot, LoadOptions};

/// The robot's shaper, started at the ready pose; `drive` emits samples
/// through it, and every sample is checked by the independent checker.
fn check_shaped(robot: BuiltinRobot, drive: impl FnOnce(&RobotModel, &mut CommandShaper, &mut Vec<Vec<f64>>)) {
    let m = load_builtin(robot, &LoadOptions::kinematics(&robot.default_tip())).unwrap().model;
    let mut sh = CommandShaper::new(&m, ShapingConfig::default()).unwrap();
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    sh.reset(&q0);
    let mut samples = Vec::new();
    drive(&m, &mut sh, &mut samples);
    if let Err(v) = check(&m, &samples, 0.001, Some(&q0[..7])) {
        panic!("{robot:?}: {v:?}");
    }
}

fn run(robot: BuiltinRobot, events: &[(u16, Vec<f64>, u8)]) {
    check_shaped(robot, |m, sh, samples| run_events(m, sh, samples, events));
}

fn run_events(m: &RobotModel, sh: &mut CommandShaper, samples: &mut Vec<Vec<f64>>, events: &[(u16, Vec<f64>, u8)]) {
    let mut target = *sh.position();
    for (hold, offs, kind) in events {
        for (i, o) in offs.iter().enumerate() {
            let j = &m.joints()[i].limits;
            // Some targets beyond the limits on purpose.
            target[i] = (j.q_min + j.q_max) / 2.0 + o * (j.q_max - j.q_min) * 0.6;
        }
        let mut t = target;
        let mode = match kind % 4 {
            0 => ShapeMode::Stop,
            1 => {
                t[2] = f64::NAN;
                ShapeMode::Track
            }
            _ => ShapeMode::Track,
        };
        for _ in 0..*hold {
            let ff = [0.0; MAX_JOINTS];
            let q = sh.step(&t, &ff, mode);
            samples.push(q[..7].to_vec());
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn random_jumps_never_break_a_limit(events in proptest::collection::vec(
        (1u16..600, proptest::collection::vec(-1.0f64..1.0, 7), 0u8..8), 1..12)) {
        run(BuiltinRobot::Fr3, &events);
        run(BuiltinRobot::Panda, &events);
    }
}

#[test]
fn first_sample_is_the_measured_position_and_stop_comes_to_rest() {
    let m = load_builtin(BuiltinRobot::Fr3, &LoadOptions::kinematics("fr3_hand_tcp")).unwrap().model;
    let mut sh = CommandShaper::new(&m, ShapingConfig::default()).unwrap();
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    sh.reset(&q0);
    let mut far = q0;
    far[0] += 1.5;
    assert_eq!(sh.step(&far, &[0.0; MAX_JOINTS], ShapeMode::Track), q0);
    for _ in 0..300 {
        sh.step(&far, &[0.0; MAX_JOINTS], ShapeMode::Track);
    }
    assert!(sh.velocity()[0] > 0.5, "moving fast before the stop");
    let mut n = 0;
    while !sh.at_rest(1e-9) && n < 2000 {
        sh.step(&far, &[0.0; MAX_JOINTS], ShapeMode::Stop);
        n += 1;
    }
    assert!(n < 2000, "came to rest");
    eprintln!("stopped from {:.2} rad/s in {n} cycles", 0.5);
}

/// Horizon mode's feed: the shaper follows an acceleration feed-forward
/// (random, some beyond the limits, some non-finite), aimed at its own last
/// sample and velocity. Every emitted sample stays within the limits, even
/// when the accelerations drive a joint into its position limit.
fn run_following(robot: BuiltinRobot, events: &[(u16, Vec<f64>, bool)]) {
    check_shaped(robot, |m, sh, samples| {
        for (hold, acc, nan) in events {
            let mut a = [0.0; MAX_JOINTS];
            for (i, x) in acc.iter().enumerate() {
                a[i] = x * m.joints()[i].limits.qdd_max * 1.5;
            }
            if *nan {
                a[1] = f64::NAN;
            }
            for _ in 0..*hold {
                let (q, v) = (*sh.position(), *sh.velocity());
                let out = sh.step_with_acceleration(&q, &v, &a, ShapeMode::Track);
                samples.push(out[..7].to_vec());
            }
        }
    });
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn followed_accelerations_never_break_a_limit(events in proptest::collection::vec(
        (1u16..800, proptest::collection::vec(-1.0f64..1.0, 7), proptest::bool::weighted(0.1)), 1..10)) {
        run_following(BuiltinRobot::Fr3, &events);
        run_following(BuiltinRobot::Panda, &events);
    }
}

#[test]
fn the_shaper_follows_an_acceleration_feed_forward() {
    let m = load_builtin(BuiltinRobot::Fr3, &LoadOptions::kinematics("fr3_hand_tcp")).unwrap().model;
    let mut sh = CommandShaper::new(&m, ShapingConfig::default()).unwrap();
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    sh.reset(&q0);
    let mut a = [0.0; MAX_JOINTS];
    a[0] = 3.0;
    a[3] = -2.0;
    let (q, v) = (*sh.position(), *sh.velocity());
    sh.step_with_acceleration(&q, &v, &a, ShapeMode::Track);
    for _ in 0..50 {
        let (q, v) = (*sh.position(), *sh.velocity());
        sh.step_with_acceleration(&q, &v, &a, ShapeMode::Track);
    }
    // Reached at the jerk limit within a few cycles, then held.
    assert!((sh.acceleration()[0] - 3.0).abs() < 1e-6, "{}", sh.acceleration()[0]);
    assert!((sh.acceleration()[3] + 2.0).abs() < 1e-6, "{}", sh.acceleration()[3]);
    assert!(sh.acceleration()[1].abs() < 1e-9);
    // Beyond the limit: the hard acceleration limit (98 % of 10 rad/s^2).
    a[0] = 50.0;
    for _ in 0..20 {
        let (q, v) = (*sh.position(), *sh.velocity());
        sh.step_with_acceleration(&q, &v, &a, ShapeMode::Track);
    }
    assert!((sh.acceleration()[0] - sh.limits().a_max[0]).abs() < 1e-9, "{}", sh.acceleration()[0]);
}
