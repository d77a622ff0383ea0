//! Compatibility re-exports; downstream imports move to `optimizer`.
//!
//! The horizon solver and its configuration are in [`crate::optimizer`].

pub use crate::optimizer::{
    predict_obstacle, HorizonConfig, HorizonSolver, KnotPrediction, MAX_HORIZON_CANDIDATES, MAX_KNOTS,
};
