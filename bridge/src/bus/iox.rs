//! iceoryx2 transport: shared-memory publish-subscribe between processes on one host.
//!
//! Each key is a `[u8]` publish-subscribe service of the same name carrying the batch in the
//! compact binary layout of [`auv_schemas::compact`] (CBOR from raw publishers, e.g. a replay,
//! decodes too; slices grow by powers of two, so large frames work). A token is an iceoryx2 node named
//! after the token's key; presence lists the nodes, and a node whose process died (SIGKILL) is
//! reported gone and its stale shared-memory resources are removed. iceoryx2 has no arrival
//! notification here, so waiting polls ([`super::Backoff`]).

use super::{
    BusError, BusKind, Payload, Presence, Qos, RawPublisher, RawSubscriber, Signal, Token,
    Transport,
};
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};

type S = ipc_threadsafe::Service;
const T: &str = "iceoryx2";
/// Queue depth per subscriber: lockstep needs one; tests and replays burst more.
const BUFFER: usize = 1024;

/// One iceoryx2 node of this process.
pub struct Iceoryx2Transport {
    node: Mutex<Node<S>>,
}

fn node(name: Option<&str>) -> Result<Node<S>, String> {
    let mut b = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled);
    if let Some(n) = name {
        let n = NodeName::new(n).map_err(|e| format!("node name `{n}`: {e:?}"))?;
        b = b.name(&n);
    }
    b.create::<S>().map_err(|e| format!("{e:?}"))
}

impl Iceoryx2Transport {
    pub fn open() -> Result<Self, BusError> {
        // iceoryx2 warns on stderr that it runs without a config file; its defaults are fine.
        static QUIET: std::sync::Once = std::sync::Once::new();
        QUIET.call_once(|| set_log_level(LogLevel::Error));
        let n = node(None).map_err(|detail| BusError::Open {
            transport: T,
            detail,
        })?;
        // Resources left by crashed processes of earlier runs.
        let _ = Node::<S>::list(Config::global_config(), |state| {
            if let NodeState::Dead(d) = state {
                let _ = d.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        });
        Ok(Self {
            node: Mutex::new(n),
        })
    }

    fn service(
        &self,
        key: &str,
        qos: Qos,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, [u8], ()>,
        BusError,
    > {
        let derr = |detail: String| BusError::Declare {
            transport: T,
            key: key.into(),
            detail,
        };
        let name: ServiceName = key.try_into().map_err(|e| derr(format!("{e:?}")))?;
        let node = self.node.lock().unwrap_or_else(|p| p.into_inner());
        let _ = qos;
        node.service_builder(&name)
            .publish_subscribe::<[u8]>()
            .subscriber_max_buffer_size(BUFFER)
            .enable_safe_overflow(true)
            .max_publishers(16)
            .max_subscribers(32)
            .max_nodes(64)
            .open_or_create()
            .map_err(|e| derr(format!("{e:?}")))
    }
}

struct Pub {
    publisher: iceoryx2::port::publisher::Publisher<S, [u8], ()>,
    key: String,
}

impl RawPublisher for Pub {
    fn put_bytes(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        let err = |detail: String| BusError::Send {
            key: self.key.clone(),
            detail,
        };
        let sample = self
            .publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| err(format!("{e:?}")))?;
        sample
            .write_from_slice(bytes)
            .send()
            .map_err(|e| err(format!("{e:?}")))?;
        Ok(())
    }
}

struct Sub {
    subscriber: iceoryx2::port::subscriber::Subscriber<S, [u8], ()>,
    newest: bool,
    key: String,
}

impl RawSubscriber for Sub {
    fn try_recv(&mut self) -> Result<Option<Payload>, BusError> {
        let err = |e: iceoryx2::port::ReceiveError| BusError::Receive {
            key: self.key.clone(),
            detail: format!("{e:?}"),
        };
        let mut out = None;
        loop {
            match self.subscriber.receive().map_err(err)? {
                Some(s) => {
                    out = Some(Payload::Bytes(s.payload().to_vec()));
                    if !self.newest {
                        return Ok(out);
                    }
                }
                None => return Ok(out),
            }
        }
    }
}

struct Watch {
    prefix: String,
}

impl Presence for Watch {
    fn alive(&mut self) -> Result<BTreeSet<String>, BusError> {
        let mut alive = BTreeSet::new();
        Node::<S>::list(Config::global_config(), |state| {
            match state {
                NodeState::Alive(v) => {
                    if let Some(d) = v.details() {
                        let name = d.name().as_str();
                        if name.starts_with(&self.prefix) {
                            alive.insert(name.to_string());
                        }
                    }
                }
                NodeState::Dead(d) => {
                    let _ = d.try_remove_stale_resources();
                }
                _ => {}
            }
            CallbackProgression::Continue
        })
        .map_err(|e| BusError::Receive {
            key: self.prefix.clone(),
            detail: format!("node list: {e:?}"),
        })?;
        Ok(alive)
    }
}

impl Transport for Iceoryx2Transport {
    fn kind(&self) -> BusKind {
        BusKind::Iceoryx2
    }

    fn polled(&self) -> bool {
        true
    }

    fn compact(&self) -> bool {
        true
    }

    fn publisher(&self, key: &str, qos: Qos) -> Result<Box<dyn RawPublisher>, BusError> {
        let service = self.service(key, qos)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| BusError::Declare {
                transport: T,
                key: key.into(),
                detail: format!("{e:?}"),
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
        _signal: Arc<Signal>,
    ) -> Result<Box<dyn RawSubscriber>, BusError> {
        let service = self.service(key, qos)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(BUFFER)
            .create()
            .map_err(|e| BusError::Declare {
                transport: T,
                key: key.into(),
                detail: format!("{e:?}"),
            })?;
        Ok(Box::new(Sub {
            subscriber,
            newest: qos == Qos::Newest,
            key: key.into(),
        }))
    }

    fn declare_token(&self, key: &str) -> Result<Token, BusError> {
        let n = node(Some(key)).map_err(|detail| BusError::Declare {
            transport: T,
            key: key.into(),
            detail,
        })?;
        Ok(Box::new(n))
    }

    fn presence(&self, prefix: &str, _signal: Arc<Signal>) -> Result<Box<dyn Presence>, BusError> {
        Ok(Box::new(Watch {
            prefix: prefix.into(),
        }))
    }
}
