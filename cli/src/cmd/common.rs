//! Options shared by the commands that build an environment.

use anyhow::{Context, Result};

/// The world of an episode. The bridge owns the flags, so that `auv run --bus` can hand the
/// very same ones to the plugin peers it spawns and every process builds one `SimConfig`.
pub use auv_bridge::cli::PeerWorld as WorldArgs;

/// Prints a value as one line of JSON on stdout.
pub fn print_json(v: &impl serde::Serialize) -> Result<()> {
    println!(
        "{}",
        serde_json::to_string(v).context("serialising output")?
    );
    Ok(())
}
