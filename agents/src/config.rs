//! Training configuration: the presets and every hyper-parameter, defined in
//! [`auv_policy::config`] so that a checkpoint's configuration reads without libtorch.

pub use auv_policy::config::*;
