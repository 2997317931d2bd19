//! Certificates for the TLS tests (generated with rcgen at test time) and the shipped Zenoh
//! configs with their example paths replaced.

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use std::path::{Path, PathBuf};

/// The repository root.
pub const REPO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

/// A certificate authority and the certificates it signed, as PEM files in one directory.
pub struct Pki {
    dir: PathBuf,
    issuer: Issuer<'static, KeyPair>,
    name: String,
}

impl Pki {
    /// A new CA named `name`, its certificate written into `dir`.
    pub fn new(dir: &Path, name: &str) -> Self {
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

    /// The CA's certificate.
    pub fn ca(&self) -> PathBuf {
        self.dir.join(format!("{}-ca.pem", self.name))
    }

    /// A certificate for host `localhost` with common name `cn`: (certificate, key).
    pub fn issue(&self, cn: &str) -> (PathBuf, PathBuf) {
        self.issue_for(cn, &["localhost"])
    }

    /// A certificate with common name `cn` naming `hosts` (DNS names or IP addresses).
    pub fn issue_for(&self, cn: &str, hosts: &[&str]) -> (PathBuf, PathBuf) {
        let key = KeyPair::generate().unwrap();
        let names: Vec<String> = hosts.iter().map(|h| h.to_string()).collect();
        let mut p = CertificateParams::new(names).unwrap();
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

/// A directory removed on drop.
pub struct TempDir(pub PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A fresh directory under the system's temporary directory.
pub fn temp_dir(tag: &str) -> TempDir {
    let d = std::env::temp_dir().join(crate::unique_sim(tag));
    std::fs::create_dir_all(&d).unwrap();
    TempDir(d)
}

/// A shipped config with `(from, to)` replaced, written into `dir` as `name`.
pub fn shipped(file: &str, subst: &[(&str, String)], dir: &Path, name: &str) -> PathBuf {
    let mut text = std::fs::read_to_string(Path::new(REPO).join(file)).unwrap();
    for (from, to) in subst {
        assert!(text.contains(from), "{file} no longer contains {from}");
        text = text.replace(from, to);
    }
    let out = dir.join(name);
    std::fs::write(&out, text).unwrap();
    out
}

pub fn path(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

/// The shipped `bridge/zenoh-client.json5` for a node whose certificate (from `pki`) names
/// role `cn`, connecting to the router at `endpoint` (`tls/HOST:PORT`); the file's path.
pub fn client_config_at(pki: &Pki, cn: &str, endpoint: &str, dir: &Path, name: &str) -> PathBuf {
    let (cert, key) = pki.issue(cn);
    shipped(
        "bridge/zenoh-client.json5",
        &[
            ("/etc/auv/tls/ca.pem", path(&pki.ca())),
            ("/etc/auv/tls/agent-key.pem", path(&key)),
            ("/etc/auv/tls/agent-cert.pem", path(&cert)),
            ("tls/localhost:7447", endpoint.to_string()),
        ],
        dir,
        &format!("{name}.json5"),
    )
}

/// The shipped `bridge/zenoh-router.json5` with a router certificate of `pki` naming `hosts`;
/// the file's path.
pub fn router_config(pki: &Pki, hosts: &[&str], dir: &Path) -> PathBuf {
    let (cert, key) = pki.issue_for("router", hosts);
    shipped(
        "bridge/zenoh-router.json5",
        &[
            ("/etc/auv/tls/ca.pem", path(&pki.ca())),
            ("/etc/auv/tls/router-key.pem", path(&key)),
            ("/etc/auv/tls/router-cert.pem", path(&cert)),
        ],
        dir,
        "router.json5",
    )
}

/// The reference router in this process on an ephemeral TLS port of localhost, with
/// certificates of `pki`: (router, port).
pub fn reference_router(pki: &Pki, dir: &Path) -> (auv_bridge::router::Router, u16) {
    use auv_bridge::router::{Router, RouterArgs};
    let file = router_config(pki, &["localhost"], dir);
    // Held until the router listens (see `PortReservation`).
    let port = auv_bridge::bus::zenoh_bus::reserve_port().unwrap();
    let args = RouterArgs {
        zenoh_config: Some(file),
        listen: vec![format!("tls/localhost:{}", port.port())],
        connect: vec![],
    };
    let router = Router::open_config(args.config().unwrap()).expect("the reference router opens");
    (router, port.port())
}
