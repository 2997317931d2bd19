//! iceoryx2 transport: shared-memory publish-subscribe between processes on one host.
//!
//! Each key is a `[u8]` publish-subscribe service of the same name carrying the batch in the
//! compact binary layout of [`auv_schemas::compact`] (CBOR from raw publishers, e.g. a replay,
//! decodes too; slices grow by powers of two, so large frames work). A token is an iceoryx2 node named
//! after the token's key; presence lists the nodes, and a node whose process died (SIGKILL) is
//! reported gone and its stale shared-memory resources are removed.
//!
//! Arrivals are notified: beside each publish-subscribe service there is an event service of
//! the same name; a publisher notifies it after every send, every subscriber holds a listener,
//! and a thread waiting on its subscribers ([`super::Bus::wait`]) blocks in `ppoll` on their
//! listeners' file descriptors instead of polling. Presence is still polled.

use super::{
    BusError, BusKind, Payload, Presence, Qos, RawPublisher, RawSubscriber, Signal, Token,
    Transport,
};
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

type S = ipc_threadsafe::Service;
const T: &str = "iceoryx2";
/// Queue depth per subscriber: lockstep needs one; tests and replays burst more.
const BUFFER: usize = 1024;

/// One iceoryx2 node of this process.
pub struct Iceoryx2Transport {
    node: Mutex<Node<S>>,
    waits: Arc<Waits>,
}

/// The listeners' file descriptors of each wake-up signal (one per [`super::Bus`] handle).
///
/// Wake-ups cost system calls only around blocking: while a thread is busy (its last look
/// found a sample) its subscribers leave the notifications pending, so publishers skip the
/// send (iceoryx2 coalesces an undrained notification). Before a thread blocks,
/// [`Waits::wait`] first *arms* its signal and returns; the next empty looks drain their
/// listeners and look again, and only the following wait blocks. A notification is only ever
/// drained by a look that then checks for samples, and an undrained one keeps its descriptor
/// readable, so no arrival is missed.
#[derive(Default)]
struct Waits {
    /// (signal address, registration id, file descriptor).
    fds: Mutex<Vec<(usize, u64, i32)>>,
    /// Per signal address: armed for blocking.
    armed: Mutex<std::collections::HashMap<usize, Arc<AtomicBool>>>,
    next: AtomicU64,
}

impl Waits {
    fn add(&self, signal: &Arc<Signal>, fd: i32) -> (u64, Arc<AtomicBool>) {
        let id = self.next.fetch_add(1, Ordering::Relaxed);
        let key = Arc::as_ptr(signal) as usize;
        self.fds
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push((key, id, fd));
        let flag = self
            .armed
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .entry(key)
            .or_default()
            .clone();
        (id, flag)
    }

    fn remove(&self, id: u64) {
        let mut fds = self.fds.lock().unwrap_or_else(|p| p.into_inner());
        let key = fds.iter().find(|(_, i, _)| *i == id).map(|(k, _, _)| *k);
        fds.retain(|(_, i, _)| *i != id);
        if let Some(k) = key {
            if !fds.iter().any(|(s, _, _)| *s == k) {
                self.armed
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .remove(&k);
            }
        }
    }

