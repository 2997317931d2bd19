//! `auv-agent` is the vehicle's binary: it links neither libtorch nor the plotting libraries,
//! and reports a bad checkpoint clearly. Its command is `auv agent`'s (the same library), which
//! `cli/tests/agent_checkpoint.rs` runs against a master over Zenoh and iceoryx2.

use std::process::{Command, Stdio};

const AGENT: &str = env!("CARGO_BIN_EXE_auv-agent");

#[cfg(target_os = "linux")]
#[test]
fn links_no_libtorch_and_no_plotting() {
    let o = Command::new("ldd").arg(AGENT).output().expect("ldd runs");
    let libs = String::from_utf8_lossy(&o.stdout);
    // A static build has no dynamic section: ldd says so and fails.
    if !o.status.success() {
        return;
    }
    for lib in [
        "libtorch",
        "libc10",
        "libfontconfig",
        "libfreetype",
        "not found",
    ] {
        assert!(!libs.contains(lib), "auv-agent needs {lib}:\n{libs}");
    }
}

#[test]
fn help_and_a_missing_checkpoint() {
    let o = Command::new(AGENT)
        .arg("--help")
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .unwrap();
    assert!(o.status.success());
    let help = String::from_utf8_lossy(&o.stdout);
    assert!(
        help.contains("--checkpoint") && help.contains("--bus"),
        "{help}"
    );

    let o = Command::new(AGENT)
        .args(["--checkpoint", "/nonexistent/model", "--bus", "zenoh"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("/nonexistent/model"), "{err}");
}
