//! The transport conformance suite: written once, generic over the transport, instantiated for
//! in-process, Zenoh and iceoryx2. Readiness is always a token, never a sleep.

use auv_bridge::bus::{Bus, BusKind};
use auv_schemas::{ActionMsg, Batch, Detection, ObsMode, ObservationMsg, Pose, SonarFrame, Stamp};
use auv_tests::{handles, unique_sim};
use std::time::{Duration, Instant};

const WAIT: Duration = Duration::from_secs(10);

/// A publisher side `a` and a subscriber side `b` that announced itself after subscribing.
fn pair<T: auv_schemas::Message>(
    kind: BusKind,
) -> (
    Bus,
    auv_bridge::bus::Publisher<T>,
    Bus,
    auv_bridge::bus::Subscriber<T>,
    auv_bridge::bus::Token,
) {
    let sim = unique_sim("conf");
    let mut h = handles(kind, &sim, 2);
    let b = h.pop().unwrap();
    let a = h.pop().unwrap();
    let sub = b.subscriber::<T>().unwrap();
    let token = b.alive_token("sub").unwrap();
    a.wait_for(&["sub"], false, WAIT).unwrap();
    let publ = a.publisher::<T>().unwrap();
    (a, publ, b, sub, token)
}

fn action(tick: u32, env: u32) -> ActionMsg {
    ActionMsg {
        stamp: Stamp::new(env, 7, tick),
        action: (tick % 6) as u8,
    }
}

pub fn delivery(kind: BusKind) {
    let (_a, mut p, b, mut s, _t) = pair::<ActionMsg>(kind);
    let sent = Batch::new(vec![action(1, 0)]);
    p.publish(sent.clone()).unwrap();
    let got = s.recv_timeout(&b, WAIT).unwrap().expect("delivered");
    assert_eq!(got, sent);
    assert_eq!(s.drops().total(), 0);
}

pub fn order_within_a_key(kind: BusKind) {
    let (_a, mut p, b, mut s, _t) = pair::<ActionMsg>(kind);
    let n = 500;
    for t in 0..n {
        p.publish(Batch::new(vec![action(t, 0)])).unwrap();
    }
    for t in 0..n {
        let got = s
            .recv_timeout(&b, WAIT)
            .unwrap()
            .unwrap_or_else(|| panic!("message {t} of {n} lost"));
        assert_eq!(got.items[0].stamp.tick, t, "out of order");
    }
}

pub fn batching(kind: BusKind) {
    let (_a, mut p, b, mut s, _t) = pair::<ObservationMsg>(kind);
    let items: Vec<ObservationMsg> = (0..64)
        .map(|e| ObservationMsg {
            stamp: Stamp::new(e, 3, 9),
            mode: ObsMode::Rich,
            values: (0..80)
                .map(|i| (i as f32 * 0.37 + e as f32).sin())
                .collect(),
            action_mask: 0b10_1101,
        })
        .collect();
    let sent = Batch::new(items);
    p.publish(sent.clone()).unwrap();
    let got = s.recv_timeout(&b, WAIT).unwrap().expect("delivered");
    assert_eq!(got.items.len(), 64);
    assert_eq!(got, sent);
}

pub fn large_frames(kind: BusKind) {
    let (_a, mut p, b, mut s, _t) = pair::<SonarFrame>(kind);
    for n in [10usize, 5_000, 40_000] {
        let dets = (0..n as u32)
            .map(|i| Detection {
                track: i,
                center: [i as f64 * 0.5, -(i as f64), 1.0 / (1.0 + i as f64)],
                half_extents: [0.5, 0.25, 1.0],
            })
            .collect();
        let sent = Batch::new(vec![SonarFrame {
            stamp: Stamp::new(0, 1, n as u32),
            origin: [0.1, 0.2, 0.3],
            detections: dets,
        }]);
        let bytes = auv_schemas::encode(&sent).len();
        p.publish(sent.clone()).unwrap();
        let got = s
            .recv_timeout(&b, WAIT)
            .unwrap()
            .unwrap_or_else(|| panic!("frame of {bytes} bytes lost"));
        assert_eq!(got, sent, "frame of {bytes} bytes");
    }
}

pub fn readiness(kind: BusKind) {
    // The first message after the token is seen must arrive: no warm-up sleeps anywhere.
    let (_a, mut p, b, mut s, _t) = pair::<Pose>(kind);
    let sent = Batch::new(vec![Pose {
        stamp: Stamp::new(2, 0, 0),
        lattice: [0, 0, 30],
        position: [0.0, 0.0, 6.0],
        last_action: None,
    }]);
    p.publish(sent.clone()).unwrap();
    assert_eq!(s.recv_timeout(&b, WAIT).unwrap(), Some(sent));
    // And waiting for a peer that never comes fails with a timeout naming it.
    let err = b
        .wait_for(&["nobody"], true, Duration::from_millis(300))
        .unwrap_err();
    assert!(err.to_string().contains("nobody"), "{err}");
}

