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
/// Subscribers per key. Each publisher keeps, for every one of the up to 255 segments its
/// dynamic data segment may grow to, a counter per sample it can have out
/// (`MAX_SUBSCRIBERS * BUFFER`), so this and `BUFFER` set a publisher's memory: 8 × 1024
/// gives 17 MB a publisher (32 gave 67 MB). A key of the tick graph has at most six readers.
const MAX_SUBSCRIBERS: usize = 8;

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
        // `as _`: the field's own type; naming `libc::time_t` is deprecated on musl.
        let ts = libc::timespec {
            tv_sec: timeout.as_secs() as _,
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

/// Removes what iceoryx2 leaves of nodes whose process was killed while creating or cleaning
/// them up: a details file without a monitor token (listed as not existing, so never cleaned),
/// a directory whose details are gone, or a monitor token without its directory (cleanup fails
/// on these every time; a token goes on the pass after its directory). Every node listing reads
/// each one again; 87 of them made a presence read take about 6 ms here. Only entries older
/// than `age` whose recorded process is gone, or whose details hold no PID, are removed.
fn remove_leftover_nodes(config: &Config, age: Duration) -> usize {
    let g = &config.global;
    let dir = std::path::PathBuf::from(g.node_dir().to_string());
    let (prefix, monitor) = (g.prefix.to_string(), g.node.monitor_suffix.to_string());
    let details = g.node.static_config_suffix.to_string();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let path = e.path();
        let Some(id) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let old_enough = e
            .metadata()
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok())
            .is_some_and(|t| t >= age);
        if !old_enough {
            continue;
        }
        if !path.is_dir() {
            // A monitor token (`<prefix><id><monitor>…`) without its node directory.
            let orphan = id
                .strip_prefix(&prefix)
                .and_then(|r| r.split_once(&monitor))
                .is_some_and(|(node, _)| !dir.join(node).exists());
            if orphan && std::fs::remove_file(&path).is_ok() {
                removed += 1;
            }
            continue;
        }
        // `process = PID` in the details file (TOML).
        let pid = std::fs::read_dir(&path)
            .ok()
            .and_then(|mut d| {
                d.find_map(|f| {
                    f.ok()
                        .filter(|f| f.file_name().to_string_lossy().ends_with(&details))
                })
            })
            .and_then(|f| std::fs::read_to_string(f.path()).ok())
            .and_then(|t| {
                t.lines()
                    .find_map(|l| l.strip_prefix("process = ")?.trim().parse::<i32>().ok())
            });
        // A live node wrote its details before its monitor token and keeps both.
        let gone = pid.is_none_or(|p| {
            // SAFETY: signal 0 only asks whether the process exists.
            p > 0
                && unsafe { libc::kill(p, 0) } == -1
                && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH)
        });
        if gone && std::fs::remove_dir_all(&path).is_ok() {
            removed += 1;
        }
    }
    if removed > 0 {
        tracing::info!(removed, "removed leftover iceoryx2 nodes of dead processes");
    }
    removed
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
        remove_leftover_nodes(Config::global_config(), Duration::from_secs(60));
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

    /// The service behind [`Transport::serve`] and [`Transport::fetch`] of `key`.
    fn served(
        &self,
        key: &str,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, [u8], ()>,
        BusError,
    > {
        self.declare(&format!("{key}/served"), |node, name| {
            node.service_builder(name)
                .publish_subscribe::<[u8]>()
                .history_size(1)
                .subscriber_max_buffer_size(1)
                .max_publishers(4)
                .max_subscribers(32)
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
                .max_subscribers(MAX_SUBSCRIBERS)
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

    /// A publish-subscribe service `<key>/served` whose history holds the value; a thread
    /// keeps delivering it to subscribers that connect later (iceoryx2 hands the history
    /// over when the publisher updates its connections).
    fn serve(&self, key: &str, bytes: Vec<u8>) -> Result<Token, BusError> {
        let derr = |e: String| BusError::Declare {
            transport: T,
            key: key.into(),
            detail: e,
        };
        let publisher = self
            .served(key)?
            .publisher_builder()
            .initial_max_slice_len(bytes.len().max(1))
            .create()
            .map_err(|e| derr(format!("{e:?}")))?;
        publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| derr(format!("{e:?}")))?
            .write_from_slice(&bytes)
            .send()
            .map_err(|e| derr(format!("{e:?}")))?;
        let thread =
            crate::stoppable::StoppableThread::spawn(format!("auv-serve-{key}"), move |stop| {
                while !stop.load(Ordering::Relaxed) {
                    let _ =
                        iceoryx2::port::update_connections::UpdateConnections::update_connections(
                            &publisher,
                        );
                    std::thread::sleep(Duration::from_millis(5));
                }
            });
        Ok(Box::new(thread))
    }

    fn fetch(&self, key: &str, timeout: Duration) -> Result<Option<Vec<u8>>, BusError> {
        let subscriber = self
            .served(key)?
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| BusError::Declare {
                transport: T,
                key: key.into(),
                detail: format!("{e:?}"),
            })?;
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let got = subscriber.receive().map_err(|e| BusError::Receive {
                key: key.into(),
                detail: format!("{e:?}"),
            })?;
            if let Some(s) = got {
                return Ok(Some(s.payload().to_vec()));
            }
            if std::time::Instant::now() >= deadline {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn presence(&self, prefix: &str, _signal: Arc<Signal>) -> Result<Box<dyn Presence>, BusError> {
        Ok(Box::new(Watch {
            prefix: prefix.into(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A node tree under a fresh root: what a killed process leaves, beside a live node.
    #[test]
    fn leftover_nodes_go_and_live_ones_stay() {
        let root = std::env::temp_dir().join(format!("auv-iox-leftovers-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let mut config = Config::default();
        config.global.set_root_path(
            &Path::new(root.to_string_lossy().as_bytes()).expect("a valid root path"),
        );
        let nodes = std::path::PathBuf::from(config.global.node_dir().to_string());
        let details = |id: &str, text: &str| {
            std::fs::create_dir_all(nodes.join(id)).unwrap();
            std::fs::write(nodes.join(id).join("iox2_node.details"), text).unwrap();
        };
        let monitor = |id: &str| {
            std::fs::write(nodes.join(format!("iox2_{id}.node_monitor_owner_lock")), "").unwrap();
        };
        // Live: this process, with its monitor token.
        details(
            "1",
            &format!("executable = \"x\"\nprocess = {}\n", std::process::id()),
        );
        monitor("1");
        // Killed while writing its details: no PID yet, no token.
        details("2", "executable = \"x\"\n");
        // Dead process (PIDs above the kernel's limit do not exist), no token.
        details("3", "process = 2147483600\n");
        // Details gone, a service tag and its token left.
        std::fs::create_dir_all(nodes.join("4")).unwrap();
        std::fs::write(nodes.join("4").join("iox2_abc.service_tag"), "").unwrap();
        monitor("4");
        // A token without any directory.
        monitor("5");

        let first = remove_leftover_nodes(&config, Duration::ZERO);
        let second = remove_leftover_nodes(&config, Duration::ZERO);
        let mut left: Vec<String> = std::fs::read_dir(&nodes)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, ["1", "iox2_1.node_monitor_owner_lock"]);
        assert_eq!(first + second, 5, "3 directories and 2 tokens");
        // Nothing is young enough to be spared here; with an age bound nothing is touched.
        details("6", "executable = \"x\"\n");
        assert_eq!(remove_leftover_nodes(&config, Duration::from_secs(3600)), 0);
        assert!(nodes.join("6").exists());
        std::fs::remove_dir_all(&root).unwrap();
    }
}
