//! Robot links: the simulated FR3/Panda plant ([`plant`]), the UDP link to a
//! plant in its own process ([`udp_link`]), and both as the runtime's
//! [`RobotInterface`] ([`SimRobot`], [`UdpRobot`], opened from a
//! [`PlantLink`]), and the real robot over the Franka Control Interface
//! ([`fci`], whose state packets clock the loop).
//!
//! **Real-time:** [`RobotInterface::read`] and [`RobotInterface::write`] of
//! both links run inside the control cycle: no allocation, non-blocking
//! sockets. Opening a link (the UDP handshake) is not real-time.
#![deny(missing_docs)]
#![allow(clippy::needless_range_loop)]

pub mod fci;
pub mod plant;
pub mod udp_link;

use plant::{PlantConfig, SimPlant};
use rt_core::control_core::RobotState;
use rt_core::executor::monotonic_ns;
use rt_core::model::{JointVector, RobotModel};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use teleop_runtime::ports::RobotStop;
use teleop_runtime::{RobotInterface, RobotReport, SessionError};
use udp_link::{to_robot_state, UdpRobotLink, UdpStopper};

/// Where the robot is.
#[derive(Clone, Debug)]
pub enum PlantLink {
    /// The simulated plant, stepped inside the control cycle.
    InProcess(PlantConfig),
    /// A plant (simulated or real bridge) over UDP.
    Udp(SocketAddr),
    /// The real robot (or an FCI simulator) over the Franka Control Interface.
    Fci(Box<fci::FciConfig>),
}

impl PlantLink {
    /// Open the link: build the in-process plant at `q0`, or hand-shake with
    /// the UDP plant (up to 3 s for its first state, whose position becomes
    /// the start). Errors name the plant. Not real-time.
    pub fn open(&self, model: &RobotModel, q0: &JointVector) -> Result<Box<dyn RobotInterface>, SessionError> {
        Ok(match self {
            Self::InProcess(pc) => Box::new(SimRobot::new(model, *pc, q0)),
            Self::Udp(addr) => Box::new(UdpRobot::connect(*addr, model.dof(), q0).map_err(SessionError::Robot)?),
            Self::Fci(cfg) => Box::new(fci::FciRobot::connect(cfg, model).map_err(SessionError::Robot)?),
        })
    }
}

/// The simulated plant, stepped inside the control cycle with the previous
/// cycle's command.
pub struct SimRobot {
    plant: Box<SimPlant>,
    q0: JointVector,
    last_cmd: Option<(u64, JointVector)>,
    /// The number of the last command the plant applied (0: none).
    applied: u64,
    /// Set by the watchdog's [`RobotStop`]; the plant stops at its next step.
    stop: Arc<AtomicBool>,
}

impl SimRobot {
    /// A plant at rest at `q0`. Not real-time.
    pub fn new(model: &RobotModel, cfg: PlantConfig, q0: &JointVector) -> Self {
        Self {
            plant: Box::new(SimPlant::new(model, cfg, q0)),
            q0: *q0,
            last_cmd: None,
            applied: 0,
            stop: Arc::default(),
        }
    }
}

struct SimStop(Arc<AtomicBool>);

impl RobotStop for SimStop {
    fn stop(&self) {
        self.0.store(true, Ordering::SeqCst);
    }
}

