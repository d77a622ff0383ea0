//! Batched multi-seed IK (`io_adapters::gpu_ik`): the WGSL shader on a real
//! wgpu adapter (Mesa's lavapipe in CI) against the CPU fallback, both checked
//! with rt-core's f64 forward kinematics.
//!
//! A missing adapter FAILS these tests (CI installs mesa-vulkan-drivers),
//! unless `TELEOP_GPU_TESTS=skip` is set, which skips only the GPU parts.
//! Batches are small (a few seconds on lavapipe in a debug build).

#![allow(clippy::needless_range_loop)]

use io_adapters::gpu_ik::{
    choose_best, joint_box, prepare_batch, prepare_batch_from, verify, BatchAnswer, BatchIkConfig, Capacity, CpuIk,
    GpuIk, GpuIkError, IkProblem, SeedOutcome, AGREEMENT_TOLERANCE_RAD, SHADER_WGSL,
};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::{Mat3, Transform, Vec3};
use rt_core::model::{JointVector, RobotModel, MAX_JOINTS};
use rt_core::solver::SeedRng;

fn model() -> RobotModel {
    io_adapters::demo::demo_model().expect("the FR3 model loads")
}

/// The GPU solver; `None` only when `TELEOP_GPU_TESTS=skip` and no adapter.
fn gpu(model: &RobotModel, cap: Capacity) -> Option<GpuIk> {
    match GpuIk::new(model, BatchIkConfig::default(), cap) {
        Ok(g) => Some(g),
        Err(e) if std::env::var("TELEOP_GPU_TESTS").as_deref() == Ok("skip") => {
            eprintln!("TELEOP_GPU_TESTS=skip: skipping the GPU part: {e}");
            None
        }
        Err(e) => panic!(
            "no wgpu adapter for the GPU IK tests: {e}. Install mesa-vulkan-drivers (lavapipe), \
             or set TELEOP_GPU_TESTS=skip to skip the GPU parts"
        ),
    }
}

fn cpu(model: &RobotModel, cap: Capacity) -> CpuIk {
    CpuIk::new(model, BatchIkConfig::default(), cap).unwrap()
}

/// `n` reachable targets (FK of random configurations) and those configurations.
fn reachable(model: &RobotModel, n: usize, rng_seed: u64) -> (Vec<IkProblem>, Vec<JointVector>) {
    let mut rng = SeedRng::new(rng_seed);
    let mut kin = Kinematics::new();
    let reference = io_adapters::commands::ik::default_reference(model);
    let mut problems = Vec::new();
    let mut qs = Vec::new();
    for _ in 0..n {
        let q = rng.config(model);
        forward_kinematics(model, &q, &mut kin);
        problems.push(IkProblem { target: kin.world_t_tip, reference, seed: None });
        qs.push(q);
    }
    (problems, qs)
}

fn max_abs_diff(a: &JointVector, b: &JointVector) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

fn success_rate(model: &RobotModel, problems: &[IkProblem], answers: &[BatchAnswer]) -> f64 {
    answers.iter().zip(problems).filter(|(a, p)| verify(model, &p.target, &a.q).success).count() as f64
        / problems.len() as f64
}

#[test]
fn gpu_and_cpu_agree_and_both_meet_the_success_criteria() {
    let m = model();
    let (problems, _) = reachable(&m, 32, 11);
    let cap = Capacity { max_problems: 32, max_seeds: 8 };
    let batch = prepare_batch(&m, &problems, 8, 3).unwrap();
    let c = cpu(&m, cap).solve(&batch).unwrap();
    assert_eq!(c.len(), 32);
    for (a, p) in c.iter().zip(&problems) {
        let v = verify(&m, &p.target, &a.q);
        assert!(v.within_limits, "CPU answer outside the joint limits: {a:?}");
        if a.converged {
            assert!(v.success, "CPU: converged in f32 but not within the criteria in f64: {a:?} {v:?}");
        }
    }
    let rate_cpu = success_rate(&m, &problems, &c);
    assert!(rate_cpu >= 0.9, "CPU success rate {rate_cpu}");
    let Some(mut g) = gpu(&m, cap) else { return };
    let gr = g.solve(&batch).unwrap();
    for (a, p) in gr.iter().zip(&problems) {
        let v = verify(&m, &p.target, &a.q);
        assert!(v.within_limits, "GPU answer outside the joint limits: {a:?}");
        if a.converged {
            assert!(v.success, "GPU: converged in f32 but not within the criteria in f64: {a:?} {v:?}");
        }
    }
    let rate_gpu = success_rate(&m, &problems, &gr);
    assert!(rate_gpu >= 0.9, "GPU success rate {rate_gpu}");
    let same: Vec<(&BatchAnswer, &BatchAnswer)> =
        gr.iter().zip(&c).filter(|(a, b)| a.seed_index == b.seed_index).collect();
    assert!(same.len() as f64 >= 0.9 * 32.0, "same seed chosen for only {} of 32 problems", same.len());
    for (a, b) in &same {
        let d = max_abs_diff(&a.q, &b.q);
        assert!(d <= AGREEMENT_TOLERANCE_RAD, "same seed {}, joints differ by {d} rad", a.seed_index);
        assert_eq!(a.converged, b.converged);
    }
}

