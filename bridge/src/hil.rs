//! Hardware in the loop: `--sonar external` replaces the sonar emulator by frames from outside.
//!
//! Any process that speaks `schemas/schema.cddl` publishes `SonarFrame` batches on
//! `auv/<sim>/sonar/frame` (a real sonar driver, `examples/hil_sonar.py`, or `replay`). The
//! relay below stands in the replaced node's place in the lockstep (it announces itself under
//! that node's name): for each tick it takes the newest external frame, waiting at most
//! `staleness` for one stamped with this tick, re-stamps it and passes it on to the node's
//! readers on `sonar/frame/lockstep` ([`crate::bus::lockstep_channel`]). A frame older than the bound, or no frame at all, is used or replaced by
//! an empty one, counted and logged once: never a hang.

use crate::bus::{lockstep_channel, Backoff, Bus, BusError, Qos};
use crate::peer::PeerOptions;
use crate::stoppable::StoppableThread;
use auv_schemas::{Batch, Control, ControlKind, SonarFrame};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// What the relay did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RelayReport {
    /// External batches received.
    pub frames_in: u64,
    /// Ticks served with a frame stamped for that tick.
    pub fresh: u64,
    /// Ticks served with an older frame (no frame for the tick within the bound).
    pub stale: u64,
    /// Ticks served with an empty frame (nothing received yet).
    pub missing: u64,
}

/// Runs the relay for node `node` until `stop`. Announces `@alive/<node>` and `@ready/<node>`.
pub fn run_sonar_relay(
    bus: &Bus,
    node: &str,
    opts: &PeerOptions,
    staleness: Duration,
    stop: &AtomicBool,
) -> Result<RelayReport, BusError> {
    let mut control = bus.subscriber::<Control>()?;
    let mut external = bus.subscriber_with::<SonarFrame>(Qos::Newest)?;
    let mut out =
        bus.publisher_on::<SonarFrame>(&lockstep_channel(auv_schemas::keys::SONAR), Qos::Reliable)?;
    let _alive = bus.alive_token(node)?;
    let _acks = bus.acknowledge(node)?;
    let names: Vec<&str> = opts.wait_for.iter().map(String::as_str).collect();
    bus.wait_for(&names, false, opts.ready_timeout)?;
    let _ready = bus.ready_token(node)?;
    let mut report = RelayReport::default();
    let mut latest: Option<SonarFrame> = None;
    let mut idle = Backoff::default();
    let mut warned = false;
    while !stop.load(Ordering::Relaxed) {
        let epoch = bus.epoch();
        let mut ctl = None;
        while let Some(c) = control.try_recv()? {
            ctl = Some(c);
        }
        while let Some(b) = external.try_recv()? {
            report.frames_in += 1;
            if let Some(f) = b.items.into_iter().next_back() {
                latest = Some(f);
            }
        }
        let Some(c) = ctl else {
            bus.wait(epoch, Duration::from_millis(50), &mut idle);
            continue;
        };
        idle.reset();
        let want = c.items.first().map(|i| (i.stamp.episode, i.stamp.tick));
        let deadline = Instant::now() + staleness;
        let fresh = |f: &Option<SonarFrame>| {
            f.as_ref()
                .map(|f| Some((f.stamp.episode, f.stamp.tick)) == want)
                .unwrap_or(false)
        };
        while !fresh(&latest) && Instant::now() < deadline && !stop.load(Ordering::Relaxed) {
            let epoch = bus.epoch();
            while let Some(b) = external.try_recv()? {
                report.frames_in += 1;
                if let Some(f) = b.items.into_iter().next_back() {
                    latest = Some(f);
                }
            }
            if !fresh(&latest) {
                bus.wait(
                    epoch,
                    deadline
                        .saturating_duration_since(Instant::now())
                        .min(Duration::from_millis(5)),
                    &mut idle,
                );
            }
        }
        match &latest {
            _ if fresh(&latest) => report.fresh += 1,
            Some(_) => report.stale += 1,
            None => report.missing += 1,
        }
        if !fresh(&latest) && !warned {
            warned = true;
            tracing::warn!(?staleness, "external sonar: no frame for this tick within the staleness bound; using the newest one (further stale ticks are only counted)");
        }
        let items = c
            .items
            .iter()
            .filter(|i| i.kind != ControlKind::Close)
            .map(|i| match &latest {
                Some(f) => SonarFrame {
                    stamp: i.stamp,
                    ..f.clone()
                },
                None => SonarFrame {
                    stamp: i.stamp,
                    origin: [0.0; 3],
                    detections: Vec::new(),
                },
            })
            .collect();
        out.publish(Batch::new(items))?;
    }
    Ok(report)
}

/// The relay on its own thread.
pub struct RelayThread(StoppableThread<Result<RelayReport, BusError>>);

impl RelayThread {
    pub fn spawn(bus: Bus, node: String, opts: PeerOptions, staleness: Duration) -> Self {
        Self(StoppableThread::spawn(
            format!("{node}-relay"),
            move |stop| run_sonar_relay(&bus, &node, &opts, staleness, stop),
        ))
    }

    pub fn stop(self) -> Result<RelayReport, BusError> {
        self.0.stop().unwrap_or_else(|| {
            Err(BusError::Receive {
                key: "sonar relay".into(),
                detail: "thread panicked".into(),
            })
        })
    }
}
