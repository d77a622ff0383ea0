//! `teleop calibrate`: VR-to-robot registration, `ee_T_controller`, camera
//! extrinsics, two-camera consistency, and the calibration file check.
//! Not real-time. The math is in the `calibration` crate; see
//! `docs/calibration.md`.
//!
//! Inputs are JSON lines (one object a line; blank lines and `#` lines are
//! skipped); poses are `{"position": [x, y, z], "quaternion_xyzw": [x, y, z, w]}`
//! in metres. Each command prints one JSON object on stdout:
//!
//! * `teleop calibrate vr --pairs FILE [--scale]`: lines `{"vr": [x,y,z], "robot": [x,y,z]}`;
//!   prints `{"robot_T_vr": pose, "scale", "rms_m", "inliers": [indices], "residuals_m": [...]}`.
//! * `teleop calibrate controller --samples FILE [--robot-t-vr ..|--calibration FILE]`: lines
//!   `{"robot_T_ee": pose, "vr_T_controller": pose}`; prints
//!   `{"ee_T_controller": pose, "robot_T_vr": pose, "rms_m", "rms_rad"}`.
//! * `teleop calibrate camera --samples FILE [--mode eye-in-hand|eye-to-hand]`: lines
//!   `{"robot_T_ee": pose, "camera_T_target": pose}`; prints
//!   `{"mode", "ee_T_camera" | "world_T_camera": pose, "rms_m", "rms_rad", "samples"}`.
//! * `teleop calibrate consistency --a FILE --b FILE`: lines `{"world_T_target": pose}` (or a
//!   bare pose); prints `{"samples", "rms_m", "max_m", "rms_rad", "max_rad", "tolerance_m",
//!   "tolerance_rad", "consistent"}`, exit code 1 when not consistent.
//! * `teleop calibrate check FILE`: validates a calibration file.
//!
//! Exit code 2 on bad input (a bad line names `FILE:LINE` and the field;
//! degenerate data says why), 1 on a failed consistency check.

use super::{parse_numbers, CliError};
use calibration::camera::{target_consistency, ConsistencyTolerance};
use calibration::registration::{register_points, OutlierRejection, RegistrationOptions};
use calibration::{
    calibrate_camera, ee_t_controller_joint, ee_t_controller_known_vr, CalibError, CalibrationFile, CameraSample,
    ControllerSample, HandEyeMode, HandEyeOptions, Pose, Transform, Vec3,
};
use serde_json::{json, Map, Value};
use std::path::{Path, PathBuf};

/// `teleop calibrate` subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum CalibrateCommand {
    /// VR-to-robot registration (robot_T_vr) from paired points.
    Vr(VrArgs),
    /// The controller held in the gripper: ee_T_controller (and robot_T_vr) from a recording.
    Controller(ControllerArgs),
    /// Camera extrinsics by hand-eye calibration (eye-in-hand or eye-to-hand).
    Camera(CameraArgs),
    /// Do two cameras agree on where the target is?
    Consistency(ConsistencyArgs),
    /// Validate a calibration TOML file.
    Check(CheckArgs),
}

/// How `teleop calibrate vr` rejects outliers.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutlierMode {
    /// RANSAC over 3-point samples (deterministic).
    Ransac,
    /// Drop the worst pair while its residual exceeds the threshold.
    Threshold,
    /// Keep every pair.
    None,
}

/// Arguments of `teleop calibrate vr`.
#[derive(clap::Args, Debug)]
pub struct VrArgs {
    /// Point pairs, one JSON object a line: {"vr": [x,y,z], "robot": [x,y,z]} (metres).
    #[arg(long, value_name = "FILE")]
    pairs: PathBuf,
    /// Also estimate a scale (p_robot = s R p_vr + t); otherwise s = 1.
    #[arg(long)]
    scale: bool,
    /// Outlier rejection.
    #[arg(long, value_enum, default_value_t = OutlierMode::Ransac)]
    outliers: OutlierMode,
    /// Largest residual of an inlier, metres.
    #[arg(long, value_name = "M", default_value_t = 0.01)]
    threshold: f64,
    /// Smallest RMS distance of the points from their best-fit line, metres (below: degenerate).
    #[arg(long, value_name = "M", default_value_t = 0.01)]
    min_spread: f64,
    /// Also write robot_T_vr and vr_scale into this calibration file (created if missing).
    #[arg(long, value_name = "FILE")]
    update: Option<PathBuf>,
}

