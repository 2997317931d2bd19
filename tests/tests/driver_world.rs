//! A Python driver asks the master for its world (`auv_driver.master_world`): it gets the
//! scene and the sonar's range the master runs, with the digest checked against the bytes.

use auv_tests::hil::{port, python_ready, DRIVERS};
use std::process::{Command, Stdio};

const PEER: &str = env!("CARGO_BIN_EXE_auv-test-peer");

#[test]
fn a_python_driver_reads_the_masters_world() {
    if !python_ready() {
        return;
    }
    let sim = auv_tests::unique_sim("drvworld");
    let (reserved, endpoint) = port();
    let mut master = Command::new(PEER)
        .args([
            "run", "--bus", "zenoh", "--sim", &sim, "--sonar", "external",
        ])
        .args([
            "--listen",
            &endpoint,
            "--scene",
            "random",
            "--sonar-range",
            "12",
        ])
        .args(["--source-timeout", "30", "--json"])
        .env("AUV_LOG", "error")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let script = format!(
        "import re, auv_driver as d\n\
         s = d.open_session(connect=['{endpoint}'])\n\
         w = d.master_world(s, '{sim}', timeout=20.0)\n\
         name = re.search(r'^name\\s*=\\s*\"([^\"]+)\"', w['scene']['toml'], re.M).group(1)\n\
         print(w['sonar']['range'], name)\n"
    );
    // The master listens once it has spawned its peers; the driver's session retries.
    std::thread::sleep(std::time::Duration::from_millis(300));
    drop(reserved);
    let out = Command::new("python3")
        .args(["-c", &script])
        .env("PYTHONPATH", DRIVERS)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let _ = master.kill();
    let _ = master.wait();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "12.0 random");
}
