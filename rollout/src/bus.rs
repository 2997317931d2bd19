//! Environments over a bus for a learner or a worker: the plugins as peers, the collector's
//! side as the lockstep master.

use crate::Error;
use auv_bridge::bus::BusKind;
use auv_bridge::cosim::{Cosim, CosimOptions, Hosting};
use auv_bridge::peer::Layout;
use auv_bridge::SimConfig;
use std::path::PathBuf;

/// `auv train --bus`: the learner is the lockstep master, the plugins are bus peers.
#[derive(Debug, Clone)]
pub struct TrainBus {
    pub kind: BusKind,
    pub peers: Layout,
    /// Peers as threads of this process (each with its own session or node), not processes.
    pub threads: bool,
    /// The executable that hosts peer processes (`plugin` subcommand); default: this one.
    pub exe: Option<PathBuf>,
}

impl TrainBus {
    /// Peers run as threads: when asked, and always on the in-process transport.
    pub fn hosts_threads(&self) -> bool {
        self.threads || self.kind == BusKind::InProcess
    }

    /// Starts the peers of `sim` and its master for `envs` environments. Peer processes get
    /// the world as one value (`--world-json`), so any configuration runs over processes.
    pub fn start(&self, sim: &SimConfig, envs: usize) -> Result<Cosim, Error> {
        let mut o = CosimOptions::new(self.kind, &format!("train-{}", std::process::id()), envs);
        o.layout = self.peers.clone();
        o.hosting = if self.hosts_threads() {
            Hosting::Threads
        } else {
            let exe = match &self.exe {
                Some(e) => e.clone(),
                None => std::env::current_exe().map_err(|e| {
                    Error::Protocol(format!("locating the current executable: {e}"))
                })?,
            };
            Hosting::Processes {
                exe,
                extra: Vec::new(),
            }
        };
        Cosim::start(sim, o).map_err(|e| {
            Error::Protocol(format!(
                "starting the plugin peers over {}: {e}",
                self.kind.name()
            ))
        })
    }
}
