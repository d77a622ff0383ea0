//! FK of all links, and FK + tip Jacobian, per call, for the FR3 (7 joints).
use criterion::{criterion_group, criterion_main, Criterion};
use rt_core::kinematics::{forward_kinematics, tip_jacobian, Jacobian, Kinematics};
use rt_core::model::MAX_JOINTS;
use std::hint::black_box;
use teleop_description::robot_description::{load_builtin, BuiltinRobot, LoadOptions};

fn bench(c: &mut Criterion) {
    let model = load_builtin(BuiltinRobot::Fr3, &LoadOptions::kinematics("fr3_hand_tcp")).unwrap().model;
    let mut q = [0.0; MAX_JOINTS];
    q[..7].copy_from_slice(&[0.1, -0.7, 0.2, -2.3, 0.1, 1.6, 0.8]);
    let mut kin = Kinematics::new();
    let mut jac = Jacobian::zeros();
    let mut k = 0u64;
    c.bench_function("fk_all_links_fr3", |b| {
        b.iter(|| {
            k += 1;
            q[0] = (k & 1023) as f64 * 1e-3;
            forward_kinematics(&model, black_box(&q), &mut kin);
            black_box(&kin);
        })
    });
    c.bench_function("fk_plus_tip_jacobian_fr3", |b| {
        b.iter(|| {
            k += 1;
            q[0] = (k & 1023) as f64 * 1e-3;
            forward_kinematics(&model, black_box(&q), &mut kin);
            tip_jacobian(&model, &kin, &mut jac);
            black_box(&jac);
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
