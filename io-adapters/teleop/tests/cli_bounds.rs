//! Hostile description files through the binary (issue 17 item 13): values
//! beyond physically sane magnitudes (1e308 as an origin or a radius: FK
//! printed `null`, IK returned zeros) and a 20,000-deep URDF (it overflowed
//! the stack: exit 134) are clean errors that name the file, the element and
//! the value: exit 2 from `teleop fk` / `teleop ik` and from a bad
//! calibration in `teleop serve --check`, exit 4 (robot not loadable) from a
//! bad `robot.urdf` in `teleop serve --check`.

use std::path::PathBuf;
use std::process::{Command, Output};

const READY: &str = "0,-0.7853981633974483,0,-2.356194490192345,0,1.5707963267948966,0.7853981633974483";

fn teleop(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_teleop")).args(args).output().expect("cannot run teleop")
}

fn write(name: &str, text: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-cli-bounds-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn fr3_urdf() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../robots/fr3.urdf")).unwrap()
}

/// The shipped FR3 with one unique piece of text replaced.
fn fr3_with(from: &str, to: &str) -> String {
    let t = fr3_urdf();
    assert_eq!(t.matches(from).count(), 1, "{from}");
    t.replace(from, to)
}

fn deep(n: usize) -> String {
    format!("<?xml version=\"1.0\"?>\n<robot name=\"deep\">\n{}{}\n</robot>\n", "<a>".repeat(n), "</a>".repeat(n))
}

/// Expect exit `code`, nothing on stdout, and every needle on stderr.
fn fails(out: &Output, code: i32, needles: &[&str], what: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{what}: {stderr}");
    assert!(out.stdout.is_empty(), "{what} printed {:?}", String::from_utf8_lossy(&out.stdout));
    for n in needles {
        assert!(stderr.contains(n), "{what}: stderr {stderr:?} does not name {n:?}");
    }
}

/// `teleop serve --check` on an in-process configuration with `robot` as the `[robot]` body plus `extra`.
fn serve_check(name: &str, robot: &str, extra: &str) -> Output {
    let cfg = write(name, &format!("version = 1\n[robot]\n{robot}\n[plant]\nkind = \"in-process\"\n{extra}"));
    teleop(&["serve", "--config", cfg.to_str().unwrap(), "--check"])
}

