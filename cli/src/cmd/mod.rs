//! One module per subcommand. Shared options live in [`common`].

pub mod bench;
pub mod common;
pub mod companion;
pub mod cpm;
pub mod eval;
pub mod gym;
pub mod run;
pub mod scene;
