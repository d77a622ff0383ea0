//! `teleop perceive`: depth frames to obstacle primitives, as JSON.
//!
//! Contract:
//! `teleop perceive --frames DIR (--robot fr3|panda | --urdf PATH) [--voxel-m 0.01] [--workspace-m XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX]`
//! reads `DIR/frames.json` (see [`teleop_perception::frames_dir`]),
//! integrates every frame (frames with the same `stamp_ns` form one update,
//! in stamp order) and prints one JSON object: the obstacles of the last
//! update in the shared obstacles format (`{"frame": "world", "obstacles":
//! [...]}`, each with `"id"` and `"velocity"`), plus `"timing_ms"`
//! (`integrate`, `filter`, `cluster`, `fit`, `total`: summed over all
//! updates), `"frames"` and `"updates"`.
//!
//! `--mcap FILE --cameras CAMERAS.json` reads `foxglove.RawImage` depth
//! instead (see [`teleop_perception::mcap_input`]); the joint states come
//! from the recording's `/robot/state` or, failing that, `--q`.
//!
//! `--simulate-to DIR` writes a frames directory of the simulated demo scene
//! instead (`--sim-frames N`, `--sim-size WxH`), for trying the command out.
//!
//! `--publish zenoh --scenario a|b|c [--robot-id ID]... [--connect EP]...
//! [--listen EP]... [--rate-hz 30] [--duration-s S]` runs perception as its
//! own process, on any host: the simulated cameras render the scenario's
//! scene with each robot in it (its joints from `teleop/<ID>/state`, the
//! controller's telemetry; the scene's clock from that state's `t_s`), the
//! pipeline turns the frames into obstacles, and each update is published
//! on `teleop/<ID>/obstacles` (`teleop.obstacles` v1, stamped with the
//! capture time on this host's wall clock). With `--frames`/`--mcap` and
//! `--publish zenoh` the updates are published in real time instead, paced
//! by their stamps. Without `--connect` it connects to `tcp/127.0.0.1:7447`
//! (a controller's default). Prints a JSON summary when stopped
//! (SIGINT/SIGTERM or `--duration-s`).
//!
//! Bad input (a missing or unreadable file, a wrong image size, a PNG that is
//! not 16-bit single-channel, non-finite intrinsics, a quaternion that is not
//! unit, a wrong joint count) is an error naming the frame, exit code 2.

use super::{parse_numbers, CliError, RobotArgs};
use rt_core::model::MAX_JOINTS;
use std::io::Write;
use std::path::PathBuf;
use teleop_description::obstacles_file;
use teleop_perception::frames_dir::{read_depth_png, read_frames_index};
use teleop_perception::mcap_input::{read_cameras_file, read_mcap_depth};
use teleop_perception::{
    CameraModel, DepthFrame, PerceptionConfig, PerceptionPipeline, RobotStateHistory, TimingMs, DEFAULT_VOXEL_M,
};

