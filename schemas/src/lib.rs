//! # auv-schemas: the wire contract of the AUV co-simulation
//!
//! Every message that crosses a plugin boundary is defined here, once, as a serde type. The same
//! types travel over every transport: the in-process bus passes them by value, Zenoh carries them
//! as CBOR (RFC 8949) produced by [`encode`] and checked by [`decode`], and iceoryx2 shared memory
//! between this crate's own peers carries the [`compact`] binary layout of the same batches
//! ([`decode`] accepts both).
//!
//! ## One tick
//!
//! ```text
//! master ─action─▶ vehicle ─pose─────────┬──────────────────────────────┬─────────────┐
//! master ─control▶ obstacles ─truth─┬─▶ sonar ─frame─▶ [tracker ─tracks─▶] cpm ─ratings─┴▶ reward ─▶ master
//!                                   └───────────────────────────────────────────────────┘  observation ─▶ master
//! ```
//!
//! Vehicle and obstacles step on the master's `control` and `action`; the sonar reads pose and
//! truth; the CPM reads pose and the frame (or the tracker's tracks, when the world has one);
//! reward reads pose, truth and ratings; observation reads pose, frame and ratings. The plugins
//! and their channels are data (`auv_plugins::graph`), so this picture is one graph of many.
//!
//! Each message is stamped with a [`Stamp`] `(env, episode, tick)` and travels inside a
//! [`Batch`], so that one message carries many environments and per-message cost is amortised.
//!
//! ## Wire format
//!
//! A batch is a CBOR map `{ "v": SCHEMA_VERSION, "items": [ ... ] }`. Structs are maps keyed by
//! their field names; enums are text strings. `schema.cddl` in this crate is the normative,
//! language-neutral description (RFC 8610): a C++ or Python sonar driver only needs that file.
//!
//! ## Decoding is total
//!
//! [`decode`] never panics. Truncated or garbage bytes, a wrong schema version, non-finite numbers
//! and out-of-range fields each give their own [`DecodeError`] variant, so a bus can drop, count and
//! log a bad message without losing the good ones.
//!
//! ```
//! use auv_schemas::{decode, encode, ActionMsg, Batch, Stamp};
//! let batch = Batch::new(vec![ActionMsg { stamp: Stamp::new(0, 1, 2), action: 2 }]);
//! let bytes = encode(&batch);
//! let back: Batch<ActionMsg> = decode(&bytes).unwrap();
//! assert_eq!(back, batch);
//! assert!(decode::<ActionMsg>(&bytes[..bytes.len() - 1]).is_err());
//! ```

pub mod compact;
pub mod keys;
mod lenient;

pub use compact::{encode_compact, encode_compact_into, Compact};

use serde::{de::DeserializeOwned, Deserialize, Serialize};

/// Version of the wire format. Bumped on any incompatible change of a message below.
pub const SCHEMA_VERSION: u16 = 1;

/// Number of discrete actions (SPEC §2).
pub const NUM_ACTIONS: usize = 6;

/// Where a message belongs: which environment of a batch, which episode, which step.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize,
)]
pub struct Stamp {
    pub env: u32,
    pub episode: u64,
    pub tick: u32,
}

impl Stamp {
    pub const fn new(env: u32, episode: u64, tick: u32) -> Self {
        Self { env, episode, tick }
    }
}

/// The envelope of every message on the wire: a schema version and one item per environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Batch<T> {
    pub v: u16,
    pub items: Vec<T>,
}

impl<T> Batch<T> {
    pub fn new(items: Vec<T>) -> Self {
        Self {
            v: SCHEMA_VERSION,
            items,
        }
    }
}

/// The six 0.2 m moves of SPEC §2. The numbering is part of the public interface.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Action {
    PlusX = 0,
    MinusX = 1,
    PlusY = 2,
    MinusY = 3,
    PlusZ = 4,
    MinusZ = 5,
}

