//! Shared helpers for the integration tests: unique simulation names and transport pairs.

use auv_bridge::bus::inproc::InProcess;
use auv_bridge::bus::iox::Iceoryx2Transport;
use auv_bridge::bus::zenoh_bus::{reserve_port, ZenohOptions, ZenohTransport};
use auv_bridge::bus::{Bus, BusKind, Transport};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Arc;

pub mod hil;
pub mod netns;
pub mod pki;

/// A simulation name no other test (or test process) uses, so that keys and iceoryx2 services
/// never collide under a parallel runner.
pub fn unique_sim(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!(
        "{tag}-{}-{}-{nanos}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// Opens `n` bus handles on one simulation that can all reach each other: in-process handles
/// share one hub; Zenoh handles are separate sessions, the first listening on a reserved loopback
/// port and the others connecting to it; iceoryx2 handles are separate nodes.
pub fn handles(kind: BusKind, sim: &str, n: usize) -> Vec<Bus> {
    let mut out = Vec::new();
    match kind {
        BusKind::InProcess => {
            let t: Arc<dyn Transport> = Arc::new(InProcess::new());
            for _ in 0..n {
                out.push(Bus::new(t.clone(), sim).unwrap());
            }
        }
        BusKind::Zenoh => {
            // Held until the first session listens on it.
            let reserved = reserve_port().unwrap();
            let port = reserved.port();
            for i in 0..n {
                let opts = if i == 0 {
                    ZenohOptions::listen_on(port)
                } else {
                    ZenohOptions::connect_to(port)
                };
                let t: Arc<dyn Transport> = Arc::new(ZenohTransport::open(&opts).unwrap());
                out.push(Bus::new(t, sim).unwrap());
            }
        }
        BusKind::Iceoryx2 => {
            for _ in 0..n {
                let t: Arc<dyn Transport> = Arc::new(Iceoryx2Transport::open().unwrap());
                out.push(Bus::new(t, sim).unwrap());
            }
        }
    }
    out
}

/// A child's output once it exits, waiting at most `limit` (on a thread; no polling sleeps).
pub fn wait_output(c: std::process::Child, limit: std::time::Duration) -> std::process::Output {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(c.wait_with_output());
    });
    rx.recv_timeout(limit)
        .expect("the process did not finish in time")
        .unwrap()
}
