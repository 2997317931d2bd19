//! One module per subcommand. Shared options live in [`common`].

pub mod agent;
pub mod bench;
pub mod bench_policy;
pub mod common;
pub mod cpm;
pub mod eval;
pub mod experiment;
pub mod run;
pub mod scene;
