//! Bad input on every key of a running co-simulation: truncated and garbage CBOR, a wrong
//! schema version, NaN and out-of-range fields, stamps of the wrong tick or episode, duplicates
//! (over iceoryx2 in the compact layout too).
//! Over Zenoh also valid messages of the coming tick put on the wildcards `auv/<sim>/*` and
//! `auv/<sim>/**`, which match every subscription of the simulation: receivers take only
//! samples put on their own key, so these are counted as `wrong_key`.
//! Each is dropped and counted, nothing panics, and the trajectory stays bit-identical.

use auv_bridge::bus::zenoh_bus::{ZenohOptions, ZenohTransport};
use auv_bridge::bus::{Bus, BusKind, DropCounts, RawPublisher, Transport};
use auv_bridge::cosim::{Cosim, CosimOptions};
use auv_bridge::eval::{Policy, ScriptedPolicy};
use auv_bridge::{InProcessEnv, SimConfig, Tick, VecEnv};
use auv_plugins::policy::ScriptedKind;
use auv_plugins::scene::Scene;
use auv_schemas::{
    encode, encode_compact, keys, ActionMsg, Batch, Control, ControlKind, Message, Stamp,
};
use auv_tests::unique_sim;
use std::sync::Arc;

fn versioned<T: Message>(item: T, v: u16, compact: bool) -> Vec<u8> {
    let mut b = Batch::new(vec![item]);
    b.v = v;
    if compact {
        encode_compact(&b)
    } else {
        encode(&b)
    }
}

/// Every kind of bad payload for one channel, built from a real message of the last tick: in
/// CBOR, and with `compact` also in the compact layout of the iceoryx2 fast path.
fn bad_payloads<T: Message>(
    last: T,
    mut nan: impl FnMut(&mut T),
    mut restamp: impl FnMut(&mut T, Stamp),
    compact: bool,
) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    for c in [false].into_iter().chain(compact.then_some(true)) {
        let good = versioned(last.clone(), auv_schemas::SCHEMA_VERSION, c);
        out.extend([
            good[..good.len() / 2].to_vec(),
            vec![0xde, 0xad, 0xbe, 0xef, 0xff],
            versioned(last.clone(), 42, c),
        ]);
        let mut n = last.clone();
        nan(&mut n);
        out.push(versioned(n, auv_schemas::SCHEMA_VERSION, c));
        let mut w = last.clone();
        restamp(&mut w, Stamp::new(0, 999, 12345));
        out.push(versioned(w, auv_schemas::SCHEMA_VERSION, c));
        out.push(good); // a duplicate of a tick already done
    }
    out
}

