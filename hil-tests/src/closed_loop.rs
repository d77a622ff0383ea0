//! Closed-loop runs of the controller against a kinematic plant that follows
//! the command exactly (the dynamic plant lives in io-adapters), recording
//! what the scenario tests assert on. Not real-time.

use rt_core::clock::NoClock;
use rt_core::controller::{Controller, UpdateMode};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::math::pose_error;
use rt_core::math::{Transform, Vec3};
use rt_core::model::READY_Q;
use rt_core::model::{JointVector, RobotModel, MAX_JOINTS};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::optimizer::{SolveReport, SolverConfig};
use rt_core::shaping::ShapingConfig;

/// The FR3 (with hand, spheres from its URDF at 5 mm tolerance).
pub fn fr3() -> RobotModel {
    use teleop_description::robot_description::{load_builtin, BuiltinRobot, CollisionSource, LoadOptions};
    let opts = LoadOptions {
        base: None,
        tip: "fr3_hand_tcp".into(),
        collision: CollisionSource::Urdf { tolerance_m: 0.005 },
        dynamic_limits: None,
    };
    load_builtin(BuiltinRobot::Fr3, &opts).expect("shipped FR3 loads").model
}

/// The ready pose as a joint vector.
pub fn ready() -> JointVector {
    let mut q = [0.0; MAX_JOINTS];
    q[..7].copy_from_slice(&READY_Q);
    q
}

/// Tip pose at `q`.
pub fn tip_pose(model: &RobotModel, q: &JointVector) -> Transform {
    let mut kin = Kinematics::new();
    forward_kinematics(model, q, &mut kin);
    kin.world_t_tip
}

/// Smallest signed distance between any robot sphere and any obstacle, by
/// brute force (every sphere, every obstacle). The table half-space is not
/// checked against the base and the first link, which stand on it.
pub fn clearance(model: &RobotModel, q: &JointVector, obstacles: &ObstacleBuffer) -> f64 {
    teleop::demo::clearance(model, &mut Kinematics::new(), q, obstacles)
}

/// What a run recorded, one entry per cycle.
#[derive(Clone, Debug, Default)]
pub struct Trace {
    /// Time, seconds.
    pub t: Vec<f64>,
    /// Commands sent (first `dof` values).
    pub q_cmd: Vec<Vec<f64>>,
    /// Tip position of the command.
    pub tip: Vec<Vec3>,
    /// Target position.
    pub target: Vec<Vec3>,
    /// Position error of the command's tip, metres.
    pub pos_err: Vec<f64>,
    /// Rotation error of the command's tip, radians.
    pub rot_err: Vec<f64>,
    /// Brute-force clearance of the command against the true obstacles.
    pub clearance: Vec<f64>,
    /// Solver reports.
    pub reports: Vec<Option<SolveReport>>,
}

impl Trace {
    /// Smallest clearance over the run.
    pub fn min_clearance(&self) -> f64 {
        self.clearance.iter().copied().fold(f64::INFINITY, f64::min)
    }
    /// Largest position error over cycles in `[t0, t1)`.
    pub fn max_pos_err(&self, t0: f64, t1: f64) -> f64 {
        self.t.iter().zip(&self.pos_err).filter(|(t, _)| **t >= t0 && **t < t1).map(|(_, e)| *e).fold(0.0, f64::max)
    }
    /// Largest rotation error over cycles in `[t0, t1)`.
    pub fn max_rot_err(&self, t0: f64, t1: f64) -> f64 {
        self.t.iter().zip(&self.rot_err).filter(|(t, _)| **t >= t0 && **t < t1).map(|(_, e)| *e).fold(0.0, f64::max)
    }
}

/// A scenario for [`run`].
pub struct Scenario<'a> {
    /// Start configuration (the plant starts at rest there).
    pub q0: JointVector,
    /// Duration, seconds.
    pub duration_s: f64,
    /// Target pose at time t.
    pub target: &'a dyn Fn(f64) -> Transform,
    /// True obstacles at time t (with velocity estimates).
    pub obstacles: &'a dyn Fn(f64) -> ObstacleBuffer,
}

/// Run a scenario at 1 kHz with a plant that follows the command exactly.
pub fn run(model: &RobotModel, cfg: SolverConfig, shaping: ShapingConfig, sc: &Scenario<'_>) -> Trace {
    let mut ctl = Controller::new(model, cfg, shaping, &sc.q0).expect("valid controller configuration");
    let dt = shaping.dt_s;
    let steps = (sc.duration_s / dt).round() as usize;
    let mut tr = Trace::default();
    for k in 0..steps {
        let t = k as f64 * dt;
        let target = (sc.target)(t);
        let obstacles = (sc.obstacles)(t);
        let out = ctl.update(model, &target, &obstacles, 1.0, UpdateMode::Track, &NoClock);
        let tip = tip_pose(model, &out.q_cmd);
        let (pe, re) = pose_error(&tip, &target);
        tr.t.push(t);
        tr.q_cmd.push(out.q_cmd[..model.dof()].to_vec());
        tr.tip.push(tip.pos);
        tr.target.push(target.pos);
        tr.pos_err.push(pe);
        tr.rot_err.push(re);
        tr.clearance.push(clearance(model, &out.q_cmd, &obstacles));
        tr.reports.push(out.report);
    }
    tr
}