/// Outlier thresholds shared by the hand-eye commands.
#[derive(clap::Args, Debug)]
pub struct HandEyeArgs {
    /// A sample whose position residual exceeds this is an outlier, metres.
    #[arg(long, value_name = "M", default_value_t = 0.01)]
    outlier_m: f64,
    /// A sample whose rotation residual exceeds this is an outlier, degrees.
    #[arg(long, value_name = "DEG", default_value_t = 2.0)]
    outlier_deg: f64,
}

impl HandEyeArgs {
    fn options(&self) -> Result<HandEyeOptions, CliError> {
        positive(self.outlier_m, "--outlier-m")?;
        positive(self.outlier_deg, "--outlier-deg")?;
        Ok(HandEyeOptions {
            outlier_m: self.outlier_m,
            outlier_rad: self.outlier_deg.to_radians(),
            ..Default::default()
        })
    }
}

/// Arguments of `teleop calibrate controller`.
#[derive(clap::Args, Debug)]
pub struct ControllerArgs {
    /// Samples, one JSON object a line: {"robot_T_ee": pose, "vr_T_controller": pose}.
    #[arg(long, value_name = "FILE")]
    samples: PathBuf,
    /// The known robot_T_vr (otherwise estimated jointly, AX = YB).
    #[arg(long, value_name = "X,Y,Z,QX,QY,QZ,QW", allow_hyphen_values = true, conflicts_with = "calibration")]
    robot_t_vr: Option<String>,
    /// Take the known robot_T_vr and vr_scale from this calibration file.
    #[arg(long, value_name = "FILE")]
    calibration: Option<PathBuf>,
    /// Scale of VR positions (p_robot = s R p_vr + t); default 1, or the file's.
    #[arg(long, value_name = "S")]
    vr_scale: Option<f64>,
    #[command(flatten)]
    hand_eye: HandEyeArgs,
    /// Also write ee_T_controller (and an estimated robot_T_vr) into this calibration file.
    #[arg(long, value_name = "FILE")]
    update: Option<PathBuf>,
}

/// Arguments of `teleop calibrate camera`.
#[derive(clap::Args, Debug)]
pub struct CameraArgs {
    /// Samples, one JSON object a line: {"robot_T_ee": pose, "camera_T_target": pose}.
    #[arg(long, value_name = "FILE")]
    samples: PathBuf,
    /// eye-in-hand (camera on the gripper: ee_T_camera) or eye-to-hand (camera fixed: world_T_camera).
    #[arg(long, value_name = "eye-in-hand|eye-to-hand", default_value = "eye-in-hand")]
    mode: String,
    #[command(flatten)]
    hand_eye: HandEyeArgs,
}

/// Arguments of `teleop calibrate consistency`.
#[derive(clap::Args, Debug)]
pub struct ConsistencyArgs {
    /// world_T_target estimates of camera a, one a line: {"world_T_target": pose} or a pose.
    #[arg(long, value_name = "FILE")]
    a: PathBuf,
    /// world_T_target estimates of camera b at the same instants.
    #[arg(long, value_name = "FILE")]
    b: PathBuf,
    /// Largest position disagreement, millimetres.
    #[arg(long, value_name = "MM", default_value_t = 5.0)]
    tolerance_mm: f64,
    /// Largest rotation disagreement, degrees.
    #[arg(long, value_name = "DEG", default_value_t = 1.0)]
    tolerance_deg: f64,
}

/// Arguments of `teleop calibrate check`.
#[derive(clap::Args, Debug)]
pub struct CheckArgs {
    /// The calibration file.
    file: PathBuf,
}

/// Run `teleop calibrate`.
pub fn run(cmd: &CalibrateCommand) -> Result<(), CliError> {
    match cmd {
        CalibrateCommand::Vr(a) => run_vr(a),
        CalibrateCommand::Controller(a) => run_controller(a),
        CalibrateCommand::Camera(a) => run_camera(a),
        CalibrateCommand::Consistency(a) => run_consistency(a),
        CalibrateCommand::Check(a) => run_check(a),
    }
}

