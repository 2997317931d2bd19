//! Record and replay in MCAP, the container Foxglove and the ROS 2 tools open.
//!
//! A recording holds every batch the master published or collected, in lockstep order: one MCAP
//! message per batch, topic = its key `auv/<label>/<channel>`, message encoding `cbor`, payload
//! = the CBOR batch (its stamps inside), schema = `schemas/schema.cddl` (encoding `cddl`).
//! Log times are a logical clock (the message's sequence number), so two recordings of the same
//! seeded run are byte for byte identical.

use crate::bus::{Backoff, Bus, BusError, RawPublisher};
use auv_schemas::{decode, keys, Pose};
use std::collections::{BTreeMap, HashMap};
use std::io::BufWriter;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

const CDDL: &str = include_str!("../../schemas/schema.cddl");

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: MCAP: {detail}")]
    Mcap { path: String, detail: String },
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// Writes a recording.
pub struct Recorder {
    writer: mcap::Writer<BufWriter<std::fs::File>>,
    path: String,
    label: String,
    schema: u16,
    channels: HashMap<String, u16>,
    seq: u32,
}

impl Recorder {
    /// Topics are written as `auv/<label>/<channel>` whatever the live simulation's name.
    pub fn create(path: &Path, label: &str) -> Result<Self, RecordError> {
        let p = path.display().to_string();
        let file = std::fs::File::create(path).map_err(|source| RecordError::Io {
            path: p.clone(),
            source,
        })?;
        let mut writer = mcap::WriteOptions::new()
            .library("auv-bridge")
            .create(BufWriter::new(file))
            .map_err(|e| RecordError::Mcap {
                path: p.clone(),
                detail: e.to_string(),
            })?;
        let schema = writer
            .add_schema("auv.Batch", "cddl", CDDL.as_bytes())
            .map_err(|e| RecordError::Mcap {
                path: p.clone(),
                detail: e.to_string(),
            })?;
        Ok(Self {
            writer,
            path: p,
            label: label.into(),
            schema,
            channels: HashMap::new(),
            seq: 0,
        })
    }

    pub fn record(&mut self, channel: &str, cbor: &[u8]) -> Result<(), RecordError> {
        let topic = keys::key(&self.label, channel);
        let id = match self.channels.get(&topic) {
            Some(id) => *id,
            None => {
                let id = self
                    .writer
                    .add_channel(self.schema, &topic, "cbor", &BTreeMap::new())
                    .map_err(|e| RecordError::Mcap {
                        path: self.path.clone(),
                        detail: e.to_string(),
                    })?;
                self.channels.insert(topic, id);
                id
            }
        };
        let t = self.seq as u64;
        self.writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: id,
                    sequence: self.seq,
                    log_time: t,
                    publish_time: t,
                },
                cbor,
            )
            .map_err(|e| RecordError::Mcap {
                path: self.path.clone(),
                detail: e.to_string(),
            })?;
        self.seq += 1;
        Ok(())
    }

    pub fn finish(mut self) -> Result<u32, RecordError> {
        self.writer.finish().map_err(|e| RecordError::Mcap {
            path: self.path.clone(),
            detail: e.to_string(),
        })?;
        Ok(self.seq)
    }
}

/// One recorded batch: its channel (the key without `auv/<label>/`) and CBOR payload.
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    pub channel: String,
    pub cbor: Vec<u8>,
}

/// Reads a recording in order.
pub fn read(path: &Path) -> Result<Vec<Recorded>, RecordError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| RecordError::Io {
        path: p.clone(),
        source,
    })?;
    let mut out = Vec::new();
    for m in mcap::MessageStream::new(&bytes).map_err(|e| RecordError::Mcap {
        path: p.clone(),
        detail: e.to_string(),
    })? {
        let m = m.map_err(|e| RecordError::Mcap {
            path: p.clone(),
            detail: e.to_string(),
        })?;
        // auv/<label>/<channel>
        let channel = m
            .channel
            .topic
            .splitn(3, '/')
            .nth(2)
            .unwrap_or_default()
            .to_string();
        out.push(Recorded {
            channel,
            cbor: m.data.into_owned(),
        });
    }
    Ok(out)
}

/// Republishes every recorded batch on `bus`, in order, as fast as the transport takes them.
pub fn replay_all(bus: &Bus, rec: &[Recorded]) -> Result<u64, RecordError> {
    let mut pubs: HashMap<&str, Box<dyn RawPublisher>> = HashMap::new();
    for r in rec {
        if !pubs.contains_key(r.channel.as_str()) {
            pubs.insert(&r.channel, bus.raw_publisher(&r.channel)?);
        }
        pubs.get_mut(r.channel.as_str())
            .expect("inserted above")
            .put_bytes(&r.cbor)?;
    }
    Ok(rec.len() as u64)
}

/// Stands in for a vehicle's sonar: for every pose on the bus, publishes the recorded sonar
/// frame of the same (episode, tick) on `auv/<sim>/sonar/frame`, for `--sonar external`.
/// Announces `@alive/sonar-driver` once subscribed. Returns the number of frames sent.
pub fn replay_sonar(bus: &Bus, rec: &[Recorded], stop: &AtomicBool) -> Result<u64, RecordError> {
    let mut frames: HashMap<(u64, u32), &[u8]> = HashMap::new();
    for r in rec.iter().filter(|r| r.channel == keys::SONAR) {
        if let Ok(b) = decode::<auv_schemas::SonarFrame>(&r.cbor) {
            if let Some(f) = b.items.first() {
                frames.insert((f.stamp.episode, f.stamp.tick), &r.cbor);
            }
        }
    }
    let mut poses = bus.subscriber::<Pose>()?;
    let mut out = bus.raw_publisher(keys::SONAR)?;
    // The name the master waits for before the first tick ([`crate::hil::driver_name`]).
    let _token = bus.alive_token(&crate::hil::driver_name("sonar"))?;
    let mut sent = 0;
    let mut idle = Backoff::default();
    while !stop.load(Ordering::Relaxed) {
        let epoch = bus.epoch();
        match poses.try_recv()? {
            Some(b) => {
                idle.reset();
                if let Some(p) = b.items.first() {
                    if let Some(f) = frames.get(&(p.stamp.episode, p.stamp.tick)) {
                        out.put_bytes(f)?;
                        sent += 1;
                    }
                }
            }
            None => bus.wait(epoch, Duration::from_millis(50), &mut idle),
        }
    }
    Ok(sent)
}
