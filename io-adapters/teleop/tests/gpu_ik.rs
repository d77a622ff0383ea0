//! Batched multi-seed IK (`teleop_gpu_ik`): the WGSL shader on a real
//! wgpu adapter (Mesa's lavapipe in CI) against the CPU fallback, both checked
//! with rt-core's f64 forward kinematics.
//!
//! A missing adapter FAILS these tests (CI installs mesa-vulkan-drivers),
//! unless `TELEOP_GPU_TESTS=skip` is set, which skips only the GPU parts.
//! Batches are small (a few seconds on lavapipe in a debug build).

#![allow(clippy::needless_range_loop)]

use rt_core::geometry::{Box3, Capsule, HalfSpace, Primitive, Sphere};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::{Mat3, Transform, Vec3};
use rt_core::model::{JointVector, RobotModel, MAX_JOINTS};
use rt_core::obstacles::{Obstacle, ObstacleBuffer};
use rt_core::optimizer::SeedRng;
use teleop_gpu_ik::{
    choose_best, joint_box, prepare_batch, prepare_batch_from, verify, verify_with_obstacles, BackendChoice,
    BackendKind, BatchAnswer, BatchIk, BatchIkConfig, Capacity, CpuIk, GpuIk, GpuIkError, IkProblem, SeedOutcome,
    AGREEMENT_TOLERANCE_RAD, SHADER_WGSL,
};