    /// Blocks until one of `signal`'s listeners is readable or `timeout`; false when it has none.
    fn wait(&self, signal: &Arc<Signal>, timeout: Duration) -> bool {
        let key = Arc::as_ptr(signal) as usize;
        let mut fds: Vec<libc::pollfd> = self
            .fds
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .filter(|(s, _, _)| *s == key)
            .map(|&(_, _, fd)| libc::pollfd {
                fd,
                events: libc::POLLIN,
                revents: 0,
            })
            .collect();
        if fds.is_empty() {
            return false;
        }
        let armed = self
            .armed
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&key)
            .cloned();
        if let Some(a) = armed {
            if !a.swap(true, Ordering::SeqCst) {
                // Not armed yet: the caller looks once more, draining, before it blocks.
                return true;
            }
        }
        let ts = libc::timespec {
            tv_sec: timeout.as_secs() as libc::time_t,
            tv_nsec: timeout.subsec_nanos() as libc::c_long,
        };
        // SAFETY: `fds` is a valid array of `fds.len()` pollfd. A subscriber dropped meanwhile by
        // another thread closes its descriptor; the kernel holds the file for the duration of
        // the call, and the list is read afresh on every wait, so at worst a wait ends early or
        // runs into its bounded timeout.
        unsafe {
            libc::ppoll(
                fds.as_mut_ptr(),
                fds.len() as libc::nfds_t,
                &ts,
                std::ptr::null(),
            );
        }
        true
    }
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
            waits: Arc::default(),
        })
    }

    /// Opens or creates the service of `key` with `build`, every failure a `Declare` error.
    fn declare<F, E: std::fmt::Debug>(
        &self,
        key: &str,
        build: impl FnOnce(&Node<S>, &ServiceName) -> Result<F, E>,
    ) -> Result<F, BusError> {
        let derr = |detail: String| BusError::Declare {
            transport: T,
            key: key.into(),
            detail,
        };
        let name: ServiceName = key.try_into().map_err(|e| derr(format!("{e:?}")))?;
        let node = self.node.lock().unwrap_or_else(|p| p.into_inner());
        build(&node, &name).map_err(|e| derr(format!("{e:?}")))
    }

    fn events(
        &self,
        key: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>, BusError> {
        self.declare(key, |node, name| {
            node.service_builder(name)
                .event()
                .max_notifiers(16)
                .max_listeners(32)
                .max_nodes(64)
                .open_or_create()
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
        let _ = qos;
        self.declare(key, |node, name| {
            node.service_builder(name)
                .publish_subscribe::<[u8]>()
                .subscriber_max_buffer_size(BUFFER)
                .enable_safe_overflow(true)
                .max_publishers(16)
                .max_subscribers(32)
                .max_nodes(64)
                .open_or_create()
        })
    }
}

struct Pub {
    publisher: iceoryx2::port::publisher::Publisher<S, [u8], ()>,
    notifier: iceoryx2::port::notifier::Notifier<S>,
    key: String,
    warned: bool,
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
        if let Err(e) = self.notifier.notify() {
            // The sample is out; only the wake-up is lost, and waits are bounded.
            if !self.warned {
                self.warned = true;
                tracing::warn!(key = self.key, "cannot notify the subscribers: {e:?}");
            }
        }
        Ok(())
    }
}

struct Sub {
    subscriber: iceoryx2::port::subscriber::Subscriber<S, [u8], ()>,
    listener: iceoryx2::port::listener::Listener<S>,
    waits: Arc<Waits>,
    wait_id: u64,
    /// Shared by the subscribers of one signal, see [`Waits`].
    armed: Arc<AtomicBool>,
    newest: bool,
    key: String,
}

impl Drop for Sub {
    fn drop(&mut self) {
        self.waits.remove(self.wait_id);
    }
}

impl RawSubscriber for Sub {
    fn try_recv(&mut self) -> Result<Option<Payload>, BusError> {
        let err = |e: iceoryx2::port::ReceiveError| BusError::Receive {
            key: self.key.clone(),
            detail: format!("{e:?}"),
        };
        let mut out = None;
        let mut drained = false;
        loop {
            match self.subscriber.receive().map_err(err)? {
                Some(s) => {
                    out = Some(Payload::Bytes(s.payload().to_vec()));
                    self.armed.store(false, Ordering::Relaxed);
                    if !self.newest {
                        return Ok(out);
                    }
                }
                None if out.is_some() || drained || !self.armed.load(Ordering::SeqCst) => {
                    return Ok(out)
                }
                None => {
                    // Nothing queued: consume the wake-ups, then look once more, so that a
                    // sample sent after the first look still leaves its wake-up pending.
                    let _ = self.listener.try_wait(|_| {});
                    drained = true;
                }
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

    fn wait(&self, signal: &Arc<Signal>, timeout: Duration) -> bool {
        self.waits.wait(signal, timeout)
    }

    fn publisher(&self, key: &str, qos: Qos) -> Result<Box<dyn RawPublisher>, BusError> {
        let service = self.service(key, qos)?;
        let derr = |e: String| BusError::Declare {
            transport: T,
            key: key.into(),
            detail: e,
        };
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| derr(format!("{e:?}")))?;
        let notifier = self
            .events(key)?
            .notifier_builder()
            .create()
            .map_err(|e| derr(format!("{e:?}")))?;
        Ok(Box::new(Pub {
            publisher,
            notifier,
            key: key.into(),
            warned: false,
        }))
    }

    fn subscriber(
        &self,
        key: &str,
        qos: Qos,
        signal: Arc<Signal>,
    ) -> Result<Box<dyn RawSubscriber>, BusError> {
        let derr = |e: String| BusError::Declare {
            transport: T,
            key: key.into(),
            detail: e,
        };
        let service = self.service(key, qos)?;
        // The listener first: a sample sent once the subscriber exists is always notified.
        let listener = self
            .events(key)?
            .listener_builder()
            .create()
            .map_err(|e| derr(format!("{e:?}")))?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(BUFFER)
            .create()
            .map_err(|e| derr(format!("{e:?}")))?;
        // SAFETY: only read, for `ppoll`; `Sub::drop` unregisters it before the listener closes.
        let fd = unsafe { listener.file_descriptor().native_handle() };
        let (wait_id, armed) = self.waits.add(&signal, fd);
        Ok(Box::new(Sub {
            subscriber,
            listener,
            waits: self.waits.clone(),
            wait_id,
            armed,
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
