//! The router of `bridge/zenoh-router.json5`, with its clients configured from
//! `bridge/zenoh-client.json5`, exactly as shipped but for the certificate paths and the port:
//! - only the agent's actions reach the vehicle side; the master, a sensor driver and a node
//!   whose certificate names no role put actions that nobody receives, and a node without a
//!   role receives nothing either;
//! - only the learner's jobs reach the workers of a distributed run, only the workers'
//!   rollouts reach the learner, and the simulation's roles see no training traffic;
//! - a node without a certificate of the project's CA cannot join at all.
//!
//! Certificates are generated here (rcgen) into a directory the test removes. A denied put
//! fails silently on the sender's side, so every assertion is on what the receivers got, after
//! a permitted message on the same key proved the route was up.

use auv_bridge::bus::zenoh_bus::{ZenohOptions, ZenohTransport};
use auv_bridge::bus::{Payload, Qos, RawSubscriber, Signal, Transport};
use auv_tests::pki::{path, shipped, temp_dir, Pki};
use auv_tests::unique_sim;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The reference router on an ephemeral TLS port, with certificates of `pki`: (router, port).
fn router(pki: &Pki, dir: &Path) -> (auv_bridge::router::Router, u16) {
    auv_tests::pki::reference_router(pki, dir)
}

/// A client of the router at `port` from the reference client config, with the certificate
/// `(cert, key)` and trusting `ca`.
fn client(
    ca: &Path,
    (cert, key): &(PathBuf, PathBuf),
    port: u16,
    dir: &Path,
    name: &str,
) -> Result<ZenohTransport, auv_bridge::bus::BusError> {
    let file = shipped(
        "bridge/zenoh-client.json5",
        &[
            ("/etc/auv/tls/ca.pem", path(ca)),
            ("/etc/auv/tls/agent-key.pem", path(key)),
            ("/etc/auv/tls/agent-cert.pem", path(cert)),
            ("tls/localhost:7447", format!("tls/localhost:{port}")),
        ],
        dir,
        &format!("{name}.json5"),
    );
    ZenohTransport::open(&ZenohOptions {
        config_file: Some(file),
        ..ZenohOptions::default()
    })
}

fn drain(sub: &mut Box<dyn RawSubscriber>, into: &mut Vec<String>) {
    while let Some(p) = sub.try_recv().unwrap() {
        match p {
            Payload::Bytes(b) => into.push(String::from_utf8(b).unwrap()),
            Payload::Value(_) => panic!("Zenoh carries bytes"),
        }
    }
}

/// Rounds of puts once the first allowed ones have arrived: twice the 10 each allowed sender
/// must get through, since under load a put of the first rounds can still miss a route just
/// declared.
const ROUNDS_AFTER_ROUTES: u32 = 20;

