//! Controller pose -> target end-effector pose (the VR adapter's mapping).
//!
//! * `robot_T_controller = robot_T_vr * (R_vc, s * t_vc)` with the VR scale
//!   `s` of the calibration (docs/calibration.md).
//! * **Absolute** (the paper's `EE_T_world = EE_T_C * C_T_world`, inverted):
//!   `world_T_ee = robot_T_controller * ee_T_controller^-1`.
//! * **Clutch**: when the operator engages (deadman held, clutch released)
//!   the controller pose and the arm's tip pose are latched; afterwards the
//!   target is the latched tip moved by the controller's motion since the
//!   latch (translation times `motion_scale`, rotation about the tip in the
//!   world frame). Re-gripping (clutch held, hand moved, clutch released)
//!   therefore does not move the arm.
//!
//! The gripper button toggles the gripper on each press.
//!
//! Not real-time (the adapter's thread); O(1), no allocation.

use rt_core::math::{Transform, Vec3};

/// How the controller drives the target.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MappingMode {
    /// The target is the controller pose through the calibration.
    Absolute,
    /// The target follows the controller's motion since the clutch closed.
    Clutch,
}

impl std::str::FromStr for MappingMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "absolute" => Ok(MappingMode::Absolute),
            "clutch" => Ok(MappingMode::Clutch),
            o => Err(format!("'{o}' (expected \"absolute\" or \"clutch\")")),
        }
    }
}

/// The mapping's fixed parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MappingConfig {
    /// Absolute or clutch.
    pub mode: MappingMode,
    /// Clutch mode: controller translation -> target translation scale.
    pub motion_scale: f64,
    /// The VR tracking frame in the robot base frame.
    pub robot_t_vr: Transform,
    /// VR scale `s` (`p_robot = s R p_vr + t`).
    pub vr_scale: f64,
    /// The controller in the gripper (tip) frame.
    pub ee_t_controller: Transform,
}

impl Default for MappingConfig {
    fn default() -> Self {
        Self {
            mode: MappingMode::Clutch,
            motion_scale: 1.0,
            robot_t_vr: Transform::IDENTITY,
            vr_scale: 1.0,
            ee_t_controller: Transform::IDENTITY,
        }
    }
}

/// What the mapping produced for one message.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mapped {
    /// Target tip pose, robot base (world) frame. `None`: no target yet
    /// (clutch mode before the first engagement with no known arm pose).
    pub world_t_ee: Option<Transform>,
    /// The controller in the robot frame.
    pub robot_t_controller: Transform,
    /// Engaged this message (deadman held, clutch released).
    pub engaged: bool,
    /// Gripper command after the toggle (true: closed).
    pub gripper_closed: bool,
}

#[derive(Clone, Copy, Debug)]
struct Latch {
    robot_t_controller0: Transform,
    world_t_ee0: Transform,
}

/// The mapping's state: the clutch latch and the gripper toggle.
#[derive(Clone, Debug)]
pub struct Mapper {
    cfg: MappingConfig,
    latch: Option<Latch>,
    engaged: bool,
    gripper_button: bool,
    gripper_closed: bool,
    last_target: Option<Transform>,
}

impl Mapper {
    /// A mapper, disengaged, gripper open.
    pub fn new(cfg: MappingConfig) -> Self {
        Self { cfg, latch: None, engaged: false, gripper_button: false, gripper_closed: false, last_target: None }
    }

    /// The configuration.
    pub fn config(&self) -> &MappingConfig {
        &self.cfg
    }

    /// Forget the latch and the button edges (a new operator took control);
    /// the gripper keeps its state.
    pub fn reset(&mut self) {
        self.latch = None;
        self.engaged = false;
        self.gripper_button = false;
        self.last_target = None;
    }

    /// The newest target produced.
    pub fn last_target(&self) -> Option<Transform> {
        self.last_target
    }

    /// The gripper command (true: closed).
    pub fn gripper_closed(&self) -> bool {
        self.gripper_closed
    }