fn model() -> RobotModel {
    teleop::demo::demo_model().expect("the FR3 model loads")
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
    let reference = teleop::commands::ik::default_reference(model);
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
    // The posture term gathers converged seeds near the same null-space
    // solution, so two backends may pick different seeds with (nearly) the
    // same answer: agreement is the same seed or the same joints.
    let agree = gr
        .iter()
        .zip(&c)
        .filter(|(a, b)| a.seed_index == b.seed_index || max_abs_diff(&a.q, &b.q) <= AGREEMENT_TOLERANCE_RAD)
        .count();
    // Measured on lavapipe: 27 of 32 (f32 rounding differences flip
    // accept/reject decisions of the damped steps, and then the path).
    assert!(agree as f64 >= 0.8 * 32.0, "the backends agree on only {agree} of 32 problems");
    let same: Vec<(&BatchAnswer, &BatchAnswer)> =
        gr.iter().zip(&c).filter(|(a, b)| a.seed_index == b.seed_index).collect();
    assert!(same.len() as f64 >= 0.7 * 32.0, "same seed chosen for only {} of 32 problems", same.len());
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
        clearance_m: f32::INFINITY,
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
    assert_eq!(entries, ["init", "solve", "choose", "probe_distance"]);
    for e in &module.entry_points {
        assert_eq!(e.workgroup_size, [teleop_gpu_ik::WORKGROUP_SIZE, 1, 1]);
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
    use teleop_description::robot_description::{load_urdf_str, LoadOptions};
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

const MARGIN: f64 = 0.03;

fn obstacle_buffer(prims: &[Primitive]) -> ObstacleBuffer {
    let mut b = ObstacleBuffer::new();
    for (i, p) in prims.iter().enumerate() {
        b.push(Obstacle { id: i as u32, primitive: *p, velocity: Vec3::zeros() }).unwrap();
    }
    b
}

fn random_primitive(rng: &mut SeedRng, kind: usize) -> Primitive {
    let mut u = || rng.next_f64() * 2.0 - 1.0;
    let c = Vec3::new(u() * 0.5, u() * 0.5, u() * 0.5);
    match kind {
        0 => Sphere { center: c, radius: 0.02 + 0.2 * u().abs() }.into(),
        1 => Capsule { a: c, b: c + Vec3::new(u(), u(), u()) * 0.3, radius: 0.02 + 0.1 * u().abs() }.into(),
        2 => Box3 {
            center: c,
            half_extents: Vec3::new(0.02 + 0.2 * u().abs(), 0.02 + 0.2 * u().abs(), 0.02 + 0.2 * u().abs()),
            rot: rt_core::math::rot_from_rpy(u() * 3.0, u() * 3.0, u() * 3.0),
        }
        .into(),
        _ => HalfSpace { normal: Vec3::new(u(), u(), u()).normalize(), offset: u() * 0.3 }.into(),
    }
}

#[test]
fn wgsl_and_cpu_sphere_distances_match_rt_core_f64_geometry() {
    let m = model();
    let mut rng = SeedRng::new(91);
    let prims: Vec<Primitive> = (0..32).map(|k| random_primitive(&mut rng, k % 4)).collect();
    let queries: Vec<(Vec3, f64)> = (0..200)
        .map(|_| {
            let c = Vec3::new(rng.next_f64() - 0.5, rng.next_f64() - 0.5, rng.next_f64() - 0.5) * 1.4;
            (c, 0.01 + 0.1 * rng.next_f64())
        })
        .collect();
    let mut runs = vec![("cpu", teleop_gpu_ik::probe_distances_cpu(&queries, &prims))];
    if let Some(mut g) = gpu(&m, Capacity { max_problems: 200, max_seeds: 32 }) {
        runs.push(("gpu", g.probe_distances(&queries, &prims).unwrap()));
    }
    for (who, got) in &runs {
        assert_eq!(got.len(), 200 * 32);
        let mut kinds_inside = [0usize; 4];
        for (qi, (c, r)) in queries.iter().enumerate() {
            for (k, p) in prims.iter().enumerate() {
                let exact = p.distance_to_sphere(c, *r);
                let (d, g) = got[qi * 32 + k];
                assert!(
                    (d as f64 - exact.distance).abs() <= 2e-6,
                    "{who}: query {qi} vs {p:?}: distance {d} vs f64 {}",
                    exact.distance
                );
                let gd = ((g[0] as f64 - exact.gradient.x).powi(2)
                    + (g[1] as f64 - exact.gradient.y).powi(2)
                    + (g[2] as f64 - exact.gradient.z).powi(2))
                .sqrt();
                assert!(gd <= 1e-4, "{who}: query {qi} vs {p:?}: gradient {g:?} vs f64 {:?}", exact.gradient);
                if exact.distance + r < 0.0 {
                    kinds_inside[k % 4] += 1;
                }
            }
        }
        // The random cases cover centres inside every kind of primitive too.
        assert!(kinds_inside.iter().all(|&n| n > 0), "{who}: {kinds_inside:?}");
    }
}

/// Reachable targets whose generating configuration keeps `MARGIN + 0.01` from `obs`.
fn clear_targets(m: &RobotModel, obs: &ObstacleBuffer, n: usize, rng_seed: u64) -> Vec<IkProblem> {
    let mut rng = SeedRng::new(rng_seed);
    let mut kin = Kinematics::new();
    let reference = teleop::commands::ik::default_reference(m);
    let mut out = Vec::new();
    while out.len() < n {
        let q = rng.config(m);
        forward_kinematics(m, &q, &mut kin);
        if teleop_gpu_ik::clearance(m, &kin, obs) >= MARGIN + 0.01 {
            out.push(IkProblem { target: kin.world_t_tip, reference, seed: None });
        }
    }
    out
}

#[test]
fn gpu_and_cpu_agree_with_obstacles_and_every_answer_is_collision_free_in_f64() {
    let m = model();
    let reference = teleop::commands::ik::default_reference(&m);
    let obs = teleop::bench_scene::obstacle_scene(&m, &reference, 12, 3, 5);
    assert_eq!(obs.len(), 12);
    let problems = clear_targets(&m, &obs, 24, 17);
    let cap = Capacity { max_problems: 24, max_seeds: 16 };
    let batch = prepare_batch(&m, &problems, 16, 3).unwrap().with_obstacles(&obs).unwrap();
    assert_eq!(batch.obstacle_count(), 12);
    let check = |answers: &[BatchAnswer], who: &str| {
        let mut ok = 0;
        for (a, p) in answers.iter().zip(&problems) {
            let v = verify_with_obstacles(&m, &p.target, &a.q, &obs, MARGIN);
            if a.converged {
                assert!(v.success, "{who}: converged in f32 but fails in f64: {a:?} {v:?}");
                assert!((v.min_clearance_m - a.min_clearance_m_f32 as f64).abs() < 1e-4, "{who}: {a:?} {v:?}");
                ok += 1;
            }
        }
        assert!(ok as f64 >= 0.8 * 24.0, "{who}: {ok} of 24 converged collision-free");
    };
    let c = cpu(&m, cap).solve(&batch).unwrap();
    check(&c, "cpu");
    let Some(mut g) = gpu(&m, cap) else { return };
    let gr = g.solve(&batch).unwrap();
    check(&gr, "gpu");
    let agree = gr
        .iter()
        .zip(&c)
        .filter(|(a, b)| a.seed_index == b.seed_index || max_abs_diff(&a.q, &b.q) <= AGREEMENT_TOLERANCE_RAD)
        .count();
    assert!(agree >= 21, "the backends agree on {agree} of 24");
    let same: Vec<_> = gr.iter().zip(&c).filter(|(a, b)| a.seed_index == b.seed_index).collect();
    assert!(same.len() >= 18, "same seed for {} of 24", same.len());
    for (a, b) in same {
        assert!(max_abs_diff(&a.q, &b.q) <= AGREEMENT_TOLERANCE_RAD, "{a:?} vs {b:?}");
    }
}

#[test]
fn the_collision_residual_routes_the_arm_around_an_obstacle() {
    let m = model();
    let cap = Capacity { max_problems: 1, max_seeds: 32 };
    // Seeded and referenced at a mid-range configuration, so that without
    // obstacles the answer is that configuration.
    let q_star: JointVector = [0.3, -0.4, 0.2, -2.0, 0.1, 1.8, 0.6, 0.0];
    let mut kin = Kinematics::new();
    forward_kinematics(&m, &q_star, &mut kin);
    let problems = vec![IkProblem { target: kin.world_t_tip, reference: q_star, seed: Some(q_star) }];
    let free = prepare_batch(&m, &problems, 32, 7).unwrap();
    let a_free = cpu(&m, cap).solve(&free).unwrap()[0];
    assert!(a_free.converged && max_abs_diff(&a_free.q, &q_star) < 1e-5, "{a_free:?}");
    // A ball right on an elbow sphere of the obstacle-free answer, far from the tip.
    forward_kinematics(&m, &a_free.q, &mut kin);
    let tip = kin.world_t_tip.pos;
    let (k, centre) = m
        .spheres()
        .iter()
        .enumerate()
        .filter(|(_, s)| s.frame == 4)
        .map(|(k, s)| (k, kin.world_t_frame[s.frame as usize].transform_point(&s.center_frame)))
        .max_by(|a, b| (a.1 - tip).norm().total_cmp(&(b.1 - tip).norm()))
        .expect("the FR3 model has spheres on frame 4");
    assert!((centre - tip).norm() > 0.2, "sphere {k} is near the tip");
    let obs = obstacle_buffer(&[Sphere { center: centre, radius: 0.02 }.into()]);
    let v_free = verify_with_obstacles(&m, &problems[0].target, &a_free.q, &obs, MARGIN);
    assert!(v_free.min_clearance_m < 0.0, "without obstacles the answer goes through the ball: {v_free:?}");
    let batch = prepare_batch(&m, &problems, 32, 7).unwrap().with_obstacles(&obs).unwrap();
    let mut runs = vec![("cpu", cpu(&m, cap).solve(&batch).unwrap()[0])];
    if let Some(mut g) = gpu(&m, cap) {
        runs.push(("gpu", g.solve(&batch).unwrap()[0]));
    }
    for (who, a) in runs {
        let v = verify_with_obstacles(&m, &problems[0].target, &a.q, &obs, MARGIN);
        assert!(a.converged && v.success, "{who}: {a:?} {v:?}");
        assert!(v.min_clearance_m >= MARGIN, "{who}: {v:?}");
        assert!(max_abs_diff(&a.q, &a_free.q) > 0.05, "{who}: the answer did not change");
    }
}

#[test]
fn the_posture_term_picks_the_null_space_solution_nearer_its_rest_configuration() {
    let m = model();
    let q_star: JointVector = [0.3, -0.4, 0.2, -2.0, 0.1, 1.8, 0.6, 0.0];
    let mut kin = Kinematics::new();
    forward_kinematics(&m, &q_star, &mut kin);
    let (mut rest_a, mut rest_b) = (q_star, q_star);
    rest_a[0] += 0.5;
    rest_a[2] += 0.5;
    rest_b[0] -= 0.5;
    rest_b[2] -= 0.5;
    let mut seed = q_star;
    seed[1] += 0.3;
    seed[3] += 0.3;
    seed[5] -= 0.3;
    let pr = |reference| IkProblem { target: kin.world_t_tip, reference, seed: Some(seed) };
    let problems = [pr(rest_a), pr(rest_b)];
    let batch = prepare_batch(&m, &problems, 1, 1).unwrap();
    let cap = Capacity { max_problems: 2, max_seeds: 1 };
    let dist = |a: &JointVector, b: &JointVector| (0..7).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt();
    let mut runs = vec![("cpu", cpu(&m, cap).solve(&batch).unwrap())];
    if let Some(mut g) = gpu(&m, cap) {
        runs.push(("gpu", g.solve(&batch).unwrap()));
    }
    for (who, r) in &runs {
        let (qa, qb) = (&r[0].q, &r[1].q);
        for (a, p) in r.iter().zip(&problems) {
            assert!(a.converged && verify(&m, &p.target, &a.q).success, "{who}: {a:?}");
        }
        assert!(max_abs_diff(qa, qb) > 0.05, "{who}: the rest configuration made no difference: {qa:?} {qb:?}");
        assert!(dist(qa, &rest_a) < dist(qb, &rest_a) && dist(qb, &rest_b) < dist(qa, &rest_b), "{who}");
    }
    // Without the posture term both problems are the same problem.
    let off = BatchIkConfig { w_posture: 0.0, ..BatchIkConfig::default() };
    let r = CpuIk::new(&m, off, cap).unwrap().solve(&batch).unwrap();
    assert!(r[0].converged && max_abs_diff(&r[0].q, &r[1].q) == 0.0, "{r:?}");
}

#[test]
fn a_lost_device_falls_back_to_the_cpu_under_auto_and_fails_under_gpu() {
    let m = model();
    let (problems, _) = reachable(&m, 6, 111);
    let cap = Capacity { max_problems: 6, max_seeds: 4 };
    let batch = prepare_batch(&m, &problems, 4, 2).unwrap();
    let expected = cpu(&m, cap).solve(&batch).unwrap();
    let mut auto = BatchIk::new(&m, BatchIkConfig::default(), cap, BackendChoice::Auto).unwrap();
    let BatchIk::Gpu(g) = &auto else {
        assert!(std::env::var("TELEOP_GPU_TESTS").as_deref() == Ok("skip"), "auto found no adapter");
        return;
    };
    g.force_device_loss();
    let got = auto.solve(&batch).unwrap();
    assert_eq!(got, expected, "the fallback's answers are the CPU solver's");
    assert_eq!(auto.kind(), BackendKind::Cpu);
    let reason = auto.fallback_reason().expect("the reason is kept").to_string();
    assert!(reason.contains("GPU failure"), "{reason}");
    assert_eq!(auto.solve(&batch).unwrap(), expected, "later batches stay on the CPU");
    let mut only = BatchIk::new(&m, BatchIkConfig::default(), cap, BackendChoice::Gpu).unwrap();
    if let BatchIk::Gpu(g) = &only {
        g.force_device_loss();
    }
    let e = only.solve(&batch).unwrap_err();
    assert!(matches!(e, GpuIkError::Device(_)), "{e:?}");
    assert_eq!(only.kind(), BackendKind::Gpu);
}

#[test]
fn obstacles_without_collision_spheres_or_in_another_frame_are_refused() {
    use teleop_description::robot_description::{load_urdf_str, LoadOptions};
    let bare = load_urdf_str(ODD_AXES_URDF, "odd.urdf", &LoadOptions::kinematics("tool")).unwrap().model;
    assert!(bare.spheres().is_empty());
    let obs = obstacle_buffer(&[Sphere { center: Vec3::new(0.3, 0.0, 0.3), radius: 0.05 }.into()]);
    let t = IkProblem { target: Transform::IDENTITY, reference: [0.0; MAX_JOINTS], seed: None };
    let batch = prepare_batch(&bare, &[t], 2, 1).unwrap().with_obstacles(&obs).unwrap();
    let e = CpuIk::new(&bare, BatchIkConfig::default(), Capacity { max_problems: 1, max_seeds: 2 })
        .unwrap()
        .solve(&batch)
        .unwrap_err();
    assert!(e.to_string().contains("no collision spheres"), "{e}");
    let e = CpuIk::new(
        &bare,
        BatchIkConfig { w_posture: -1.0, ..Default::default() },
        Capacity { max_problems: 1, max_seeds: 1 },
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("w_posture"), "{e}");
}
