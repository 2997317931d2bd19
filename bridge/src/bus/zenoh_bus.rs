//! Zenoh transport: CBOR payloads on `auv/<sim>/<channel>`, liveliness tokens for presence.
//!
//! By default a session is a **peer on loopback**: multicast scouting off, explicit endpoints
//! (`listen` and `connect` of [`ZenohOptions`]). Router or client mode, TLS and anything else
//! zenoh offers come from a config file (`--zenoh-config F`; `bridge/zenoh.json5` is a
//! commented reference); the options given on the command line are applied on top of it.
//!
//! QoS per channel ([`Qos`]): control, action and reward are reliable, block on congestion and
//! are sent express at real-time priority; external sonar frames are newest-wins (drop on
//! congestion, the subscriber keeps one sample).

use super::{
    BusError, BusKind, Payload, Presence, Qos, RawPublisher, RawSubscriber, Signal, Token,
    Transport,
};
use std::collections::{BTreeSet, VecDeque};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;
use zenoh::Wait;

const T: &str = "zenoh";

/// How a Zenoh session is opened.
#[derive(Debug, Clone, Default)]
pub struct ZenohOptions {
    /// A zenoh JSON5 config file; the fields below override it.
    pub config_file: Option<PathBuf>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`. Empty: `tcp/127.0.0.1:0`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Turn gossip scouting off: only the explicit endpoints are used (a full mesh given
    /// endpoint by endpoint, as [`crate::cosim`] does).
    pub no_gossip: bool,
}

impl ZenohOptions {
    /// A peer listening on `tcp/127.0.0.1:port`.
    pub fn listen_on(port: u16) -> Self {
        Self {
            listen: vec![format!("tcp/127.0.0.1:{port}")],
            ..Self::default()
        }
    }

    /// A peer connecting to `tcp/127.0.0.1:port` (and listening on an ephemeral loopback port
    /// so that other peers can reach it directly).
    pub fn connect_to(port: u16) -> Self {
        Self {
            connect: vec![format!("tcp/127.0.0.1:{port}")],
            ..Self::default()
        }
    }

    pub fn config(&self) -> Result<zenoh::Config, BusError> {
        let err = |detail: String| BusError::Open {
            transport: T,
            detail,
        };
        let mut c = match &self.config_file {
            Some(p) => {
                zenoh::Config::from_file(p).map_err(|e| err(format!("{}: {e}", p.display())))?
            }
            None => {
                let mut c = zenoh::Config::default();
                c.insert_json5("mode", r#""peer""#)
                    .map_err(|e| err(e.to_string()))?;
                c.insert_json5("scouting/multicast/enabled", "false")
                    .map_err(|e| err(e.to_string()))?;
                c
            }
        };
        let listen = if self.listen.is_empty() && self.config_file.is_none() {
            vec!["tcp/127.0.0.1:0".to_string()]
        } else {
            self.listen.clone()
        };
        if !listen.is_empty() {
            let v = serde_json::to_string(&listen).expect("strings serialise");
            c.insert_json5("listen/endpoints", &v)
                .map_err(|e| err(e.to_string()))?;
        }
        if self.no_gossip {
            c.insert_json5("scouting/gossip/enabled", "false")
                .map_err(|e| err(e.to_string()))?;
        }
        if !self.connect.is_empty() {
            let v = serde_json::to_string(&self.connect).expect("strings serialise");
            c.insert_json5("connect/endpoints", &v)
                .map_err(|e| err(e.to_string()))?;
        }
        Ok(c)
    }
}

/// A TCP port on 127.0.0.1 held for a Zenoh listener, of this process or of a child.
///
/// The socket is bound with `SO_REUSEADDR` but never listens. The kernel gives a bound port to
/// no other `bind` to port 0, so a parallel test or process cannot pick it. A Zenoh listener
/// also sets `SO_REUSEADDR`, so it can still bind and listen on the port. Keep the reservation
/// until that listener is up; while it lasts, nobody else can take the port. Binding a port,
/// freeing it and handing its number over would leave a window for someone else.
#[derive(Debug)]
pub struct PortReservation {
    _socket: socket2::Socket,
    port: u16,
}

impl PortReservation {
    pub fn new() -> std::io::Result<Self> {
        use socket2::{Domain, Socket, Type};
        let socket = Socket::new(Domain::IPV4, Type::STREAM, None)?;
        socket.set_reuse_address(true)?;
        let any: std::net::SocketAddr = ([127, 0, 0, 1], 0).into();
        socket.bind(&any.into())?;
        let port = socket
            .local_addr()?
            .as_socket()
            .map(|a| a.port())
            .ok_or_else(|| std::io::Error::other("bound socket has no IP address"))?;
        Ok(Self {
            _socket: socket,
            port,
        })
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    /// `tcp/127.0.0.1:<port>`.
    pub fn endpoint(&self) -> String {
        format!("tcp/127.0.0.1:{}", self.port)
    }
}

/// Reserves a loopback port for a Zenoh listener ([`PortReservation`]).
pub fn reserve_port() -> std::io::Result<PortReservation> {
    PortReservation::new()
}

/// One Zenoh session on its own tokio multi-thread runtime.
pub struct ZenohTransport {
    session: zenoh::Session,
    _rt: tokio::runtime::Runtime,
}

impl ZenohTransport {
    pub fn open(opts: &ZenohOptions) -> Result<Self, BusError> {
        Self::open_config(opts.config()?)
    }

    /// A session from a zenoh config as it is (a router's, say: [`crate::router`]).
    pub fn open_config(config: zenoh::Config) -> Result<Self, BusError> {
        let err = |detail: String| BusError::Open {
            transport: T,
            detail,
        };
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .thread_name("auv-zenoh")
            .build()
            .map_err(|e| err(e.to_string()))?;
        let session = rt
            .block_on(async { zenoh::open(config).await })
            .map_err(|e| err(e.to_string()))?;
        Ok(Self { session, _rt: rt })
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }
}

impl Drop for ZenohTransport {
    fn drop(&mut self) {
        let _ = self.session.close().wait();
    }
}

struct Pub {
    publisher: zenoh::pubsub::Publisher<'static>,
    key: String,
}

impl RawPublisher for Pub {
    fn put_bytes(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        self.publisher
            .put(bytes.to_vec())
            .wait()
            .map_err(|e| BusError::Send {
                key: self.key.clone(),
                detail: e.to_string(),
            })
    }
}

struct Sub {
    queue: Arc<Mutex<VecDeque<Vec<u8>>>>,
    foreign: Arc<Mutex<Option<(u64, String)>>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl RawSubscriber for Sub {
    fn try_recv(&mut self) -> Result<Option<Payload>, BusError> {
        Ok(self
            .queue
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .pop_front()
            .map(Payload::Bytes))
    }

    fn take_foreign(&mut self) -> Option<(u64, String)> {
        self.foreign
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
    }
}

/// True when `key` names one resource: no chunk is or holds a wildcard (`*`, `**`, `$*`).
/// A subscription matches any put whose key expression intersects it, so a sample put on
/// `auv/<sim>/*` reaches the subscriber of `auv/<sim>/action`; receivers take only samples
/// put on their own key, and tokens only on concrete keys.
fn is_concrete(key: &str) -> bool {
    !key.contains('*') && !key.contains('$')
}

struct Watch {
    alive: Arc<Mutex<BTreeSet<String>>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Presence for Watch {
    fn alive(&mut self) -> Result<BTreeSet<String>, BusError> {
        Ok(self.alive.lock().unwrap_or_else(|p| p.into_inner()).clone())
    }
}

impl Transport for ZenohTransport {
    fn kind(&self) -> BusKind {
        BusKind::Zenoh
    }

    fn declarations_per_link(&self) -> bool {
        true
    }

    fn notifies_from_io_threads(&self) -> bool {
        true
    }

    fn publisher(&self, key: &str, qos: Qos) -> Result<Box<dyn RawPublisher>, BusError> {
        let b = self.session.declare_publisher(key.to_string());
        let b = match qos {
            Qos::Lockstep => b
                .congestion_control(CongestionControl::Block)
                .express(true)
                .priority(Priority::RealTime),
            Qos::Reliable => b
                .congestion_control(CongestionControl::Block)
                .priority(Priority::Data),
            Qos::Newest => b
                .congestion_control(CongestionControl::Drop)
                .express(true)
                .priority(Priority::DataHigh),
        };
        let publisher = b.wait().map_err(|e| BusError::Declare {
            transport: T,
            key: key.into(),
            detail: e.to_string(),
        })?;
        Ok(Box::new(Pub {
            publisher,
            key: key.into(),
        }))
    }

    fn subscriber(
        &self,
        key: &str,
        qos: Qos,
        signal: Arc<Signal>,
    ) -> Result<Box<dyn RawSubscriber>, BusError> {
        let queue: Arc<Mutex<VecDeque<Vec<u8>>>> = Arc::default();
        let foreign: Arc<Mutex<Option<(u64, String)>>> = Arc::default();
        let (q, f) = (queue.clone(), foreign.clone());
        let newest = qos == Qos::Newest;
        let own = key.to_string();
        let sub = self
            .session
            .declare_subscriber(key.to_string())
            .callback(move |sample| {
                let put_on = sample.key_expr().as_str();
                if put_on != own {
                    let mut f = f.lock().unwrap_or_else(|p| p.into_inner());
                    let (n, _) = f.get_or_insert_with(|| (0, put_on.to_string()));
                    *n += 1;
                    drop(f);
                    signal.notify();
                    return;
                }
                let bytes = sample.payload().to_bytes().into_owned();
                {
                    let mut q = q.lock().unwrap_or_else(|p| p.into_inner());
                    if newest {
                        q.clear();
                    }
                    q.push_back(bytes);
                }
                signal.notify();
            })
            .wait()
            .map_err(|e| BusError::Declare {
                transport: T,
                key: key.into(),
                detail: e.to_string(),
            })?;
        Ok(Box::new(Sub {
            queue,
            foreign,
            _sub: sub,
        }))
    }

    fn declare_token(&self, key: &str) -> Result<Token, BusError> {
        let t = self
            .session
            .liveliness()
            .declare_token(key.to_string())
            .wait()
            .map_err(|e| BusError::Declare {
                transport: T,
                key: key.into(),
                detail: e.to_string(),
            })?;
        Ok(Box::new(t))
    }

    fn serve(&self, key: &str, bytes: Vec<u8>) -> Result<Token, BusError> {
        let own = key.to_string();
        let q = self
            .session
            .declare_queryable(key.to_string())
            .complete(true)
            .callback(move |query| {
                let _ = query.reply(own.clone(), bytes.clone()).wait();
            })
            .wait()
            .map_err(|e| BusError::Declare {
                transport: T,
                key: key.into(),
                detail: e.to_string(),
            })?;
        Ok(Box::new(q))
    }

    fn fetch(&self, key: &str, timeout: std::time::Duration) -> Result<Option<Vec<u8>>, BusError> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            // Short queries, repeated: a server's queryable may reach this session's
            // router a moment after the token that says the server is there.
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            let replies = self
                .session
                .get(key.to_string())
                .timeout(left.min(std::time::Duration::from_millis(500)))
                .wait()
                .map_err(|e| BusError::Receive {
                    key: key.into(),
                    detail: e.to_string(),
                })?;
            while let Ok(r) = replies.recv() {
                // Only a reply on the key itself: a queryable on a wildcard answers too.
                if let Ok(s) = r.result() {
                    if s.key_expr().as_str() == key {
                        return Ok(Some(s.payload().to_bytes().into_owned()));
                    }
                }
            }
            if std::time::Instant::now() >= deadline {
                return Ok(None);
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }

    fn presence(&self, prefix: &str, signal: Arc<Signal>) -> Result<Box<dyn Presence>, BusError> {
        let alive: Arc<Mutex<BTreeSet<String>>> = Arc::default();
        let a = alive.clone();
        let pattern = format!("{prefix}**");
        let sub = self
            .session
            .liveliness()
            .declare_subscriber(pattern.clone())
            .history(true)
            .callback(move |sample| {
                let key = sample.key_expr().as_str().to_string();
                if !is_concrete(&key) {
                    tracing::warn!(key, "ignored a liveliness token on a wildcard key");
                    return;
                }
                {
                    let mut a = a.lock().unwrap_or_else(|p| p.into_inner());
                    match sample.kind() {
                        SampleKind::Put => a.insert(key),
                        SampleKind::Delete => a.remove(&key),
                    };
                }
                signal.notify();
            })
            .wait()
            .map_err(|e| BusError::Declare {
                transport: T,
                key: pattern,
                detail: e.to_string(),
            })?;
        Ok(Box::new(Watch { alive, _sub: sub }))
    }
}