#[test]
fn the_choice_rule_prefers_converged_then_closest_to_the_reference() {
    let cfg = BatchIkConfig::default();
    let mk = |q0: f32, conv: bool, ep: f32, er: f32| SeedOutcome {
        q: [q0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        position_error_m: ep,
        rotation_error_rad: er,
        iterations: 5,
        converged: conv,
    };
    let reference = [0.0f32; MAX_JOINTS];
    // A converged seed beats a closer but unconverged one; among converged the closest wins.
    let a = choose_best(
        &[mk(0.0, false, 1e-3, 0.0), mk(0.9, true, 0.0, 0.0), mk(0.5, true, 0.0, 0.0)],
        &reference,
        7,
        &cfg,
    );
    assert_eq!((a.seed_index, a.converged, a.converged_seeds, a.total_iterations), (2, true, 2, 15));
    assert_eq!(a.q[0], 0.5);
    // Ties keep the lower index.
    let a = choose_best(&[mk(-0.5, true, 0.0, 0.0), mk(0.5, true, 0.0, 0.0)], &reference, 7, &cfg);
    assert_eq!(a.seed_index, 0);
    // None converged: the smallest error relative to the tolerances (rotation 5 tol < position 10 tol).
    let a = choose_best(&[mk(0.0, false, 1e-3, 0.0), mk(0.0, false, 0.0, 5e-3)], &reference, 7, &cfg);
    assert_eq!((a.seed_index, a.converged, a.converged_seeds), (1, false, 0));
}

#[test]
fn per_seed_outcomes_follow_the_rule_and_the_gpu_chooses_alike() {
    let m = model();
    let (problems, _) = reachable(&m, 12, 21);
    let cap = Capacity { max_problems: 12, max_seeds: 6 };
    let batch = prepare_batch(&m, &problems, 6, 9).unwrap();
    let c = cpu(&m, cap);
    let seeds = c.solve_seeds(&batch).unwrap();
    let answers = cpu(&m, cap).solve(&batch).unwrap();
    let cfg = BatchIkConfig::default();
    for (p, (outs, ans)) in seeds.chunks(6).zip(&answers).enumerate() {
        let mut reference = [0.0f32; MAX_JOINTS];
        for (r, v) in reference.iter_mut().zip(&problems[p].reference) {
            *r = *v as f32;
        }
        assert_eq!(&choose_best(outs, &reference, 7, &cfg), ans, "problem {p}");
        let chosen = &outs[ans.seed_index as usize];
        assert_eq!(chosen.converged, outs.iter().any(|o| o.converged), "problem {p}");
        let dist = |o: &SeedOutcome| (0..7).map(|j| (o.q[j] - reference[j]).powi(2)).sum::<f32>();
        for o in outs.iter().filter(|o| o.converged) {
            assert!(dist(chosen) <= dist(o), "problem {p}: a converged seed is closer to the reference");
        }
        // Every seed started from the batch's seed, clamped into the box.
        assert!(chosen.iterations <= cfg.max_iterations);
    }
    let Some(mut g) = gpu(&m, cap) else { return };
    let gr = g.solve(&batch).unwrap();
    let same = gr.iter().zip(&answers).filter(|(a, b)| a.seed_index == b.seed_index).count();
    assert!(same >= 11, "GPU and CPU chose the same seed for {same} of 12 problems");
}

#[test]
fn a_reference_seed_is_seed_zero_and_an_exact_seed_is_kept() {
    let m = model();
    let (mut problems, qs) = reachable(&m, 4, 31);
    for (p, q) in problems.iter_mut().zip(&qs) {
        // Inside the inset box, so the clamp does not move it.
        let (lb, ub) = joint_box(&m, 0.02);
        let mut s = *q;
        for i in 0..7 {
            s[i] = s[i].clamp(lb[i], ub[i]);
        }
        let mut kin = Kinematics::new();
        forward_kinematics(&m, &s, &mut kin);
        p.target = kin.world_t_tip;
        p.reference = s;
        p.seed = Some(s);
    }
    let batch = prepare_batch(&m, &problems, 5, 4).unwrap();
    for (p, pr) in problems.iter().enumerate() {
        let s0 = batch.seed(p, 0);
        for i in 0..7 {
            assert_eq!(s0[i], pr.seed.unwrap()[i] as f32);
        }
    }
    let cap = Capacity { max_problems: 4, max_seeds: 5 };
    let check = |answers: &[BatchAnswer], who: &str| {
        for (a, pr) in answers.iter().zip(&problems) {
            assert_eq!(a.seed_index, 0, "{who}: the exact seed is the closest converged one");
            assert!(max_abs_diff(&a.q, &pr.seed.unwrap()) < 1e-5, "{who}: {a:?}");
            assert!(verify(&m, &pr.target, &a.q).success, "{who}");
        }
    };
    check(&cpu(&m, cap).solve(&batch).unwrap(), "cpu");
    if let Some(mut g) = gpu(&m, cap) {
        check(&g.solve(&batch).unwrap(), "gpu");
    }
}

#[test]
fn seeds_are_deterministic_per_problem_and_within_limits() {
    let m = model();
    let (problems, _) = reachable(&m, 6, 41);
    let a = prepare_batch(&m, &problems, 4, 5).unwrap();
    let b = prepare_batch(&m, &problems, 4, 5).unwrap();
    let tail = prepare_batch_from(&m, &problems[3..], 4, 5, 3).unwrap();
    let other = prepare_batch(&m, &problems, 4, 6).unwrap();
    let mut differs = false;
    for p in 0..6 {
        for k in 0..4 {
            assert_eq!(a.seed(p, k), b.seed(p, k));
            if p >= 3 {
                assert_eq!(a.seed(p, k), tail.seed(p - 3, k), "chunking changed problem {p}'s seeds");
            }
            differs |= a.seed(p, k) != other.seed(p, k);
            for (j, joint) in m.joints().iter().enumerate() {
                let v = a.seed(p, k)[j] as f64;
                assert!(v >= joint.limits.q_min - 1e-6 && v <= joint.limits.q_max + 1e-6);
            }
        }
    }
    assert!(differs, "another RNG seed must give other seeds");
    assert_ne!(a.seed(0, 0), a.seed(1, 0), "problems draw from their own streams");
}

#[test]
fn unreachable_targets_fail_on_both_backends() {
    let m = model();
    let far = Transform::new(Mat3::identity(), Vec3::new(3.0, 0.0, 0.5));
    let problems = vec![IkProblem { target: far, reference: [0.0; MAX_JOINTS], seed: None }];
    let cap = Capacity { max_problems: 1, max_seeds: 4 };
    let batch = prepare_batch(&m, &problems, 4, 1).unwrap();
    let mut answers = vec![cpu(&m, cap).solve(&batch).unwrap()[0]];
    if let Some(mut g) = gpu(&m, cap) {
        answers.push(g.solve(&batch).unwrap()[0]);
    }
    for a in answers {
        assert!(!a.converged && a.converged_seeds == 0, "{a:?}");
        assert_eq!(a.total_iterations, 4 * BatchIkConfig::default().max_iterations);
        let v = verify(&m, &far, &a.q);
        assert!(!v.success && v.position_error_m > 1.5, "{v:?}");
        assert!(v.within_limits);
    }
}

#[test]
fn gpu_buffers_are_reused_across_batches_without_stale_results() {
    let m = model();
    let cap = Capacity { max_problems: 16, max_seeds: 4 };
    let Some(mut g) = gpu(&m, cap) else { return };
    let (pa, _) = reachable(&m, 16, 51);
    let (pb, _) = reachable(&m, 5, 52);
    let a = prepare_batch(&m, &pa, 4, 1).unwrap();
    let b = prepare_batch(&m, &pb, 3, 2).unwrap();
    let a1 = g.solve(&a).unwrap();
    let b1 = g.solve(&b).unwrap();
    let a2 = g.solve(&a).unwrap();
    assert_eq!(a1, a2, "the same batch twice through the same buffers");
    assert_eq!(b1.len(), 5);
    let mut fresh = gpu(&m, Capacity { max_problems: 5, max_seeds: 3 }).unwrap();
    assert_eq!(b1, fresh.solve(&b).unwrap(), "a smaller batch after a larger one sees no stale data");
    assert!(b1.iter().all(|x| (x.seed_index as usize) < 3));
}

#[test]
fn capacity_and_input_errors_are_clear() {
    let m = model();
    let (problems, _) = reachable(&m, 9, 61);
    let cap = Capacity { max_problems: 8, max_seeds: 4 };
    let nine = prepare_batch(&m, &problems, 4, 1).unwrap();
    let five_seeds = prepare_batch(&m, &problems[..2], 5, 1).unwrap();
    let mut c = cpu(&m, cap);
    let e = c.solve(&nine).unwrap_err();
    assert_eq!(e, GpuIkError::TooManyProblems { problems: 9, capacity: 8 });
    assert!(e.to_string().contains("batch of 9 problems exceeds the pre-allocated capacity of 8"), "{e}");
    let e = c.solve(&five_seeds).unwrap_err();
    assert!(e.to_string().contains("5 seeds per problem exceeds the pre-allocated capacity of 4"), "{e}");
    if let Some(mut g) = gpu(&m, cap) {
        assert_eq!(g.solve(&nine).unwrap_err(), GpuIkError::TooManyProblems { problems: 9, capacity: 8 });
        assert!(matches!(g.solve(&five_seeds), Err(GpuIkError::TooManySeeds { seeds: 5, capacity: 4 })));
    }
    let mut bad = problems.clone();
    bad[3].target.pos.y = f64::NAN;
    let e = prepare_batch(&m, &bad, 2, 1).unwrap_err();
    assert!(e.to_string().contains("problem 3") && e.to_string().contains("NaN"), "{e}");
    let mut bad = problems.clone();
    bad[2].target.rot *= 1.1;
    let e = prepare_batch(&m, &bad, 2, 1).unwrap_err();
    assert!(e.to_string().contains("problem 2") && e.to_string().contains("orthonormal"), "{e}");
    assert!(prepare_batch(&m, &problems, 0, 1).is_err());
    assert!(prepare_batch(&m, &[], 2, 1).is_err());
    let e = CpuIk::new(&m, BatchIkConfig { lambda_down: 1.5, ..Default::default() }, cap).err().unwrap();
    assert!(e.to_string().contains("lambda_down"), "{e}");
    let e = CpuIk::new(&m, BatchIkConfig::default(), Capacity { max_problems: 1 << 20, max_seeds: 64 }).err().unwrap();
    assert!(e.to_string().contains("capacity"), "{e}");
}

#[test]
fn the_wgsl_shader_validates_with_naga() {
    let module =
        naga::front::wgsl::parse_str(SHADER_WGSL).unwrap_or_else(|e| panic!("{}", e.emit_to_string(SHADER_WGSL)));
    let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty());
    v.validate(&module).unwrap_or_else(|e| panic!("{}", e.emit_to_string(SHADER_WGSL)));
    let entries: Vec<&str> = module.entry_points.iter().map(|e| e.name.as_str()).collect();
    assert_eq!(entries, ["solve", "choose"]);
    for e in &module.entry_points {
        assert_eq!(e.workgroup_size, [io_adapters::gpu_ik::WORKGROUP_SIZE, 1, 1]);
    }
}