fn positive(v: f64, what: &str) -> Result<(), CliError> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(CliError::usage(format!("{what}: {v} is not a positive number")))
    }
}

/// A calibration failure on the data of `path` (bad data: exit code 2).
fn data_error(path: &Path, e: CalibError) -> CliError {
    CliError::usage(format!("{}: {e}", path.display()))
}

/// The JSON object of a transform.
pub fn pose_json(t: &Transform) -> Value {
    let p = Pose::from_transform(t);
    json!({"position": p.position, "quaternion_xyzw": p.quaternion_xyzw})
}

/// One parsed line: where it is (`FILE:LINE`) and the object.
struct Line {
    at: String,
    obj: Map<String, Value>,
}

/// The JSON objects of a JSON-lines file (blank and `#` lines skipped).
fn read_lines(path: &Path, flag: &str) -> Result<Vec<Line>, CliError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| CliError::usage(format!("{flag} {}: cannot read: {e}", path.display())))?;
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = format!("{}:{}", path.display(), i + 1);
        let value: Value =
            serde_json::from_str(line).map_err(|e| CliError::usage(format!("{at}: not valid JSON: {e}")))?;
        match value {
            Value::Object(obj) => out.push(Line { at, obj }),
            other => return Err(CliError::usage(format!("{at}: expected a JSON object, found {other}"))),
        }
    }
    Ok(out)
}

fn numbers<const N: usize>(obj: &Map<String, Value>, field: &str, key: &str, at: &str) -> Result<[f64; N], CliError> {
    let v = obj.get(field).ok_or_else(|| CliError::usage(format!("{at}: missing field \"{key}\"")))?;
    let arr = v
        .as_array()
        .ok_or_else(|| CliError::usage(format!("{at}: {key}: expected an array of {N} numbers, found {v}")))?;
    if arr.len() != N {
        return Err(CliError::usage(format!("{at}: {key}: expected {N} numbers, found {}", arr.len())));
    }
    let mut out = [0.0; N];
    for (i, x) in arr.iter().enumerate() {
        out[i] = x.as_f64().ok_or_else(|| CliError::usage(format!("{at}: {key}[{i}]: {x} is not a number")))?;
    }
    Ok(out)
}

fn pose_of(value: &Value, key: &str, at: &str) -> Result<Transform, CliError> {
    let obj = value.as_object().ok_or_else(|| {
        CliError::usage(format!("{at}: {key}: expected an object {{\"position\", \"quaternion_xyzw\"}}, found {value}"))
    })?;
    let pose = Pose {
        position: numbers::<3>(obj, "position", &format!("{key}.position"), at)?,
        quaternion_xyzw: numbers::<4>(obj, "quaternion_xyzw", &format!("{key}.quaternion_xyzw"), at)?,
    };
    if let Some(p) = pose.problems(key).first() {
        return Err(CliError::usage(format!("{at}: {p}")));
    }
    Ok(pose.to_transform())
}

fn pose_field(obj: &Map<String, Value>, key: &str, at: &str) -> Result<Transform, CliError> {
    let v = obj.get(key).ok_or_else(|| CliError::usage(format!("{at}: missing field \"{key}\"")))?;
    pose_of(v, key, at)
}

/// Load `path` for `--update`, or start from the defaults when it does not exist.
fn load_for_update(path: &Path) -> Result<CalibrationFile, CliError> {
    if path.exists() {
        CalibrationFile::load(path).map_err(|e| CliError::usage(format!("--update {}: {e}", path.display())))
    } else {
        Ok(CalibrationFile::default())
    }
}

fn save(file: &CalibrationFile, path: &Path) -> Result<(), CliError> {
    file.save(path).map_err(|e| CliError::runtime(format!("--update {}: {e}", path.display())))
}

