//! Record/replay contracts (MCAP): two recordings of the same seeded run are identical, and
//! replaying a recording's sonar frames into CPM, reward and the agent (the sonar emulator
//! removed) reproduces the recorded actions exactly.

use auv_bridge::bus::BusKind;
use auv_bridge::cosim::{Cosim, CosimOptions};
use auv_bridge::eval::ScriptedPolicy;
use auv_bridge::master::record_episode_on;
use auv_bridge::record::{read, replay_sonar, Recorder};
use auv_bridge::SimConfig;
use auv_plugins::policy::ScriptedKind;
use auv_plugins::scene::Scene;
use auv_schemas::keys;
use auv_tests::unique_sim;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// With `tracker`, a noisy sonar and the alpha-beta tracker: a graph of seven nodes.
fn config(tracker: bool) -> SimConfig {
    let mut c = SimConfig::new(Scene::load("random").unwrap());
    c.cpm.action_conditioned = true;
    if tracker {
        c.sonar = auv_plugins::sonar::SonarConfig::realistic();
        c.cpm.tracker = auv_plugins::cpm::Tracker::FILTERED;
    }
    c
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(unique_sim("rec"));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn record(
    kind: BusKind,
    path: &PathBuf,
    seed: u64,
    external: bool,
    tracker: bool,
) -> (u32, Option<u64>) {
    let cfg = config(tracker);
    let sim = unique_sim("rec");
    let mut o = CosimOptions::new(kind, &sim, 1);
    if external {
        o.external_sonar = Some(Duration::from_secs(2));
    }
    let mut cosim = Cosim::start(&cfg, o).unwrap();
    let mut replayer = None;
    if external {
        let rec = read(&tmp_source()).unwrap();
        let bus = cosim.env.bus().fork();
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let h = std::thread::spawn(move || replay_sonar(&bus, &rec, &s).unwrap());
        cosim
            .env
            .bus()
            .wait_for(&["sonar-driver"], false, Duration::from_secs(10))
            .unwrap();
        replayer = Some((stop, h));
    }
    cosim
        .env
        .set_recorder(Recorder::create(path, "rec").unwrap());
    let mut policy = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &cfg, 1).unwrap();
    let ep = record_episode_on(&mut cosim.env, seed, &mut policy, false).unwrap();
    let n = cosim.env.take_recorder().unwrap().finish().unwrap();
    let sent = replayer.map(|(stop, h)| {
        stop.store(true, Ordering::Relaxed);
        h.join().unwrap()
    });
    eprintln!(
        "{}: recorded {n} batches of a {} episode of {} steps to {}",
        kind.name(),
        ep.outcome.as_str(),
        ep.steps,
        path.display()
    );
    (ep.steps, sent)
}

thread_local! {
    static SOURCE: std::cell::RefCell<PathBuf> = std::cell::RefCell::new(PathBuf::new());
}

fn tmp_source() -> PathBuf {
    SOURCE.with(|s| s.borrow().clone())
}

fn actions(path: &PathBuf) -> Vec<Vec<u8>> {
    read(path)
        .unwrap()
        .into_iter()
        .filter(|r| r.channel == keys::ACTION)
        .map(|r| r.cbor)
        .collect()
}

fn contracts(kind: BusKind, tracker: bool) {
    let (a, b) = (tmp("a.mcap"), tmp("b.mcap"));
    let (steps, _) = record(kind, &a, 8, false, tracker);
    record(kind, &b, 8, false, tracker);
    let (ba, bb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert!(
        ba == bb,
        "two recordings of the same seeded run differ ({} vs {} bytes)",
        ba.len(),
        bb.len()
    );
    let msgs = read(&a).unwrap();
    // Control, action and one batch per node of the graph.
    let per_tick = if tracker { 9 } else { 8 };
    assert_eq!(
        msgs.len() as u32,
        per_tick * (steps + 1),
        "{per_tick} batches per tick"
    );
    let tracks = msgs.iter().filter(|r| r.channel == keys::TRACKS).count() as u32;
    assert_eq!(tracks, if tracker { steps + 1 } else { 0 });

    // Sonar frames from the recording, CPM + reward + agent live: the same actions.
    SOURCE.with(|s| *s.borrow_mut() = a.clone());
    let c = tmp("c.mcap");
    let (steps_c, sent) = record(kind, &c, 8, true, tracker);
    assert_eq!(steps_c, steps);
    assert_eq!(sent, Some(steps as u64 + 1), "one replayed frame per tick");
    let (want, got) = (actions(&a), actions(&c));
    assert!(want.len() > 10);
    assert_eq!(want, got, "replayed sonar frames gave other actions");
    // Kept when an assertion above fails, for a look.
    for f in [a, b, c] {
        if let Some(dir) = f.parent() {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
}

#[test]
fn in_process() {
    contracts(BusKind::InProcess, false);
}

#[test]
fn zenoh() {
    contracts(BusKind::Zenoh, false);
}

/// The tracker is recorded like every node, and replayed sonar frames feed it.
#[test]
fn zenoh_with_the_tracker() {
    contracts(BusKind::Zenoh, true);
}

#[test]
fn iceoryx2_with_the_tracker() {
    contracts(BusKind::Iceoryx2, true);
}
