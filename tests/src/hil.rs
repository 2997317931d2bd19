//! What the HIL tests share: the reference Python drivers (`drivers/python`), reserved ports
//! and the outputs of `run`.

use auv_bridge::bus::zenoh_bus::{reserve_port, PortReservation};
use serde_json::Value;
use std::process::{Child, Command, Output, Stdio};

/// The Python driver package, run from the repository through PYTHONPATH.
pub const DRIVERS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../drivers/python");

/// True when python3 has eclipse-zenoh and cbor2; says SKIPPED otherwise.
pub fn python_ready() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import zenoh, cbor2"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if !ok {
        eprintln!(
            "SKIPPED: python3 with eclipse-zenoh and cbor2 is needed: scripts/setup-python.sh"
        );
    }
    ok
}

/// A driver of the package (`auv_driver.exact_sonar`, `auv_driver.vehicle`) on `sim`.
pub fn python(module: &str, sim: &str, args: &[&str]) -> Child {
    Command::new("python3")
        .args(["-m", module, "--sim", sim, "--max-seconds", "300"])
        .args(args)
        .env("PYTHONPATH", DRIVERS)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .expect("python3 runs")
}

/// The master's output once it exits; then the other process is stopped.
pub fn finish(mut other: Child, master: Child) -> Output {
    let out = master.wait_with_output().unwrap();
    let _ = other.kill();
    let _ = other.wait();
    out
}

/// A reserved loopback port and its `tcp/` endpoint (keep the reservation until it listens).
pub fn port() -> (PortReservation, String) {
    let p = reserve_port().unwrap();
    let e = p.endpoint();
    (p, e)
}

/// The JSON a run printed, or a panic with what it said.
pub fn json(out: &Output) -> Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{e}: stdout {:?}, stderr {}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    })
}