fn run_vr(a: &VrArgs) -> Result<(), CliError> {
    positive(a.threshold, "--threshold")?;
    positive(a.min_spread, "--min-spread")?;
    let lines = read_lines(&a.pairs, "--pairs")?;
    let mut vr = Vec::with_capacity(lines.len());
    let mut robot = Vec::with_capacity(lines.len());
    for l in &lines {
        vr.push(Vec3::from(numbers::<3>(&l.obj, "vr", "vr", &l.at)?));
        robot.push(Vec3::from(numbers::<3>(&l.obj, "robot", "robot", &l.at)?));
    }
    let outliers = match a.outliers {
        OutlierMode::Ransac => OutlierRejection::Ransac { threshold_m: a.threshold, max_iterations: 2000, seed: 1 },
        OutlierMode::Threshold => OutlierRejection::Threshold { max_residual_m: a.threshold },
        OutlierMode::None => OutlierRejection::None,
    };
    let opts = RegistrationOptions { allow_scale: a.scale, outliers, min_spread_m: a.min_spread, ..Default::default() };
    let reg = register_points(&vr, &robot, &opts).map_err(|e| data_error(&a.pairs, e))?;
    if let Some(path) = &a.update {
        let mut file = load_for_update(path)?;
        file.robot_t_vr = Pose::from_transform(&reg.robot_t_vr);
        file.vr_scale = reg.scale;
        save(&file, path)?;
    }
    println!(
        "{}",
        json!({
            "robot_T_vr": pose_json(&reg.robot_t_vr),
            "scale": reg.scale,
            "rms_m": reg.rms_m,
            "inliers": reg.inliers,
            "residuals_m": reg.residuals_m,
        })
    );
    Ok(())
}

/// Tell the operator (stderr) which data lines the fit dropped.
fn note_outliers(cmd: &str, lines: &[Line], inliers: &[usize]) {
    let dropped: Vec<&str> =
        (0..lines.len()).filter(|i| inliers.binary_search(i).is_err()).map(|i| lines[i].at.as_str()).collect();
    if !dropped.is_empty() {
        eprintln!("teleop calibrate {cmd}: {} outlier sample(s) dropped: {}", dropped.len(), dropped.join(", "));
    }
}

fn run_controller(a: &ControllerArgs) -> Result<(), CliError> {
    let opts = a.hand_eye.options()?;
    let (known, file_scale) = match (&a.robot_t_vr, &a.calibration) {
        (Some(text), _) => {
            let v = parse_numbers(text, "--robot-t-vr")?;
            if v.len() != 7 {
                return Err(CliError::usage(format!("--robot-t-vr: expected 7 numbers, got {}", v.len())));
            }
            let pose = Pose { position: [v[0], v[1], v[2]], quaternion_xyzw: [v[3], v[4], v[5], v[6]] };
            if let Some(p) = pose.problems("--robot-t-vr").first() {
                return Err(CliError::usage(p.to_string()));
            }
            (Some(pose.to_transform()), None)
        }
        (None, Some(path)) => {
            let f = CalibrationFile::load(path)
                .map_err(|e| CliError::usage(format!("--calibration {}: {e}", path.display())))?;
            (Some(f.robot_t_vr.to_transform()), Some(f.vr_scale))
        }
        (None, None) => (None, None),
    };
    let vr_scale = a.vr_scale.or(file_scale).unwrap_or(1.0);
    positive(vr_scale, "--vr-scale")?;
    let lines = read_lines(&a.samples, "--samples")?;
    let mut samples = Vec::with_capacity(lines.len());
    for l in &lines {
        samples.push(ControllerSample {
            robot_t_ee: pose_field(&l.obj, "robot_T_ee", &l.at)?,
            vr_t_controller: pose_field(&l.obj, "vr_T_controller", &l.at)?,
        });
    }
    let cal = match &known {
        Some(y) => ee_t_controller_known_vr(&samples, y, vr_scale, &opts),
        None => ee_t_controller_joint(&samples, vr_scale, &opts),
    }
    .map_err(|e| data_error(&a.samples, e))?;
    note_outliers("controller", &lines, &cal.inliers);
    if let Some(path) = &a.update {
        let mut file = load_for_update(path)?;
        file.ee_t_controller = Pose::from_transform(&cal.ee_t_controller);
        if known.is_none() {
            file.robot_t_vr = Pose::from_transform(&cal.robot_t_vr);
            file.vr_scale = vr_scale;
        }
        save(&file, path)?;
    }
    println!(
        "{}",
        json!({
            "ee_T_controller": pose_json(&cal.ee_t_controller),
            "robot_T_vr": pose_json(&cal.robot_t_vr),
            "rms_m": cal.rms_m,
            "rms_rad": cal.rms_rad,
        })
    );
    Ok(())
}

