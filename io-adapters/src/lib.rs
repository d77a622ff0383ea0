//! `io-adapters`: everything of teleop-rt that may block or allocate.
//!
//! Nothing in this crate runs on the real-time path; each module says so.
#![deny(missing_docs)]
#![allow(clippy::needless_range_loop)]

pub mod bench_scene;
pub mod certify;
pub mod commands;
pub mod demo;
pub mod demo_perception;
pub mod gpu_ik;
pub mod limit_check;
pub mod obstacles_file;
pub mod operator;
pub mod perception;
pub mod plant;
pub mod plots;
pub mod recorder;
pub mod reseed;
pub mod robot_description;
pub mod runtime;
pub mod timing;
pub mod udp_link;