/// Arguments of `teleop perceive`.
#[derive(clap::Args, Debug)]
pub struct PerceiveArgs {
    #[command(flatten)]
    robot: RobotArgs,
    /// A frames directory: DIR/frames.json and 16-bit PNG depth images.
    #[arg(
        long,
        value_name = "DIR",
        required_unless_present_any = ["mcap", "simulate_to", "scenario"],
        conflicts_with_all = ["mcap", "simulate_to"]
    )]
    frames: Option<PathBuf>,
    /// An MCAP recording with foxglove.RawImage depth (16UC1 or 32FC1), JSON-encoded.
    #[arg(long, value_name = "FILE", requires = "cameras", conflicts_with = "simulate_to")]
    mcap: Option<PathBuf>,
    /// The cameras of --mcap (frames.json-style; topic "/NAME/depth" unless a camera has "topic").
    #[arg(long, value_name = "CAMERAS.json")]
    cameras: Option<PathBuf>,
    /// A fixed joint configuration for --mcap when the recording has no /robot/state.
    #[arg(long, value_name = "Q1,Q2,...", allow_hyphen_values = true)]
    q: Option<String>,
    /// Voxel edge, metres.
    #[arg(long, value_name = "M", default_value_t = DEFAULT_VOXEL_M)]
    voxel_m: f64,
    /// The workspace box (base frame), metres (default -0.3,-0.6,0.02,0.9,0.6,1.02).
    #[arg(long, value_name = "XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX", allow_hyphen_values = true)]
    workspace_m: Option<String>,
    /// DBSCAN radius, metres (default: 2 voxels).
    #[arg(long, value_name = "M")]
    eps_m: Option<f64>,
    /// DBSCAN core threshold (default 6).
    #[arg(long, value_name = "N")]
    min_points: Option<usize>,
    /// Robot sphere padding for self-filtering, metres (default 0.03).
    #[arg(long, value_name = "M")]
    padding_m: Option<f64>,
    /// Instead of perceiving: write a frames directory of the simulated demo
    /// scene (4 cameras, the arm sweeping joint 1, a conveyor) to DIR.
    #[arg(long, value_name = "DIR")]
    simulate_to: Option<PathBuf>,
    /// With --simulate-to: stamps to render (30 Hz).
    #[arg(long, value_name = "N", default_value_t = 30)]
    sim_frames: usize,
    /// With --simulate-to: image size.
    #[arg(long, value_name = "WxH", default_value = "640x480")]
    sim_size: String,
    /// Publish each update over a network (`zenoh`) instead of printing the last.
    #[arg(long, value_name = "zenoh", value_parser = ["zenoh"])]
    publish: Option<String>,
    /// With --publish: live simulated cameras over this scenario's scene (a, b, c).
    #[arg(long, value_name = "a|b|c", requires = "publish", conflicts_with_all = ["frames", "mcap", "simulate_to"])]
    scenario: Option<String>,
    /// With --publish: the robot(s) fed (keys teleop/ID/...); repeat for several (default: the robot's name).
    #[arg(long = "robot-id", value_name = "ID", requires = "publish")]
    robot_id: Vec<String>,
    /// With --publish: Zenoh endpoints to connect to (default tcp/127.0.0.1:7447).
    #[arg(long, value_name = "tcp/HOST:PORT", requires = "publish")]
    connect: Vec<String>,
    /// With --publish: Zenoh endpoints to listen on (default none).
    #[arg(long, value_name = "tcp/HOST:PORT", requires = "publish")]
    listen: Vec<String>,
    /// With --publish: Zenoh's low-latency transport (`zenoh.lowlatency`;
    /// the controller must set it too).
    #[arg(long, requires = "publish")]
    zenoh_lowlatency: bool,
    /// With --publish --scenario: updates per second.
    #[arg(long, value_name = "HZ", default_value_t = 30.0, requires = "scenario")]
    rate_hz: f64,
    /// With --publish: stop after this many seconds (default: at SIGINT/SIGTERM).
    #[arg(long, value_name = "S", requires = "publish")]
    duration_s: Option<f64>,
}

/// The Zenoh configurations of `--publish` (one per robot id), validated.
fn zenoh_configs(args: &PerceiveArgs, robot_name: &str) -> Result<Vec<teleop_zenoh::ZenohConfig>, CliError> {
    let ids = if args.robot_id.is_empty() { vec![robot_name.to_string()] } else { args.robot_id.clone() };
    let connect = if args.connect.is_empty() && args.listen.is_empty() {
        vec![teleop_zenoh::DEFAULT_LISTEN.to_string()]
    } else {
        args.connect.clone()
    };
    let mut out = Vec::new();
    for id in ids {
        let c = teleop_zenoh::ZenohConfig {
            connect: connect.clone(),
            listen: args.listen.clone(),
            lowlatency: args.zenoh_lowlatency,
            ..teleop_zenoh::ZenohConfig::loopback(&id)
        };
        c.validate().map_err(|e| CliError::usage(format!("--{}", e.replacen("robot_id", "robot-id", 1))))?;
        out.push(c);
    }
    if let Some(d) = args.duration_s {
        if !(d.is_finite() && d > 0.0) {
            return Err(CliError::usage(format!("--duration-s: {d} must be > 0")));
        }
    }
    Ok(out)
}

