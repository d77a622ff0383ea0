//! The live view of the session for the operator page and the clutch latch:
//! the newest measured robot state, tip pose, collision spheres, target,
//! supervisor state and obstacles.
//!
//! Not real-time: the recorder thread updates it from the telemetry records
//! (never the control thread), the operator adapter's threads read it. It is
//! behind a mutex, which the real-time path never touches.

use rt_core::geometry::Primitive;
use rt_core::kinematics::{forward_kinematics, sphere_centers, Kinematics};
use rt_core::math::{Transform, Vec3};
use rt_core::model::{JointVector, RobotModel, MAX_SPHERES};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::telemetry::CycleRecord;
use std::sync::{Arc, Mutex};

/// One snapshot of the live view.
#[derive(Clone, Debug, Default)]
pub struct LiveState {
    /// Time of the newest record, nanoseconds (monotonic; 0: none yet).
    pub stamp_ns: u64,
    /// Supervisor state (`SupervisorState as u8`), once known.
    pub supervisor: Option<u8>,
    /// Measured joint positions (rad), the model's dof.
    pub q_rad: Vec<f64>,
    /// Measured tip pose, world frame.
    pub world_t_tip: Option<Transform>,
    /// The target the controller used: position and quaternion `[x, y, z, w]`.
    pub target: Option<[f64; 7]>,
    /// Collision spheres, world frame: `[x, y, z, r]`.
    pub spheres: Vec<[f64; 4]>,
    /// Newest obstacle buffer.
    pub obstacles: Option<ObstacleBuffer>,
    /// Gripper command (true: closed).
    pub gripper_closed: bool,
    /// Gripper opening, metres.
    pub gripper_width_m: f64,
}

/// The shared live view. Not real-time.
pub struct LiveView {
    model: RobotModel,
    state: Mutex<LiveState>,
    kin: Mutex<Kinematics>,
}

/// Supervisor state names in the page's protocol.
pub fn supervisor_name(code: u8) -> &'static str {
    match code {
        0 => "idle",
        1 => "tracking",
        2 => "hold",
        3 => "safe_posture",
        _ => "fault",
    }
}

impl LiveView {
    /// An empty view of `model`.
    pub fn new(model: RobotModel) -> Self {
        Self { model, state: Mutex::new(LiveState::default()), kin: Mutex::new(Kinematics::new()) }
    }

    /// The robot model.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// Update from one telemetry record (the recorder calls this; it skips
    /// records less than 5 ms newer than the last one used).
    pub fn update_from_record(&self, rec: &CycleRecord) {
        let Some(robot) = rec.robot else { return };
        {
            let s = self.state.lock().unwrap_or_else(|e| e.into_inner());
            if s.stamp_ns != 0 && rec.now_ns < s.stamp_ns + 5_000_000 {
                return;
            }
        }
        self.update_measured(rec.now_ns, &robot.q, robot.gripper_width_m);
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        s.supervisor = Some(rec.state);
        s.target = Some(rec.target);
        s.gripper_closed = rec.operator.map(|o| o.gripper).unwrap_or(false);
    }

    /// Update the measured joint positions (FK of the tip and the spheres).
    pub fn update_measured(&self, stamp_ns: u64, q: &JointVector, gripper_width_m: f64) {
        let mut kin = self.kin.lock().unwrap_or_else(|e| e.into_inner());
        forward_kinematics(&self.model, q, &mut kin);
        let mut centers = [Vec3::zeros(); MAX_SPHERES];
        sphere_centers(&self.model, &kin, &mut centers);
        let spheres =
            self.model.spheres().iter().zip(centers.iter()).map(|(s, c)| [c.x, c.y, c.z, s.radius]).collect::<Vec<_>>();
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        s.stamp_ns = stamp_ns;
        s.q_rad = q[..self.model.dof()].to_vec();
        s.world_t_tip = Some(kin.world_t_tip);
        s.spheres = spheres;
        s.gripper_width_m = gripper_width_m;
    }

    /// Update the obstacles (the recorder calls this for every buffer).
    pub fn update_obstacles(&self, b: &ObstacleBuffer) {
        self.state.lock().unwrap_or_else(|e| e.into_inner()).obstacles = Some(*b);
    }

    /// A copy of the newest state.
    pub fn snapshot(&self) -> LiveState {
        self.state.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// The supervisor state (`SupervisorState as u8`), once known.
    pub fn supervisor(&self) -> Option<u8> {
        self.state.lock().unwrap_or_else(|e| e.into_inner()).supervisor
    }

    /// The measured tip pose, once known.
    pub fn world_t_tip(&self) -> Option<Transform> {
        self.state.lock().unwrap_or_else(|e| e.into_inner()).world_t_tip
    }
}

fn v3(v: &Vec3) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// The obstacle primitives as the page's JSON (docs/message-formats.md).
pub fn obstacles_json(b: &ObstacleBuffer) -> serde_json::Value {
    let list: Vec<serde_json::Value> = b
        .as_slice()
        .iter()
        .map(|o| match &o.primitive {
            Primitive::Sphere(s) => serde_json::json!({"kind": "sphere", "center": v3(&s.center), "radius": s.radius}),
            Primitive::Capsule(c) => {
                serde_json::json!({"kind": "capsule", "a": v3(&c.a), "b": v3(&c.b), "radius": c.radius})
            }
            Primitive::Box(bx) => serde_json::json!({"kind": "box", "center": v3(&bx.center),
                "quaternion_xyzw": rt_core::math::quaternion_from_rot(&bx.rot), "half_extents": v3(&bx.half_extents)}),
            Primitive::HalfSpace(h) => {
                serde_json::json!({"kind": "halfspace", "normal": v3(&h.normal), "offset_m": h.offset})
            }
        })
        .collect();
    serde_json::Value::Array(list)
}

/// The page's `state` message for a snapshot.
pub fn state_json(s: &LiveState, control: &str, counters: serde_json::Value) -> serde_json::Value {
    let pose = |t: &Transform| serde_json::json!({"position": v3(&t.pos), "quaternion_xyzw": t.quaternion_xyzw()});
    serde_json::json!({
        "type": "state",
        "stamp_ns": s.stamp_ns,
        "supervisor": s.supervisor.map(supervisor_name),
        "control": control,
        "q_rad": s.q_rad,
        "tip": s.world_t_tip.as_ref().map(pose),
        "target": s.target.map(|t| serde_json::json!({"position": [t[0], t[1], t[2]], "quaternion_xyzw": [t[3], t[4], t[5], t[6]]})),
        "spheres": s.spheres,
        "obstacles": s.obstacles.as_ref().map(obstacles_json).unwrap_or(serde_json::Value::Array(vec![])),
        "gripper_closed": s.gripper_closed,
        "gripper_width_m": s.gripper_width_m,
        "counters": counters,
    })
}

/// The live view as a telemetry sink: kept current from the records and
/// obstacle buffers (the operator page, the clutch latch). Not real-time.
pub struct LiveSink(pub Arc<LiveView>);

impl teleop_runtime::TelemetrySink for LiveSink {
    fn start(&mut self, _q_start: &JointVector) -> Result<(), String> {
        Ok(())
    }
    /// A view: the session runs without it.
    fn required(&self) -> bool {
        false
    }
    fn obstacles(&mut self, buffer: &ObstacleBuffer) -> Result<(), String> {
        self.0.update_obstacles(buffer);
        Ok(())
    }
    fn cycle(&mut self, record: &CycleRecord) -> Result<(), String> {
        self.0.update_from_record(record);
        Ok(())
    }
    fn finish(self: Box<Self>) -> Result<u64, String> {
        Ok(0)
    }
}
