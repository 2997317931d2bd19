//! Observation and reward normalisers, defined in [`auv_policy::normalize`] (a checkpoint
//! carries their state).

pub use auv_policy::normalize::*;