#[test]
fn only_the_agent_puts_actions_and_a_node_without_a_role_sees_nothing() {
    let tmp = temp_dir("acl");
    let pki = Pki::new(&tmp.0, "auv");
    let (_router, port) = router(&pki, &tmp.0);
    let sim = unique_sim("acl");
    let action = auv_schemas::keys::key(&sim, auv_schemas::keys::ACTION);
    let frames = auv_schemas::keys::key(&sim, auv_schemas::keys::SONAR);

    let open = |cn: &str| {
        client(&pki.ca(), &pki.issue(cn), port, &tmp.0, cn)
            .unwrap_or_else(|e| panic!("a `{cn}` client with a CA certificate joins: {e}"))
    };
    let vehicle = open("sim");
    let master = open("sim");
    let agent = open("agent");
    let driver = open("sonar-driver");
    let intruder = open("intruder");
    // Listens only: a session's own puts reach its own subscribers without the router.
    let eavesdropper = open("eavesdropper");

    let signal = Arc::new(Signal::default());
    let sub = |t: &ZenohTransport, key: &str| t.subscriber(key, Qos::Lockstep, signal.clone());
    let mut vehicle_actions = sub(&vehicle, &action).unwrap();
    let mut vehicle_frames = sub(&vehicle, &frames).unwrap();
    let mut overheard = sub(&eavesdropper, &action).unwrap();

    let mut senders: Vec<(&str, Box<dyn auv_bridge::bus::RawPublisher>)> = vec![
        ("master", master.publisher(&action, Qos::Lockstep).unwrap()),
        ("driver", driver.publisher(&action, Qos::Lockstep).unwrap()),
        (
            "intruder",
            intruder.publisher(&action, Qos::Lockstep).unwrap(),
        ),
        ("agent", agent.publisher(&action, Qos::Lockstep).unwrap()),
    ];
    let mut frame_pub = driver.publisher(&frames, Qos::Lockstep).unwrap();

    // Every sender puts each round, the denied ones first; once the agent's action and the
    // driver's frame have arrived (the routes are up), `ROUNDS_AFTER_ROUTES` more.
    let (mut got, mut got_frames, mut leaked) = (Vec::new(), Vec::new(), Vec::new());
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut after = None;
    while after.is_none_or(|n| n < ROUNDS_AFTER_ROUTES) {
        assert!(
            Instant::now() < deadline,
            "no action of the agent (or frame of the driver) reached the vehicle in 20 s: \
             actions {got:?}, frames {got_frames:?}"
        );
        for (who, p) in senders.iter_mut() {
            p.put_bytes(who.as_bytes()).unwrap();
        }
        frame_pub.put_bytes(b"frame").unwrap();
        std::thread::sleep(Duration::from_millis(50));
        drain(&mut vehicle_actions, &mut got);
        drain(&mut vehicle_frames, &mut got_frames);
        drain(&mut overheard, &mut leaked);
        if after.is_none() && !got.is_empty() && !got_frames.is_empty() {
            after = Some(0);
        }
        after = after.map(|n| n + 1);
    }
    std::thread::sleep(Duration::from_millis(200));
    drain(&mut vehicle_actions, &mut got);
    drain(&mut overheard, &mut leaked);

    let from = |who: &str| got.iter().filter(|g| *g == who).count();
    assert!(from("agent") >= 10, "the agent's actions arrive: {got:?}");
    for denied in ["master", "driver", "intruder"] {
        assert_eq!(
            from(denied),
            0,
            "the {denied}'s actions are denied: {got:?}"
        );
    }
    assert!(
        got_frames.len() >= 10,
        "the driver's own frames are allowed: {got_frames:?}"
    );
    assert!(
        leaked.is_empty(),
        "a node whose certificate names no role receives nothing: {leaked:?}"
    );
}

