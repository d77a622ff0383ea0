//! A real session (executor at 1 kHz, in-process plant, recorder) with the
//! re-seeding worker on: the operator's target jumps, the worker's
//! suggestions arrive through the slot and are blended in, and the
//! recording replays bit for bit with no GPU (the recorded suggestions are
//! fed back).

use rt_core::control_core::{CoreConfig, RobotState};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::{rot_from_axis_angle, Transform, Vec3};
use rt_core::model::MAX_JOINTS;
use rt_core::model::READY_Q;
use rt_core::reseed::SuggestionVerdict;
use rt_core::rt_setup::RtSettings;
use teleop::demo::demo_model;
use teleop_gpu_ik::reseed::ReseedWorkerConfig;
use teleop_gpu_ik::reseed::Worker;
use teleop_gpu_ik::BackendChoice;
use teleop_recording::RecordingSink;
use teleop_recording::{replay, replay_inputs};
use teleop_robot_link::plant::PlantConfig;
use teleop_robot_link::PlantLink;
use teleop_runtime::{run_session, OperatorCommand, OperatorSource, SessionConfig};

#[test]
fn a_session_with_suggestions_replays_bit_for_bit() {
    let model = demo_model().unwrap();
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    let mut kin = Kinematics::new();
    forward_kinematics(&model, &q0, &mut kin);
    let start = kin.world_t_tip;
    let twist = rot_from_axis_angle(&Vec3::new(0.0, 0.0, 1.0), 170f64.to_radians());
    let far = Transform::new(start.rot * twist, start.pos + Vec3::new(0.0, 0.0, -0.1));
    let mut core = CoreConfig::default();
    core.supervisor.perception_required = false;
    // This shared machine stalls threads now and then (as the demo allows).
    core.supervisor.state_timeout_ns = 200_000_000;
    let dir = std::env::temp_dir().join(format!("teleop-reseed-session-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("session.mcap");
    let robot = PlantLink::InProcess(PlantConfig::default()).open(&model, &q0).unwrap();
    let mut cfg = SessionConfig {
        duration_s: 4.0,
        rt: RtSettings::default(),
        watchdog_stall_periods: 1000,
        reseed: Some(Box::new(Worker::new(&model, ReseedWorkerConfig::new(BackendChoice::Cpu)))),
        ..SessionConfig::new(&model, core, robot)
    };
    cfg.telemetry.push(Box::new(RecordingSink::new(&file, &model, "fr3", &core)));
    let operator = Box::new(move |t: f64| {
        let target = if t < 0.8 { start } else { far };
        Some(OperatorCommand { world_t_target: target, deadman: t > 0.2, clutch: false, gripper: false })
    });
    let obstacles = Box::new(|_: f64, _: &RobotState| None);
    let rep = run_session(cfg, OperatorSource::Script(operator), obstacles).unwrap();
    assert_eq!(rep.recorder_error, None);
    let worker = rep.reseed_worker.clone().expect("the worker ran");
    eprintln!("session reseed counts {:?}, worker {:?}", rep.reseed, worker);
    assert_eq!(worker.backend.as_deref(), Some("cpu"));
    assert!(rep.reseed.requests >= 1, "{:?}", rep.reseed);
    assert!(worker.published >= 1, "{worker:?}");
    assert!(rep.reseed.accepted_cpu >= 1, "{:?}", rep.reseed);
    let bytes = std::fs::read(&file).unwrap();
    let inp = replay_inputs(&bytes).unwrap();
    let recorded = inp
        .cycles
        .iter()
        .filter(|r| r.suggestion.is_some() && r.suggestion_verdict == Some(SuggestionVerdict::Accepted))
        .count();
    assert!(recorded >= 1, "an accepted suggestion is in the recording");
    let result = replay(&bytes).unwrap();
    assert_eq!(result.cycles, inp.cycles.len() as u64);
    assert_eq!(result.first_divergence, None, "bit for bit");
    let _ = std::fs::remove_dir_all(&dir);
}
