//! Kinematics of the shipped and third-party robot descriptions, checked
//! against independent evaluations (the DH table of franka-facts.md, a naive
//! URDF walker built on nalgebra's `Rotation3`, and finite differences).

use nalgebra::{Isometry3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use rt_core::kinematics::{
    directional_point_jacobian, forward_kinematics, jacobian_at_point, link_pose, sphere_centers, tip_jacobian,
    Jacobian, Kinematics,
};
use rt_core::math::{so3_log, Transform, Vec3};
use rt_core::model::{RobotModel, MAX_JOINTS, MAX_SPHERES};
use std::f64::consts::PI;
use std::path::PathBuf;
use teleop_description::robot_description::{
    cover_box, cover_capsule, cover_cylinder, load_builtin, load_urdf_file, load_urdf_str, BuiltinRobot,
    CollisionSource, DescriptionError, LoadOptions,
};

fn fr3(tip: &str) -> RobotModel {
    load_builtin(BuiltinRobot::Fr3, &LoadOptions::kinematics(tip)).unwrap().model
}

fn fr3_with_spheres() -> RobotModel {
    let opts = LoadOptions {
        base: None,
        tip: "fr3_hand_tcp".into(),
        collision: CollisionSource::Urdf { tolerance_m: 0.005 },
        dynamic_limits: None,
    };
    load_builtin(BuiltinRobot::Fr3, &opts).unwrap().model
}

/// Modified DH (Craig): Rot_x(alpha) Trans_x(a) Rot_z(q) Trans_z(d), evaluated as 4x4 matrices.
fn dh_flange(q: &[f64]) -> Matrix4<f64> {
    const DH: [(f64, f64, f64); 7] = [
        (0.0, 0.0, 0.333),
        (0.0, -PI / 2.0, 0.0),
        (0.0, PI / 2.0, 0.316),
        (0.0825, PI / 2.0, 0.0),
        (-0.0825, -PI / 2.0, 0.384),
        (0.0, PI / 2.0, 0.0),
        (0.088, PI / 2.0, 0.0),
    ];
    let rx = |a: f64| Rotation3::from_axis_angle(&Vector3::x_axis(), a).to_homogeneous();
    let rz = |a: f64| Rotation3::from_axis_angle(&Vector3::z_axis(), a).to_homogeneous();
    let tx = |a: f64| Translation3::new(a, 0.0, 0.0).to_homogeneous();
    let tz = |d: f64| Translation3::new(0.0, 0.0, d).to_homogeneous();
    let mut t: Matrix4<f64> = Matrix4::identity();
    for (i, (a, alpha, d)) in DH.iter().enumerate() {
        t = t * rx(*alpha) * tx(*a) * rz(q[i]) * tz(*d);
    }
    t * tz(0.107)
}

fn to_h(t: &Transform) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    for r in 0..3 {
        for c in 0..3 {
            m[(r, c)] = t.rot[(r, c)];
        }
        m[(r, 3)] = t.pos[r];
    }
    m
}

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn config(&mut self, m: &RobotModel) -> [f64; MAX_JOINTS] {
        let mut q = [0.0; MAX_JOINTS];
        for (i, j) in m.joints().iter().enumerate() {
            let (lo, hi) = (j.limits.q_min.max(-PI), j.limits.q_max.min(PI));
            q[i] = lo + (hi - lo) * self.next();
        }
        q
    }
}

#[test]
fn fr3_fk_matches_dh_table() {
    let flange = fr3("fr3_link8");
    let tcp = fr3("fr3_hand_tcp");
    let mut rng = Lcg(7);
    let mut kin = Kinematics::new();
    let hand = Rotation3::from_axis_angle(&Vector3::z_axis(), -PI / 4.0).to_homogeneous()
        * Translation3::new(0.0, 0.0, 0.1034).to_homogeneous();
    for _ in 0..2000 {
        let q = rng.config(&flange);
        let want = dh_flange(&q);
        forward_kinematics(&flange, &q, &mut kin);
        assert!((to_h(&kin.world_t_tip) - want).abs().max() < 1e-12, "flange at {q:?}");
        forward_kinematics(&tcp, &q, &mut kin);
        assert!((to_h(&kin.world_t_tip) - want * hand).abs().max() < 1e-12, "tcp at {q:?}");
    }
}