/// Whether to stop: SIGINT/SIGTERM, or `--duration-s` passed.
fn stop_now(flag: &std::sync::atomic::AtomicBool, start: std::time::Instant, duration_s: Option<f64>) -> bool {
    flag.load(std::sync::atomic::Ordering::SeqCst) || duration_s.is_some_and(|d| start.elapsed().as_secs_f64() >= d)
}

/// `--publish zenoh --scenario S`: live simulated cameras, one pipeline per robot.
fn publish_live(args: &PerceiveArgs, model: &rt_core::model::RobotModel, robot_name: &str) -> Result<(), CliError> {
    use crate::demo::Scenario;
    use rt_core::control_core::RobotState;
    use std::sync::{Arc, Mutex};
    use std::time::{Duration, Instant};
    use teleop_zenoh::codec::{decode_state, StateMessage};
    use zenoh::Wait;
    let scenario = match args.scenario.as_deref() {
        Some("a") => Scenario::A,
        Some("b") => Scenario::B,
        Some("c") => Scenario::C,
        other => return Err(CliError::usage(format!("--scenario: '{}' (expected a, b or c)", other.unwrap_or("")))),
    };
    if !(args.rate_hz.is_finite() && args.rate_hz > 0.0 && args.rate_hz <= 200.0) {
        return Err(CliError::usage(format!("--rate-hz: {} (expected 0 < hz <= 200)", args.rate_hz)));
    }
    let cfgs = zenoh_configs(args, robot_name)?;
    let session = cfgs[0].open().map_err(CliError::runtime)?;
    let dof = model.dof();
    struct Feed {
        cfg: teleop_zenoh::ZenohConfig,
        latest: Arc<Mutex<Option<(StateMessage, Instant)>>>,
        _sub: zenoh::pubsub::Subscriber<()>,
        publisher: teleop_zenoh::obstacles::ObstaclePublisher,
        script: teleop_runtime::ObstacleScript,
        published: u64,
        bad_states: Arc<std::sync::atomic::AtomicU64>,
    }
    let mut feeds = Vec::new();
    for cfg in cfgs {
        let latest: Arc<Mutex<Option<(StateMessage, Instant)>>> = Arc::new(Mutex::new(None));
        let bad_states = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let (l2, b2, id) = (latest.clone(), bad_states.clone(), cfg.robot_id.clone());
        let sub = session
            .declare_subscriber(cfg.key("state"))
            .callback(move |sample: zenoh::sample::Sample| match decode_state(&sample.payload().to_bytes()) {
                Ok(m) if m.robot_id == id && m.q_rad.as_ref().is_some_and(|q| q.len() == dof) => {
                    *l2.lock().unwrap_or_else(|p| p.into_inner()) = Some((m, Instant::now()));
                }
                _ => {
                    b2.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(|e| CliError::runtime(format!("zenoh: cannot subscribe to {}: {e}", cfg.key("state"))))?;
        let publisher = teleop_zenoh::obstacles::ObstaclePublisher::new(&session, &cfg).map_err(CliError::runtime)?;
        let script = crate::demo_perception::perception_script(scenario, model).map_err(CliError::runtime)?;
        feeds.push(Feed { cfg, latest, _sub: sub, publisher, script, published: 0, bad_states });
    }
    let flag = super::plant::install_stop_handlers();
    let start = Instant::now();
    let period = Duration::from_secs_f64(1.0 / args.rate_hz);
    let mut next = Instant::now();
    let mut slowest_update_ms: f64 = 0.0;
    eprintln!(
        "teleop perceive: publishing on {} (zenoh {})",
        feeds.iter().map(|f| f.cfg.key("obstacles")).collect::<Vec<_>>().join(", "),
        session.zid()
    );
    while !stop_now(flag, start, args.duration_s) {
        for f in feeds.iter_mut() {
            let Some((m, at)) = f.latest.lock().unwrap_or_else(|p| p.into_inner()).clone() else { continue };
            // The scene's clock: the controller's session time, carried forward since the state arrived.
            let t_s = m.t_s + at.elapsed().as_secs_f64();
            let mut q = [0.0; MAX_JOINTS];
            q[..dof].copy_from_slice(&m.q_rad.as_deref().unwrap_or_default()[..dof]);
            let state = RobotState::at_rest(rt_core::executor::monotonic_ns(), q);
            let captured = teleop_zenoh::unix_now_ns();
            let t0 = Instant::now();
            if let Some(buf) = (f.script)(t_s, &state) {
                f.publisher.publish(&buf, captured).map_err(CliError::runtime)?;
                f.published += 1;
            }
            slowest_update_ms = slowest_update_ms.max(t0.elapsed().as_secs_f64() * 1e3);
        }
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now; // Behind: skip, never burst.
        }
    }
    let doc = serde_json::json!({
        "published": feeds.iter().map(|f| (f.cfg.robot_id.clone(), serde_json::json!(f.published))).collect::<serde_json::Map<_, _>>(),
        "bad_states": feeds.iter().map(|f| f.bad_states.load(std::sync::atomic::Ordering::Relaxed)).sum::<u64>(),
        "slowest_update_ms": slowest_update_ms,
        "seconds": start.elapsed().as_secs_f64(),
    });
    writeln!(std::io::stdout().lock(), "{doc}").map_err(|e| CliError::runtime(format!("cannot write output: {e}")))
}

/// `--simulate-to DIR`: render the demo scene and write it as a frames directory.
fn simulate(args: &PerceiveArgs, dir: &std::path::Path, model: &rt_core::model::RobotModel) -> Result<(), CliError> {
    use teleop_perception::sim::{demo_cameras, demo_scene, simulate_frames, NoiseModel};
    let bad = || CliError::usage(format!("--sim-size: expected WxH, got '{}'", args.sim_size));
    let (w, h) = args.sim_size.split_once('x').ok_or_else(bad)?;
    let (w, h): (usize, usize) = (w.parse().map_err(|_| bad())?, h.parse().map_err(|_| bad())?);
    if !(1..=4096).contains(&w) || !(1..=4096).contains(&h) || args.sim_frames == 0 {
        return Err(CliError::usage("--sim-size: 1..=4096 each; --sim-frames: at least 1"));
    }
    let cams = demo_cameras(w, h);
    let dof = model.dof();
    let q_of_t = |t: f64| {
        let ready =
            [0.0, -std::f64::consts::FRAC_PI_4, 0.0, -2.356194490192345, 0.0, std::f64::consts::FRAC_PI_2, 0.785];
        let mut q = [0.0; MAX_JOINTS];
        q[..dof.min(7)].copy_from_slice(&ready[..dof.min(7)]);
        q[0] = 0.4 * (1.5 * t).sin();
        q
    };
    let frames =
        simulate_frames(&demo_scene(), &cams, model, &q_of_t, args.sim_frames, 1.0 / 30.0, Some(NoiseModel::default()));
    teleop_perception::write_frames_dir(dir, &cams, &frames).map_err(CliError::runtime)?;
    // The colour image of every frame, from the same cameras and pixels
    // (no depth noise), beside its depth image: CAMERA_NNNN_rgb.png.
    let scene = demo_scene();
    let (mut depth, mut labels, mut rgb) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..args.sim_frames {
        let t = k as f64 / 30.0;
        let snap = scene.snapshot(t, Some((model, &q_of_t(t))));
        for cam in &cams {
            teleop_perception::sim::render(cam, &snap, 4.0, None, &mut depth, Some(&mut labels));
            teleop_perception::sim::shade_rgb(cam, &depth, &labels, &mut rgb).map_err(CliError::runtime)?;
            let path = dir.join(format!("{}_{k:04}_rgb.png", cam.name));
            teleop_perception::write_rgb_png(&path, cam.width, cam.height, &rgb).map_err(CliError::runtime)?;
        }
    }
    let doc = serde_json::json!({
        "written": dir.display().to_string(),
        "cameras": cams.len(),
        "frames": frames.len(),
        "colour_images": frames.len(),
    });
    writeln!(std::io::stdout().lock(), "{doc}").map_err(|e| CliError::runtime(format!("cannot write output: {e}")))
}

/// One frame to integrate: where its depth comes from.
enum Source {
    Png { index: usize, path: PathBuf, name: String },
    Loaded(Vec<f32>),
}

struct Pending {
    camera: usize,
    stamp_ns: u64,
    source: Source,
}

/// Run `teleop perceive`.
pub fn run(args: &PerceiveArgs) -> Result<(), CliError> {
    let loaded = args.robot.load(true)?;
    let model = &loaded.model;
    if let Some(dir) = &args.simulate_to {
        return simulate(args, dir, model);
    }
    if args.publish.is_some() && args.scenario.is_some() {
        return publish_live(args, model, &loaded.robot_name);
    }
    // Recorded frames published in real time (paced by their stamps).
    let mut publishers = Vec::new();
    let session = if args.publish.is_some() {
        let cfgs = zenoh_configs(args, &loaded.robot_name)?;
        let session = cfgs[0].open().map_err(CliError::runtime)?;
        for c in &cfgs {
            publishers.push(teleop_zenoh::obstacles::ObstaclePublisher::new(&session, c).map_err(CliError::runtime)?);
        }
        Some(session)
    } else {
        None
    };
    let stop_flag = session.as_ref().map(|_| super::plant::install_stop_handlers());
    let replay_start = std::time::Instant::now();
    let mut first_stamp: Option<u64> = None;
    let mut published = 0u64;
    let dof = model.dof();
    let mut history_states: Vec<(u64, Vec<f64>)> = Vec::new();
    let (cameras, mut pending): (Vec<CameraModel>, Vec<Pending>) = if let Some(dir) = &args.frames {
        let index = read_frames_index(dir, Some(dof)).map_err(CliError::usage)?;
        let pending = index
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| {
                history_states.push((f.stamp_ns, f.joint_positions.clone()));
                Pending {
                    camera: f.camera,
                    stamp_ns: f.stamp_ns,
                    source: Source::Png { index: i, path: dir.join(&f.depth), name: f.depth.clone() },
                }
            })
            .collect();
        (index.cameras, pending)
    } else {
        let mcap_path = args.mcap.as_ref().ok_or_else(|| CliError::usage("give --frames DIR or --mcap FILE"))?;
        let cams_path = args.cameras.as_ref().ok_or_else(|| CliError::usage("--mcap needs --cameras CAMERAS.json"))?;
        let set = read_cameras_file(cams_path).map_err(CliError::usage)?;
        let bytes = std::fs::read(mcap_path)
            .map_err(|e| CliError::usage(format!("{}: cannot read: {e}", mcap_path.display())))?;
        let rec =
            read_mcap_depth(&bytes, &set).map_err(|e| CliError::usage(format!("{}: {e}", mcap_path.display())))?;
        if rec.frames.is_empty() {
            return Err(CliError::usage(format!(
                "{}: no depth messages on the cameras' topics ({})",
                mcap_path.display(),
                set.topics.join(", ")
            )));
        }
        for (s, q) in &rec.robot_states {
            if q.len() < dof {
                return Err(CliError::usage(format!(
                    "/robot/state at {s}: {} joint values, the chain has {dof}",
                    q.len()
                )));
            }
            history_states.push((*s, q[..dof].to_vec()));
        }
        if history_states.is_empty() {
            let q = args.q.as_ref().ok_or_else(|| {
                CliError::usage("the recording has no /robot/state messages: give the configuration with --q Q1,...")
            })?;
            let q = parse_numbers(q, "--q")?;
            if q.len() != dof {
                return Err(CliError::usage(format!("--q: {} values, the chain has {dof} joints", q.len())));
            }
            history_states.push((0, q));
        }
        let pending = rec
            .frames
            .into_iter()
            .map(|f| Pending { camera: f.camera, stamp_ns: f.stamp_ns, source: Source::Loaded(f.depth_m) })
            .collect();
        (set.cameras, pending)
    };

    let mut config = PerceptionConfig::new(cameras, args.voxel_m);
    if let Some(w) = &args.workspace_m {
        let v = parse_numbers(w, "--workspace-m")?;
        if v.len() != 6 {
            return Err(CliError::usage(format!("--workspace-m: expected 6 numbers, got {}", v.len())));
        }
        config = config.with_workspace([v[0], v[1], v[2], v[3], v[4], v[5]]);
    }
    if let Some(e) = args.eps_m {
        config.dbscan_eps_m = e;
    }
    if let Some(m) = args.min_points {
        config.dbscan_min_points = m;
    }
    if let Some(p) = args.padding_m {
        config.robot_padding_m = p;
    }
    let mut pipeline =
        PerceptionPipeline::new(config, model).map_err(|e| CliError::usage(format!("configuration: {e}")))?;
    let mut history = RobotStateHistory::new(history_states.len() + 2);
    for (s, q) in &history_states {
        let mut jv = [0.0; MAX_JOINTS];
        jv[..dof].copy_from_slice(&q[..dof]);
        history.push(*s, &jv);
    }

    pending.sort_by_key(|p| p.stamp_ns); // stable: file order within a stamp
    let mut total = TimingMs::default();
    let mut last = None;
    let mut updates = 0usize;
    let mut buffers: Vec<Vec<f32>> = Vec::new();
    let mut start = 0;
    while start < pending.len() {
        let stamp = pending[start].stamp_ns;
        let end = start + pending[start..].iter().take_while(|p| p.stamp_ns == stamp).count();
        let group = &mut pending[start..end];
        buffers.resize_with(buffers.len().max(group.len()), Vec::new);
        for (k, p) in group.iter_mut().enumerate() {
            match &mut p.source {
                Source::Png { index, path, name } => {
                    let cam = &pipeline.config().cameras[p.camera];
                    read_depth_png(path, cam, &mut buffers[k])
                        .map_err(|e| CliError::usage(format!("frames[{index}] \"{name}\": {e}")))?;
                }
                Source::Loaded(d) => std::mem::swap(&mut buffers[k], d),
            }
        }
        let frames: Vec<DepthFrame> = group
            .iter()
            .enumerate()
            .map(|(k, p)| DepthFrame { camera: p.camera, stamp_ns: p.stamp_ns, depth_m: &buffers[k] })
            .collect();
        let out = pipeline.process(&frames, &history).map_err(|e| CliError::runtime(e.to_string()))?;
        if !publishers.is_empty() {
            let first = *first_stamp.get_or_insert(stamp);
            let due = std::time::Duration::from_nanos(stamp.saturating_sub(first));
            if let Some(wait) = due.checked_sub(replay_start.elapsed()) {
                std::thread::sleep(wait);
            }
            if stop_flag.is_some_and(|f| stop_now(f, replay_start, args.duration_s)) {
                break;
            }
            let captured = teleop_zenoh::unix_now_ns();
            for p in publishers.iter_mut() {
                p.publish(&out.obstacles, captured).map_err(CliError::runtime)?;
            }
            published += 1;
        }
        total.accumulate(&out.timing_ms);
        last = Some(out);
        updates += 1;
        start = end;
    }
    let out = last.ok_or_else(|| CliError::usage("no frames to integrate"))?;
    let mut doc = obstacles_file::to_value(&out.obstacles);
    doc["timing_ms"] = serde_json::json!({
        "integrate": total.integrate, "filter": total.filter, "cluster": total.cluster, "fit": total.fit,
        "total": total.total()});
    doc["frames"] = serde_json::json!(pending.len());
    doc["updates"] = serde_json::json!(updates);
    if session.is_some() {
        doc["published"] = serde_json::json!(published);
    }
    let mut stdout = std::io::stdout().lock();
    writeln!(stdout, "{doc}").map_err(|e| CliError::runtime(format!("cannot write output: {e}")))?;
    Ok(())
}
