//! Trained policies without libtorch.
//!
//! A checkpoint written by `auv-agents` (a directory with `meta.json` and `model.safetensors`)
//! is read here, and its network runs as plain Rust over contiguous weights, so evaluation,
//! the vehicle agent and rollout workers need no libtorch.