#[test]
fn ready_pose_tcp_is_where_franka_documents_it() {
    let m = fr3("fr3_hand_tcp");
    let mut q = [0.0; MAX_JOINTS];
    q[..7].copy_from_slice(&[0.0, -PI / 4.0, 0.0, -3.0 * PI / 4.0, 0.0, PI / 2.0, PI / 4.0]);
    let mut kin = Kinematics::new();
    forward_kinematics(&m, &q, &mut kin);
    let p = kin.world_t_tip.pos;
    assert!((p - Vec3::new(0.3069, 0.0, 0.4869)).norm() < 2e-4, "{p:?}");
    // Gripper pointing down: tool z = -world z.
    assert!((kin.world_t_tip.rot.column(2) - Vec3::new(0.0, 0.0, -1.0)).norm() < 1e-9);
}

/// Finite-difference Jacobian at the tip: linear from positions, angular from log(R+ R^T).
fn fd_jacobian(m: &RobotModel, q: &[f64; MAX_JOINTS]) -> Jacobian {
    let h = 1e-6;
    let mut j = Jacobian::zeros();
    let mut kp = Kinematics::new();
    let mut km = Kinematics::new();
    for c in 0..m.dof() {
        let (mut qp, mut qm) = (*q, *q);
        qp[c] += h;
        qm[c] -= h;
        forward_kinematics(m, &qp, &mut kp);
        forward_kinematics(m, &qm, &mut km);
        let dp = (kp.world_t_tip.pos - km.world_t_tip.pos) / (2.0 * h);
        let dw = so3_log(&(kp.world_t_tip.rot * km.world_t_tip.rot.transpose())) / (2.0 * h);
        for r in 0..3 {
            j[(r, c)] = dp[r];
            j[(r + 3, c)] = dw[r];
        }
    }
    j
}

#[test]
fn tip_jacobian_matches_finite_differences() {
    for robot in [BuiltinRobot::Fr3, BuiltinRobot::Panda] {
        let m = load_builtin(robot, &LoadOptions::kinematics(&robot.default_tip())).unwrap().model;
        let mut rng = Lcg(11);
        let mut kin = Kinematics::new();
        let mut j = Jacobian::zeros();
        for _ in 0..500 {
            let q = rng.config(&m);
            forward_kinematics(&m, &q, &mut kin);
            tip_jacobian(&m, &kin, &mut j);
            let fd = fd_jacobian(&m, &q);
            assert!((j - fd).abs().max() < 1e-7, "{robot:?} at {q:?}:\n{j}\n{fd}");
        }
    }
}

#[test]
fn point_jacobians_on_every_link_match_finite_differences() {
    let m = fr3_with_spheres();
    let mut rng = Lcg(5);
    let mut kin = Kinematics::new();
    let mut kp = Kinematics::new();
    let mut c0 = [Vec3::zeros(); MAX_SPHERES];
    let mut cp = [Vec3::zeros(); MAX_SPHERES];
    let mut j = Jacobian::zeros();
    let mut dj = [0.0; MAX_JOINTS];
    for _ in 0..100 {
        let q = rng.config(&m);
        forward_kinematics(&m, &q, &mut kin);
        sphere_centers(&m, &kin, &mut c0);
        for (k, s) in m.spheres().iter().enumerate() {
            jacobian_at_point(&m, &kin, s.frame as usize, &c0[k], &mut j);
            let g = Vec3::new(0.3, -0.8, 0.5).normalize();
            directional_point_jacobian(&m, &kin, s.frame as usize, &c0[k], &g, &mut dj);
            for c in 0..m.dof() {
                let mut q2 = q;
                q2[c] += 1e-7;
                forward_kinematics(&m, &q2, &mut kp);
                sphere_centers(&m, &kp, &mut cp);
                let fd = (cp[k] - c0[k]) / 1e-7;
                let col = Vec3::new(j[(0, c)], j[(1, c)], j[(2, c)]);
                assert!((fd - col).norm() < 1e-5, "sphere {k} joint {c}");
                assert!((g.dot(&col) - dj[c]).abs() < 1e-12);
            }
        }
    }
}