impl Action {
    pub const ALL: [Action; NUM_ACTIONS] = [
        Action::PlusX,
        Action::MinusX,
        Action::PlusY,
        Action::MinusY,
        Action::PlusZ,
        Action::MinusZ,
    ];

    pub fn from_index(i: u8) -> Option<Action> {
        Self::ALL.get(i as usize).copied()
    }

    pub fn index(self) -> u8 {
        self as u8
    }

    /// Unit step on the lattice.
    pub fn lattice_delta(self) -> [i32; 3] {
        match self {
            Action::PlusX => [1, 0, 0],
            Action::MinusX => [-1, 0, 0],
            Action::PlusY => [0, 1, 0],
            Action::MinusY => [0, -1, 0],
            Action::PlusZ => [0, 0, 1],
            Action::MinusZ => [0, 0, -1],
        }
    }
}

/// Control from the co-simulation master: start an episode or advance one tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlKind {
    /// Start episode `stamp.episode` with `seed`; tick is 0.
    Reset,
    /// Advance to `stamp.tick` with the action published for it.
    Step,
    /// The environment is closed; peers may release its resources.
    Close,
    /// Advance to `stamp.tick` with the vehicle keeping station (no action): the master's
    /// fallback while an external source gives no input (HIL, `--on-missing hold`).
    Hold,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Control {
    pub stamp: Stamp,
    pub kind: ControlKind,
    pub seed: u64,
}

/// The agent's choice for one environment at one tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActionMsg {
    pub stamp: Stamp,
    /// 0:+x 1:-x 2:+y 3:-y 4:+z 5:-z.
    pub action: u8,
}

/// The vehicle's pose after the tick's action.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub stamp: Stamp,
    /// Position in lattice units (0.2 m); the authoritative state.
    pub lattice: [i32; 3],
    /// The same position in metres, world frame.
    pub position: [f64; 3],
    /// The action that produced this pose (the CPM evaluates it); `None` after a reset.
    pub last_action: Option<u8>,
}

/// One obstacle's true state (never shown to the agent).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObstacleState {
    pub id: u32,
    pub center: [f64; 3],
    pub half_extents: [f64; 3],
    /// Displacement over the last step, metres per step.
    pub velocity: [f64; 3],
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ObstacleTruth {
    pub stamp: Stamp,
    pub obstacles: Vec<ObstacleState>,
}

/// One sonar return: a tracked obstacle with measured centre and size.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    pub track: u32,
    #[serde(deserialize_with = "lenient::vec3")]
    pub center: [f64; 3],
    #[serde(deserialize_with = "lenient::vec3")]
    pub half_extents: [f64; 3],
}

/// What the sonar saw at a tick. Simulated or real, it has this one shape.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SonarFrame {
    pub stamp: Stamp,
    /// The vehicle position the frame was taken from, metres.
    #[serde(deserialize_with = "lenient::vec3")]
    pub origin: [f64; 3],
    pub detections: Vec<Detection>,
}

/// One track of a tracker: a filtered obstacle estimate with its uncertainty.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackEstimate {
    /// The sonar's track id (stable over time).
    pub id: u32,
    /// Filtered centre, metres.
    pub position: [f64; 3],
    /// Estimated velocity, metres per step.
    pub velocity: [f64; 3],
    /// The size of the last detection, metres.
    pub half_extents: [f64; 3],
    /// Variance of each coordinate of `position`, m².
    pub position_var: f64,
    /// Variance of each coordinate of `velocity`, (m/step)².
    pub velocity_var: f64,
    /// 0 when the track was detected in this tick's frame; n when it coasts on its last n frames.
    pub frames_since_seen: u32,
}

/// A tracker's output for one tick: the tracks detected in the frame (in the frame's order),
/// then the coasting ones.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Tracks {
    pub stamp: Stamp,
    pub tracks: Vec<TrackEstimate>,
}

