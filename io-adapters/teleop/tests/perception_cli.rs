//! The `teleop perceive` contract, checked on the built binary:
//! `teleop perceive --frames DIR (--robot fr3|panda | --urdf PATH) [--voxel-m 0.01] [--workspace-m XMIN,...,ZMAX]`
//! reads `DIR/frames.json` and its 16-bit PNG depth images and prints
//! `{"frame": "world", "obstacles": [... each with "id" ...], "timing_ms": {integrate, filter, cluster, fit}}`;
//! bad input is exit code 2 with a message naming the frame. Also
//! `--mcap FILE --cameras CAMERAS.json` (foxglove.RawImage, 16UC1 and 32FC1).

use rt_core::geometry::{Box3, Sphere};
use rt_core::math::{rot_from_axis_angle, Vec3};
use serde_json::Value;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};
use teleop_description::obstacles_file;
use teleop_description::robot_description::{load_builtin, BuiltinRobot, CollisionSource, LoadOptions};
use teleop_perception::mcap_input::{cameras_json, write_mcap_depth, CameraSet, DepthEncoding};
use teleop_perception::sim::{render, Shape, SimObject, SimScene};
use teleop_perception::{look_at, read_frames_dir, write_frames_dir, CameraModel, FrameRecord};

const READY: [f64; 7] = [0.0, -PI / 4.0, 0.0, -3.0 * PI / 4.0, 0.0, PI / 2.0, PI / 4.0];

fn teleop(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_teleop")).args(args).output().expect("cannot run teleop")
}

fn scratch(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let d = std::env::temp_dir().join(format!(
        "teleop-perceive-{}-{}-{name}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn objects() -> Vec<Shape> {
    vec![
        Shape::Box(Box3 {
            center: Vec3::new(0.55, -0.25, 0.1),
            half_extents: Vec3::new(0.06, 0.04, 0.1),
            rot: rot_from_axis_angle(&Vec3::z(), 0.5),
        }),
        Shape::Sphere(Sphere { center: Vec3::new(0.5, 0.3, 0.25), radius: 0.06 }),
        Shape::Cylinder { a: Vec3::new(0.3, 0.4, 0.05), b: Vec3::new(0.3, 0.4, 0.3), radius: 0.04 },
    ]
}

/// The centre of the part above z = 0.02 (the default workspace floor).
fn expected_centers() -> Vec<Vec3> {
    vec![Vec3::new(0.55, -0.25, 0.11), Vec3::new(0.5, 0.3, 0.25), Vec3::new(0.3, 0.4, 0.175)]
}

/// Three 320 x 240 cameras, three stamps of a static scene with the FR3 at READY.
fn scene_frames() -> (Vec<CameraModel>, Vec<FrameRecord>) {
    let opts = LoadOptions {
        base: None,
        tip: BuiltinRobot::Fr3.default_tip(),
        collision: CollisionSource::Urdf { tolerance_m: 0.005 },
        dynamic_limits: None,
    };
    let model = load_builtin(BuiltinRobot::Fr3, &opts).unwrap().model;
    let mut q = [0.0; 8];
    q[..7].copy_from_slice(&READY);
    let target = Vec3::new(0.45, 0.0, 0.15);
    let cams: Vec<CameraModel> = [Vec3::new(1.4, 0.3, 0.9), Vec3::new(0.5, 1.1, 0.9), Vec3::new(0.6, -1.1, 0.9)]
        .iter()
        .enumerate()
        .map(|(i, e)| CameraModel::with_fov(&format!("cam{i}"), 320, 240, 1.2, look_at(*e, target, Vec3::z())))
        .collect();
    let scene = SimScene { table_height: Some(0.0), objects: objects().into_iter().map(SimObject::fixed).collect() };
    let snap = scene.snapshot(0.0, Some((&model, &q)));
    let mut frames = Vec::new();
    for k in 0..3u64 {
        for (i, c) in cams.iter().enumerate() {
            let mut d = Vec::new();
            render(c, &snap, 4.0, None, &mut d, None);
            frames.push(FrameRecord {
                camera: i,
                stamp_ns: k * 33_333_333,
                depth_m: d,
                joint_positions: READY.to_vec(),
            });
        }
    }
    (cams, frames)
}

fn frames_dir(name: &str) -> PathBuf {
    let dir = scratch(name);
    let (cams, frames) = scene_frames();
    write_frames_dir(&dir, &cams, &frames).unwrap();
    dir
}

fn perceive_ok(args: &[&str]) -> Value {
    let mut all = vec!["perceive"];
    all.extend_from_slice(args);
    let out = teleop(&all);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "teleop {all:?} failed ({:?}): {stderr}", out.status.code());
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert_eq!(stdout.lines().count(), 1, "{stdout}");
    serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("not JSON ({e}): {stdout}"))
}

