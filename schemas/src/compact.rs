//! The compact binary layout: the same batches as the CBOR wire format, for same-host fast
//! paths (iceoryx2 shared memory) where the CBOR encode and decode would dominate a tick.
//!
//! ```text
//! batch  = 0xFF "auv", v: u16, n: u32, n × item   (all integers and floats little-endian)
//! Stamp  = env: u32, episode: u64, tick: u32
//! vec3   = 3 × f64
//! list   = n: u32, n × element
//! option = 0, or 1 followed by the value
//! enums  = u8, in declaration order (ControlKind, Rating, Outcome, ObsMode)
//! ```
//!
//! Fields follow the struct declarations in order. The first byte, 0xFF, is the CBOR "break"
//! code, which never starts a CBOR data item: [`crate::decode`] tells the two formats apart by
//! the four bytes of [`MAGIC`], so a subscriber accepts either (other input starting with 0xFF
//! is malformed CBOR). Decoding is total like the CBOR path: truncated input,
//! unknown enum values, trailing bytes, a wrong version, non-finite and out-of-range fields
//! each give their [`DecodeError`]. Only peers of this crate use the layout; every documented
//! key keeps CBOR (`schema.cddl`).

use crate::*;

/// The first bytes of a compact batch.
pub const MAGIC: [u8; 4] = [0xFF, b'a', b'u', b'v'];

/// True when `bytes` start like a compact batch.
pub fn is_compact(bytes: &[u8]) -> bool {
    bytes.starts_with(&MAGIC)
}

/// A message with a compact binary layout.
pub trait Compact: Sized {
    fn put(&self, w: &mut Vec<u8>);
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError>;
    /// The fewest bytes one value takes (bounds the allocation for a claimed count).
    const MIN_LEN: usize;
}

/// Reads a compact layout, failing with [`DecodeError::Truncated`] at the end of the input.
pub struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, pos: 0 }
    }

    pub fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }

    fn take<const N: usize>(&mut self, what: &str) -> Result<[u8; N], DecodeError> {
        let end = self.pos + N;
        let s = self
            .bytes
            .get(self.pos..end)
            .ok_or_else(|| DecodeError::Truncated(format!("input ended inside {what}")))?;
        self.pos = end;
        Ok(s.try_into().expect("slice of N bytes"))
    }

    pub fn u8(&mut self, what: &str) -> Result<u8, DecodeError> {
        Ok(self.take::<1>(what)?[0])
    }
    pub fn u16(&mut self, what: &str) -> Result<u16, DecodeError> {
        Ok(u16::from_le_bytes(self.take(what)?))
    }
    pub fn u32(&mut self, what: &str) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.take(what)?))
    }
    pub fn i32(&mut self, what: &str) -> Result<i32, DecodeError> {
        Ok(i32::from_le_bytes(self.take(what)?))
    }
    pub fn u64(&mut self, what: &str) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.take(what)?))
    }
    pub fn f32(&mut self, what: &str) -> Result<f32, DecodeError> {
        Ok(f32::from_le_bytes(self.take(what)?))
    }
    pub fn f64(&mut self, what: &str) -> Result<f64, DecodeError> {
        Ok(f64::from_le_bytes(self.take(what)?))
    }
    pub fn vec3(&mut self, what: &str) -> Result<[f64; 3], DecodeError> {
        Ok([self.f64(what)?, self.f64(what)?, self.f64(what)?])
    }

    /// A count of values of at least `min_len` bytes each, checked against the input left.
    pub fn count(&mut self, what: &str, min_len: usize) -> Result<usize, DecodeError> {
        let n = self.u32(what)? as usize;
        if n.saturating_mul(min_len.max(1)) > self.remaining() {
            return Err(DecodeError::Truncated(format!(
                "{what} claims {n} elements, more than the input holds"
            )));
        }
        Ok(n)
    }

    pub fn list<T: Compact>(&mut self, what: &str) -> Result<Vec<T>, DecodeError> {
        let n = self.count(what, T::MIN_LEN)?;
        (0..n).map(|_| T::get(self)).collect()
    }

    fn flag(&mut self, what: &'static str) -> Result<bool, DecodeError> {
        match self.u8(what)? {
            0 => Ok(false),
            1 => Ok(true),
            x => Err(bad_enum(what, x)),
        }
    }
}