/// The CPM's risk class (SPEC §5, eq 15): A is safest, D is a predicted collision.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Rating {
    A,
    B,
    C,
    D,
}

impl Rating {
    pub const ALL: [Rating; 4] = [Rating::A, Rating::B, Rating::C, Rating::D];

    pub fn as_str(self) -> &'static str {
        match self {
            Rating::A => "A",
            Rating::B => "B",
            Rating::C => "C",
            Rating::D => "D",
        }
    }
}

/// The CPM's verdict on one detection for the action just taken.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackRating {
    pub track: u32,
    /// Discounted distance score G (eq 14).
    pub g: f64,
    pub rating: Rating,
    /// Estimated obstacle velocity, metres per step (eq 8-10).
    pub velocity: [f64; 3],
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CpmRatings {
    pub stamp: Stamp,
    /// The collision prediction set S (eq 16) for the action just taken.
    pub ratings: Vec<TrackRating>,
    /// Action-conditioned CPM: the worst G over all detections if action i were repeated.
    /// `None` when the configuration does not ask for it (it costs six roll-outs per detection).
    pub action_g: Option<[f64; NUM_ACTIONS]>,
}

/// How an episode stands after a tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Running,
    Success,
    Collision,
    OutOfBounds,
    TimeLimit,
    /// An external source (HIL) gave no input for a tick under the `abort` policy: the
    /// episode ends, and it says nothing about the agent. Never set by the plugins.
    SensorFault,
    /// The return so far crossed a bound (the cumulative reading of the paper's end rule).
    ReturnLimit,
    /// The step limit, read as a failure: R3's penalty, and a terminal state.
    TimeLimitFailure,
}

impl Outcome {
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Running => "running",
            Outcome::Success => "success",
            Outcome::Collision => "collision",
            Outcome::OutOfBounds => "out_of_bounds",
            Outcome::TimeLimit => "time_limit",
            Outcome::SensorFault => "sensor_fault",
            Outcome::ReturnLimit => "return_limit",
            Outcome::TimeLimitFailure => "time_limit_failure",
        }
    }

    /// A terminal state in the Gymnasium sense: no bootstrapping past it.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            Outcome::Success
                | Outcome::Collision
                | Outcome::OutOfBounds
                | Outcome::ReturnLimit
                | Outcome::TimeLimitFailure
        )
    }

    /// Ended by the step limit or a sensor fault: the learner bootstraps the value.
    pub fn is_truncated(self) -> bool {
        matches!(self, Outcome::TimeLimit | Outcome::SensorFault)
    }

    pub fn is_done(self) -> bool {
        self != Outcome::Running
    }
}

/// Reward of one tick with its parts (SPEC §7).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardMsg {
    pub stamp: Stamp,
    pub r1: f64,
    pub r2: f64,
    pub r3: f64,
    pub total: f64,
    pub outcome: Outcome,
    /// Distance to the target after the tick, metres.
    pub dist_end: f64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObsMode {
    #[default]
    Paper,
    Rich,
}

/// The agent's input for the next action.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ObservationMsg {
    pub stamp: Stamp,
    pub mode: ObsMode,
    pub values: Vec<f32>,
    /// Bit i set: action i is allowed by the safety shield (all six when the shield is off).
    pub action_mask: u8,
}

/// Why a message failed to decode.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DecodeError {
    #[error("message is truncated: {0}")]
    Truncated(String),
    #[error("message is not valid CBOR for this type: {0}")]
    Malformed(String),
    #[error("schema version {found} is not supported (this build speaks {expected})")]
    WrongVersion { found: u16, expected: u16 },
    #[error("field `{field}` is not a finite number")]
    NonFinite { field: &'static str },
    #[error("field `{field}` is out of range: {detail}")]
    OutOfRange { field: &'static str, detail: String },
}

/// Field-level checks that serde's types cannot express.
pub trait Validate {
    fn validate(&self) -> Result<(), DecodeError>;
}

fn finite(field: &'static str, xs: &[f64]) -> Result<(), DecodeError> {
    if xs.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(DecodeError::NonFinite { field })
    }
}

