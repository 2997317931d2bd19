//! `auv router`: a Zenoh router, the meeting point of a set-up that spans hosts.
//!
//! On one machine the bus needs no router: its sessions are peers on loopback. Across hosts,
//! run one router on an address everyone reaches and make every other node a *client* of it
//! (`mode: "client"` in its `--zenoh-config`): all traffic then passes the router, which is
//! where access control is enforced. `bridge/zenoh-router.json5` is the reference config
//! (mutual TLS, and access control by certificate common name); `bridge/zenoh-client.json5`
//! is its client side. The router is zenoh's own; `zenohd` with the same file works too.

use crate::bus::BusError;
use std::path::PathBuf;
use zenoh::Wait;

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

/// A running router; dropping it closes it.
pub struct Router {
    session: zenoh::Session,
    _rt: tokio::runtime::Runtime,
}

impl Router {
    pub fn open(config: zenoh::Config) -> Result<Self, BusError> {
        let err = |detail: String| BusError::Open {
            transport: "zenoh",
            detail,
        };
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .thread_name("auv-router")
            .build()
            .map_err(|e| err(e.to_string()))?;
        let session = rt
            .block_on(async { zenoh::open(config).await })
            .map_err(|e| err(format!("opening the router: {e}")))?;
        Ok(Self { session, _rt: rt })
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }
}

impl Drop for Router {
    fn drop(&mut self) {
        let _ = self.session.close().wait();
    }
}

/// `auv router`: opens the router, says where it listens, and serves until killed.
pub fn run(args: &RouterArgs) -> anyhow::Result<()> {
    let config = args.config()?;
    let at = config
        .get_json("listen/endpoints")
        .unwrap_or_else(|_| "[]".into());
    let _router = Router::open(config)?;
    eprintln!("auv router listening on {at}");
    loop {
        std::thread::park();
    }
}
