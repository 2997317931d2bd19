//! Bus peers without libtorch: `auv-peer plugin <name>`, `auv-peer run --bus ...`.

fn main() -> std::process::ExitCode {
    auv_bridge::cli::peer_main()
}
