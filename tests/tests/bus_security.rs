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

use auv_bridge::bus::zenoh_bus::{reserve_port, ZenohOptions, ZenohTransport};
use auv_bridge::bus::{Payload, Qos, RawSubscriber, Signal, Transport};
use auv_bridge::router::{Router, RouterArgs};
use auv_tests::pki::{path, shipped, temp_dir, Pki};
use auv_tests::unique_sim;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The reference router on an ephemeral TLS port, with certificates of `pki`: (router, port).
fn router(pki: &Pki, dir: &Path) -> (Router, u16) {
    let (cert, key) = pki.issue("router");
    let file = shipped(
        "bridge/zenoh-router.json5",
        &[
            ("/etc/auv/tls/ca.pem", path(&pki.ca())),
            ("/etc/auv/tls/router-key.pem", path(&key)),
            ("/etc/auv/tls/router-cert.pem", path(&cert)),
        ],
        dir,
        "router.json5",
    );
    // Held until the router listens (see `PortReservation`).
    let port = reserve_port().unwrap();
    let args = RouterArgs {
        zenoh_config: Some(file),
        listen: vec![format!("tls/localhost:{}", port.port())],
        connect: vec![],
    };
    let router = Router::open_config(args.config().unwrap()).expect("the reference router opens");
    (router, port.port())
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
