//! A real session (executor at 1 kHz, in-process plant, recorder) with the
//! re-seeding worker on: the operator's target jumps, the worker's
//! suggestions arrive through the slot and are blended in, and the
//! recording replays bit for bit with no GPU (the recorded suggestions are
//! fed back).

use io_adapters::demo::demo_model;
use io_adapters::gpu_ik::BackendChoice;
use io_adapters::plant::PlantConfig;
use io_adapters::recorder::{replay, replay_inputs};
use io_adapters::reseed::ReseedWorkerConfig;
use io_adapters::runtime::{run_session, PlantLink, SessionConfig};
use rt_core::control_core::{CoreConfig, RobotState};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::{rot_from_axis_angle, Transform, Vec3};
use rt_core::model::MAX_JOINTS;
use rt_core::reseed::SuggestionVerdict;
use rt_core::rt_setup::RtSettings;
use rt_core::solver::READY_Q;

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
    let cfg = SessionConfig {
        robot: "fr3".into(),
        model: model.clone(),
        core,
        q0,
        duration_s: 4.0,
        plant: PlantLink::InProcess(PlantConfig::default()),
        record: Some(file.clone()),
        rt: RtSettings::default(),
        period_ns: 1_000_000,
        watchdog_stall_periods: 1000,
        operator_hz: 90.0,
        perception_hz: 30.0,
        stop: None,
        operator_link: None,
        live: None,
        reseed: Some(ReseedWorkerConfig::new(BackendChoice::Cpu)),
    };
    let operator = Box::new(move |t: f64| {
        let target = if t < 0.8 { start } else { far };
        Some((target, t > 0.2, false, false))
    });
    let obstacles = Box::new(|_: f64, _: &RobotState| None);
    let rep = run_session(cfg, operator, obstacles).unwrap();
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