fn run_camera(a: &CameraArgs) -> Result<(), CliError> {
    let mode = match a.mode.as_str() {
        "eye-in-hand" => HandEyeMode::EyeInHand,
        "eye-to-hand" => HandEyeMode::EyeToHand,
        other => {
            return Err(CliError::usage(format!(
                "--mode: unknown mode '{other}' (expected eye-in-hand or eye-to-hand)"
            )))
        }
    };
    let opts = a.hand_eye.options()?;
    let lines = read_lines(&a.samples, "--samples")?;
    let mut samples = Vec::with_capacity(lines.len());
    for l in &lines {
        samples.push(CameraSample {
            robot_t_ee: pose_field(&l.obj, "robot_T_ee", &l.at)?,
            camera_t_target: pose_field(&l.obj, "camera_T_target", &l.at)?,
        });
    }
    let cal = calibrate_camera(&samples, mode, &opts).map_err(|e| data_error(&a.samples, e))?;
    note_outliers("camera", &lines, &cal.inliers);
    let mut out = Map::new();
    out.insert("mode".into(), json!(mode.as_str()));
    out.insert(mode.camera_key().into(), pose_json(&cal.camera));
    out.insert("rms_m".into(), json!(cal.rms_m));
    out.insert("rms_rad".into(), json!(cal.rms_rad));
    out.insert("samples".into(), json!(cal.inliers.len()));
    println!("{}", Value::Object(out));
    Ok(())
}

fn target_poses(path: &Path, flag: &str) -> Result<Vec<Transform>, CliError> {
    read_lines(path, flag)?
        .iter()
        .map(|l| match l.obj.get("world_T_target") {
            Some(v) => pose_of(v, "world_T_target", &l.at),
            None if l.obj.contains_key("position") => pose_of(&Value::Object(l.obj.clone()), "pose", &l.at),
            None => Err(CliError::usage(format!("{}: missing field \"world_T_target\"", l.at))),
        })
        .collect()
}

fn run_consistency(a: &ConsistencyArgs) -> Result<(), CliError> {
    positive(a.tolerance_mm, "--tolerance-mm")?;
    positive(a.tolerance_deg, "--tolerance-deg")?;
    let pa = target_poses(&a.a, "--a")?;
    let pb = target_poses(&a.b, "--b")?;
    if pa.len() != pb.len() {
        return Err(CliError::usage(format!(
            "--a {} has {} poses but --b {} has {}: the lines must pair up",
            a.a.display(),
            pa.len(),
            a.b.display(),
            pb.len()
        )));
    }
    let tol = ConsistencyTolerance { max_m: a.tolerance_mm * 1e-3, max_rad: a.tolerance_deg.to_radians() };
    let c = target_consistency(&pa, &pb, tol).map_err(|e| CliError::usage(e.to_string()))?;
    println!(
        "{}",
        json!({
            "samples": pa.len(),
            "rms_m": c.rms_m,
            "max_m": c.max_m,
            "rms_rad": c.rms_rad,
            "max_rad": c.max_rad,
            "tolerance_m": tol.max_m,
            "tolerance_rad": tol.max_rad,
            "consistent": c.consistent,
        })
    );
    if c.consistent {
        Ok(())
    } else {
        Err(CliError::runtime(format!(
            "the cameras disagree by up to {:.2} mm and {:.3} deg (tolerance {} mm, {} deg)",
            c.max_m * 1e3,
            c.max_rad.to_degrees(),
            a.tolerance_mm,
            a.tolerance_deg
        )))
    }
}

fn run_check(a: &CheckArgs) -> Result<(), CliError> {
    let f = CalibrationFile::load(&a.file).map_err(|e| match e {
        CalibError::Invalid(problems) => {
            let lines: Vec<String> = problems.iter().map(|p| format!("  {p}")).collect();
            CliError::usage(format!("{}: {} problem(s):\n{}", a.file.display(), problems.len(), lines.join("\n")))
        }
        io @ CalibError::Io { .. } => CliError::usage(io.to_string()),
        other => CliError::usage(format!("{}: {other}", a.file.display())),
    })?;
    println!(
        "{}",
        json!({
            "valid": true,
            "version": f.version,
            "vr_scale": f.vr_scale,
            "cameras": f.cameras.iter().map(|c| c.name.as_str()).collect::<Vec<_>>(),
        })
    );
    Ok(())
}