fn action_in_range(field: &'static str, a: u8) -> Result<(), DecodeError> {
    if (a as usize) < NUM_ACTIONS {
        Ok(())
    } else {
        Err(DecodeError::OutOfRange {
            field,
            detail: format!("{a} is not an action 0..=5"),
        })
    }
}

fn non_negative(field: &'static str, xs: &[f64]) -> Result<(), DecodeError> {
    finite(field, xs)?;
    if xs.iter().all(|x| *x >= 0.0) {
        Ok(())
    } else {
        Err(DecodeError::OutOfRange {
            field,
            detail: "must be >= 0".into(),
        })
    }
}

impl Validate for Control {
    fn validate(&self) -> Result<(), DecodeError> {
        Ok(())
    }
}

impl Validate for ActionMsg {
    fn validate(&self) -> Result<(), DecodeError> {
        action_in_range("action", self.action)
    }
}

impl Validate for Pose {
    fn validate(&self) -> Result<(), DecodeError> {
        finite("position", &self.position)?;
        match self.last_action {
            Some(a) => action_in_range("last_action", a),
            None => Ok(()),
        }
    }
}

impl Validate for ObstacleTruth {
    fn validate(&self) -> Result<(), DecodeError> {
        for o in &self.obstacles {
            finite("obstacles.center", &o.center)?;
            non_negative("obstacles.half_extents", &o.half_extents)?;
            finite("obstacles.velocity", &o.velocity)?;
        }
        Ok(())
    }
}

impl Validate for SonarFrame {
    fn validate(&self) -> Result<(), DecodeError> {
        finite("origin", &self.origin)?;
        for d in &self.detections {
            finite("detections.center", &d.center)?;
            non_negative("detections.half_extents", &d.half_extents)?;
        }
        Ok(())
    }
}

impl Validate for Tracks {
    fn validate(&self) -> Result<(), DecodeError> {
        for t in &self.tracks {
            finite("tracks.position", &t.position)?;
            finite("tracks.velocity", &t.velocity)?;
            non_negative("tracks.half_extents", &t.half_extents)?;
            non_negative("tracks.position_var", &[t.position_var])?;
            non_negative("tracks.velocity_var", &[t.velocity_var])?;
        }
        Ok(())
    }
}

impl Validate for CpmRatings {
    fn validate(&self) -> Result<(), DecodeError> {
        if let Some(g) = &self.action_g {
            finite("action_g", g)?;
        }
        for r in &self.ratings {
            finite("ratings.g", &[r.g])?;
            finite("ratings.velocity", &r.velocity)?;
        }
        Ok(())
    }
}

impl Validate for RewardMsg {
    fn validate(&self) -> Result<(), DecodeError> {
        finite("reward", &[self.r1, self.r2, self.r3, self.total])?;
        non_negative("dist_end", &[self.dist_end])
    }
}

impl Validate for ObservationMsg {
    fn validate(&self) -> Result<(), DecodeError> {
        if !self.values.iter().all(|x| x.is_finite()) {
            return Err(DecodeError::NonFinite { field: "values" });
        }
        if self.action_mask >> NUM_ACTIONS != 0 {
            return Err(DecodeError::OutOfRange {
                field: "action_mask",
                detail: format!("{:#x} has bits above the six actions", self.action_mask),
            });
        }
        Ok(())
    }
}

