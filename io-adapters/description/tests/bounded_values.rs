//! Geometry and limit values beyond physically sane magnitudes are refused
//! (issue 17 item 13, second part: a radius or origin of 1e308 was accepted,
//! FK printed `null` and IK returned zeros). Each error names the file, the
//! element and the value; the bounds are `teleop_description::bounds`.

use teleop_description::bounds::{MAX_EXTENT_M, MAX_POSITION_M};
use teleop_description::obstacles_file;
use teleop_description::robot_description::{
    load_urdf_file, load_urdf_str, BuiltinRobot, CollisionSource, DescriptionError, DynamicLimits, LoadOptions,
};

fn fr3_with(from: &str, to: &str) -> String {
    let text = BuiltinRobot::Fr3.urdf();
    assert_eq!(text.matches(from).count(), 1, "{from} is not unique in fr3.urdf");
    text.replace(from, to)
}

fn opts(collision: CollisionSource) -> LoadOptions {
    LoadOptions { base: None, tip: "fr3_hand_tcp".into(), collision, dynamic_limits: None }
}

fn tmp(name: &str, text: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("bounded-values-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// Load `urdf`, expect `OutOfBounds`, and check the message names all of `needles`.
fn refused(urdf: &str, collision: CollisionSource, needles: &[&str]) {
    let err = load_urdf_str(urdf, "bad.urdf", &opts(collision)).expect_err("refused");
    assert!(matches!(err, DescriptionError::OutOfBounds { .. }), "{err:?}");
    let msg = err.to_string();
    for n in ["bad.urdf"].iter().chain(needles) {
        assert!(msg.contains(n), "{msg:?} does not name {n:?}");
    }
}

#[test]
fn urdf_joint_origins_axes_and_limits_beyond_the_bounds_are_refused() {
    let joint1 = r#"<origin xyz="0.0 0.0 0.333" rpy="0.0 0.0 0.0"/>
    <axis xyz="0.0 0.0 1"/>
    <limit lower="-2.7437" upper="2.7437" velocity="2.62" effort="87"/>"#;
    for (bad, needles) in [
        (joint1.replace("0.333", "1e308"), ["joint 'fr3_joint1' origin xyz[2]", "1e308", "[-10, 10] m"]),
        (joint1.replace("0.0 0.0 0.333", "0.0 -11 0.333"), ["joint 'fr3_joint1' origin xyz[1]", "-11", "10"]),
        (joint1.replace(r#"rpy="0.0 0.0 0.0""#, r#"rpy="0.0 1e308 0.0""#), ["origin rpy[1]", "1e308", "rad"]),
        (
            joint1.replace(r#"<axis xyz="0.0 0.0 1"/>"#, r#"<axis xyz="0.0 0.0 1e308"/>"#),
            ["axis xyz[2]", "1e308", "norm"],
        ),
        (
            joint1.replace(r#"<axis xyz="0.0 0.0 1"/>"#, r#"<axis xyz="0.0 0.0 0.1"/>"#),
            ["'fr3_joint1' axis", "norm 0.1", ""],
        ),
        (
            joint1.replace(r#"upper="2.7437""#, r#"upper="1e308""#),
            ["joint 'fr3_joint1' limits (upper)", "1e308", "rad"],
        ),
        (joint1.replace(r#"lower="-2.7437""#, r#"lower="-100""#), ["joint 'fr3_joint1' limits (lower)", "-100", "rad"]),
        (
            joint1.replace(r#"velocity="2.62""#, r#"velocity="1e308""#),
            ["joint 'fr3_joint1' limits (velocity)", "1e308", "rad/s"],
        ),
        (
            joint1.replace(r#"velocity="2.62""#, r#"velocity="inf""#),
            ["joint 'fr3_joint1' limits (velocity)", "non-finite value inf", ""],
        ),
        (joint1.replace(r#"effort="87""#, r#"effort="1e308""#), ["joint 'fr3_joint1' limits (effort)", "1e308", "N m"]),
        (joint1.replace(r#"effort="87""#, r#"effort="-1""#), ["joint 'fr3_joint1' limits (effort)", "-1", "N m"]),
    ] {
        refused(&fr3_with(joint1, &bad), CollisionSource::None, &needles);
    }
    // A fixed joint's origin (the hand on the flange) is bounded as well.
    let tcp = r#"<child link="fr3_hand_tcp"/>
    <origin xyz="0.0 0.0 0.1034""#;
    let bad = fr3_with(tcp, &tcp.replace("0.1034", "1e308"));
    refused(&bad, CollisionSource::None, &["joint 'fr3_hand_tcp_joint' origin xyz[2]", "1e308"]);
    // The shipped robots are well within every bound.
    for r in [BuiltinRobot::Fr3, BuiltinRobot::Panda] {
        let o = LoadOptions {
            base: None,
            tip: r.default_tip(),
            collision: CollisionSource::Urdf { tolerance_m: 0.005 },
            dynamic_limits: None,
        };
        load_urdf_str(r.urdf(), r.name(), &o).unwrap_or_else(|e| panic!("{}: {e}", r.name()));
    }
}

#[test]
fn urdf_collision_radii_sizes_and_origins_beyond_the_bounds_are_refused() {
    let urdf = |link0_collision: &str| {
        fr3_with(
            r#"<collision>
      <origin xyz="-0.09 0.0 0.06" rpy="0 0 0"/>
      <geometry><sphere radius="0.06"/></geometry>"#,
            &format!("<collision>{link0_collision}"),
        )
    };
    let tol = CollisionSource::Urdf { tolerance_m: 0.005 };
    for (collision, needles) in [
        (
            r#"<origin xyz="-0.09 0.0 0.06" rpy="0 0 0"/><geometry><sphere radius="1e308"/></geometry>"#,
            vec!["link 'fr3_link0' collision[1] sphere radius", "1e308", "(0, 5] m"],
        ),
        (
            r#"<origin xyz="-0.09 0.0 1e308" rpy="0 0 0"/><geometry><sphere radius="0.06"/></geometry>"#,
            vec!["link 'fr3_link0' collision[1] origin xyz[2]", "1e308"],
        ),
        (
            r#"<origin xyz="0 0 0" rpy="0 0 0"/><geometry><box size="0.1 6 0.1"/></geometry>"#,
            vec!["link 'fr3_link0' collision[1] box size[1]", "6", "(0, 5] m"],
        ),
        (
            r#"<origin xyz="0 0 0" rpy="0 0 0"/><geometry><cylinder radius="0.05" length="1e308"/></geometry>"#,
            vec!["link 'fr3_link0' collision[1] cylinder length", "1e308"],
        ),
    ] {
        refused(&urdf(collision), tol.clone(), &needles);
    }
    // Kinematics only: collision geometry is not read, so not refused.
    let big = urdf(r#"<origin xyz="0 0 0" rpy="0 0 0"/><geometry><sphere radius="1e308"/></geometry>"#);
    assert!(load_urdf_str(&big, "k.urdf", &opts(CollisionSource::None)).is_ok());
    // At the bound it loads.
    let at =
        urdf(&format!(r#"<origin xyz="0 0 0" rpy="0 0 0"/><geometry><sphere radius="{MAX_EXTENT_M}"/></geometry>"#));
    load_urdf_str(&at, "at.urdf", &opts(tol)).expect("a radius of MAX_EXTENT_M loads");
}

#[test]
fn sphere_file_radii_and_centres_beyond_the_bounds_are_refused() {
    for (text, needles) in [
        ("fr3_link1 0 0 0 1e308\n", vec!["spheres.txt:1", "link 'fr3_link1' radius", "1e308", "(0, 5] m"]),
        ("# c\nfr3_link1 0 1e308 0 0.05\n", vec!["spheres.txt:2", "link 'fr3_link1' centre Y", "1e308", "10"]),
        ("fr3_link1 0 0 -10.5 0.05\n", vec!["centre Z", "-10.5"]),
    ] {
        let p = tmp("spheres.txt", text);
        let err = load_urdf_str(BuiltinRobot::Fr3.urdf(), "fr3", &opts(CollisionSource::SphereFile(p))).err();
        let msg = err.expect("refused").to_string();
        for n in &needles {
            assert!(msg.contains(n), "{text:?}: {msg:?} does not name {n:?}");
        }
    }
    let p = tmp("ok.txt", &format!("fr3_link1 {MAX_POSITION_M} 0 0 {MAX_EXTENT_M}\n"));
    load_urdf_str(BuiltinRobot::Fr3.urdf(), "fr3", &opts(CollisionSource::SphereFile(p))).expect("at the bounds");
}

#[test]
fn acceleration_and_jerk_limits_beyond_the_bounds_are_refused() {
    let p = tmp(
        "limits.json",
        r#"{"qdd_max": [10, 10, 10, 1e308, 10, 10, 10], "jerk_max": [5000, 5000, 5000, 5000, 5000, 5000, 5000]}"#,
    );
    let msg = DynamicLimits::from_file(&p).expect_err("refused").to_string();
    assert!(msg.contains("limits.json") && msg.contains("qdd_max[3]") && msg.contains("1e308"), "{msg}");
    let p = tmp(
        "jerk.json",
        r#"{"qdd_max": [10, 10, 10, 10, 10, 10, 10], "jerk_max": [5000, 5000, 5000, 5000, 5000, 5000, 2e6]}"#,
    );
    let msg = DynamicLimits::from_file(&p).expect_err("refused").to_string();
    assert!(msg.contains("jerk.json") && msg.contains("jerk_max[6]") && msg.contains("2e6"), "{msg}");
    // Given in code: the error also names the joint.
    let d = DynamicLimits { qdd_max: vec![10.0, 1e308, 10.0, 10.0, 10.0, 10.0, 10.0], jerk_max: vec![5000.0; 7] };
    let o = LoadOptions { dynamic_limits: Some(d), ..opts(CollisionSource::None) };
    let path = tmp("fr3.urdf", BuiltinRobot::Fr3.urdf());
    let msg = load_urdf_file(&path, &o).expect_err("refused").to_string();
    assert!(
        msg.contains("fr3.urdf") && msg.contains("qdd_max[1] (joint 'fr3_joint2')") && msg.contains("1e308"),
        "{msg}"
    );
}

#[test]
fn obstacle_positions_sizes_and_velocities_beyond_the_bounds_are_refused() {
    let doc = |o: &str| format!(r#"{{"frame": "world", "obstacles": [{o}]}}"#);
    for (o, needles) in [
        (
            r#"{"kind": "sphere", "center": [0, 0, 0], "radius": 1e308}"#,
            vec!["obstacles[0].radius", "1e308", "(0, 5] m"],
        ),
        (
            r#"{"kind": "sphere", "center": [1e308, 0, 0], "radius": 0.1}"#,
            vec!["obstacles[0].center[0]", "1e308", "[-10, 10] m"],
        ),
        (
            r#"{"kind": "capsule", "a": [0, 0, 0], "b": [0, 0, 1e308], "radius": 0.1}"#,
            vec!["obstacles[0].b[2]", "1e308"],
        ),
        (r#"{"kind": "capsule", "a": [0, 0, 0], "b": [0, 0, 1], "radius": 6}"#, vec!["obstacles[0].radius", "6"]),
        (
            r#"{"kind": "box", "center": [0, 0, 0], "half_extents": [0.1, 1e308, 0.1]}"#,
            vec!["obstacles[0].half_extents[1]", "1e308", "(0, 5] m"],
        ),
        (
            r#"{"kind": "box", "center": [0, -20, 0], "half_extents": [0.1, 0.1, 0.1]}"#,
            vec!["obstacles[0].center[1]", "-20"],
        ),
        (r#"{"kind": "halfspace", "normal": [0, 0, 1], "offset": 1e308}"#, vec!["obstacles[0].offset", "1e308"]),
        (r#"{"kind": "halfspace", "normal": [0, 0, 1e308], "offset": 0}"#, vec![]),
        (
            r#"{"kind": "sphere", "center": [0, 0, 0], "radius": 0.1, "velocity": [0, 1e308, 0]}"#,
            vec!["obstacles[0].velocity[1]", "1e308", "m/s"],
        ),
    ] {
        let text = doc(o);
        if needles.is_empty() {
            // A huge normal is only a direction: it normalises to +z (it overflowed to a zero normal).
            let b = obstacles_file::parse(&text).expect("a huge normal is a direction");
            let p = rt_core::math::Vec3::new(0.0, 0.0, 0.5);
            let d = b.as_slice()[0].primitive.distance_to_sphere(&p, 0.0).distance;
            assert!((d - 0.5).abs() < 1e-12, "{d}");
            continue;
        }
        let p = tmp("obstacles.json", &text);
        let msg = obstacles_file::read(&p).expect_err("refused");
        for n in ["obstacles.json"].iter().chain(&needles) {
            assert!(msg.contains(n), "{o}: {msg:?} does not name {n:?}");
        }
    }
}