/// A naive URDF evaluator: origin * Rot(axis, q) along the chain, with nalgebra.
fn naive_urdf_fk(xml: &str, tip: &str, q: &[f64]) -> Isometry3<f64> {
    let robot = urdf_rs::read_from_string(xml).unwrap();
    let mut chain = Vec::new();
    let mut at = tip.to_string();
    while let Some(j) = robot.joints.iter().find(|j| j.child.link == at) {
        chain.push(j.clone());
        at = j.parent.link.clone();
    }
    chain.reverse();
    let mut t = Isometry3::identity();
    let mut k = 0;
    for j in chain {
        let o = Isometry3::from_parts(
            Translation3::new(j.origin.xyz[0], j.origin.xyz[1], j.origin.xyz[2]),
            UnitQuaternion::from_euler_angles(j.origin.rpy[0], j.origin.rpy[1], j.origin.rpy[2]),
        );
        t *= o;
        let axis = Vector3::new(j.axis.xyz[0], j.axis.xyz[1], j.axis.xyz[2]).normalize();
        let moving = j.mimic.is_none();
        match j.joint_type {
            urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous if moving => {
                t *= UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), q[k]);
                k += 1;
            }
            urdf_rs::JointType::Prismatic if moving => {
                t *= Translation3::from(axis * q[k]);
                k += 1;
            }
            _ => {}
        }
    }
    t
}

fn iso_to_transform(i: &Isometry3<f64>) -> Transform {
    let r = i.rotation.to_rotation_matrix();
    Transform::new(*r.matrix(), i.translation.vector)
}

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
fn arbitrary_axes_and_joint_kinds_match_a_naive_urdf_walk() {
    let m = load_urdf_str(ODD_AXES_URDF, "odd.urdf", &LoadOptions::kinematics("tool")).unwrap().model;
    assert_eq!(m.dof(), 5);
    let mut rng = Lcg(3);
    let mut kin = Kinematics::new();
    let mut j = Jacobian::zeros();
    for _ in 0..300 {
        let mut q = [0.0; MAX_JOINTS];
        for (i, v) in q.iter_mut().take(5).enumerate() {
            *v = if i == 2 { -0.1 + 0.4 * rng.next() } else { -2.0 + 4.0 * rng.next() };
        }
        let want = iso_to_transform(&naive_urdf_fk(ODD_AXES_URDF, "tool", &q[..5]));
        forward_kinematics(&m, &q, &mut kin);
        assert!((to_h(&kin.world_t_tip) - to_h(&want)).abs().max() < 1e-12);
        tip_jacobian(&m, &kin, &mut j);
        assert!((j - fd_jacobian(&m, &q)).abs().max() < 1e-7);
        // Every link pose matches too (frames re-expressed internally about +z).
        for l in m.links() {
            let w = iso_to_transform(&naive_urdf_fk(ODD_AXES_URDF, &l.name, &q[..5]));
            assert!((to_h(&link_pose(&kin, l)) - to_h(&w)).abs().max() < 1e-12, "link {}", l.name);
        }
    }
}

/// The Panda URDF of example-robot-data (installed from PyPI by .ci/run).
fn third_party_panda() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("TELEOP_THIRD_PARTY_PANDA_URDF") {
        return Some(PathBuf::from(p));
    }
    let out = std::process::Command::new("python3")
        .args(["-c", "import sysconfig;print(sysconfig.get_paths()['purelib'])"])
        .output()
        .ok()?;
    let site = String::from_utf8(out.stdout).ok()?;
    let p = PathBuf::from(site.trim())
        .join("cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf");
    p.exists().then_some(p)
}

