//! The router of `bridge/zenoh-router.json5`, with its clients configured from
//! `bridge/zenoh-client.json5`, exactly as shipped but for the certificate paths and the port:
//! - only the agent's actions reach the vehicle side; the master, a sensor driver and a node
//!   whose certificate names no role put actions that nobody receives, and a node without a
//!   role receives nothing either;
//! - a node without a certificate of the project's CA cannot join at all.
//!
//! Certificates are generated here (rcgen) into a directory the test removes. A denied put
//! fails silently on the sender's side, so every assertion is on what the receivers got, after
//! a permitted message on the same key proved the route was up.

use auv_bridge::bus::zenoh_bus::{reserve_port, ZenohOptions, ZenohTransport};
use auv_bridge::bus::{Payload, Qos, RawSubscriber, Signal, Transport};
use auv_bridge::router::{Router, RouterArgs};
use auv_tests::unique_sim;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

const REPO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

/// A certificate authority and the certificates it signed, as PEM files in a directory of
/// their own (removed on drop).
struct Pki {
    dir: PathBuf,
    issuer: Issuer<'static, KeyPair>,
    name: String,
}

impl Pki {
    fn new(dir: &Path, name: &str) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let key = KeyPair::generate().unwrap();
        let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
        p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        p.distinguished_name
            .push(DnType::CommonName, format!("{name} CA"));
        p.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        let cert = p.self_signed(&key).unwrap();
        std::fs::write(dir.join(format!("{name}-ca.pem")), cert.pem()).unwrap();
        Self {
            dir: dir.to_path_buf(),
            issuer: Issuer::new(p, key),
            name: name.into(),
        }
    }

    fn ca(&self) -> PathBuf {
        self.dir.join(format!("{}-ca.pem", self.name))
    }

    /// A certificate for host `localhost` with common name `cn`: (certificate, key).
    fn issue(&self, cn: &str) -> (PathBuf, PathBuf) {
        let key = KeyPair::generate().unwrap();
        let mut p = CertificateParams::new(vec!["localhost".to_string()]).unwrap();
        p.distinguished_name.push(DnType::CommonName, cn);
        p.use_authority_key_identifier_extension = true;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        let cert = p.signed_by(&key, &self.issuer).unwrap();
        let c = self.dir.join(format!("{}-{cn}-cert.pem", self.name));
        let k = self.dir.join(format!("{}-{cn}-key.pem", self.name));
        std::fs::write(&c, cert.pem()).unwrap();
        std::fs::write(&k, key.serialize_pem()).unwrap();
        (c, k)
    }
}

struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn temp_dir(tag: &str) -> TempDir {
    let d = std::env::temp_dir().join(unique_sim(tag));
    std::fs::create_dir_all(&d).unwrap();
    TempDir(d)
}

/// A shipped config with `(from, to)` replaced, written into `dir` as `name`.
fn shipped(file: &str, subst: &[(&str, String)], dir: &Path, name: &str) -> PathBuf {
    let mut text = std::fs::read_to_string(Path::new(REPO).join(file)).unwrap();
    for (from, to) in subst {
        assert!(text.contains(from), "{file} no longer contains {from}");
        text = text.replace(from, to);
    }
    let out = dir.join(name);
    std::fs::write(&out, text).unwrap();
    out
}

fn path(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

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
    let router = Router::open(args.config().unwrap()).expect("the reference router opens");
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
    // driver's frame have arrived (the routes are up), ten more rounds.
    let (mut got, mut got_frames, mut leaked) = (Vec::new(), Vec::new(), Vec::new());
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut after = None;
    while after.is_none_or(|n| n < 10) {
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