fn bad_enum(what: &str, x: u8) -> DecodeError {
    DecodeError::Malformed(format!("{x} is not a value of {what}"))
}

fn put_vec3(w: &mut Vec<u8>, v: &[f64; 3]) {
    for x in v {
        w.extend_from_slice(&x.to_le_bytes());
    }
}

fn put_list<T: Compact>(w: &mut Vec<u8>, xs: &[T]) {
    w.extend_from_slice(&(xs.len() as u32).to_le_bytes());
    for x in xs {
        x.put(w);
    }
}

impl Compact for Stamp {
    const MIN_LEN: usize = 16;
    fn put(&self, w: &mut Vec<u8>) {
        w.extend_from_slice(&self.env.to_le_bytes());
        w.extend_from_slice(&self.episode.to_le_bytes());
        w.extend_from_slice(&self.tick.to_le_bytes());
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(Stamp {
            env: r.u32("stamp.env")?,
            episode: r.u64("stamp.episode")?,
            tick: r.u32("stamp.tick")?,
        })
    }
}

impl Compact for Control {
    const MIN_LEN: usize = 16 + 1 + 8;
    fn put(&self, w: &mut Vec<u8>) {
        self.stamp.put(w);
        w.push(self.kind as u8);
        w.extend_from_slice(&self.seed.to_le_bytes());
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        let stamp = Stamp::get(r)?;
        let kind = match r.u8("kind")? {
            0 => ControlKind::Reset,
            1 => ControlKind::Step,
            2 => ControlKind::Close,
            3 => ControlKind::Hold,
            x => return Err(bad_enum("ControlKind", x)),
        };
        Ok(Control {
            stamp,
            kind,
            seed: r.u64("seed")?,
        })
    }
}

impl Compact for ActionMsg {
    const MIN_LEN: usize = 16 + 1;
    fn put(&self, w: &mut Vec<u8>) {
        self.stamp.put(w);
        w.push(self.action);
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(ActionMsg {
            stamp: Stamp::get(r)?,
            action: r.u8("action")?,
        })
    }
}

impl Compact for Pose {
    const MIN_LEN: usize = 16 + 12 + 24 + 1;
    fn put(&self, w: &mut Vec<u8>) {
        self.stamp.put(w);
        for x in self.lattice {
            w.extend_from_slice(&x.to_le_bytes());
        }
        put_vec3(w, &self.position);
        match self.last_action {
            None => w.push(0),
            Some(a) => w.extend_from_slice(&[1, a]),
        }
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(Pose {
            stamp: Stamp::get(r)?,
            lattice: [r.i32("lattice")?, r.i32("lattice")?, r.i32("lattice")?],
            position: r.vec3("position")?,
            last_action: if r.flag("last_action")? {
                Some(r.u8("last_action")?)
            } else {
                None
            },
        })
    }
}

impl Compact for ObstacleState {
    const MIN_LEN: usize = 4 + 72;
    fn put(&self, w: &mut Vec<u8>) {
        w.extend_from_slice(&self.id.to_le_bytes());
        put_vec3(w, &self.center);
        put_vec3(w, &self.half_extents);
        put_vec3(w, &self.velocity);
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(ObstacleState {
            id: r.u32("obstacles.id")?,
            center: r.vec3("obstacles.center")?,
            half_extents: r.vec3("obstacles.half_extents")?,
            velocity: r.vec3("obstacles.velocity")?,
        })
    }
}

