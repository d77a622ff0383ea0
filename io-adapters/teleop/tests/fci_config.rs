//! `teleop serve` with `[robot] link = "fci"`: every bad key is refused by
//! name before anything connects, `realtime = "enforce"` refuses an
//! ordinary kernel, and a robot that is not there is a start-up error
//! (exit code 4) naming it. No simulator needed.

use std::process::Command;

fn serve(name: &str, robot: &str, extra: &str) -> (Option<i32>, String) {
    let dir = std::env::temp_dir().join(format!("teleop-fci-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(
        &p,
        format!(
            "version = 1\nduration_s = 1\n[robot]\nname = \"fr3\"\n{robot}\n[realtime]\npolicy = \"warn\"\n\
             [operator]\nsource = \"none\"\n{extra}"
        ),
    )
    .unwrap();
    let out =
        Command::new(env!("CARGO_BIN_EXE_teleop")).args(["serve", "--config", p.to_str().unwrap()]).output().unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn fci_configuration_is_validated_by_key_and_an_absent_robot_is_named() {
    let cases: [(&str, &str, &str, &str); 6] = [
        ("nohost", "link = \"fci\"", "", "robot.host"),
        ("plant", "link = \"fci\"\nhost = \"127.0.0.1\"", "[plant]\nkind = \"in-process\"\n", "plant: give no [plant]"),
        ("control", "link = \"fci\"\nhost = \"127.0.0.1\"\ncontrol = \"torque\"", "", "robot.control: 'torque'"),
        ("realtime", "link = \"fci\"\nhost = \"127.0.0.1\"\nrealtime = \"maybe\"", "", "robot.realtime: 'maybe'"),
        ("torque", "link = \"fci\"\nhost = \"127.0.0.1\"\ncollision_torque_nm = [1.0, 2.0]\ncollision_force_n = [1.0,1.0,1.0,1.0,1.0,1.0]", "", "robot.collision_torque_nm: 2 values given, 7 expected"),
        ("link", "link = \"ros\"", "", "robot.link: 'ros'"),
    ];
    for (name, robot, extra, want) in cases {
        let (code, err) = serve(name, robot, extra);
        assert_eq!(code, Some(2), "{name}: {err}");
        assert!(err.contains(want), "{name}: {err}");
    }
    // enforce on an ordinary kernel (this CI machine's): refused, exit 3.
    let rt_kernel = std::fs::read_to_string("/sys/kernel/realtime").map(|s| s.trim() == "1").unwrap_or(false);
    if !rt_kernel {
        let (code, err) = serve("enforce", "link = \"fci\"\nhost = \"127.0.0.1\"", "");
        assert_eq!(code, Some(3), "{err}");
        assert!(err.contains("PREEMPT_RT"), "{err}");
    }
    // No robot at the address: a start-up error naming it, exit 4.
    let (code, err) = serve("absent", "link = \"fci\"\nhost = \"127.0.0.1:9\"\nrealtime = \"ignore\"", "");
    assert_eq!(code, Some(4), "{err}");
    assert!(err.contains("FCI 127.0.0.1:9"), "{err}");
}