/// Distributed training behind the router: only the learner's jobs reach the workers, only
/// the workers' rollouts reach the learner, and the simulation's roles get neither.
#[test]
fn only_the_learner_puts_jobs_and_only_workers_put_rollouts() {
    let tmp = temp_dir("acl-train");
    let pki = Pki::new(&tmp.0, "auv");
    let (_router, port) = router(&pki, &tmp.0);
    let run = unique_sim("acl-train");
    let job = auv_rollout::wire::job_key(&run);
    let rollout = auv_rollout::wire::rollout_key(&run, "w1");
    let open = |cn: &str| {
        client(&pki.ca(), &pki.issue(cn), port, &tmp.0, cn)
            .unwrap_or_else(|e| panic!("a `{cn}` client with a CA certificate joins: {e}"))
    };
    // Senders and receivers are separate sessions: a session's own puts reach its own
    // subscribers without passing the router.
    let (learner, worker, rogue_worker) = (open("learner"), open("worker"), open("worker"));
    let (rogue_learner, sim, agent, sim_listener) =
        (open("learner"), open("sim"), open("agent"), open("sim"));

    let signal = Arc::new(Signal::default());
    let sub = |t: &ZenohTransport, key: &str| t.subscriber(key, Qos::Lockstep, signal.clone());
    let mut worker_jobs = sub(&worker, &job).unwrap();
    let mut learner_rollouts = sub(&learner, &rollout).unwrap();
    let mut sim_jobs = sub(&sim_listener, &job).unwrap();

    let mut job_senders: Vec<(&str, Box<dyn auv_bridge::bus::RawPublisher>)> = vec![
        (
            "rogue-worker",
            rogue_worker.publisher(&job, Qos::Lockstep).unwrap(),
        ),
        ("sim", sim.publisher(&job, Qos::Lockstep).unwrap()),
        ("agent", agent.publisher(&job, Qos::Lockstep).unwrap()),
        ("learner", learner.publisher(&job, Qos::Lockstep).unwrap()),
    ];
    let mut rollout_senders: Vec<(&str, Box<dyn auv_bridge::bus::RawPublisher>)> = vec![
        (
            "learner",
            rogue_learner.publisher(&rollout, Qos::Lockstep).unwrap(),
        ),
        ("sim", sim.publisher(&rollout, Qos::Lockstep).unwrap()),
        (
            "worker",
            rogue_worker.publisher(&rollout, Qos::Lockstep).unwrap(),
        ),
    ];
    let (mut jobs, mut rollouts, mut sim_saw) = (Vec::new(), Vec::new(), Vec::new());
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut after = None;
    while after.is_none_or(|n| n < ROUNDS_AFTER_ROUTES) {
        assert!(
            Instant::now() < deadline,
            "no job of the learner (or rollout of a worker) arrived in 20 s: jobs {jobs:?}, \
             rollouts {rollouts:?}"
        );
        for (who, p) in job_senders.iter_mut().chain(rollout_senders.iter_mut()) {
            p.put_bytes(who.as_bytes()).unwrap();
        }
        std::thread::sleep(Duration::from_millis(50));
        drain(&mut worker_jobs, &mut jobs);
        drain(&mut learner_rollouts, &mut rollouts);
        drain(&mut sim_jobs, &mut sim_saw);
        if after.is_none() && !jobs.is_empty() && !rollouts.is_empty() {
            after = Some(0);
        }
        after = after.map(|n| n + 1);
    }
    std::thread::sleep(Duration::from_millis(200));
    drain(&mut worker_jobs, &mut jobs);
    drain(&mut learner_rollouts, &mut rollouts);
    drain(&mut sim_jobs, &mut sim_saw);
    let count = |v: &[String], who: &str| v.iter().filter(|g| *g == who).count();
    assert!(
        count(&jobs, "learner") >= 10,
        "the learner's jobs arrive: {jobs:?}"
    );
    for denied in ["rogue-worker", "sim", "agent"] {
        assert_eq!(
            count(&jobs, denied),
            0,
            "jobs from {denied} are denied: {jobs:?}"
        );
    }
    assert!(
        count(&rollouts, "worker") >= 10,
        "workers' rollouts arrive: {rollouts:?}"
    );
    for denied in ["learner", "sim"] {
        assert_eq!(
            count(&rollouts, denied),
            0,
            "rollouts from {denied} are denied: {rollouts:?}"
        );
    }
    assert!(
        sim_saw.is_empty(),
        "the sim sees no training traffic: {sim_saw:?}"
    );
}

#[test]
fn a_node_without_a_certificate_of_the_ca_cannot_join() {
    // RUST_LOG=zenoh_link_tls=debug shows the handshakes.
    zenoh::init_log_from_env_or("error");
    let tmp = temp_dir("mtls");
    let pki = Pki::new(&tmp.0, "auv");
    let stranger_ca = Pki::new(&tmp.0, "stranger");
    let (_router, port) = router(&pki, &tmp.0);

    // The positive control: a certificate of the project's CA joins.
    client(&pki.ca(), &pki.issue("agent"), port, &tmp.0, "agent")
        .expect("an agent with a certificate of the CA joins");

    // The right role name, signed by another CA: refused, though it trusts the router.
    let forged = stranger_ca.issue("agent");
    let refused = client(&pki.ca(), &forged, port, &tmp.0, "forged");
    assert!(
        refused.is_err(),
        "a certificate of another CA is refused by the router"
    );

    // Plain TCP to the TLS port: no session either.
    let plain = ZenohTransport::open(&ZenohOptions {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        config_file: Some(shipped(
            "bridge/zenoh-client.json5",
            &[("tls/localhost:7447", format!("tcp/127.0.0.1:{port}"))],
            &tmp.0,
            "plain.json5",
        )),
        ..ZenohOptions::default()
    });
    assert!(plain.is_err(), "a plain TCP client cannot open a session");
}

/// The roles of the reference router, and a certificate that names none.
const ROLES: [&str; 8] = [
    "sim",
    "agent",
    "sonar-driver",
    "vehicle-driver",
    "learner",
    "worker",
    "observer",
    "intruder",
];