impl RobotInterface for SimRobot {
    fn initial_q(&self) -> JointVector {
        self.q0
    }
    /// Steps the plant with the last command. Real-time: O(dof), no allocation.
    fn read(&mut self, now_ns: u64) -> Option<RobotState> {
        if self.stop.load(Ordering::Relaxed) {
            self.plant.stop();
        }
        let applied_before = self.plant.received();
        let mut s = self.plant.step(self.last_cmd.as_ref().map(|(_, q)| q));
        s.stamp_ns = now_ns;
        // The plant answers the command it applied (none after a reflex).
        if let Some((seq, _)) = self.last_cmd {
            if self.plant.received() > applied_before {
                self.applied = seq;
            }
        }
        s.command_seq = self.applied;
        Some(s)
    }
    /// Real-time: stores the command for the next step.
    fn write(&mut self, _now_ns: u64, command_seq: u64, q_cmd: &JointVector, gripper_closed: bool) {
        self.last_cmd = Some((command_seq, *q_cmd));
        self.plant.set_gripper(gripper_closed);
    }
    fn report(&self) -> RobotReport {
        RobotReport {
            received: self.plant.received(),
            missed: self.plant.missed_total(),
            reflex: udp_link::reflex_code(self.plant.reflex()),
            link: None,
            clocked: None,
        }
    }
    fn stop_handle(&self) -> Box<dyn RobotStop> {
        Box::new(SimStop(self.stop.clone()))
    }
}

/// A plant over UDP: commands out, state packets in, both non-blocking.
pub struct UdpRobot {
    link: UdpRobotLink,
    dof: usize,
    q_start: JointVector,
    last: Option<RobotState>,
    /// The counters of the newest state packet (the link's own are added at the end).
    reported: RobotReport,
    /// Wire numbers up to this one were the hand-shake's (all at the start
    /// position); the core's command `n` goes out as `seq_base + n`.
    seq_base: u64,
    stopper: Arc<UdpStopper>,
}

impl UdpRobot {
    /// Connect and wait (up to 3 s) for the plant's first state: the plant
    /// answers every period once it hears from us, so ask with `q0` until it
    /// does. Not real-time.
    pub fn connect(addr: SocketAddr, dof: usize, q0: &JointVector) -> Result<Self, String> {
        let mut link = UdpRobotLink::connect(addr).map_err(|e| format!("plant {addr}: {e}"))?;
        let t0 = monotonic_ns();
        let mut first = None;
        while first.is_none() && monotonic_ns() - t0 < 3_000_000_000 {
            link.send(monotonic_ns(), dof, q0, false);
            std::thread::sleep(Duration::from_millis(5));
            first = link.poll();
        }
        let p = first.ok_or_else(|| format!("plant {addr}: no state within 3 s"))?;
        let stopper = Arc::new(link.stopper().map_err(|e| format!("plant {addr}: the watchdog's socket: {e}"))?);
        let seq_base = link.next_seq() - 1;
        // The hand-shake's state is the first the core sees (it answers the
        // start position, the core's command 0), until a newer one arrives.
        let last = Some(to_robot_state(&p, monotonic_ns(), 0));
        Ok(Self { link, dof, q_start: p.q_rad, last, reported: RobotReport::default(), seq_base, stopper })
    }
}

struct UdpStop(Arc<UdpStopper>);

impl RobotStop for UdpStop {
    fn stop(&self) {
        self.0.stop();
    }
}

impl RobotInterface for UdpRobot {
    fn initial_q(&self) -> JointVector {
        self.q_start
    }
    /// The newest state packet, else the last one. Real-time: non-blocking receive.
    fn read(&mut self, now_ns: u64) -> Option<RobotState> {
        if let Some(p) = self.link.poll() {
            // A hand-shake number answers the start position (the core's 0).
            let answered = p.seq.saturating_sub(self.seq_base);
            self.last = Some(to_robot_state(&p, now_ns, answered));
            self.reported = RobotReport {
                received: p.received_total,
                missed: p.missed_total,
                reflex: p.reflex,
                link: None,
                clocked: None,
            };
        }
        self.last
    }
    /// Real-time: one non-blocking send.
    fn write(&mut self, now_ns: u64, command_seq: u64, q_cmd: &JointVector, gripper_closed: bool) {
        self.link.send_numbered(self.seq_base + command_seq, now_ns, self.dof, q_cmd, gripper_closed);
    }
    fn report(&self) -> RobotReport {
        RobotReport { link: Some(self.link.stats()), ..self.reported }
    }
    fn stop_handle(&self) -> Box<dyn RobotStop> {
        Box::new(UdpStop(self.stopper.clone()))
    }
}
