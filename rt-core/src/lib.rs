//! `rt-core`: the allocation-free real-time core of teleop-rt.
//!
//! This crate is `#![no_std]` and has no `alloc`: nothing in it can allocate,
//! because it has no allocator. Every type has a fixed capacity chosen at
//! compile time; every function documents its real-time contract.
#![no_std]
#![deny(missing_docs)]
#![allow(clippy::needless_range_loop)]
#![forbid(unsafe_op_in_unsafe_fn)]

#[cfg(any(test, feature = "std"))]
extern crate std;

pub mod banded;
pub mod clock;
pub mod control_core;
pub mod controller;
#[cfg(test)]
mod fixtures;
pub mod geometry;
pub mod kinematics;
pub mod math;
pub mod model;
pub mod obstacles;
pub mod optimizer;
pub mod qp;
pub mod reseed;
pub mod safe_path;
pub mod shaping;
pub mod slot;
pub mod spsc;
pub mod supervisor;
mod sync;
pub mod target;
pub mod telemetry;

// The fixed-rate executor and its real-time set-up (Linux, `std` feature):
// not part of the no_std core, and the only modules here that use `std`.
#[cfg(feature = "std")]
pub mod executor;
#[cfg(feature = "std")]
pub mod rt_setup;
#[cfg(feature = "std")]
pub mod watchdog;