impl Compact for ObstacleTruth {
    const MIN_LEN: usize = 16 + 4;
    fn put(&self, w: &mut Vec<u8>) {
        self.stamp.put(w);
        put_list(w, &self.obstacles);
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(ObstacleTruth {
            stamp: Stamp::get(r)?,
            obstacles: r.list("obstacles")?,
        })
    }
}

impl Compact for Detection {
    const MIN_LEN: usize = 4 + 48;
    fn put(&self, w: &mut Vec<u8>) {
        w.extend_from_slice(&self.track.to_le_bytes());
        put_vec3(w, &self.center);
        put_vec3(w, &self.half_extents);
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(Detection {
            track: r.u32("detections.track")?,
            center: r.vec3("detections.center")?,
            half_extents: r.vec3("detections.half_extents")?,
        })
    }
}

impl Compact for SonarFrame {
    const MIN_LEN: usize = 16 + 24 + 4;
    fn put(&self, w: &mut Vec<u8>) {
        self.stamp.put(w);
        put_vec3(w, &self.origin);
        put_list(w, &self.detections);
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(SonarFrame {
            stamp: Stamp::get(r)?,
            origin: r.vec3("origin")?,
            detections: r.list("detections")?,
        })
    }
}

impl Compact for TrackEstimate {
    const MIN_LEN: usize = 4 + 72 + 16 + 4;
    fn put(&self, w: &mut Vec<u8>) {
        w.extend_from_slice(&self.id.to_le_bytes());
        put_vec3(w, &self.position);
        put_vec3(w, &self.velocity);
        put_vec3(w, &self.half_extents);
        w.extend_from_slice(&self.position_var.to_le_bytes());
        w.extend_from_slice(&self.velocity_var.to_le_bytes());
        w.extend_from_slice(&self.frames_since_seen.to_le_bytes());
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(TrackEstimate {
            id: r.u32("tracks.id")?,
            position: r.vec3("tracks.position")?,
            velocity: r.vec3("tracks.velocity")?,
            half_extents: r.vec3("tracks.half_extents")?,
            position_var: r.f64("tracks.position_var")?,
            velocity_var: r.f64("tracks.velocity_var")?,
            frames_since_seen: r.u32("tracks.frames_since_seen")?,
        })
    }
}

impl Compact for Tracks {
    const MIN_LEN: usize = 16 + 4;
    fn put(&self, w: &mut Vec<u8>) {
        self.stamp.put(w);
        put_list(w, &self.tracks);
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(Tracks {
            stamp: Stamp::get(r)?,
            tracks: r.list("tracks")?,
        })
    }
}

impl Compact for TrackRating {
    const MIN_LEN: usize = 4 + 8 + 1 + 24;
    fn put(&self, w: &mut Vec<u8>) {
        w.extend_from_slice(&self.track.to_le_bytes());
        w.extend_from_slice(&self.g.to_le_bytes());
        w.push(self.rating as u8);
        put_vec3(w, &self.velocity);
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        let track = r.u32("ratings.track")?;
        let g = r.f64("ratings.g")?;
        let rating = match r.u8("ratings.rating")? {
            x @ 0..=3 => Rating::ALL[x as usize],
            x => return Err(bad_enum("Rating", x)),
        };
        Ok(TrackRating {
            track,
            g,
            rating,
            velocity: r.vec3("ratings.velocity")?,
        })
    }
}

impl Compact for CpmRatings {
    const MIN_LEN: usize = 16 + 4 + 1;
    fn put(&self, w: &mut Vec<u8>) {
        self.stamp.put(w);
        put_list(w, &self.ratings);
        match &self.action_g {
            None => w.push(0),
            Some(g) => {
                w.push(1);
                for x in g {
                    w.extend_from_slice(&x.to_le_bytes());
                }
            }
        }
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        let stamp = Stamp::get(r)?;
        let ratings = r.list("ratings")?;
        let action_g = if r.flag("action_g")? {
            let mut g = [0.0; NUM_ACTIONS];
            for x in g.iter_mut() {
                *x = r.f64("action_g")?;
            }
            Some(g)
        } else {
            None
        };
        Ok(CpmRatings {
            stamp,
            ratings,
            action_g,
        })
    }
}