#[test]
fn third_party_panda_urdf_with_meshes_agrees_with_our_panda() {
    let Some(path) = third_party_panda() else {
        assert!(std::env::var("CI").is_err(), "CI must install example-robot-data (pip) for this test");
        eprintln!("skipped: example-robot-data not installed (pip install example-robot-data)");
        return;
    };
    let xml = std::fs::read_to_string(&path).unwrap();
    assert!(xml.contains("package://"), "expected a URDF with package:// meshes");
    for tip in ["panda_link8", "panda_hand_tcp"] {
        let theirs = load_urdf_file(&path, &LoadOptions::kinematics(tip)).unwrap();
        assert!(!theirs.mesh_only_links.is_empty(), "their collision geometry is meshes");
        assert!(theirs.model.dynamic_limits_known(), "panda joint names pick the Panda table");
        let ours = load_builtin(BuiltinRobot::Panda, &LoadOptions::kinematics(tip)).unwrap().model;
        assert_eq!(theirs.model.dof(), 7);
        for (a, b) in theirs.model.joints().iter().zip(ours.joints()) {
            assert_eq!(a.name, b.name);
            assert_eq!(a.limits, b.limits, "{}", a.name);
        }
        let mut rng = Lcg(17);
        let (mut k1, mut k2) = (Kinematics::new(), Kinematics::new());
        for _ in 0..1000 {
            let q = rng.config(&ours);
            forward_kinematics(&theirs.model, &q, &mut k1);
            forward_kinematics(&ours, &q, &mut k2);
            assert!((to_h(&k1.world_t_tip) - to_h(&k2.world_t_tip)).abs().max() < 1e-12, "{tip} at {q:?}");
        }
    }
    // Asking for spheres from a mesh-only URDF names the link and the remedy.
    let opts = LoadOptions {
        base: None,
        tip: "panda_hand_tcp".into(),
        collision: CollisionSource::Urdf { tolerance_m: 0.005 },
        dynamic_limits: None,
    };
    let err = load_urdf_file(&path, &opts).unwrap_err();
    assert!(matches!(err, DescriptionError::MeshOnlyLink { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("panda_link0") && msg.contains("--spheres"), "{msg}");
}

#[test]
fn sphere_file_supplies_spheres_for_a_mesh_urdf() {
    let dir = tempdir();
    let spheres = dir.join("panda.spheres");
    std::fs::write(&spheres, "# link x y z r\npanda_link3 0 0 -0.145 0.065\npanda_hand 0 0 0.04 0.05\n").unwrap();
    let urdf = BuiltinRobot::Panda.urdf();
    let opts = LoadOptions {
        base: None,
        tip: "panda_hand_tcp".into(),
        collision: CollisionSource::SphereFile(spheres.clone()),
        dynamic_limits: None,
    };
    let m = load_urdf_str(urdf, "panda.urdf", &opts).unwrap().model;
    assert_eq!(m.spheres().len(), 2);
    std::fs::write(&spheres, "panda_link3 0 0 -0.145\n").unwrap();
    let err = load_urdf_str(urdf, "panda.urdf", &opts).unwrap_err().to_string();
    assert!(err.contains(":1:") && err.contains("LINK X Y Z RADIUS"), "{err}");
    std::fs::write(&spheres, "nosuchlink 0 0 0 0.1\n").unwrap();
    let err = load_urdf_str(urdf, "panda.urdf", &opts).unwrap_err().to_string();
    assert!(err.contains("nosuchlink"), "{err}");
}

fn tempdir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-test-{}-{:?}", std::process::id(), std::thread::current().id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn load_err(xml: &str, tip: &str) -> String {
    load_urdf_str(xml, "bad.urdf", &LoadOptions::kinematics(tip)).unwrap_err().to_string()
}

fn two_joint(j1_extra: &str, axis: &str, origin: &str) -> String {
    format!(
        r#"<robot name="r"><link name="l0"/><link name="l1"/><link name="l2"/>
        <joint name="j1" type="revolute"><parent link="l0"/><child link="l1"/>{origin}<axis xyz="{axis}"/>
          <limit lower="-1" upper="1" velocity="1" effort="1"/></joint>
        <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>{j1_extra}<axis xyz="0 0 1"/>
          <limit lower="-1" upper="1" velocity="1" effort="1"/></joint></robot>"#
    )
}

#[test]
fn bad_urdfs_give_clear_errors() {
    let ok = two_joint("", "0 0 1", r#"<origin xyz="0 0 0.1"/>"#);
    assert!(load_urdf_str(&ok, "ok.urdf", &LoadOptions::kinematics("l2")).is_ok());

    let e = load_err(&ok, "nope");
    assert!(e.contains("tip link 'nope'") && e.contains("bad.urdf"), "{e}");

    let e = load_urdf_str(&ok, "bad.urdf", &LoadOptions { base: Some("zz".into()), ..LoadOptions::kinematics("l2") })
        .unwrap_err()
        .to_string();
    assert!(e.contains("base link 'zz'"), "{e}");

    let e = load_urdf_str(&ok, "bad.urdf", &LoadOptions { base: Some("l2".into()), ..LoadOptions::kinematics("l1") })
        .unwrap_err()
        .to_string();
    assert!(e.contains("not an ancestor"), "{e}");

    let e = load_err(&two_joint("", "0 0 0", ""), "l2");
    assert!(e.contains("joint 'j1'") && e.contains("zero length"), "{e}");

    let e = load_err(&two_joint("", "0 0 1", r#"<origin xyz="0 NaN 0.1"/>"#), "l2");
    assert!(e.contains("joint 'j1'") && e.contains("non-finite"), "{e}");

    let e = load_err(&two_joint("", "0 0 1", r#"<origin xyz="0 0 0" rpy="nan 0 0"/>"#), "l2");
    assert!(e.contains("joint 'j1'"), "{e}");

    let unknown = ok.replacen(r#"name="j2" type="revolute""#, r#"name="j2" type="screw""#, 1);
    let e = load_err(&unknown, "l2");
    assert!(e.contains("joint 'j2'") && e.contains("screw"), "{e}");

    let floating = ok.replacen(r#"name="j2" type="revolute""#, r#"name="j2" type="floating""#, 1);
    let e = load_err(&floating, "l2");
    assert!(e.contains("joint 'j2'") && e.contains("floating"), "{e}");

    let cycle = r#"<robot name="r"><link name="a"/><link name="b"/>
        <joint name="ab" type="fixed"><parent link="a"/><child link="b"/></joint>
        <joint name="ba" type="fixed"><parent link="b"/><child link="a"/></joint></robot>"#;
    let e = load_err(cycle, "b");
    assert!(e.contains("cycle"), "{e}");

    let no_limits = ok.replacen(r#"<limit lower="-1" upper="1" velocity="1" effort="1"/>"#, "", 1);
    let e = load_err(&no_limits, "l2");
    assert!(e.contains("joint 'j1'") && e.contains("limits"), "{e}");

    let e = load_err("<robot name='r'><link name='a'>", "a");
    assert!(e.contains("bad.urdf") && e.contains("not a readable URDF"), "{e}");

    let mesh = r#"<robot name="r"><link name="l0"/><link name="l1"><collision><geometry><mesh filename="package://x/l1.stl"/></geometry></collision></link>
        <joint name="j1" type="revolute"><parent link="l0"/><child link="l1"/><axis xyz="0 0 1"/>
          <limit lower="-1" upper="1" velocity="1" effort="1"/></joint></robot>"#;
    let opts = LoadOptions {
        base: None,
        tip: "l1".into(),
        collision: CollisionSource::Urdf { tolerance_m: 0.005 },
        dynamic_limits: None,
    };
    let e = load_urdf_str(mesh, "mesh.urdf", &opts).unwrap_err().to_string();
    assert!(e.contains("link 'l1'") && e.contains("only mesh") && e.contains("--spheres"), "{e}");
    assert!(load_urdf_str(mesh, "mesh.urdf", &LoadOptions::kinematics("l1")).is_ok());
}

#[test]
fn too_many_joints_is_an_error() {
    let mut xml = String::from(r#"<robot name="r"><link name="l0"/>"#);
    for i in 1..=9 {
        xml += &format!(
            r#"<link name="l{i}"/><joint name="j{i}" type="revolute"><parent link="l{}"/><child link="l{i}"/>
            <axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1" effort="1"/></joint>"#,
            i - 1
        );
    }
    xml += "</robot>";
    assert!(load_urdf_str(&xml, "r", &LoadOptions::kinematics("l8")).is_ok());
    let e = load_err(&xml, "l9");
    assert!(e.contains("joint 'j9'") && e.contains("more than 8"), "{e}");
}

fn segment_distance(p: &Vec3, a: &Vec3, b: &Vec3) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.dot(&ab).max(1e-12)).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

#[test]
fn collision_spheres_sit_on_the_arm_at_every_configuration() {
    let m = fr3_with_spheres();
    assert!(m.spheres().len() >= 40 && m.spheres().len() <= MAX_SPHERES, "{}", m.spheres().len());
    let mut kin = Kinematics::new();
    let mut centres = [Vec3::zeros(); MAX_SPHERES];
    let mut rng = Lcg(23);
    for _ in 0..200 {
        let q = rng.config(&m);
        forward_kinematics(&m, &q, &mut kin);
        sphere_centers(&m, &kin, &mut centres);
        // The arm's skeleton: base, joint origins, flange, TCP.
        let mut pts: Vec<Vec3> = vec![Vec3::zeros()];
        pts.extend(kin.world_t_frame[1..=7].iter().map(|f| f.pos));
        pts.push(kin.world_t_tip.pos);
        for (k, s) in m.spheres().iter().enumerate() {
            let d = pts.windows(2).map(|w| segment_distance(&centres[k], &w[0], &w[1])).fold(f64::MAX, f64::min);
            // Every sphere centre is within 0.13 m of the skeleton (link5's offset capsule is the farthest at 0.08 m + ends).
            assert!(d < 0.13, "sphere {k} on link {} is {d} m off the arm", m.links()[s.link as usize].name);
        }
        // The hand spheres straddle the TCP axis between the flange and the TCP.
        let hand = m.link("fr3_hand").unwrap();
        let hand_pose = link_pose(&kin, hand);
        for (k, s) in m.spheres().iter().enumerate() {
            if m.links()[s.link as usize].name == "fr3_hand" {
                let local = hand_pose.inverse().transform_point(&centres[k]);
                assert!(local.z > 0.0 && local.z < 0.11 && local.x.abs() < 1e-9, "{local:?}");
            }
        }
    }
}

fn covered(p: &Vec3, spheres: &[(Vec3, f64)]) -> bool {
    spheres.iter().any(|(c, r)| (p - c).norm() <= r + 1e-12)
}

#[test]
fn sphere_coverings_cover_their_primitives_within_tolerance() {
    let tol = 0.005;
    let mut rng = Lcg(31);
    for _ in 0..50 {
        let r = 0.01 + 0.08 * rng.next();
        let len = 0.3 * rng.next();
        let a = Vec3::new(rng.next(), rng.next(), rng.next());
        let dir = Vec3::new(rng.next() - 0.5, rng.next() - 0.5, rng.next() - 0.5).normalize();
        let b = a + dir * len;
        let mut caps = Vec::new();
        cover_capsule(&a, &b, r, tol, &mut caps);
        let perp = dir.cross(&Vec3::new(0.3, 0.5, 0.7)).normalize();
        let perp2 = dir.cross(&perp);
        for _ in 0..2000 {
            // A random point of the capsule surface.
            let t = rng.next();
            let ang = 2.0 * PI * rng.next();
            let radial = perp * ang.cos() + perp2 * ang.sin();
            let p = a + (b - a) * t + radial * r;
            assert!(covered(&p, &caps), "capsule surface point not covered");
            // And the union does not reach beyond tol.
            assert!(segment_distance(&(a + (b - a) * t + radial * (r + tol + 1e-6)), &a, &b) > r + tol);
        }
        for (c, rad) in &caps {
            assert!(segment_distance(c, &a, &b) < 1e-12 && (*rad - (r + tol)).abs() < 1e-12);
        }
        // Cylinder (axis z of t): the surface and the end discs are covered.
        let t = Transform::from_xyz_rpy([0.1, -0.2, 0.3], [rng.next(), rng.next(), rng.next()]);
        let mut cyl = Vec::new();
        cover_cylinder(&t, r, len, tol, &mut cyl);
        for _ in 0..2000 {
            let z = (rng.next() - 0.5) * len;
            let ang = 2.0 * PI * rng.next();
            let rr = if rng.next() < 0.5 { r } else { r * rng.next() };
            let zz = if rr < r { len / 2.0 * if rng.next() < 0.5 { -1.0 } else { 1.0 } } else { z };
            let p = t.transform_point(&Vec3::new(rr * ang.cos(), rr * ang.sin(), zz));
            assert!(covered(&p, &cyl), "cylinder point not covered (len {len})");
        }
        // Box: every corner and random surface points covered.
        let size = [0.02 + 0.2 * rng.next(), 0.02 + 0.2 * rng.next(), 0.02 + 0.2 * rng.next()];
        let mut bx = Vec::new();
        cover_box(&t, size, tol, &mut bx);
        for _ in 0..2000 {
            let mut local =
                Vec3::new((rng.next() - 0.5) * size[0], (rng.next() - 0.5) * size[1], (rng.next() - 0.5) * size[2]);
            let axis = (rng.next() * 3.0) as usize % 3;
            local[axis] = size[axis] / 2.0 * if rng.next() < 0.5 { -1.0 } else { 1.0 };
            assert!(covered(&t.transform_point(&local), &bx), "box point not covered");
        }
    }
}

#[test]
fn capsule_triples_in_the_shipped_urdf_become_capsules() {
    let m = fr3_with_spheres();
    // 12 capsules of franka-facts.md; each becomes >= 2 spheres of radius r + 5 mm.
    let radii: Vec<f64> = m.spheres().iter().map(|s| s.radius).collect();
    for r in [0.065, 0.055, 0.045, 0.035, 0.03, 0.025] {
        assert!(radii.iter().any(|x| (x - r).abs() < 1e-12), "no sphere of radius {r}");
    }
    assert!(radii.iter().all(|r| [0.065, 0.055, 0.045, 0.035, 0.03, 0.025].iter().any(|x| (x - r).abs() < 1e-12)));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]
    #[test]
    fn fk_rotations_are_proper_and_jacobian_matches_over_the_joint_ranges(
        u in proptest::collection::vec(0.0f64..1.0, 7)
    ) {
        let m = fr3("fr3_hand_tcp");
        let mut q = [0.0; MAX_JOINTS];
        for (i, j) in m.joints().iter().enumerate() {
            q[i] = j.limits.q_min + (j.limits.q_max - j.limits.q_min) * u[i];
        }
        let mut kin = Kinematics::new();
        forward_kinematics(&m, &q, &mut kin);
        for f in kin.world_t_frame.iter().take(8).chain(std::iter::once(&kin.world_t_tip)) {
            prop_assert!((f.rot.transpose() * f.rot - nalgebra::Matrix3::identity()).abs().max() < 1e-12);
            prop_assert!((f.rot.determinant() - 1.0).abs() < 1e-12);
        }
        let want = dh_flange(&q);
        let flange = kin.world_t_frame[7].mul(&Transform::from_xyz_rpy([0.0, 0.0, 0.107], [0.0; 3]));
        prop_assert!((to_h(&flange) - want).abs().max() < 1e-12);
        let mut j = Jacobian::zeros();
        tip_jacobian(&m, &kin, &mut j);
        prop_assert!((j - fd_jacobian(&m, &q)).abs().max() < 1e-7);
    }
}
