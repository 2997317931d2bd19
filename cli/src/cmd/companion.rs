//! The commands that train run `auv-train`, the companion binary that links libtorch, so that
//! `auv` itself needs no libtorch and starts in milliseconds. `auv` has already parsed the
//! arguments (its `--help` and argument errors are the real ones); the companion gets the very
//! same arguments and replaces this process, so signals and the exit code are its own.

use anyhow::{bail, Context, Result};
use std::ffi::OsString;
use std::path::PathBuf;

/// The companion's file name.
pub const NAME: &str = "auv-train";
/// Overrides where the companion is looked for (a path to the binary).
pub const ENV: &str = "AUV_TRAIN_EXE";

/// `$AUV_TRAIN_EXE` if set, else `auv-train` in the directory of this executable (where
/// `cargo build` and `cargo install` put both).
pub fn path() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os(ENV).filter(|p| !p.is_empty()) {
        return Ok(PathBuf::from(p));
    }
    let exe = std::env::current_exe().context("locating the auv executable")?;
    let dir = exe
        .parent()
        .with_context(|| format!("{} has no parent directory", exe.display()))?;
    Ok(dir.join(format!("{NAME}{}", std::env::consts::EXE_SUFFIX)))
}

/// Runs the companion with this process's arguments; on Unix it replaces this process and
/// returns only if it could not be started.
pub fn exec() -> Result<()> {
    let exe = path()?;
    let args: Vec<OsString> = std::env::args_os().skip(1).collect();
    let what = args
        .first()
        .map(|a| a.to_string_lossy().into_owned())
        .unwrap_or_default();
    if !exe.is_file() {
        let from = if std::env::var_os(ENV).is_some_and(|p| !p.is_empty()) {
            format!("${ENV}")
        } else {
            "the directory of auv".to_string()
        };
        bail!(
            "`auv {what}` needs libtorch and is served by the companion binary `{NAME}`, which \
             is not at {} ({from}); build it with `cargo build --release -p auv-train-cli` or \
             install it beside auv with `cargo install --path train-cli`, or point ${ENV} at it",
            exe.display()
        );
    }
    let mut cmd = std::process::Command::new(&exe);
    cmd.args(&args);
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        let err = cmd.exec();
        Err(err).with_context(|| format!("running {}", exe.display()))
    }
    #[cfg(not(unix))]
    {
        let status = cmd
            .status()
            .with_context(|| format!("running {}", exe.display()))?;
        std::process::exit(status.code().unwrap_or(1));
    }
}
