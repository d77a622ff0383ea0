//! The robot link over UDP (loopback by default): fixed-size little-endian
//! packets, documented in `docs/message-formats.md`.
//!
//! * Command (controller -> plant), 96 bytes: magic `TPC1`, `seq: u64`,
//!   `stamp_ns: u64`, `dof: u8`, `gripper: u8`, `stop: u8` (1: the
//!   watchdog's stop, SUP-08: the plant brakes and follows no further
//!   command), 1 pad byte, `q_rad: [f64; 8]`, 4 pad bytes.
//! * State (plant -> controller), 176 bytes: magic `TPS1`, `seq: u64` (the
//!   last command applied), `stamp_ns: u64`, `dof: u8`, `reflex: u8` (0 none),
//!   2 pad bytes, `q_rad: [f64; 8]`, `qd_rad_s: [f64; 8]`,
//!   `gripper_width_m: f64`, `missed_total: u64`, `received_total: u64`,
//!   4 pad bytes.
//!
//! Anything else on the socket (wrong size, wrong magic, a dof over 8,
//! non-finite values) is dropped and counted. Sockets are non-blocking: the
//! control loop never waits on the network.

use rt_core::control_core::RobotState;
use rt_core::model::{JointVector, MAX_JOINTS};
use std::io;
use std::net::{SocketAddr, UdpSocket};

/// Size of a command packet.
pub const COMMAND_LEN: usize = 96;
/// Size of a state packet.
pub const STATE_LEN: usize = 176;
const CMD_MAGIC: &[u8; 4] = b"TPC1";
const STATE_MAGIC: &[u8; 4] = b"TPS1";

/// A joint command on the wire.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CommandPacket {
    /// Sequence number (from 1).
    pub seq: u64,
    /// Controller time, nanoseconds.
    pub stamp_ns: u64,
    /// Joints used.
    pub dof: u8,
    /// Gripper closed.
    pub gripper: bool,
    /// The watchdog's stop (SUP-08): brake, follow nothing more.
    pub stop: bool,
    /// Positions.
    pub q_rad: JointVector,
}

/// A robot state on the wire.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StatePacket {
    /// Last command applied.
    pub seq: u64,
    /// Plant time, nanoseconds.
    pub stamp_ns: u64,
    /// Joints used.
    pub dof: u8,
    /// Reflex code (0: none).
    pub reflex: u8,
    /// Positions.
    pub q_rad: JointVector,
    /// Velocities.
    pub qd_rad_s: JointVector,
    /// Gripper opening.
    pub gripper_width_m: f64,
    /// Commands the plant missed.
    pub missed_total: u64,
    /// Commands the plant received.
    pub received_total: u64,
}

fn put_f64s(out: &mut [u8], at: usize, v: &[f64]) {
    for (i, x) in v.iter().enumerate() {
        out[at + 8 * i..at + 8 * i + 8].copy_from_slice(&x.to_le_bytes());
    }
}

