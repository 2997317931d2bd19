//! Three zenoh 1.10.2 sessions and nothing else: a router listening on TLS, and two clients.
//! Client `echo` answers every `q/ping` with a `q/pong`. Client `busy` puts six samples on
//! `q/data/*` and then one `q/ping`, and waits for the `q/pong` before the next round: its one
//! TLS link carries outgoing data while pongs come in. Every put is reliable and blocks on
//! congestion, so none may be lost.
//!
//! A round whose pong does not come within 2 s is a lost message. Over TLS this happens in a
//! fraction of runs (the link's reading and writing tasks poll one rustls session through an
//! `UnsafeCell`, at the same time); over TCP (`--tcp`) it does not.
//!
//!     cargo run --release -- [--tcp] [ROUNDS]    # default 3000 rounds; exit 1 on a loss

use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::{Config, Wait};

fn pki(dir: &std::path::Path) -> [String; 5] {
    use rcgen::{BasicConstraints, CertificateParams, IsCa, Issuer, KeyPair};
    let ca_key = KeyPair::generate().unwrap();
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca_cert = ca.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca, ca_key);
    let write = |name: &str, text: String| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    };
    let ca_path = write("ca.pem", ca_cert.pem());
    let leaf = |name: &str| {
        let key = KeyPair::generate().unwrap();
        let p = CertificateParams::new(vec!["localhost".to_string()]).unwrap();
        let cert = p.signed_by(&key, &issuer).unwrap();
        (
            write(&format!("{name}-cert.pem"), cert.pem()),
            write(&format!("{name}-key.pem"), key.serialize_pem()),
        )
    };
    let (rc, rk) = leaf("router");
    let (cc, ck) = leaf("client");
    [ca_path, rc, rk, cc, ck]
}

fn config(mode: &str, endpoint: &str, tls: Option<&[String; 5]>) -> Config {
    let mut c = Config::default();
    c.insert_json5("mode", &format!("\"{mode}\"")).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let key = if mode == "router" { "listen/endpoints" } else { "connect/endpoints" };
    c.insert_json5(key, &format!("[\"{endpoint}\"]")).unwrap();
    if let Some([ca, rc, rk, cc, ck]) = tls {
        c.insert_json5("transport/link/tls/root_ca_certificate", &format!("\"{ca}\"")).unwrap();
        if mode == "router" {
            c.insert_json5("transport/link/tls/listen_certificate", &format!("\"{rc}\"")).unwrap();
            c.insert_json5("transport/link/tls/listen_private_key", &format!("\"{rk}\"")).unwrap();
        } else {
            c.insert_json5("transport/link/tls/connect_certificate", &format!("\"{cc}\"")).unwrap();
            c.insert_json5("transport/link/tls/connect_private_key", &format!("\"{ck}\"")).unwrap();
        }
        c.insert_json5("transport/link/tls/enable_mtls", "true").unwrap();
    }
    c
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let tcp = args.iter().any(|a| a == "--tcp");
    let rounds: u64 = args.iter().find_map(|a| a.parse().ok()).unwrap_or(3000);
    let dir = std::env::temp_dir().join(format!("zenoh-tls-race-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let tls = pki(&dir);
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let (endpoint, tls) = if tcp {
        (format!("tcp/127.0.0.1:{port}"), None)
    } else {
        (format!("tls/localhost:{port}"), Some(&tls))
    };
    let _router = zenoh::open(config("router", &endpoint, tls)).wait().unwrap();
    let echo = zenoh::open(config("client", &endpoint, tls)).wait().unwrap();
    let busy = zenoh::open(config("client", &endpoint, tls)).wait().unwrap();

    let lockstep = |s: &zenoh::Session, k: &str| {
        s.declare_publisher(k.to_string())
            .congestion_control(CongestionControl::Block)
            .express(true)
            .priority(Priority::RealTime)
            .wait()
            .unwrap()
    };
    let pong = lockstep(&echo, "q/pong");
    let _answer = echo
        .declare_subscriber("q/ping")
        .callback(move |s| pong.put(s.payload().to_bytes().into_owned()).wait().unwrap())
        .wait()
        .unwrap();
    let (tx, rx) = mpsc::channel::<u64>();
    let _pongs = busy
        .declare_subscriber("q/pong")
        .callback(move |s| {
            let b = s.payload().to_bytes();
            let _ = tx.send(u64::from_le_bytes(b[..8].try_into().unwrap()));
        })
        .wait()
        .unwrap();
    let ping = lockstep(&busy, "q/ping");
    let data: Vec<_> = (0..6)
        .map(|i| {
            busy.declare_publisher(format!("q/data/{i}"))
                .congestion_control(CongestionControl::Block)
                .priority(Priority::Data)
                .wait()
                .unwrap()
        })
        .collect();
    let _sink = echo.declare_subscriber("q/data/*").callback(|_| {}).wait().unwrap();
    // Routes up: the first pong.
    let t0 = Instant::now();
    while rx.try_recv().is_err() {
        ping.put(u64::MAX.to_le_bytes().to_vec()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(50));
        assert!(t0.elapsed() < Duration::from_secs(10), "no route in 10 s");
    }
    std::thread::sleep(Duration::from_millis(200));
    while rx.try_recv().is_ok() {}
    let start = Instant::now();
    for round in 0..rounds {
        for d in &data {
            d.put(vec![0u8; 900]).wait().unwrap();
        }
        ping.put(round.to_le_bytes().to_vec()).wait().unwrap();
        loop {
            match rx.recv_timeout(Duration::from_secs(2)) {
                Ok(r) if r == round => break,
                Ok(_) => continue,
                Err(_) => {
                    println!(
                        "{}: round {round} of {rounds}: the pong never came (lost after {:.1} s)",
                        if tcp { "tcp" } else { "tls" },
                        start.elapsed().as_secs_f64()
                    );
                    let _ = std::fs::remove_dir_all(&dir);
                    std::process::exit(1);
                }
            }
        }
    }
    println!(
        "{}: {rounds} rounds, no message lost ({:.1} s)",
        if tcp { "tcp" } else { "tls" },
        start.elapsed().as_secs_f64()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