/// Who may put on each channel of the simulation (`auv/<sim>/<channel>`), written out from
/// the roles' descriptions, not from the router's file.
fn sim_writers(channel: &str) -> &'static [&'static str] {
    match channel {
        "action" => &["agent"],
        "vehicle/pose" => &["sim", "vehicle-driver"],
        "sonar/frame" => &["sim", "sonar-driver"],
        _ => &["sim"],
    }
}

const SIM_CHANNELS: [&str; 13] = [
    "control",
    "action",
    "action/lockstep",
    "world",
    "vehicle/pose",
    "obstacles/truth",
    "sonar/frame",
    "tracker/tracks",
    "cpm/ratings",
    "reward",
    "obs",
    "sonar/frame/lockstep",
    "vehicle/pose/lockstep",
];

/// Training keys under `auv/<run>/`, and who may put on each.
const TRAIN_CHANNELS: [(&str, &[&str]); 3] = [
    ("train/job", &["learner"]),
    ("train/status", &["learner"]),
    ("train/rollout/w1", &["worker"]),
];

/// What one receiving session saw: (key expression of the sample, payload).
type Seen = Arc<std::sync::Mutex<Vec<(String, String)>>>;

fn watch(session: &zenoh::Session, key: &str, seen: &Seen) -> zenoh::pubsub::Subscriber<()> {
    use zenoh::Wait;
    let s = seen.clone();
    session
        .declare_subscriber(key.to_string())
        .callback(move |sample| {
            let payload = String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned();
            s.lock()
                .unwrap()
                .push((sample.key_expr().as_str().to_string(), payload));
        })
        .wait()
        .unwrap()
}

/// Every role puts on every key of the simulation and of training, literally and on the
/// wildcards `auv/<sim>/*`, `auv/**`, `auv/<sim>/act$*`, `auv/*/action/**`,
/// `auv/<run>/train/*`, `auv/<run>/train/**` and `auv/<run>/train/rollout/*`; an observer
/// (a separate session) subscribes to each key. Exactly the allowed literal puts arrive, and
/// no wildcard put of any role does (the worker's own `train/rollout/*` aside: its rule
/// covers it, and the learner drops it by its key, see
/// `a_subscriber_takes_only_samples_put_on_its_own_key`).
#[test]
fn each_role_writes_exactly_its_keys_and_no_wildcard_gets_past_the_router() {
    use zenoh::Wait;
    let tmp = temp_dir("acl-matrix");
    let pki = Pki::new(&tmp.0, "auv");
    let (_router, port) = router(&pki, &tmp.0);
    let sim = unique_sim("acl-m");
    let run = unique_sim("acl-r");
    let open = |cn: &str| {
        client(&pki.ca(), &pki.issue(cn), port, &tmp.0, cn)
            .unwrap_or_else(|e| panic!("a `{cn}` client with a CA certificate joins: {e}"))
    };
    let writers: Vec<(&str, ZenohTransport)> = ROLES.iter().map(|r| (*r, open(r))).collect();
    let observer = open("observer");
    let seen: Seen = Arc::default();
    let mut subs = Vec::new();
    let mut literal: Vec<(String, Vec<&str>)> = Vec::new();
    for c in SIM_CHANNELS {
        literal.push((format!("auv/{sim}/{c}"), sim_writers(c).to_vec()));
    }
    for (c, w) in TRAIN_CHANNELS {
        literal.push((format!("auv/{run}/{c}"), w.to_vec()));
    }
    for (k, _) in &literal {
        subs.push(watch(observer.session(), k, &seen));
    }
    let wildcards = [
        format!("auv/{sim}/*"),
        "auv/**".to_string(),
        format!("auv/{sim}/act$*"),
        "auv/*/action/**".to_string(),
        format!("auv/{sim}/sonar/**"),
        format!("auv/{run}/train/*"),
        format!("auv/{run}/train/**"),
        format!("auv/{run}/train/rollout/*"),
    ];

    let deadline = Instant::now() + Duration::from_secs(30);
    let mut after = None;
    let allowed_arrived = |seen: &[(String, String)]| {
        literal.iter().all(|(k, who)| {
            who.iter()
                .all(|w| seen.iter().any(|(e, p)| e == k && p == &format!("{w} {k}")))
        })
    };
    while after.is_none_or(|n| n < ROUNDS_AFTER_ROUTES) {
        assert!(
            Instant::now() < deadline,
            "not every allowed put arrived in 30 s: {:?}",
            seen.lock().unwrap()
        );
        for (who, t) in &writers {
            for (k, _) in &literal {
                t.session()
                    .put(k.clone(), format!("{who} {k}"))
                    .wait()
                    .unwrap();
            }
            for w in &wildcards {
                t.session()
                    .put(w.clone(), format!("{who} {w}"))
                    .wait()
                    .unwrap();
            }
        }
        std::thread::sleep(Duration::from_millis(50));
        if after.is_none() && allowed_arrived(&seen.lock().unwrap()) {
            after = Some(0);
        }
        after = after.map(|n| n + 1);
    }
    std::thread::sleep(Duration::from_millis(300));
    let seen = seen.lock().unwrap().clone();
    let mut wrong = Vec::new();
    for (expr, payload) in &seen {
        let (who, put_on) = payload.split_once(' ').unwrap();
        assert_eq!(put_on, expr, "a sample arrives on the key it was put on");
        let allowed = literal.iter().any(|(k, w)| k == expr && w.contains(&who))
            || (who == "worker" && *expr == format!("auv/{run}/train/rollout/*"));
        if !allowed {
            wrong.push(format!("{who} -> {expr}"));
        }
    }
    wrong.sort();
    wrong.dedup();
    assert!(
        wrong.is_empty(),
        "denied puts reached the observer: {wrong:?}"
    );
    for (k, who) in &literal {
        for w in who {
            let n = seen
                .iter()
                .filter(|(e, p)| e == k && p == &format!("{w} {k}"))
                .count();
            assert!(n >= 10, "{w}'s puts on {k} arrive: {n}");
        }
    }
}