#[test]
fn cpu_answers_do_not_depend_on_the_thread_count() {
    let m = model();
    let (problems, _) = reachable(&m, 7, 71);
    let cap = Capacity { max_problems: 7, max_seeds: 3 };
    let batch = prepare_batch(&m, &problems, 3, 8).unwrap();
    let one = CpuIk::with_threads(&m, BatchIkConfig::default(), cap, 1).unwrap().solve(&batch).unwrap();
    let three = CpuIk::with_threads(&m, BatchIkConfig::default(), cap, 3).unwrap().solve(&batch).unwrap();
    let many = CpuIk::with_threads(&m, BatchIkConfig::default(), cap, 16).unwrap().solve(&batch).unwrap();
    assert_eq!(one, three);
    assert_eq!(one, many);
    assert!(one.iter().any(|a| a.converged), "a batch of reachable targets converges somewhere");
}

/// A 5-DoF chain with odd axes, a fixed joint, a continuous and a prismatic
/// joint (the same as in tests/kinematics.rs).
const ODD_AXES_URDF: &str = r#"<?xml version="1.0"?>
<robot name="odd">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="d"/><link name="e"/><link name="tool"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0.1 0.2 0.3" rpy="0.3 -0.2 0.9"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" velocity="1" effort="1"/></joint>
  <joint name="fixed1" type="fixed"><parent link="a"/><child link="b"/><origin xyz="0 0 0.25" rpy="1 0 0"/></joint>
  <joint name="j2" type="continuous"><parent link="b"/><child link="c"/>
    <origin xyz="0.05 0 0" rpy="0 0 0.4"/><axis xyz="1 1 0"/><limit velocity="1" effort="1"/></joint>
  <joint name="j3" type="prismatic"><parent link="c"/><child link="d"/>
    <origin xyz="0 0.1 0" rpy="0 0.5 0"/><axis xyz="0 0 -1"/><limit lower="-0.1" upper="0.3" velocity="0.5" effort="1"/></joint>
  <joint name="j4" type="revolute"><parent link="d"/><child link="e"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="-1 0 0"/><limit lower="-2" upper="2" velocity="1" effort="1"/></joint>
  <joint name="j5" type="revolute"><parent link="e"/><child link="tool"/>
    <origin xyz="0.02 0.03 0.04" rpy="0.1 0.2 0.3"/><axis xyz="0.2 -0.3 0.9"/><limit lower="-2" upper="2" velocity="1" effort="1"/></joint>