/// A type that travels on the bus.
pub trait Message:
    Serialize
    + DeserializeOwned
    + Compact
    + Validate
    + Clone
    + PartialEq
    + std::fmt::Debug
    + Send
    + Sync
    + 'static
{
    /// Short channel name, also the last part of the key expression (see [`keys`]).
    const CHANNEL: &'static str;
    /// Which of the [`MessageKind`]s this is.
    const KIND: MessageKind;
    fn stamp(&self) -> Stamp;
    /// The same message re-stamped (relays that stand in for a source).
    fn with_stamp(self, stamp: Stamp) -> Self;
    fn into_any(self) -> AnyMessage;
    /// The message inside `m`, when `m` holds this type.
    fn from_any(m: &AnyMessage) -> Option<&Self>;
    fn from_any_owned(m: AnyMessage) -> Result<Self, AnyMessage>;
    fn from_any_mut(m: &mut AnyMessage) -> Option<&mut Self>;
}

/// Runs code generic over one message type chosen at run time ([`MessageKind::visit`]): how a
/// host that reads its channels from a graph opens typed publishers and subscribers.
pub trait MessageVisitor {
    type Output;
    fn visit<T: Message>(self) -> Self::Output;
}

/// Declares every message type once: its channel, its [`MessageKind`] and its variant of
/// [`AnyMessage`]. A new message is one more line here (and its CDDL rule).
macro_rules! messages {
    ($($variant:ident($t:ty) = $channel:expr),* $(,)?) => {
        /// The message types, as values: what a graph's channel carries.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum MessageKind { $($variant),* }

        impl MessageKind {
            pub const ALL: &'static [MessageKind] = &[$(MessageKind::$variant),*];

            /// Calls `v` with the Rust type of this kind.
            pub fn visit<V: MessageVisitor>(self, v: V) -> V::Output {
                match self { $(MessageKind::$variant => v.visit::<$t>()),* }
            }

            /// The channel this type travels on unless a graph says otherwise.
            pub fn default_channel(self) -> &'static str {
                match self { $(MessageKind::$variant => $channel),* }
            }

            pub fn type_name(self) -> &'static str {
                match self { $(MessageKind::$variant => stringify!($t)),* }
            }
        }

        /// One message of any type: a graph host stores and hands over messages as these.
        #[derive(Clone, Debug, PartialEq)]
        pub enum AnyMessage { $($variant($t)),* }

        impl AnyMessage {
            pub fn kind(&self) -> MessageKind {
                match self { $(AnyMessage::$variant(_) => MessageKind::$variant),* }
            }
            pub fn stamp(&self) -> Stamp {
                match self { $(AnyMessage::$variant(m) => m.stamp),* }
            }
        }

        $(impl Message for $t {
            const CHANNEL: &'static str = $channel;
            const KIND: MessageKind = MessageKind::$variant;
            fn stamp(&self) -> Stamp {
                self.stamp
            }
            fn with_stamp(self, stamp: Stamp) -> Self {
                Self { stamp, ..self }
            }
            fn into_any(self) -> AnyMessage {
                AnyMessage::$variant(self)
            }
            fn from_any(m: &AnyMessage) -> Option<&Self> {
                match m {
                    AnyMessage::$variant(x) => Some(x),
                    #[allow(unreachable_patterns)]
                    _ => None,
                }
            }
            fn from_any_owned(m: AnyMessage) -> Result<Self, AnyMessage> {
                match m {
                    AnyMessage::$variant(x) => Ok(x),
                    #[allow(unreachable_patterns)]
                    other => Err(other),
                }
            }
            fn from_any_mut(m: &mut AnyMessage) -> Option<&mut Self> {
                match m {
                    AnyMessage::$variant(x) => Some(x),
                    #[allow(unreachable_patterns)]
                    _ => None,
                }
            }
        })*
    };
}

messages! {
    Control(Control) = keys::CONTROL,
    Action(ActionMsg) = keys::ACTION,
    Pose(Pose) = keys::POSE,
    Truth(ObstacleTruth) = keys::TRUTH,
    Frame(SonarFrame) = keys::SONAR,
    Tracks(Tracks) = keys::TRACKS,
    Ratings(CpmRatings) = keys::CPM,
    Reward(RewardMsg) = keys::REWARD,
    Observation(ObservationMsg) = keys::OBS,
}