impl Compact for RewardMsg {
    const MIN_LEN: usize = 16 + 32 + 1 + 8;
    fn put(&self, w: &mut Vec<u8>) {
        self.stamp.put(w);
        for x in [self.r1, self.r2, self.r3, self.total] {
            w.extend_from_slice(&x.to_le_bytes());
        }
        w.push(self.outcome as u8);
        w.extend_from_slice(&self.dist_end.to_le_bytes());
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        let stamp = Stamp::get(r)?;
        let (r1, r2, r3, total) = (r.f64("r1")?, r.f64("r2")?, r.f64("r3")?, r.f64("total")?);
        let outcome = match r.u8("outcome")? {
            0 => Outcome::Running,
            1 => Outcome::Success,
            2 => Outcome::Collision,
            3 => Outcome::OutOfBounds,
            4 => Outcome::TimeLimit,
            5 => Outcome::SensorFault,
            6 => Outcome::ReturnLimit,
            7 => Outcome::TimeLimitFailure,
            x => return Err(bad_enum("Outcome", x)),
        };
        Ok(RewardMsg {
            stamp,
            r1,
            r2,
            r3,
            total,
            outcome,
            dist_end: r.f64("dist_end")?,
        })
    }
}

impl Compact for ObservationMsg {
    const MIN_LEN: usize = 16 + 1 + 4 + 1;
    fn put(&self, w: &mut Vec<u8>) {
        self.stamp.put(w);
        w.push(self.mode as u8);
        w.extend_from_slice(&(self.values.len() as u32).to_le_bytes());
        for x in &self.values {
            w.extend_from_slice(&x.to_le_bytes());
        }
        w.push(self.action_mask);
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        let stamp = Stamp::get(r)?;
        let mode = match r.u8("mode")? {
            0 => ObsMode::Paper,
            1 => ObsMode::Rich,
            x => return Err(bad_enum("ObsMode", x)),
        };
        let n = r.count("values", 4)?;
        let values = (0..n)
            .map(|_| r.f32("values"))
            .collect::<Result<Vec<f32>, _>>()?;
        Ok(ObservationMsg {
            stamp,
            mode,
            values,
            action_mask: r.u8("action_mask")?,
        })
    }
}

/// Encodes a batch in the compact layout into `buf` (cleared first).
pub fn encode_compact_into<T: Message>(batch: &Batch<T>, buf: &mut Vec<u8>) {
    buf.clear();
    buf.extend_from_slice(&MAGIC);
    buf.extend_from_slice(&batch.v.to_le_bytes());
    put_list(buf, &batch.items);
}

/// Encodes a batch in the compact layout.
pub fn encode_compact<T: Message>(batch: &Batch<T>) -> Vec<u8> {
    let mut buf = Vec::with_capacity(10 + T::MIN_LEN * batch.items.len());
    encode_compact_into(batch, &mut buf);
    buf
}

/// Decodes a compact batch (starting with [`MAGIC`]) without validating its items.
pub(crate) fn decode_compact<T: Message>(bytes: &[u8]) -> Result<Batch<T>, DecodeError> {
    if !is_compact(bytes) {
        return Err(DecodeError::Malformed("not a compact batch".into()));
    }
    let mut r = Reader::new(&bytes[MAGIC.len()..]);
    let v = r.u16("v")?;
    if v != SCHEMA_VERSION {
        return Err(DecodeError::WrongVersion {
            found: v,
            expected: SCHEMA_VERSION,
        });
    }
    let items = r.list("items")?;
    if r.remaining() != 0 {
        return Err(DecodeError::Malformed(format!(
            "{} bytes after the batch",
            r.remaining()
        )));
    }
    Ok(Batch { v, items })
}