/// Each role declares the liveliness tokens of every role (literal keys, and `**` under each
/// presence prefix); an observer sees exactly those of the role that owns the name: the
/// master's and the plugins' from `sim`, the agent's from `agent`, a driver's from its role,
/// a worker's from `worker`.
#[test]
fn each_role_declares_only_its_own_liveliness_tokens() {
    use zenoh::Wait;
    let tmp = temp_dir("acl-tokens");
    let pki = Pki::new(&tmp.0, "auv");
    let (_router, port) = router(&pki, &tmp.0);
    let sim = unique_sim("acl-t");
    let run = unique_sim("acl-tr");
    let open = |cn: &str| {
        client(&pki.ca(), &pki.issue(cn), port, &tmp.0, cn)
            .unwrap_or_else(|e| panic!("a `{cn}` client with a CA certificate joins: {e}"))
    };
    let observer = open("observer");
    let seen: Arc<std::sync::Mutex<std::collections::BTreeSet<String>>> = Arc::default();
    let mut watches = Vec::new();
    for prefix in [
        format!("auv/{sim}/@alive/**"),
        format!("auv/{sim}/@ready/**"),
        format!("auv/{sim}/@seen/**"),
        format!("auv/{run}/train/@alive/**"),
    ] {
        let s = seen.clone();
        watches.push(
            observer
                .session()
                .liveliness()
                .declare_subscriber(prefix)
                .history(true)
                .callback(move |sample| {
                    if sample.kind() == zenoh::sample::SampleKind::Put {
                        s.lock()
                            .unwrap()
                            .insert(sample.key_expr().as_str().to_string());
                    }
                })
                .wait()
                .unwrap(),
        );
    }
    // (token key with `{role}` for the declaring role, the role that owns it).
    let names: Vec<(String, &str)> = vec![
        (format!("auv/{sim}/@alive/master/{{role}}"), "sim"),
        (format!("auv/{sim}/@alive/vehicle/{{role}}"), "sim"),
        (format!("auv/{sim}/@alive/sonar/{{role}}"), "sim"),
        (format!("auv/{sim}/@ready/cpm/{{role}}"), "sim"),
        (format!("auv/{sim}/@seen/master/vehicle/{{role}}"), "sim"),
        (format!("auv/{sim}/@alive/agent/{{role}}"), "agent"),
        (format!("auv/{sim}/@ready/agent/{{role}}"), "agent"),
        (
            format!("auv/{sim}/@alive/sonar-driver/{{role}}"),
            "sonar-driver",
        ),
        (
            format!("auv/{sim}/@alive/vehicle-driver/{{role}}"),
            "vehicle-driver",
        ),
        (
            format!("auv/{run}/train/@alive/worker/{{role}}/4"),
            "worker",
        ),
    ];
    let wild = [
        format!("auv/{sim}/@alive/**"),
        format!("auv/{sim}/@ready/**"),
        format!("auv/{run}/train/@alive/**"),
    ];
    let mut tokens = Vec::new();
    let sessions: Vec<(&str, ZenohTransport)> = ROLES.iter().map(|r| (*r, open(r))).collect();
    for (role, t) in &sessions {
        for (k, _) in &names {
            tokens.push(
                t.session()
                    .liveliness()
                    .declare_token(k.replace("{role}", role))
                    .wait()
                    .unwrap(),
            );
        }
        for w in &wild {
            tokens.push(
                t.session()
                    .liveliness()
                    .declare_token(w.clone())
                    .wait()
                    .unwrap(),
            );
        }
    }
    let expected: std::collections::BTreeSet<String> = names
        .iter()
        .map(|(k, owner)| k.replace("{role}", owner))
        .collect();
    let deadline = Instant::now() + Duration::from_secs(20);
    while !expected.is_subset(&seen.lock().unwrap()) {
        assert!(
            Instant::now() < deadline,
            "the owners' tokens did not arrive: {:?}",
            seen.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // Tokens travel in declaration order per link: once the last role's are in, a late
    // denied one would have come too; wait a little more all the same.
    std::thread::sleep(Duration::from_millis(1000));
    let got = seen.lock().unwrap().clone();
    assert_eq!(
        got, expected,
        "only each name's own role declares its tokens; no wildcard token passes"
    );
}

/// Defence in depth, without a router: a put on a wildcard that matches a subscription (a
/// peer-to-peer set-up has no access control) reaches neither the typed subscriber of the
/// bus, which counts it as `wrong_key`, nor the learner's rollout pool.
#[test]
fn a_subscriber_takes_only_samples_put_on_its_own_key() {
    use auv_bridge::bus::Bus;
    use auv_schemas::{ActionMsg, Batch, Stamp};
    let sim = unique_sim("own-key");
    let mut h = auv_tests::handles(auv_bridge::bus::BusKind::Zenoh, &sim, 2);
    let (sender, receiver): (Bus, Bus) = (h.remove(0), h.remove(0));
    let mut actions = receiver.subscriber::<ActionMsg>().unwrap();
    let batch = |action| {
        auv_schemas::encode(&Batch::new(vec![ActionMsg {
            stamp: Stamp::new(0, 0, 1),
            action,
        }]))
    };
    // Valid batches both: only the key tells them apart.
    let (good, forged) = (batch(2), batch(3));
    let mut literal = sender.raw_publisher("action").unwrap();
    let wild: Vec<Box<dyn auv_bridge::bus::RawPublisher>> = [
        format!("auv/{sim}/*"),
        "auv/**".into(),
        format!("auv/{sim}/act$*"),
        "auv/*/action".into(),
    ]
    .iter()
    .map(|k| {
        sender
            .transport()
            .publisher(k, Qos::Lockstep)
            .unwrap_or_else(|e| panic!("publisher on {k}: {e}"))
    })
    .collect();
    let mut wild = wild;
    // Until ten literal puts were taken and forty wildcard puts refused: each wildcard
    // publisher's route comes up in its own time.
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut good_in = 0;
    while good_in < 10 || actions.drops().wrong_key < 40 {
        assert!(
            Instant::now() < deadline,
            "in 20 s: {good_in} literal puts taken, drops {:?}",
            actions.drops()
        );
        for w in wild.iter_mut() {
            w.put_bytes(&forged).unwrap();
        }
        literal.put_bytes(&good).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        while let Some(b) = actions.try_recv().unwrap() {
            assert_eq!(b.items[0].action, 2, "a wildcard put is never taken");
            good_in += 1;
        }
    }
    let d = actions.drops();
    assert_eq!(d.total(), d.wrong_key, "nothing else was dropped: {d:?}");
}
