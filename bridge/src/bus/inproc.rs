//! In-process transport: values move through shared queues, no serialisation. The speed
//! reference, and the default for single-machine training.

use super::{
    BusError, BusKind, Payload, Presence, Qos, RawPublisher, RawSubscriber, Signal, Token,
    Transport,
};
use std::any::Any;
use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::sync::{Arc, Mutex, Weak};

struct Queue {
    items: Mutex<VecDeque<Payload>>,
    newest: bool,
    signal: Arc<Signal>,
}

#[derive(Default)]
struct Hub {
    subs: Mutex<HashMap<String, Vec<Weak<Queue>>>>,
    tokens: Mutex<BTreeMap<String, usize>>,
    watchers: Mutex<Vec<Weak<Signal>>>,
    /// What [`Transport::serve`] serves, by key (the newest server wins).
    served: Mutex<HashMap<String, (u64, Arc<Vec<u8>>)>>,
    next_served: std::sync::atomic::AtomicU64,
}

/// The in-process transport. Clone the `Arc` to share it between threads.
#[derive(Default, Clone)]
pub struct InProcess {
    hub: Arc<Hub>,
}

impl InProcess {
    pub fn new() -> Self {
        Self::default()
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

struct Pub {
    hub: Arc<Hub>,
    key: String,
    /// The live subscribers of one delivery, kept to reuse its allocation.
    queues: Vec<Arc<Queue>>,
}

impl Pub {
    /// Queues the payload for every subscriber, then notifies them outside every lock of the
    /// hub: a notification may run a subscriber's hook, which steps a plugin and publishes
    /// right here, on the publishing thread (see [`Transport::notifies_from_io_threads`]).
    fn deliver(&mut self, make: impl Fn() -> Payload) {
        {
            let mut subs = lock(&self.hub.subs);
            let Some(list) = subs.get_mut(&self.key) else {
                return;
            };
            list.retain(|w| w.strong_count() > 0);
            self.queues.extend(list.iter().filter_map(Weak::upgrade));
        }
        for q in &self.queues {
            let mut items = lock(&q.items);
            if q.newest {
                items.clear();
            }
            items.push_back(make());
        }
        for q in self.queues.drain(..) {
            q.signal.notify();
        }
    }
}

impl RawPublisher for Pub {
    fn put_bytes(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        self.deliver(|| Payload::Bytes(bytes.to_vec()));
        Ok(())
    }

    fn put_value(&mut self, value: Arc<dyn Any + Send + Sync>) -> Result<(), BusError> {
        self.deliver(|| Payload::Value(value.clone()));
        Ok(())
    }
}

struct Sub {
    queue: Arc<Queue>,
}

impl RawSubscriber for Sub {
    fn try_recv(&mut self) -> Result<Option<Payload>, BusError> {
        Ok(lock(&self.queue.items).pop_front())
    }
}

struct TokenGuard {
    hub: Arc<Hub>,
    key: String,
}

impl Drop for TokenGuard {
    fn drop(&mut self) {
        {
            let mut t = lock(&self.hub.tokens);
            if let Some(n) = t.get_mut(&self.key) {
                *n -= 1;
                if *n == 0 {
                    t.remove(&self.key);
                }
            }
        }
        notify_watchers(&self.hub);
    }
}

struct Served {
    hub: Arc<Hub>,
    key: String,
    id: u64,
}

impl Drop for Served {
    fn drop(&mut self) {
        let mut s = lock(&self.hub.served);
        if s.get(&self.key).is_some_and(|(id, _)| *id == self.id) {
            s.remove(&self.key);
        }
    }
}

fn notify_watchers(hub: &Hub) {
    let mut w = lock(&hub.watchers);
    w.retain(|s| s.strong_count() > 0);
    for s in w.iter().filter_map(Weak::upgrade) {
        s.notify();
    }
}

struct Watch {
    hub: Arc<Hub>,
    prefix: String,
}

impl Presence for Watch {
    fn alive(&mut self) -> Result<BTreeSet<String>, BusError> {
        Ok(lock(&self.hub.tokens)
            .keys()
            .filter(|k| k.starts_with(&self.prefix))
            .cloned()
            .collect())
    }
}

impl Transport for InProcess {
    fn kind(&self) -> BusKind {
        BusKind::InProcess
    }

    fn carries_values(&self) -> bool {
        true
    }

    /// The publisher's thread delivers: a peer with a hook steps on it, so a tick runs as one
    /// chain of calls instead of a hand-over between threads per hop.
    fn notifies_from_io_threads(&self) -> bool {
        true
    }

    fn publisher(&self, key: &str, _qos: Qos) -> Result<Box<dyn RawPublisher>, BusError> {
        Ok(Box::new(Pub {
            hub: self.hub.clone(),
            key: key.into(),
            queues: Vec::new(),
        }))
    }

    fn subscriber(
        &self,
        key: &str,
        qos: Qos,
        signal: Arc<Signal>,
    ) -> Result<Box<dyn RawSubscriber>, BusError> {
        let queue = Arc::new(Queue {
            items: Mutex::new(VecDeque::new()),
            newest: qos == Qos::Newest,
            signal,
        });
        lock(&self.hub.subs)
            .entry(key.into())
            .or_default()
            .push(Arc::downgrade(&queue));
        Ok(Box::new(Sub { queue }))
    }

    fn declare_token(&self, key: &str) -> Result<Token, BusError> {
        *lock(&self.hub.tokens).entry(key.into()).or_default() += 1;
        notify_watchers(&self.hub);
        Ok(Box::new(TokenGuard {
            hub: self.hub.clone(),
            key: key.into(),
        }))
    }

    fn serve(&self, key: &str, bytes: Vec<u8>) -> Result<Token, BusError> {
        let id = self
            .hub
            .next_served
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        lock(&self.hub.served).insert(key.into(), (id, Arc::new(bytes)));
        Ok(Box::new(Served {
            hub: self.hub.clone(),
            key: key.into(),
            id,
        }))
    }

    fn fetch(&self, key: &str, timeout: std::time::Duration) -> Result<Option<Vec<u8>>, BusError> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if let Some((_, b)) = lock(&self.hub.served).get(key) {
                return Ok(Some(b.as_ref().clone()));
            }
            if std::time::Instant::now() >= deadline {
                return Ok(None);
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
    }

    fn presence(&self, prefix: &str, signal: Arc<Signal>) -> Result<Box<dyn Presence>, BusError> {
        lock(&self.hub.watchers).push(Arc::downgrade(&signal));
        Ok(Box::new(Watch {
            hub: self.hub.clone(),
            prefix: prefix.into(),
        }))
    }
}