fn get_u64(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

fn get_f64s(b: &[u8], at: usize) -> Option<JointVector> {
    let mut v = [0.0; MAX_JOINTS];
    for (i, x) in v.iter_mut().enumerate() {
        *x = f64::from_le_bytes(b[at + 8 * i..at + 8 * i + 8].try_into().ok()?);
        if !x.is_finite() {
            return None;
        }
    }
    Some(v)
}

impl CommandPacket {
    /// Encode. No allocation.
    pub fn encode(&self) -> [u8; COMMAND_LEN] {
        let mut b = [0u8; COMMAND_LEN];
        b[0..4].copy_from_slice(CMD_MAGIC);
        b[4..12].copy_from_slice(&self.seq.to_le_bytes());
        b[12..20].copy_from_slice(&self.stamp_ns.to_le_bytes());
        b[20] = self.dof;
        b[21] = self.gripper as u8;
        b[22] = self.stop as u8;
        put_f64s(&mut b, 24, &self.q_rad);
        b
    }

    /// Decode and validate; `None` for anything malformed.
    pub fn decode(b: &[u8]) -> Option<Self> {
        if b.len() != COMMAND_LEN || &b[0..4] != CMD_MAGIC || b[20] as usize > MAX_JOINTS || b[21] > 1 || b[22] > 1 {
            return None;
        }
        Some(Self {
            seq: get_u64(b, 4),
            stamp_ns: get_u64(b, 12),
            dof: b[20],
            gripper: b[21] == 1,
            stop: b[22] == 1,
            q_rad: get_f64s(b, 24)?,
        })
    }
}

impl StatePacket {
    /// Encode. No allocation.
    pub fn encode(&self) -> [u8; STATE_LEN] {
        let mut b = [0u8; STATE_LEN];
        b[0..4].copy_from_slice(STATE_MAGIC);
        b[4..12].copy_from_slice(&self.seq.to_le_bytes());
        b[12..20].copy_from_slice(&self.stamp_ns.to_le_bytes());
        b[20] = self.dof;
        b[21] = self.reflex;
        put_f64s(&mut b, 24, &self.q_rad);
        put_f64s(&mut b, 88, &self.qd_rad_s);
        b[152..160].copy_from_slice(&self.gripper_width_m.to_le_bytes());
        b[160..168].copy_from_slice(&self.missed_total.to_le_bytes());
        b[168..176].copy_from_slice(&self.received_total.to_le_bytes());
        b
    }

    /// Decode and validate; `None` for anything malformed.
    pub fn decode(b: &[u8]) -> Option<Self> {
        if b.len() != STATE_LEN || &b[0..4] != STATE_MAGIC || b[20] as usize > MAX_JOINTS {
            return None;
        }
        let gw = f64::from_le_bytes(b[152..160].try_into().ok()?);
        if !gw.is_finite() {
            return None;
        }
        Some(Self {
            seq: get_u64(b, 4),
            stamp_ns: get_u64(b, 12),
            dof: b[20],
            reflex: b[21],
            q_rad: get_f64s(b, 24)?,
            qd_rad_s: get_f64s(b, 88)?,
            gripper_width_m: gw,
            missed_total: get_u64(b, 160),
            received_total: get_u64(b, 168),
        })
    }
}

/// Reflex codes on the wire (0: none; [`crate::plant::Reflex::code`]).
pub fn reflex_code(r: Option<crate::plant::Reflex>) -> u8 {
    r.map_or(0, |r| r.code())
}

pub use teleop_runtime::LinkStats;

/// The controller's end: sends commands, polls states. Non-blocking.
pub struct UdpRobotLink {
    sock: UdpSocket,
    stats: LinkStats,
    last_seq_seen: u64,
    next_seq: u64,
}

impl UdpRobotLink {
    /// Connect to a plant (binds an ephemeral port on the same interface). Not real-time.
    pub fn connect(plant: SocketAddr) -> io::Result<Self> {
        let bind: SocketAddr =
            if plant.is_ipv4() { "127.0.0.1:0".parse().expect("addr") } else { "[::1]:0".parse().expect("addr") };
        let sock = UdpSocket::bind(bind)?;
        sock.connect(plant)?;
        sock.set_nonblocking(true)?;
        Ok(Self { sock, stats: LinkStats::default(), last_seq_seen: 0, next_seq: 1 })
    }

    /// Send one command numbered after the last; never blocks (a full
    /// socket buffer drops the packet). Returns its sequence number.
    pub fn send(&mut self, stamp_ns: u64, dof: usize, q: &JointVector, gripper: bool) -> u64 {
        let seq = self.next_seq;
        self.send_numbered(seq, stamp_ns, dof, q, gripper);
        seq
    }

    /// Send one command with the sequence number `seq` (the numbers must
    /// increase: the plant drops any not above the last it applied); never
    /// blocks.
    pub fn send_numbered(&mut self, seq: u64, stamp_ns: u64, dof: usize, q: &JointVector, gripper: bool) {
        self.next_seq = self.next_seq.max(seq.saturating_add(1));
        let p = CommandPacket { seq, stamp_ns, dof: dof as u8, gripper, stop: false, q_rad: *q };
        if self.sock.send(&p.encode()).is_ok() {
            self.stats.sent += 1;
        }
    }

    /// The number the next [`send`](Self::send) will use.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// A stopper with its own handle on the socket (for the watchdog
    /// thread). Not real-time.
    pub fn stopper(&self) -> io::Result<UdpStopper> {
        Ok(UdpStopper { sock: self.sock.try_clone()? })
    }

    /// Drain the socket; the newest valid state, if any arrived. Never blocks.
    pub fn poll(&mut self) -> Option<StatePacket> {
        let mut buf = [0u8; 512];
        let mut newest = None;
        loop {
            match self.sock.recv(&mut buf) {
                Ok(n) => match StatePacket::decode(&buf[..n]) {
                    Some(s) if s.seq >= self.last_seq_seen => {
                        self.last_seq_seen = s.seq;
                        self.stats.received += 1;
                        newest = Some(s);
                    }
                    Some(_) => self.stats.stale += 1,
                    None => self.stats.malformed += 1,
                },
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(_) => break,
            }
        }
        newest
    }

    /// Counters.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }
}

/// Sends the watchdog's stop packet on its own clone of the controller's
/// socket (so it works while the control thread is hung).
pub struct UdpStopper {
    sock: UdpSocket,
}

impl UdpStopper {
    /// Send one stop packet; never blocks. Bounded.
    pub fn stop(&self) {
        let p = CommandPacket { seq: 0, stamp_ns: 0, dof: 0, gripper: false, stop: true, q_rad: [0.0; MAX_JOINTS] };
        let _ = self.sock.send(&p.encode());
    }
}

/// A state packet as the core's robot state, stamped with the local receive
/// time; `command_seq` is the core's number of the command it answers and
/// its reflex code becomes the fault code.
pub fn to_robot_state(p: &StatePacket, local_stamp_ns: u64, command_seq: u64) -> RobotState {
    RobotState {
        stamp_ns: local_stamp_ns,
        q: p.q_rad,
        qd: p.qd_rad_s,
        gripper_width_m: p.gripper_width_m,
        command_seq,
        fault_code: p.reflex as u32,
        reference: None,
    }
}

/// The plant's end: a socket that answers each period with the state.
///
/// It follows one controller: the sender of the first valid command becomes
/// its peer for the plant's life, and valid packets from any other address
/// are dropped and counted (`foreign`), so another local process cannot
/// drive the arm (or stop it) by guessing the port.
pub struct UdpPlantServer {
    sock: UdpSocket,
    peer: Option<SocketAddr>,
    stats: LinkStats,
    last_seq: u64,
    stop_requested: bool,
}

impl UdpPlantServer {
    /// Bind the plant's socket. Not real-time.
    pub fn bind(addr: SocketAddr) -> io::Result<Self> {
        let sock = UdpSocket::bind(addr)?;
        sock.set_nonblocking(true)?;
        Ok(Self { sock, peer: None, stats: LinkStats::default(), last_seq: 0, stop_requested: false })
    }

    /// Whether the peer's watchdog sent a stop (latched).
    pub fn stop_requested(&self) -> bool {
        self.stop_requested
    }

    /// The controller this plant follows, once one has spoken.
    pub fn peer(&self) -> Option<SocketAddr> {
        self.peer
    }

    /// Judge one valid packet from `from`: `true` if it is the peer's (the
    /// first sender becomes the peer); a stop is latched, not returned.
    fn accept(&mut self, c: &CommandPacket, from: SocketAddr) -> bool {
        match self.peer {
            Some(p) if p != from => {
                self.stats.foreign += 1;
                return false;
            }
            None if c.stop => {
                // A stop from nobody we follow.
                self.stats.foreign += 1;
                return false;
            }
            None => self.peer = Some(from),
            Some(_) => {}
        }
        if c.stop {
            self.stop_requested = true;
            return false;
        }
        true
    }

    /// The bound address.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.sock.local_addr()
    }

    /// Drain the socket; the newest valid command that arrived. Never blocks.
    pub fn poll(&mut self) -> Option<CommandPacket> {
        let mut buf = [0u8; 512];
        let mut newest = None;
        loop {
            match self.sock.recv_from(&mut buf) {
                Ok((n, from)) => match CommandPacket::decode(&buf[..n]) {
                    Some(c) if !self.accept(&c, from) => {}
                    Some(c) if c.seq > self.last_seq => {
                        self.last_seq = c.seq;
                        self.stats.received += 1;
                        newest = Some(c);
                    }
                    Some(_) => self.stats.stale += 1,
                    None => self.stats.malformed += 1,
                },
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(_) => break,
            }
        }
        newest
    }

    /// Drain the socket into `out` (cleared first): every valid new command, in
    /// sequence order. Never blocks.
    pub fn poll_all(&mut self, out: &mut Vec<CommandPacket>) {
        out.clear();
        let mut buf = [0u8; 512];
        loop {
            match self.sock.recv_from(&mut buf) {
                Ok((n, from)) => match CommandPacket::decode(&buf[..n]) {
                    Some(c) if !self.accept(&c, from) => {}
                    Some(c) if c.seq > self.last_seq => {
                        self.stats.received += 1;
                        out.push(c);
                    }
                    Some(_) => self.stats.stale += 1,
                    None => self.stats.malformed += 1,
                },
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(_) => break,
            }
        }
        out.sort_by_key(|c| c.seq);
        out.dedup_by_key(|c| c.seq);
    }

    /// Mark `seq` as applied (the highest command the plant has stepped with).
    pub fn set_applied(&mut self, seq: u64) {
        self.last_seq = self.last_seq.max(seq);
    }

    /// Send the state to the controller (the last sender). Never blocks.
    pub fn reply(&mut self, s: &StatePacket) {
        if let Some(peer) = self.peer {
            if self.sock.send_to(&s.encode(), peer).is_ok() {
                self.stats.sent += 1;
            }
        }
    }

    /// The last command sequence number applied.
    pub fn last_seq(&self) -> u64 {
        self.last_seq
    }

    /// Counters.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packets_round_trip_and_garbage_is_refused() {
        let c = CommandPacket {
            seq: 7,
            stamp_ns: 99,
            dof: 7,
            gripper: true,
            stop: false,
            q_rad: [0.1, -0.2, 0.3, -2.0, 0.0, 1.5, 0.7, 0.0],
        };
        assert_eq!(CommandPacket::decode(&c.encode()), Some(c));
        let s = StatePacket {
            seq: 7,
            stamp_ns: 5,
            dof: 7,
            reflex: 0,
            q_rad: c.q_rad,
            qd_rad_s: [0.01; 8],
            gripper_width_m: 0.04,
            missed_total: 3,
            received_total: 10,
        };
        assert_eq!(StatePacket::decode(&s.encode()), Some(s));
        let mut bad = c.encode();
        bad[0] = b'X';
        assert_eq!(CommandPacket::decode(&bad), None);
        let mut nan = c.encode();
        nan[24..32].copy_from_slice(&f64::NAN.to_le_bytes());
        assert_eq!(CommandPacket::decode(&nan), None);
        assert_eq!(CommandPacket::decode(&c.encode()[..50]), None);
        let mut dof = c.encode();
        dof[20] = 9;
        assert_eq!(CommandPacket::decode(&dof), None);
        assert_eq!(StatePacket::decode(b"garbage"), None);
        let stop = CommandPacket { stop: true, ..c };
        assert_eq!(CommandPacket::decode(&stop.encode()), Some(stop));
        let mut flag = c.encode();
        flag[22] = 2;
        assert_eq!(CommandPacket::decode(&flag), None);
    }

    fn poll_for(server: &mut UdpPlantServer) -> Option<CommandPacket> {
        for _ in 0..200 {
            if let Some(c) = server.poll() {
                return Some(c);
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        None
    }

    #[test]
    fn the_plant_follows_only_its_controller_and_its_watchdog_stop() {
        let mut server = UdpPlantServer::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let addr = server.local_addr().unwrap();
        let mut link = UdpRobotLink::connect(addr).unwrap();
        link.send(1, 7, &[0.5; MAX_JOINTS], false);
        assert!(poll_for(&mut server).is_some());
        let controller = server.peer().unwrap();
        // Another local process sends a valid command with a higher number, and a stop.
        let mut intruder = UdpRobotLink::connect(addr).unwrap();
        intruder.send_numbered(1000, 2, 7, &[0.9; MAX_JOINTS], false);
        intruder.stopper().unwrap().stop();
        std::thread::sleep(std::time::Duration::from_millis(20));
        assert_eq!(server.poll(), None, "a stranger's command was followed");
        assert_eq!(server.stats().foreign, 2);
        assert!(!server.stop_requested(), "a stranger stopped the plant");
        assert_eq!(server.peer(), Some(controller));
        // The controller's own stopper (a clone of its socket) is obeyed.
        link.stopper().unwrap().stop();
        for _ in 0..200 {
            server.poll();
            if server.stop_requested() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert!(server.stop_requested());
    }

    #[test]
    fn loopback_exchange_counts_garbage() {
        let mut server = UdpPlantServer::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let addr = server.local_addr().unwrap();
        let mut link = UdpRobotLink::connect(addr).unwrap();
        let q = [0.5; MAX_JOINTS];
        link.send(1, 7, &q, false);
        // Garbage from a third party.
        let junk = UdpSocket::bind("127.0.0.1:0").unwrap();
        junk.send_to(b"hello plant", addr).unwrap();
        let mut got = None;
        for _ in 0..200 {
            if let Some(c) = server.poll() {
                got = Some(c);
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        let c = got.expect("command arrives");
        assert_eq!(c.q_rad, q);
        let st = StatePacket {
            seq: c.seq,
            stamp_ns: 2,
            dof: 7,
            reflex: 0,
            q_rad: q,
            qd_rad_s: [0.0; 8],
            gripper_width_m: 0.08,
            missed_total: 0,
            received_total: 1,
        };
        server.reply(&st);
        let mut back = None;
        for _ in 0..200 {
            if let Some(s) = link.poll() {
                back = Some(s);
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert_eq!(back, Some(st));
        std::thread::sleep(std::time::Duration::from_millis(5));
        server.poll();
        assert_eq!(server.stats().malformed, 1, "the garbage was counted");
    }
}
