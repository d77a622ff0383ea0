//! `hil-tests`: scenario runs, timing tests and the fallback certification of
//! teleop-rt. The library holds what the tests share: an independent limit
//! checker and closed-loop runners. Not real-time.
#![deny(missing_docs)]
// Limit checks are written `!(x < limit)` on purpose: a NaN must fail them.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod closed_loop;
pub mod core_sim;
pub mod limit_check;