</robot>"#;

#[test]
fn odd_axes_prismatic_and_continuous_joints_match_rt_core_fk_on_both_backends() {
    use io_adapters::robot_description::{load_urdf_str, LoadOptions};
    let m = load_urdf_str(ODD_AXES_URDF, "odd.urdf", &LoadOptions::kinematics("tool")).unwrap().model;
    assert_eq!(m.dof(), 5);
    let (lb, ub) = joint_box(&m, 0.02);
    let mut rng = SeedRng::new(81);
    let mut kin = Kinematics::new();
    let mut exact = Vec::new();
    for _ in 0..16 {
        let mut q = rng.config(&m);
        for i in 0..5 {
            q[i] = q[i].clamp(lb[i], ub[i]);
        }
        forward_kinematics(&m, &q, &mut kin);
        exact.push(IkProblem { target: kin.world_t_tip, reference: q, seed: Some(q) });
    }
    // Seeded at the answer, one seed: the f32 FK of both backends must agree with
    // rt-core's f64 FK to within the convergence tolerance, so no iteration runs.
    let cap = Capacity { max_problems: 16, max_seeds: 8 };
    let one = prepare_batch(&m, &exact, 1, 1).unwrap();
    let mut runs = vec![("cpu", cpu(&m, cap).solve(&one).unwrap())];
    let mut g = gpu(&m, cap);
    if let Some(g) = g.as_mut() {
        runs.push(("gpu", g.solve(&one).unwrap()));
    }
    for (who, answers) in &runs {
        for (a, p) in answers.iter().zip(&exact) {
            assert!(a.converged && a.total_iterations == 0, "{who}: f32 FK disagrees with f64 FK: {a:?}");
            assert!(max_abs_diff(&a.q, &p.reference) < 1e-6, "{who}");
        }
    }
    // From random seeds: both backends find answers that rt-core's FK confirms, and agree.
    let problems: Vec<IkProblem> = exact.iter().map(|p| IkProblem { seed: None, ..*p }).collect();
    let batch = prepare_batch(&m, &problems, 8, 2).unwrap();
    let c = cpu(&m, cap).solve(&batch).unwrap();
    for (a, p) in c.iter().zip(&problems) {
        assert!(!a.converged || verify(&m, &p.target, &a.q).success, "{a:?}");
    }
    let rate = success_rate(&m, &problems, &c);
    assert!(rate >= 0.75, "CPU success rate {rate} on the odd chain");
    if let Some(g) = g.as_mut() {
        let gr = g.solve(&batch).unwrap();
        assert!((success_rate(&m, &problems, &gr) - rate).abs() <= 0.125, "GPU and CPU success rates differ");
        let same: Vec<_> = gr.iter().zip(&c).filter(|(a, b)| a.seed_index == b.seed_index).collect();
        assert!(same.len() >= 14, "same seed for {} of 16", same.len());
        for (a, b) in same {
            assert!(max_abs_diff(&a.q, &b.q) <= AGREEMENT_TOLERANCE_RAD, "{a:?} vs {b:?}");
        }
    }
}
