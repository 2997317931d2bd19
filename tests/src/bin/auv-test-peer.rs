//! `auv-peer` built inside the tests package, so integration tests can spawn it
//! (`CARGO_BIN_EXE_auv-test-peer`).

fn main() -> std::process::ExitCode {
    auv_bridge::cli::peer_main()
}