pub fn peer_loss(kind: BusKind) {
    let sim = unique_sim("loss");
    let mut h = handles(kind, &sim, 2);
    let b = h.pop().unwrap();
    let a = h.pop().unwrap();
    let token = b.alive_token("vehicle").unwrap();
    a.wait_for(&["vehicle"], false, WAIT).unwrap();
    let mut watch = a.presence(false).unwrap();
    let t0 = Instant::now();
    while !watch.names().unwrap().contains("vehicle") {
        assert!(
            t0.elapsed() < WAIT,
            "a new presence watch never saw the token"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let t0 = Instant::now();
    drop(token);
    drop(b);
    loop {
        if !watch.names().unwrap().contains("vehicle") {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(1),
            "peer loss not seen within 1 s"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    eprintln!("{}: peer loss seen after {:?}", kind.name(), t0.elapsed());
}

pub fn bad_input_is_dropped_and_counted(kind: BusKind) {
    let (a, mut p, b, mut s, _t) = pair::<ActionMsg>(kind);
    let mut raw = a.raw_publisher(auv_schemas::keys::ACTION).unwrap();
    let good = auv_schemas::encode(&Batch::new(vec![action(1, 0)]));
    raw.put_bytes(&good[..good.len() / 2]).unwrap(); // truncated
    raw.put_bytes(&[0xff, 0x00, 0x13, 0x37]).unwrap(); // garbage
    let mut wrong = Batch::new(vec![action(1, 0)]);
    wrong.v = 99;
    raw.put_bytes(&auv_schemas::encode(&wrong)).unwrap(); // wrong version
    raw.put_bytes(&auv_schemas::encode(&Batch::new(vec![ActionMsg {
        stamp: Stamp::new(0, 0, 1),
        action: 9,
    }])))
    .unwrap(); // out of range
               // The good one on the same publisher, so it is ordered after the bad ones.
    raw.put_bytes(&auv_schemas::encode(&Batch::new(vec![action(2, 0)])))
        .unwrap();
    let _ = &mut p;
    let got = s
        .recv_timeout(&b, WAIT)
        .unwrap()
        .expect("the good one arrives");
    assert_eq!(got.items[0].stamp.tick, 2);
    let d = s.drops();
    assert_eq!(
        (d.truncated + d.malformed, d.wrong_version, d.out_of_range),
        (2, 1, 1),
        "{d:?}"
    );
}

/// Every message type of the schema, on its channel, through the publishers and subscribers
/// a graph host opens by kind: each arrives unchanged; a batch of another type is an error.
fn every_kind_by_kind(kind: BusKind) {
    use auv_bridge::bus::AnyBatch;
    use auv_schemas::{AnyMessage, Control, ControlKind, Message};
    let mut world = auv_bridge::SimConfig::new(auv_plugins::scene::Scene::load("random").unwrap());
    world.cpm.tracker = auv_plugins::cpm::Tracker::FILTERED;
    let mut sim = auv_bridge::Sim::new(&world, 0);
    sim.reset(0, 5);
    let mut msgs: Vec<AnyMessage> = sim
        .step(auv_schemas::Action::PlusY)
        .messages()
        .iter()
        .flatten()
        .cloned()
        .collect();
    msgs.push(action(1, 0).into_any());
    msgs.push(
        Control {
            stamp: Stamp::new(0, 0, 1),
            kind: ControlKind::Step,
            seed: 0,
        }
        .into_any(),
    );
    let mut kinds: Vec<_> = msgs.iter().map(AnyMessage::kind).collect();
    kinds.sort_by_key(|k| k.type_name());
    kinds.dedup();
    assert_eq!(
        kinds.len(),
        auv_schemas::MessageKind::ALL.len(),
        "{kinds:?}"
    );
    let sim_name = unique_sim("kinds");
    let mut h = handles(kind, &sim_name, 2);
    let b = h.pop().unwrap();
    let a = h.pop().unwrap();
    let qos = auv_bridge::bus::Qos::Reliable;
    let mut subs: Vec<_> = msgs
        .iter()
        .map(|m| {
            b.any_subscriber(m.kind().default_channel(), m.kind(), qos)
                .unwrap()
        })
        .collect();
    let _token = b.alive_token("sub").unwrap();
    a.wait_for(&["sub"], false, WAIT).unwrap();
    for (m, sub) in msgs.iter().zip(&mut subs) {
        let mut publ = a
            .any_publisher(m.kind().default_channel(), m.kind(), qos)
            .unwrap();
        let sent = AnyBatch::new(m.kind(), vec![m.clone(), m.clone()]);
        let deadline = Instant::now() + WAIT;
        let got = loop {
            publ.publish(sent.clone()).unwrap();
            let epoch = b.epoch();
            if let Some(g) = sub.try_recv().unwrap() {
                break g;
            }
            assert!(Instant::now() < deadline, "no {:?} arrived", m.kind());
            b.wait(epoch, Duration::from_millis(20), &mut Default::default());
        };
        assert_eq!(got, sent, "{:?}", m.kind());
        let wrong = msgs.iter().find(|o| o.kind() != m.kind()).unwrap();
        assert!(publ
            .publish(AnyBatch::new(m.kind(), vec![wrong.clone()]))
            .is_err());
    }
}

macro_rules! conformance {
    ($m:ident, $kind:expr) => {
        mod $m {
            use super::*;
            #[test]
            fn delivery() {
                super::delivery($kind)
            }
            #[test]
            fn order_within_a_key() {
                super::order_within_a_key($kind)
            }
            #[test]
            fn batching() {
                super::batching($kind)
            }
            #[test]
            fn large_frames() {
                super::large_frames($kind)
            }
            #[test]
            fn readiness() {
                super::readiness($kind)
            }
            #[test]
            fn peer_loss() {
                super::peer_loss($kind)
            }
            #[test]
            fn bad_input_is_dropped_and_counted() {
                super::bad_input_is_dropped_and_counted($kind)
            }
            #[test]
            fn every_kind_by_kind() {
                super::every_kind_by_kind($kind)
            }
        }
    };
}

conformance!(in_process, BusKind::InProcess);
conformance!(zenoh, BusKind::Zenoh);
conformance!(iceoryx2, BusKind::Iceoryx2);

/// The reference config file parses and opens a loopback peer that works like the default.
#[test]
fn zenoh_reference_config_file_opens() {
    use auv_bridge::bus::zenoh_bus::{reserve_port, ZenohOptions, ZenohTransport};
    let file = concat!(env!("CARGO_MANIFEST_DIR"), "/../bridge/zenoh.json5");
    let reserved = reserve_port().unwrap();
    let port = reserved.port();
    let a = ZenohOptions {
        config_file: Some(file.into()),
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        ..Default::default()
    };
    let b = ZenohOptions {
        config_file: Some(file.into()),
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..Default::default()
    };
    let sim = unique_sim("cfg");
    let ta: std::sync::Arc<dyn auv_bridge::bus::Transport> =
        std::sync::Arc::new(ZenohTransport::open(&a).unwrap());
    let tb: std::sync::Arc<dyn auv_bridge::bus::Transport> =
        std::sync::Arc::new(ZenohTransport::open(&b).unwrap());
    let (a, b) = (Bus::new(ta, &sim).unwrap(), Bus::new(tb, &sim).unwrap());
    let mut s = b.subscriber::<ActionMsg>().unwrap();
    let _t = b.alive_token("sub").unwrap();
    a.wait_for(&["sub"], false, WAIT).unwrap();
    a.publisher::<ActionMsg>()
        .unwrap()
        .publish(Batch::new(vec![action(3, 1)]))
        .unwrap();
    assert_eq!(
        s.recv_timeout(&b, WAIT).unwrap().unwrap().items[0]
            .stamp
            .tick,
        3
    );
}

/// A reserved port is given to no `bind` to port 0 while it is held, and a Zenoh session still
/// listens on it (both sides set `SO_REUSEADDR`; the reservation never listens).
#[test]
fn a_reserved_port_is_not_handed_out_and_zenoh_listens_on_it() {
    use auv_bridge::bus::zenoh_bus::{reserve_port, ZenohOptions, ZenohTransport};
    let reserved = reserve_port().unwrap();
    let port = reserved.port();
    let others: Vec<std::net::TcpListener> = (0..2000)
        .map(|_| std::net::TcpListener::bind("127.0.0.1:0").unwrap())
        .collect();
    assert!(
        others
            .iter()
            .all(|l| l.local_addr().unwrap().port() != port),
        "port {port} was handed out while reserved"
    );
    drop(others);
    let ta: std::sync::Arc<dyn auv_bridge::bus::Transport> =
        std::sync::Arc::new(ZenohTransport::open(&ZenohOptions::listen_on(port)).unwrap());
    let tb: std::sync::Arc<dyn auv_bridge::bus::Transport> =
        std::sync::Arc::new(ZenohTransport::open(&ZenohOptions::connect_to(port)).unwrap());
    let sim = unique_sim("rsv");
    let (a, b) = (Bus::new(ta, &sim).unwrap(), Bus::new(tb, &sim).unwrap());
    let _t = b.alive_token("b").unwrap();
    a.wait_for(&["b"], false, WAIT).unwrap();
}
