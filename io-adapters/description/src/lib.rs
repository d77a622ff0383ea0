//! Robot and scene descriptions: URDF files (the built-in FR3 and Panda, or
//! any 7-DoF URDF) loaded and validated into the core's `RobotModel` with its
//! collision-sphere model, and obstacle files (JSON primitives).
//!
//! Not real-time: everything here runs at set-up, allocates and reads files;
//! the core only ever sees the finished, fixed-capacity model.
#![deny(missing_docs)]
#![allow(clippy::needless_range_loop)]

pub mod bounds;
pub mod obstacles_file;
pub mod robot_description;

/// Sphere covering tolerance used when collision spheres are generated from a URDF, metres.
pub const DEFAULT_SPHERE_TOLERANCE_M: f64 = 0.005;