fn perceive_err(args: &[&str], wants: &[&str]) {
    let mut all = vec!["perceive"];
    all.extend_from_slice(args);
    let out = teleop(&all);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "teleop {all:?}: expected exit 2, stderr: {stderr}");
    assert!(out.stdout.is_empty(), "{}", String::from_utf8_lossy(&out.stdout));
    for w in wants {
        assert!(stderr.contains(w), "teleop {all:?}: stderr does not name {w:?}: {stderr}");
    }
}

fn centers(doc: &Value) -> Vec<(u64, Vec3)> {
    let buf = obstacles_file::from_value(doc).expect("the output is an obstacles document");
    buf.as_slice().iter().map(|o| (o.id as u64, o.primitive.bounding_sphere().unwrap().0)).collect()
}

fn check_doc(doc: &Value, frames: u64) {
    assert_eq!(doc["frame"], "world");
    let list = doc["obstacles"].as_array().unwrap();
    assert_eq!(list.len(), 3, "{doc:#}");
    for o in list {
        assert!(o["id"].is_u64(), "{o}");
        assert!(["box", "sphere", "capsule"].contains(&o["kind"].as_str().unwrap()), "{o}");
        assert_eq!(o["velocity"].as_array().unwrap().len(), 3);
    }
    let got = centers(doc);
    for want in expected_centers() {
        let best = got.iter().map(|(_, c)| (c - want).norm()).fold(f64::MAX, f64::min);
        assert!(best <= 0.02, "no obstacle within 2 cm of {want:?}: {got:?}");
    }
    let t = &doc["timing_ms"];
    for k in ["integrate", "filter", "cluster", "fit"] {
        assert!(t[k].as_f64().is_some_and(|v| v >= 0.0 && v.is_finite()), "timing_ms.{k}: {t}");
    }
    assert_eq!(doc["frames"], frames);
}

#[test]
fn a_written_frames_dir_gives_the_obstacles() {
    let dir = frames_dir("ok");
    let d = dir.to_str().unwrap();
    check_doc(&perceive_ok(&["--frames", d, "--robot", "fr3", "--voxel-m", "0.02"]), 9);
    check_doc(&perceive_ok(&["--frames", d, "--robot", "fr3"]), 9);
    // The reader gives back what was written (depth to the millimetre).
    let (cams, frames) = scene_frames();
    let back = read_frames_dir(&dir, Some(7)).unwrap();
    assert_eq!(back.cameras.len(), 3);
    for (a, b) in back.cameras.iter().zip(&cams) {
        assert_eq!((a.width, a.height, a.fx, a.cx), (b.width, b.height, b.fx, b.cx));
        assert!((a.world_t_camera.pos - b.world_t_camera.pos).norm() < 1e-12);
        assert!((a.world_t_camera.rot - b.world_t_camera.rot).norm() < 1e-9);
    }
    for (a, b) in back.frames.iter().zip(&frames) {
        assert_eq!((a.camera, a.stamp_ns), (b.camera, b.stamp_ns));
        assert!(a.depth_m.iter().zip(&b.depth_m).all(|(x, y)| (x - y).abs() <= 0.0005 + 1e-6));
    }
    // A workspace without the ball (y < 0.2) reports the other two.
    let doc = perceive_ok(&[
        "--frames",
        d,
        "--robot",
        "fr3",
        "--voxel-m",
        "0.02",
        "--workspace-m",
        "-0.3,-0.6,0.02,0.9,0.2,1.0",
    ]);
    let got = centers(&doc);
    assert_eq!(got.len(), 1, "{doc:#}");
    assert!((got[0].1 - expected_centers()[0]).norm() < 0.02);
}

