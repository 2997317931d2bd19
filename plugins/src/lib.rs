//! # auv-plugins: the simulation as pure, deterministic components
//!
//! Each plugin is one small struct with a `reset` and a `step` over the typed messages of
//! [`auv_schemas`]. Plugins do no I/O, read no clocks and spawn no threads: given the same scene,
//! parameters and seed they produce the same messages, wherever they run. The bridge composes them
//! in tick order (in-process, or over Zenoh / iceoryx2):
//!
//! | plugin | module | consumes | produces |
//! |---|---|---|---|
//! | vehicle | [`vehicle`] | action | pose |
//! | obstacles | [`obstacles`] | tick | obstacle truth |
//! | sonar | [`sonar`] | pose, truth | sonar frame |
//! | tracker (optional) | [`tracker`] | sonar frame | tracks |
//! | CPM | [`cpm`] | pose, sonar frame (or tracks) | ratings |
//! | reward | [`reward`] | pose, truth, ratings | reward, outcome |
//! | observation | [`observation`] | pose, frame, ratings | observation, action mask |
//!
//! Every plugin implements the contract of [`plugin`] and declares its ports in a node;
//! [`graph`] assembles the nodes of a [`world::WorldConfig`] into the tick graph that every host
//! walks.
//!
//! [`scene`] loads scenes from data files, [`policy`] holds the scripted yardsticks, [`seed`]
//! derives every random stream from an explicit seed.

pub mod cpm;
pub mod geometry;
pub mod graph;
pub mod lookahead;
pub mod observation;
pub mod obstacles;
pub mod oracle;
pub mod plugin;
pub mod policy;
pub mod reward;
pub mod scene;
pub mod seed;
pub mod sonar;
pub mod tracker;
pub mod vehicle;
pub mod world;