    /// The controller pose in the robot frame.
    pub fn robot_t_controller(&self, vr_t_controller: &Transform) -> Transform {
        let scaled = Transform::new(vr_t_controller.rot, vr_t_controller.pos * self.cfg.vr_scale);
        self.cfg.robot_t_vr.mul(&scaled)
    }

    /// Map one message. `arm_tip`: the arm's current tip pose (world frame),
    /// used to latch the clutch; when unknown, the last target is used.
    /// `relatch`: the arm is not following (the supervisor holds), so the
    /// clutch latches anew at the arm's pose: when it follows again it
    /// starts from where it stands, whatever the hand did meanwhile.
    pub fn map(
        &mut self,
        vr_t_controller: &Transform,
        deadman: bool,
        clutch: bool,
        gripper_button: bool,
        arm_tip: Option<&Transform>,
        relatch: bool,
    ) -> Mapped {
        if gripper_button && !self.gripper_button {
            self.gripper_closed = !self.gripper_closed;
        }
        self.gripper_button = gripper_button;
        let robot_t_controller = self.robot_t_controller(vr_t_controller);
        let engaged = deadman && !clutch;
        let target = match self.cfg.mode {
            MappingMode::Absolute => Some(robot_t_controller.mul(&self.cfg.ee_t_controller.inverse())),
            MappingMode::Clutch => {
                if engaged && (!self.engaged || (relatch && arm_tip.is_some())) {
                    // Latch: the arm's pose now and the hand's pose now.
                    let base = arm_tip.copied().or(self.last_target);
                    self.latch = base.map(|world_t_ee0| Latch { robot_t_controller0: robot_t_controller, world_t_ee0 });
                }
                match (&self.latch, engaged) {
                    (Some(l), true) => {
                        let dp: Vec3 = (robot_t_controller.pos - l.robot_t_controller0.pos) * self.cfg.motion_scale;
                        let dr = robot_t_controller.rot * l.robot_t_controller0.rot.transpose();
                        Some(Transform::new(dr * l.world_t_ee0.rot, l.world_t_ee0.pos + dp))
                    }
                    // Disengaged: the target stays where it was (the core holds anyway).
                    _ => self.last_target.or(arm_tip.copied()),
                }
            }
        };
        // An engagement without a latch base cannot produce a target.
        let engaged = engaged && (self.cfg.mode == MappingMode::Absolute || self.latch.is_some());
        self.engaged = deadman && !clutch;
        if target.is_some() {
            self.last_target = target;
        }
        Mapped { world_t_ee: target, robot_t_controller, engaged, gripper_closed: self.gripper_closed }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt_core::math::rot_from_axis_angle;

    fn at(x: f64, y: f64, z: f64) -> Transform {
        Transform::new(Transform::IDENTITY.rot, Vec3::new(x, y, z))
    }

    #[test]
    fn absolute_mode_composes_the_calibration() {
        let robot_t_vr = Transform::new(rot_from_axis_angle(&Vec3::z(), 0.5), Vec3::new(1.0, -0.5, 0.2));
        let ee_t_controller = at(0.0, 0.0, 0.09);
        let cfg = MappingConfig {
            mode: MappingMode::Absolute,
            robot_t_vr,
            ee_t_controller,
            vr_scale: 1.0,
            motion_scale: 1.0,
        };
        let mut m = Mapper::new(cfg);
        let vr_t_c = Transform::new(rot_from_axis_angle(&Vec3::x(), 0.3), Vec3::new(0.2, 0.1, 0.4));
        let out = m.map(&vr_t_c, true, false, false, None, false);
        let t = out.world_t_ee.unwrap();
        // world_T_ee * ee_T_controller = robot_T_vr * vr_T_controller.
        let lhs = t.mul(&ee_t_controller);
        let rhs = robot_t_vr.mul(&vr_t_c);
        assert!((lhs.pos - rhs.pos).norm() < 1e-12 && (lhs.rot - rhs.rot).norm() < 1e-12);
        assert!(out.engaged);
    }

    #[test]
    fn clutch_regrip_does_not_move_the_target() {
        let cfg = MappingConfig { motion_scale: 0.5, ..Default::default() };
        let mut m = Mapper::new(cfg);
        let arm = at(0.3, 0.0, 0.5);
        // Engage at the hand's pose (1, 1, 1): the target is the arm's pose.
        let t0 = m.map(&at(1.0, 1.0, 1.0), true, false, false, Some(&arm), false).world_t_ee.unwrap();
        assert!((t0.pos - arm.pos).norm() < 1e-12);
        // Move the hand 0.2 m in x: the target moves 0.1 m (scale 0.5).
        let t1 = m.map(&at(1.2, 1.0, 1.0), true, false, false, Some(&arm), false).world_t_ee.unwrap();
        assert!((t1.pos - Vec3::new(0.4, 0.0, 0.5)).norm() < 1e-12);
        // Re-grip: clutch held, hand back to the start, clutch released.
        let held = m.map(&at(1.0, 1.0, 1.0), true, true, false, Some(&t1), false).world_t_ee.unwrap();
        assert!((held.pos - t1.pos).norm() < 1e-12, "the target stays while the clutch is held");
        let t2 = m.map(&at(1.0, 1.0, 1.0), true, false, false, Some(&t1), false).world_t_ee.unwrap();
        assert!((t2.pos - t1.pos).norm() < 1e-12, "re-gripping does not move the arm");
        // And motion continues from there.
        let t3 = m.map(&at(1.0, 1.2, 1.0), true, false, false, Some(&t1), false).world_t_ee.unwrap();
        assert!((t3.pos - Vec3::new(0.4, 0.1, 0.5)).norm() < 1e-12);
    }

    #[test]
    fn clutch_rotation_is_applied_about_the_tip() {
        let mut m = Mapper::new(MappingConfig::default());
        let arm = at(0.3, 0.0, 0.5);
        m.map(&at(0.0, 0.0, 0.0), true, false, false, Some(&arm), false);
        let turned = Transform::new(rot_from_axis_angle(&Vec3::z(), 0.4), Vec3::zeros());
        let t = m.map(&turned, true, false, false, Some(&arm), false).world_t_ee.unwrap();
        assert!((t.pos - arm.pos).norm() < 1e-12);
        assert!((t.rot - turned.rot).norm() < 1e-12);
    }

    #[test]
    fn a_hold_relatches_at_the_arm() {
        let mut m = Mapper::new(MappingConfig::default());
        let arm = at(0.3, 0.0, 0.5);
        m.map(&at(0.0, 0.0, 0.0), true, false, false, Some(&arm), false);
        // The core holds (say, a VR timeout) while the hand moves 0.2 m away.
        let held = m.map(&at(0.2, 0.0, 0.0), true, false, false, Some(&arm), true).world_t_ee.unwrap();
        assert!((held.pos - arm.pos).norm() < 1e-12, "while held the target stays at the arm");
        // Following again: motion counts from the hand's pose at the last hold message.
        let t = m.map(&at(0.25, 0.0, 0.0), true, false, false, Some(&arm), false).world_t_ee.unwrap();
        assert!((t.pos - (arm.pos + Vec3::new(0.05, 0.0, 0.0))).norm() < 1e-12);
    }

    #[test]
    fn gripper_toggles_on_each_press() {
        let mut m = Mapper::new(MappingConfig::default());
        let p = at(0.0, 0.0, 0.0);
        let presses = [false, true, true, false, true, false];
        let closed: Vec<bool> =
            presses.iter().map(|&b| m.map(&p, false, false, b, None, false).gripper_closed).collect();
        assert_eq!(closed, [false, true, true, true, false, false]);
    }

    #[test]
    fn clutch_without_an_arm_pose_gives_no_target() {
        let mut m = Mapper::new(MappingConfig::default());
        let out = m.map(&at(0.0, 0.0, 0.0), true, false, false, None, false);
        assert!(out.world_t_ee.is_none() && !out.engaged);
    }
}
