//! `auv router`: a Zenoh router, the meeting point of a set-up that spans hosts.
//!
//! On one machine the bus needs no router: its sessions are peers on loopback. Across hosts,
//! run one router on an address everyone reaches and make every other node a *client* of it
//! (`mode: "client"` in its `--zenoh-config`): all traffic then passes the router, which is
//! where access control is enforced. `bridge/zenoh-router.json5` is the reference config
//! (mutual TLS, and access control by certificate common name); `bridge/zenoh-client.json5`
//! is its client side. The router is zenoh's own; `zenohd` with the same file works too.

use crate::bus::zenoh_bus::ZenohTransport;
use crate::bus::BusError;
use std::path::PathBuf;

/// Where a router listens when neither the command line nor its config says.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

#[derive(clap::Args, Clone, Debug)]
pub struct RouterArgs {
    /// Zenoh JSON5 config file; `bridge/zenoh-router.json5` is the reference (TLS, access
    /// control). Its mode is forced to "router".
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Endpoint to listen on (repeatable), e.g. tls/0.0.0.0:7447. Default: the config's
    /// endpoints, or tcp/127.0.0.1:7447 without a config.
    #[arg(long)]
    pub listen: Vec<String>,
    /// Endpoint of another router to connect to (repeatable).
    #[arg(long)]
    pub connect: Vec<String>,
}

impl RouterArgs {
    /// The router's zenoh config: the file (or zenoh's defaults), mode router, multicast
    /// scouting off unless the file turns it on, then the command line's endpoints.
    pub fn config(&self) -> Result<zenoh::Config, BusError> {
        let err = |detail: String| BusError::Open {
            transport: "zenoh",
            detail,
        };
        let mut c = match &self.zenoh_config {
            Some(p) => {
                zenoh::Config::from_file(p).map_err(|e| err(format!("{}: {e}", p.display())))?
            }
            None => {
                let mut c = zenoh::Config::default();
                c.insert_json5("scouting/multicast/enabled", "false")
                    .map_err(|e| err(e.to_string()))?;
                c.insert_json5("listen/endpoints", &format!(r#"["{DEFAULT_LISTEN}"]"#))
                    .map_err(|e| err(e.to_string()))?;
                c
            }
        };
        c.insert_json5("mode", r#""router""#)
            .map_err(|e| err(e.to_string()))?;
        for (key, v) in [
            ("listen/endpoints", &self.listen),
            ("connect/endpoints", &self.connect),
        ] {
            if !v.is_empty() {
                let json = serde_json::to_string(v).expect("strings serialise");
                c.insert_json5(key, &json)
                    .map_err(|e| err(format!("{key}: {e}")))?;
            }
        }
        Ok(c)
    }
}

/// A running router: a Zenoh session in router mode; dropping it closes it.
pub type Router = ZenohTransport;

/// `auv router`: opens the router, says where it listens, and serves until killed.
pub fn run(args: &RouterArgs) -> anyhow::Result<()> {
    let config = args.config()?;
    let at = config
        .get_json("listen/endpoints")
        .unwrap_or_else(|_| "[]".into());
    let _router = Router::open_config(config)?;
    eprintln!("auv router listening on {at}");
    loop {
        std::thread::park();
    }
}