#[test]
fn fk_refuses_a_urdf_origin_of_1e308_naming_the_joint_and_the_value() {
    let good = write("good.urdf", &fr3_urdf());
    let ok = teleop(&["fk", "--urdf", good.to_str().unwrap(), "--tip", "fr3_hand_tcp", "--q", READY]);
    assert_eq!(ok.status.code(), Some(0), "{}", String::from_utf8_lossy(&ok.stderr));
    let bad = write("origin.urdf", &fr3_with(r#"<origin xyz="0.0 0.0 0.333""#, r#"<origin xyz="0.0 0.0 1e308""#));
    let out = teleop(&["fk", "--urdf", bad.to_str().unwrap(), "--tip", "fr3_hand_tcp", "--q", READY]);
    fails(&out, 2, &["origin.urdf", "joint 'fr3_joint1' origin xyz[2]", "1e308"], "fk origin 1e308");
    let bad = write(
        "vel.urdf",
        &fr3_with(
            r#"velocity="2.62" effort="87"/>
  </joint>
  <joint name="fr3_joint2""#,
            r#"velocity="1e308" effort="87"/>
  </joint>
  <joint name="fr3_joint2""#,
        ),
    );
    let out = teleop(&["fk", "--urdf", bad.to_str().unwrap(), "--tip", "fr3_hand_tcp", "--q", READY]);
    fails(&out, 2, &["vel.urdf", "joint 'fr3_joint1' limits (velocity)", "1e308"], "fk velocity 1e308");
}

#[test]
fn fk_refuses_a_sphere_file_radius_and_a_limits_sidecar_beyond_the_bounds() {
    let s = write("spheres.txt", "fr3_link3 0 0 0 0.05\nfr3_link4 0 0 0 1e308\n");
    let out = teleop(&["fk", "--robot", "fr3", "--spheres", s.to_str().unwrap(), "--q", READY]);
    fails(&out, 2, &["spheres.txt:2", "link 'fr3_link4' radius", "1e308"], "fk sphere radius");
    let l = write(
        "limits.json",
        r#"{"qdd_max": [10, 10, 10, 10, 10, 10, 1e308], "jerk_max": [5000, 5000, 5000, 5000, 5000, 5000, 5000]}"#,
    );
    let out = teleop(&["fk", "--robot", "fr3", "--limits", l.to_str().unwrap(), "--q", READY]);
    fails(&out, 2, &["limits.json", "qdd_max[6]", "1e308"], "fk qdd_max");
}

#[test]
fn ik_refuses_an_obstacle_radius_of_1e308() {
    let o = write(
        "obstacles.json",
        r#"{"frame": "world", "obstacles": [{"kind": "sphere", "center": [0.5, 0, 0.3], "radius": 1e308}]}"#,
    );
    let out = teleop(&["ik", "--robot", "fr3", "--target", "0.4,0,0.5,1,0,0,0", "--obstacles", o.to_str().unwrap()]);
    fails(&out, 2, &["obstacles.json", "obstacles[0].radius", "1e308"], "ik obstacle radius");
}

#[test]
fn serve_check_refuses_a_collision_radius_and_a_calibration_translation_of_1e308() {
    let urdf = write(
        "radius.urdf",
        &fr3_with(
            r#"<collision>
      <origin xyz="-0.09 0.0 0.06" rpy="0 0 0"/>
      <geometry><sphere radius="0.06"/></geometry>"#,
            r#"<collision>
      <origin xyz="-0.09 0.0 0.06" rpy="0 0 0"/>
      <geometry><sphere radius="1e308"/></geometry>"#,
        ),
    );
    let robot = format!("urdf = \"{}\"\ntip = \"fr3_hand_tcp\"", urdf.display());
    let out = serve_check("radius.toml", &robot, "");
    fails(&out, 4, &["radius.urdf", "link 'fr3_link0' collision[1] sphere radius", "1e308"], "serve radius");
    // The same file with a sane radius passes the check.
    let ok = write("ok.urdf", &fr3_urdf());
    let out = serve_check("ok.toml", &format!("urdf = \"{}\"\ntip = \"fr3_hand_tcp\"", ok.display()), "");
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));

    let cal = write(
        "cal.toml",
        "version = 1\nvr_scale = 1.0\n[robot_T_vr]\nposition = [1e308, 0.0, 0.0]\nquaternion_xyzw = [0.0, 0.0, 0.0, 1.0]\n\
         [ee_T_controller]\nposition = [0.0, 0.0, 0.05]\nquaternion_xyzw = [0.0, 0.0, 0.0, 1.0]\n",
    );
    let out = serve_check("cal-ref.toml", "name = \"fr3\"", &format!("[calibration]\npath = \"{}\"\n", cal.display()));
    fails(&out, 2, &["calibration.path", "robot_T_vr.position[0]", "1e308"], "serve calibration translation");
}

#[test]
fn a_20000_deep_urdf_is_a_clean_error_from_fk_and_serve_check() {
    let p = write("deep.urdf", &deep(20_000));
    let out = teleop(&["fk", "--urdf", p.to_str().unwrap(), "--tip", "tip", "--q", "0"]);
    fails(&out, 2, &["deep.urdf", "more than 64 deep"], "fk deep");
    let out = serve_check("deep.toml", &format!("urdf = \"{}\"\ntip = \"tip\"", p.display()), "");
    fails(&out, 4, &["deep.urdf", "more than 64 deep"], "serve --check deep");
}
