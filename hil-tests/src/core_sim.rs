//! A scripted run of the full control core (supervisor, solver, shaper)
//! against a plant that follows the command exactly, with an injected clock.
//! Not real-time.

use rt_core::clock::{Clock, NoClock};
use rt_core::control_core::{ControlCore, CoreConfig, CycleInput, CycleOutput, OperatorSample, RobotState};
use rt_core::math::Transform;
use rt_core::model::{JointVector, RobotModel};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::reseed::IkSuggestion;

/// Period of the simulated loop, nanoseconds.
pub const PERIOD_NS: u64 = 1_000_000;

/// The sim: core + plant state + the newest value of each input slot.
pub struct CoreSim {
    /// The core, on the heap as the executor keeps it: a `ControlCore` is about
    /// 200 KiB, and the unoptimised test build copies values through
    /// several frames of a test thread's 2 MiB stack.
    pub core: Box<ControlCore>,
    /// Cycle counter.
    pub cycle: u64,
    /// Newest operator sample (as the slot would hold it).
    pub operator: Option<OperatorSample>,
    /// Newest robot state.
    pub robot: Option<RobotState>,
    /// Newest obstacles.
    pub obstacles: ObstacleBuffer,
    /// Whether the plant publishes its state each cycle.
    pub plant_publishes: bool,
    /// Watchdog fault input.
    pub watchdog_fault: bool,
    /// Failed-recording input (SUP-10).
    pub recording_failed: bool,
    /// Every command sent (when `record`).
    pub commands: Vec<Vec<f64>>,
    /// Record commands (the recording allocates; off for allocation tests).
    pub record: bool,
    /// A batched-IK suggestion offered to the next cycle only (then cleared).
    pub suggestion: Option<IkSuggestion>,
    next_seq: u64,
    dof: usize,
}

impl CoreSim {
    /// Start at rest at `q0`.
    pub fn new(model: &RobotModel, cfg: CoreConfig, q0: &JointVector) -> Self {
        let core = Box::new(ControlCore::new(model, cfg, q0).expect("valid core configuration"));
        Self {
            core,
            cycle: 0,
            operator: None,
            robot: Some(RobotState::at_rest(0, *q0)),
            obstacles: ObstacleBuffer::new(),
            plant_publishes: true,
            watchdog_fault: false,
            recording_failed: false,
            commands: Vec::new(),
            record: true,
            suggestion: None,
            next_seq: 1,
            dof: model.dof(),
        }
    }

    /// Now, nanoseconds.
    pub fn now_ns(&self) -> u64 {
        self.cycle * PERIOD_NS
    }

    /// Publish an operator sample stamped now.
    pub fn send_operator(&mut self, target: &Transform, deadman: bool, clutch: bool) {
        let q = target.quaternion_xyzw();
        self.operator = Some(OperatorSample {
            seq: self.next_seq,
            stamp_ns: self.now_ns(),
            deadman,
            clutch,
            gripper: false,
            position: [target.pos.x, target.pos.y, target.pos.z],
            quaternion_xyzw: q,
        });
        self.next_seq += 1;
    }

    /// Publish obstacles stamped now.
    pub fn send_obstacles(&mut self, mut b: ObstacleBuffer) {
        b.stamp_ns = self.now_ns();
        b.seq = self.obstacles.seq + 1;
        self.obstacles = b;
    }

    /// Run one cycle with the given solver clock.
    pub fn step_with_clock(&mut self, clock: &dyn Clock) -> CycleOutput {
        let input = CycleInput {
            now_ns: self.now_ns(),
            operator: self.operator.as_ref(),
            robot: self.robot.as_ref(),
            obstacles: &self.obstacles,
            watchdog_fault: self.watchdog_fault,
            recording_failed: self.recording_failed,
            suggestion: self.suggestion.as_ref(),
        };
        let out = self.core.cycle(&input, clock);
        // A suggestion is offered once (the runtime passes fresh slot values only).
        self.suggestion = None;
        if self.record {
            self.commands.push(out.q_cmd[..self.dof].to_vec());
        }
        self.cycle += 1;
        if self.plant_publishes {
            self.robot = Some(RobotState::at_rest(self.now_ns(), out.q_cmd).answering(out.command_seq));
        }
        out
    }

    /// Run one cycle (no time budget).
    pub fn step(&mut self) -> CycleOutput {
        self.step_with_clock(&NoClock)
    }
}