/// Encodes items of one type, held as [`AnyMessage`]s, as a CBOR batch of `kind` (recorders
/// of a graph's channels). Items of another type are an error.
pub fn encode_any(kind: MessageKind, items: &[AnyMessage]) -> Result<Vec<u8>, DecodeError> {
    struct Enc<'a>(&'a [AnyMessage]);
    impl MessageVisitor for Enc<'_> {
        type Output = Result<Vec<u8>, DecodeError>;
        fn visit<T: Message>(self) -> Self::Output {
            let items = self
                .0
                .iter()
                .map(|m| {
                    T::from_any(m).cloned().ok_or_else(|| {
                        DecodeError::Malformed(format!(
                            "a {:?} message in a batch of {}",
                            m.kind(),
                            std::any::type_name::<T>()
                        ))
                    })
                })
                .collect::<Result<Vec<T>, _>>()?;
            Ok(encode(&Batch::new(items)))
        }
    }
    kind.visit(Enc(items))
}

/// Decodes a batch of `kind` into [`AnyMessage`]s (replay of a graph's channels).
pub fn decode_any(kind: MessageKind, bytes: &[u8]) -> Result<Vec<AnyMessage>, DecodeError> {
    struct Dec<'a>(&'a [u8]);
    impl MessageVisitor for Dec<'_> {
        type Output = Result<Vec<AnyMessage>, DecodeError>;
        fn visit<T: Message>(self) -> Self::Output {
            Ok(decode::<T>(self.0)?
                .items
                .into_iter()
                .map(Message::into_any)
                .collect())
        }
    }
    kind.visit(Dec(bytes))
}

/// Encodes a batch as CBOR. Infallible for these types: they hold no maps with non-string keys.
pub fn encode<T: Message>(batch: &Batch<T>) -> Vec<u8> {
    let mut buf = Vec::with_capacity(64 + 64 * batch.items.len());
    encode_into(batch, &mut buf);
    buf
}

/// Encodes into a caller-owned buffer (cleared first), to reuse its allocation.
pub fn encode_into<T: Message>(batch: &Batch<T>, buf: &mut Vec<u8>) {
    buf.clear();
    let taken = std::mem::take(buf);
    *buf = cbor4ii::serde::to_vec(taken, batch).expect("schema types always encode");
}

#[derive(Deserialize)]
struct VersionProbe {
    v: u16,
}

fn classify(err: cbor4ii::serde::DecodeError<std::convert::Infallible>) -> DecodeError {
    use cbor4ii::core::error::DecodeError as Core;
    match err {
        cbor4ii::serde::DecodeError::Core(Core::Eof { name, .. }) => {
            DecodeError::Truncated(format!("input ended inside {name}"))
        }
        other => DecodeError::Malformed(other.to_string()),
    }
}

/// Decodes and validates a batch, CBOR or the [`compact`] layout (told apart by the first
/// byte). Never panics, whatever the bytes.
pub fn decode<T: Message>(bytes: &[u8]) -> Result<Batch<T>, DecodeError> {
    if bytes.is_empty() {
        return Err(DecodeError::Truncated("empty message".into()));
    }
    if compact::is_compact(bytes) {
        let batch = compact::decode_compact::<T>(bytes)?;
        for item in &batch.items {
            item.validate()?;
        }
        return Ok(batch);
    }
    let probe: VersionProbe = cbor4ii::serde::from_slice(bytes).map_err(classify)?;
    if probe.v != SCHEMA_VERSION {
        return Err(DecodeError::WrongVersion {
            found: probe.v,
            expected: SCHEMA_VERSION,
        });
    }
    let batch: Batch<T> = cbor4ii::serde::from_slice(bytes).map_err(classify)?;
    for item in &batch.items {
        item.validate()?;
    }
    Ok(batch)
}

#[cfg(test)]
mod tests;