fn edit_json(dir: &Path, f: impl FnOnce(&mut Value)) {
    let p = dir.join("frames.json");
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

fn write_png(path: &Path, w: u32, h: u32, depth: png::BitDepth) {
    let file = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(depth);
    let bytes = if depth == png::BitDepth::Sixteen { 2 } else { 1 };
    let mut wr = enc.write_header().unwrap();
    wr.write_image_data(&vec![7u8; (w * h) as usize * bytes]).unwrap();
}

#[test]
fn bad_input_is_exit_2_naming_the_frame() {
    let base = ["--robot", "fr3", "--voxel-m", "0.02"];
    let run = |dir: &Path, wants: &[&str]| {
        let mut args = vec!["--frames", dir.to_str().unwrap()];
        args.extend_from_slice(&base);
        perceive_err(&args, wants);
    };
    // Frames order: stamp 0 cam0, cam1, cam2; stamp 1 cam0, ...; stamp 2 cam0, ...
    let d = frames_dir("missing");
    std::fs::remove_file(d.join("cam1_0001.png")).unwrap();
    run(&d, &["frames[4]", "cam1_0001.png", "cannot open"]);

    let d = frames_dir("size");
    write_png(&d.join("cam0_0002.png"), 160, 120, png::BitDepth::Sixteen);
    run(&d, &["frames[6]", "cam0_0002.png", "160x120", "320x240"]);

    let d = frames_dir("8bit");
    write_png(&d.join("cam1_0000.png"), 320, 240, png::BitDepth::Eight);
    run(&d, &["frames[1]", "cam1_0000.png", "8-bit", "16-bit"]);

    // Non-finite intrinsics, as Python's json writes them (NaN), and as null.
    let d = frames_dir("nan");
    edit_json(&d, |v| v["cameras"][0]["fx"] = serde_json::json!(123456.5));
    let p = d.join("frames.json");
    let text = std::fs::read_to_string(&p).unwrap().replace("123456.5", "NaN");
    std::fs::write(&p, text).unwrap();
    run(&d, &["frames[0]", "cam0_0000.png", "camera \"cam0\"", "fx = NaN"]);
    let d = frames_dir("inf");
    edit_json(&d, |v| v["cameras"][1]["cy"] = Value::Null);
    run(&d, &["frames[1]", "cam1_0000.png", "cy"]);

    let d = frames_dir("quat");
    edit_json(&d, |v| v["cameras"][1]["world_T_camera"]["quaternion_xyzw"] = serde_json::json!([0.0, 0.0, 0.0, 2.0]));
    run(&d, &["frames[1]", "cam1_0000.png", "quaternion", "not 1"]);

    let d = frames_dir("joints");
    edit_json(&d, |v| v["frames"][2]["joint_positions"] = serde_json::json!([0.0, 0.0, 0.0]));
    run(&d, &["frames[2]", "cam2_0000.png", "joint_positions", "expected 7"]);

    let d = frames_dir("camera");
    edit_json(&d, |v| v["frames"][5]["camera"] = serde_json::json!("cam9"));
    run(&d, &["frames[5]", "cam2_0001.png", "cam9"]);

    let d = scratch("empty");
    run(&d, &["frames.json", "cannot read"]);

    // Usage errors.
    let d = frames_dir("usage");
    perceive_err(&["--frames", d.to_str().unwrap()], &["--robot"]);
    perceive_err(
        &["--frames", d.to_str().unwrap(), "--robot", "fr3", "--workspace-m", "0,0,0,1,1"],
        &["--workspace-m"],
    );
    perceive_err(&["--frames", d.to_str().unwrap(), "--robot", "fr3", "--voxel-m", "0"], &["voxel_m"]);
}

#[test]
fn mcap_raw_image_depth_gives_the_same_obstacles() {
    let dir = scratch("mcap");
    let (cams, frames) = scene_frames();
    let set = CameraSet {
        cameras: cams.clone(),
        topics: vec!["/cam0/depth".into(), "/wrist/depth".into(), "/cam2/depth".into()],
    };
    let cams_path = dir.join("cameras.json");
    std::fs::write(&cams_path, cameras_json(&set).to_string()).unwrap();
    for enc in [DepthEncoding::Mono16Mm, DepthEncoding::Float32M] {
        let path = dir.join(format!("{}.mcap", enc.name()));
        write_mcap_depth(&path, &set, &frames, enc).unwrap();
        let doc = perceive_ok(&[
            "--mcap",
            path.to_str().unwrap(),
            "--cameras",
            cams_path.to_str().unwrap(),
            "--robot",
            "fr3",
            "--voxel-m",
            "0.02",
        ]);
        check_doc(&doc, 9);
    }
    // Without robot states in the recording, --q is required.
    let bare: Vec<FrameRecord> = frames.iter().map(|f| FrameRecord { joint_positions: vec![], ..f.clone() }).collect();
    let path = dir.join("bare.mcap");
    write_mcap_depth(&path, &set, &bare, DepthEncoding::Mono16Mm).unwrap();
    let args = ["--mcap", path.to_str().unwrap(), "--cameras", cams_path.to_str().unwrap(), "--robot", "fr3"];
    perceive_err(&args, &["/robot/state", "--q"]);
    let q = READY.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(",");
    let mut with_q = args.to_vec();
    with_q.extend_from_slice(&["--q", &q, "--voxel-m", "0.02"]);
    check_doc(&perceive_ok(&with_q), 9);
    // A camera whose image size does not match its topic's messages.
    let mut wrong = set.clone();
    wrong.cameras[1].width = 300;
    let wrong_path = dir.join("wrong.json");
    std::fs::write(&wrong_path, cameras_json(&wrong).to_string()).unwrap();
    perceive_err(
        &["--mcap", path.to_str().unwrap(), "--cameras", wrong_path.to_str().unwrap(), "--robot", "fr3", "--q", &q],
        &["/wrist/depth", "message 0", "320x240"],
    );
}

#[test]
fn simulate_to_writes_a_frames_dir_the_command_reads() {
    let dir = scratch("sim");
    let d = dir.join("frames");
    let out = teleop(&[
        "perceive",
        "--simulate-to",
        d.to_str().unwrap(),
        "--robot",
        "fr3",
        "--sim-frames",
        "3",
        "--sim-size",
        "320x240",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"], 12);
    assert_eq!(v["colour_images"], 12);
    // Each frame's colour image lines up with its depth: every pixel with a
    // depth reading shows a surface, not the background.
    let read = |name: &str| {
        let mut r =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(d.join(name)).unwrap())).read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (320, 240), "{name}");
        (info.color_type, buf)
    };
    for cam in ["cam0", "cam3"] {
        let (ct, rgb) = read(&format!("{cam}_0002_rgb.png"));
        assert_eq!(ct, png::ColorType::Rgb);
        let (_, depth) = read(&format!("{cam}_0002.png"));
        let bg = teleop_perception::sim::BACKGROUND.map(|c| (c * 255.0).round() as u8);
        let seen = (0..320 * 240).filter(|&i| depth[2 * i] != 0 || depth[2 * i + 1] != 0).collect::<Vec<_>>();
        assert!(seen.len() > 320 * 240 / 2, "{cam}: {} pixels with depth", seen.len());
        assert!(seen.iter().all(|&i| rgb[3 * i..3 * i + 3] != bg), "{cam}: a pixel with depth shows the background");
    }
    let doc = perceive_ok(&["--frames", d.to_str().unwrap(), "--robot", "fr3", "--voxel-m", "0.02"]);
    assert_eq!(doc["frames"], 12);
    assert_eq!(doc["updates"], 3);
    // The demo scene's five objects (the arm is filtered out).
    assert_eq!(obstacles_file::from_value(&doc).unwrap().len(), 5, "{doc:#}");
}
