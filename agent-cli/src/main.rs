//! `auv-agent`: `auv agent` on its own, for a vehicle's computer: a scripted policy or a
//! checkpoint (through `auv-policy`) as the agent peer of the master on Zenoh or iceoryx2.

use clap::Parser;

#[derive(Parser)]
#[command(
    name = "auv-agent",
    version,
    about = "Host a policy (scripted or a checkpoint) as the agent peer of a co-simulation (`auv run --agent external`) or a vehicle"
)]
struct Cli {
    #[command(flatten)]
    agent: auv_agent_cli::AgentCmd,
}

fn main() -> std::process::ExitCode {
    auv_bridge::cli::default_sigpipe();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("AUV_LOG")
                .unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match auv_agent_cli::run(Cli::parse().agent) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(1)
        }
    }
}