fn inject(
    pubs: &mut [(&'static str, Box<dyn RawPublisher>)],
    tick: &Tick,
    prev_action: ActionMsg,
    compact: bool,
) {
    for (ch, p) in pubs.iter_mut() {
        let payloads = match *ch {
            keys::POSE => bad_payloads(
                *tick.pose(),
                |m| m.position[1] = f64::NAN,
                |m, s| m.stamp = s,
                compact,
            ),
            keys::TRUTH => bad_payloads(
                tick.truth().unwrap().clone(),
                |m| m.obstacles[0].center[0] = f64::NAN,
                |m, s| m.stamp = s,
                compact,
            ),
            keys::SONAR => bad_payloads(
                tick.frame().unwrap().clone(),
                |m| m.origin[2] = f64::INFINITY,
                |m, s| m.stamp = s,
                compact,
            ),
            keys::CPM => bad_payloads(
                tick.ratings().unwrap().clone(),
                |m| m.action_g = Some([f64::NAN; 6]),
                |m, s| m.stamp = s,
                compact,
            ),
            keys::REWARD => match tick.reward() {
                Some(r) => bad_payloads(*r, |m| m.total = f64::NAN, |m, s| m.stamp = s, compact),
                None => continue,
            },
            keys::OBS => bad_payloads(
                tick.obs().clone(),
                |m| m.values[0] = f32::NAN,
                |m, s| m.stamp = s,
                compact,
            ),
            keys::ACTION => {
                bad_payloads(prev_action, |m| m.action = 17, |m, s| m.stamp = s, compact)
            }
            keys::CONTROL => bad_payloads(
                Control {
                    stamp: tick.pose().stamp,
                    kind: if tick.pose().stamp.tick == 0 {
                        ControlKind::Reset
                    } else {
                        ControlKind::Step
                    },
                    seed: 0,
                },
                |m| m.stamp.tick = u32::MAX, // a step far ahead: out of sequence
                |m, s| m.stamp = s,
                compact,
            ),
            _ => continue,
        };
        for b in payloads {
            p.put_bytes(&b).unwrap();
        }
    }
}

fn every_key(kind: BusKind) {
    let mut cfg = SimConfig::new(Scene::load("multi-dynamic").unwrap());
    cfg.cpm.action_conditioned = true;
    let sim = unique_sim("bad");
    let mut cosim = Cosim::start(&cfg, CosimOptions::new(kind, &sim, 1)).unwrap();
    let injector: Arc<dyn Transport> = match kind {
        BusKind::Zenoh => Arc::new(
            ZenohTransport::open(&ZenohOptions {
                connect: cosim.mesh.clone(),
                no_gossip: true,
                ..Default::default()
            })
            .unwrap(),
        ),
        // The in-process hub is private to the co-simulation: reuse the master's transport.
        _ => cosim.env.bus().transport().clone(),
    };
    let ibus = Bus::new(injector, &sim).unwrap();
    let mut pubs: Vec<(&'static str, Box<dyn RawPublisher>)> = keys::CHANNELS
        .iter()
        .map(|c| (*c, ibus.raw_publisher(c).unwrap()))
        .collect();
    let mut wildcards: Vec<Box<dyn RawPublisher>> = match kind {
        BusKind::Zenoh => [format!("auv/{sim}/*"), format!("auv/{sim}/**")]
            .iter()
            .map(|k| {
                ibus.transport()
                    .publisher(k, auv_bridge::bus::Qos::Lockstep)
                    .unwrap()
            })
            .collect(),
        _ => Vec::new(),
    };
    let mut reference = InProcessEnv::new(cfg.clone(), 1);
    let mut pa = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &cfg, 1).unwrap();
    let mut pb = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &cfg, 1).unwrap();
    reference.reset(&[21]).unwrap();
    cosim.env.reset(&[21]).unwrap();
    pa.begin(0, 21);
    pb.begin(0, 21);
    let (mut a, mut b) = ([0u8], [0u8]);
    let mut prev = ActionMsg {
        stamp: Stamp::new(0, 0, 0),
        action: 0,
    };
    for t in 0..150 {
        inject(
            &mut pubs,
            cosim.env.last_tick(0).unwrap(),
            prev,
            kind == BusKind::Iceoryx2,
        );
        // An action for the coming tick, valid in every way but its key.
        let s = cosim.env.last_tick(0).unwrap().pose().stamp;
        let forged = encode(&Batch::new(vec![ActionMsg {
            stamp: Stamp::new(s.env, s.episode, s.tick + 1),
            action: 5,
        }]));
        for w in wildcards.iter_mut() {
            w.put_bytes(&forged).unwrap();
        }
        pa.act(reference.batch(), &mut a);
        pb.act(cosim.env.batch(), &mut b);
        reference.step(&a).unwrap();
        cosim.env.step(&b).unwrap();
        assert_eq!(reference.last_tick(0), cosim.env.last_tick(0), "tick {t}");
        prev = ActionMsg {
            stamp: cosim.env.last_tick(0).unwrap().pose().stamp,
            action: b[0],
        };
        if reference.batch().done(0) {
            break;
        }
    }
    let mut total = cosim.env.drops();
    eprintln!("{} master dropped {:?}", kind.name(), total);
    for (k, r) in cosim.stop_threads() {
        let r = r.expect("peer ran to the end without error or panic");
        eprintln!(
            "{} peer {} dropped {:?}, rejected {} controls",
            kind.name(),
            k.name(),
            r.drops,
            r.bad_control
        );
        total.add(&r.drops);
    }
    let DropCounts {
        truncated,
        malformed,
        wrong_version,
        non_finite,
        out_of_range,
        wrong_stamp,
        duplicate,
        wrong_key,
    } = total;
    assert_eq!(
        wrong_key > 0,
        kind == BusKind::Zenoh,
        "the wildcard puts (Zenoh only) are counted as wrong_key: {total:?}"
    );
    for (what, n) in [
        ("truncated or garbage", truncated + malformed),
        ("wrong version", wrong_version),
        ("non-finite", non_finite),
        ("out of range", out_of_range),
        ("wrong stamp", wrong_stamp),
        ("duplicate", duplicate),
    ] {
        assert!(n > 0, "no {what} input was counted: {total:?}");
    }
}

#[test]
fn in_process() {
    every_key(BusKind::InProcess);
}
#[test]
fn zenoh() {
    every_key(BusKind::Zenoh);
}
#[test]
fn iceoryx2() {
    every_key(BusKind::Iceoryx2);
}
