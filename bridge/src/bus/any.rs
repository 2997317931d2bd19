//! Publishers and subscribers whose message type is chosen at run time: how the master and the
//! peers open the channels a graph's ports name ([`auv_plugins::plugin::Port`]).

use super::{stamps, Bus, BusError, DropCounts, Publisher, Qos, Subscriber};
use auv_schemas::{AnyMessage, Message, MessageKind, MessageVisitor, Stamp};

/// A batch of one message type, its items held as [`AnyMessage`]s.
#[derive(Debug, Clone, PartialEq)]
pub struct AnyBatch {
    pub kind: MessageKind,
    pub items: Vec<AnyMessage>,
}

impl AnyBatch {
    pub fn new(kind: MessageKind, items: Vec<AnyMessage>) -> Self {
        Self { kind, items }
    }

    pub fn stamps(&self) -> Vec<Stamp> {
        self.items.iter().map(AnyMessage::stamp).collect()
    }

    /// The items carry exactly `stamps`, in order (no list is built: it runs per arrival).
    pub fn has_stamps(&self, stamps: &[Stamp]) -> bool {
        self.items.len() == stamps.len()
            && self.items.iter().zip(stamps).all(|(m, s)| m.stamp() == *s)
    }

    /// The CBOR batch of these items (recordings).
    pub fn encode(&self) -> Result<Vec<u8>, auv_schemas::DecodeError> {
        auv_schemas::encode_any(self.kind, &self.items)
    }
}

trait ErasedSubscriber: Send {
    fn try_recv(&mut self) -> Result<Option<AnyBatch>, BusError>;
    fn key(&self) -> &str;
    fn drops(&self) -> DropCounts;
    fn note_duplicate(&mut self);
    fn note_wrong_stamp(&mut self, detail: &str);
}

impl<T: Message> ErasedSubscriber for Subscriber<T> {
    fn try_recv(&mut self) -> Result<Option<AnyBatch>, BusError> {
        Ok(Subscriber::try_recv(self)?.map(|b| {
            debug_assert_eq!(stamps(&b).len(), b.items.len());
            AnyBatch::new(T::KIND, b.items.into_iter().map(T::into_any).collect())
        }))
    }
    fn key(&self) -> &str {
        Subscriber::key(self)
    }
    fn drops(&self) -> DropCounts {
        Subscriber::drops(self)
    }
    fn note_duplicate(&mut self) {
        Subscriber::note_duplicate(self)
    }
    fn note_wrong_stamp(&mut self, detail: &str) {
        Subscriber::note_wrong_stamp(self, detail)
    }
}

/// A subscriber of the type its channel carries.
pub struct AnySubscriber(Box<dyn ErasedSubscriber>);

impl AnySubscriber {
    /// The next good batch, if one is queued.
    pub fn try_recv(&mut self) -> Result<Option<AnyBatch>, BusError> {
        self.0.try_recv()
    }
    pub fn key(&self) -> &str {
        self.0.key()
    }
    pub fn drops(&self) -> DropCounts {
        self.0.drops()
    }
    pub fn note_duplicate(&mut self) {
        self.0.note_duplicate()
    }
    pub fn note_wrong_stamp(&mut self, detail: &str) {
        self.0.note_wrong_stamp(detail)
    }
}

trait ErasedPublisher: Send {
    fn publish(&mut self, b: AnyBatch) -> Result<(), BusError>;
    fn republish(&mut self) -> Result<(), BusError>;
    fn key(&self) -> &str;
}

impl<T: Message> ErasedPublisher for Publisher<T> {
    fn publish(&mut self, b: AnyBatch) -> Result<(), BusError> {
        let items = b
            .items
            .into_iter()
            .map(|m| {
                T::from_any_owned(m).map_err(|m| BusError::Send {
                    key: self.key().to_string(),
                    detail: format!(
                        "a {} message on a channel of {}",
                        m.kind().type_name(),
                        T::KIND.type_name()
                    ),
                })
            })
            .collect::<Result<Vec<T>, _>>()?;
        Publisher::publish(self, auv_schemas::Batch::new(items))
    }
    fn republish(&mut self) -> Result<(), BusError> {
        Publisher::republish(self)
    }
    fn key(&self) -> &str {
        Publisher::key(self)
    }
}

/// A publisher of the type its channel carries.
pub struct AnyPublisher(Box<dyn ErasedPublisher>);

impl AnyPublisher {
    pub fn publish(&mut self, b: AnyBatch) -> Result<(), BusError> {
        self.0.publish(b)
    }
    /// Sends the last batch again ([`Publisher::republish`]).
    pub fn republish(&mut self) -> Result<(), BusError> {
        self.0.republish()
    }
    pub fn key(&self) -> &str {
        self.0.key()
    }
}

impl Bus {
    /// A subscriber of `kind` on `channel`.
    pub fn any_subscriber(
        &self,
        channel: &str,
        kind: MessageKind,
        qos: Qos,
    ) -> Result<AnySubscriber, BusError> {
        struct Open<'a>(&'a Bus, &'a str, Qos);
        impl MessageVisitor for Open<'_> {
            type Output = Result<AnySubscriber, BusError>;
            fn visit<T: Message>(self) -> Self::Output {
                Ok(AnySubscriber(Box::new(
                    self.0.subscriber_on::<T>(self.1, self.2)?,
                )))
            }
        }
        kind.visit(Open(self, channel, qos))
    }

    /// A publisher of `kind` on `channel`.
    pub fn any_publisher(
        &self,
        channel: &str,
        kind: MessageKind,
        qos: Qos,
    ) -> Result<AnyPublisher, BusError> {
        struct Open<'a>(&'a Bus, &'a str, Qos);
        impl MessageVisitor for Open<'_> {
            type Output = Result<AnyPublisher, BusError>;
            fn visit<T: Message>(self) -> Self::Output {
                Ok(AnyPublisher(Box::new(
                    self.0.publisher_on::<T>(self.1, self.2)?,
                )))
            }
        }
        kind.visit(Open(self, channel, qos))
    }
}
