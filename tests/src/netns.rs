//! Hosts simulated on one machine: network namespaces a test creates and removes, each joined
//! by a veth pair to the router's namespace, with addresses of their own. Needs root (`ip
//! netns`); [`Hosts::create`] returns `None`, with a message, where namespaces are not allowed.

use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The router's port in every namespace.
pub const PORT: u16 = 7447;

pub fn ip(args: &[&str]) -> std::io::Result<Output> {
    Command::new("ip").args(args).stdin(Stdio::null()).output()
}

/// `ip args...`, or what it said when it failed.
pub fn must(args: &[&str]) -> Result<(), String> {
    let out = ip(args).map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// The namespaces and the processes in them; all removed on drop, pass or fail.
pub struct Hosts {
    pub router: String,
    /// (namespace, the router's address on its link, its own address)
    pub clients: Vec<(String, String, String)>,
    pub children: Vec<Child>,
}

impl Hosts {
    /// `n` client namespaces, each on its own /30 to the router's namespace. None, with a
    /// message, when this machine does not let us create namespaces and links.
    pub fn create(n: usize) -> Option<Self> {
        let tag = format!("auvt{}", std::process::id() % 100_000);
        let router = format!("{tag}r");
        match ip(&["netns", "add", &router]) {
            Ok(o) if o.status.success() => {}
            Ok(o) => {
                eprintln!(
                    "SKIPPED: cannot create a network namespace (needs root): {}",
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                return None;
            }
            Err(e) => {
                eprintln!("SKIPPED: `ip` is not available: {e}");
                return None;
            }
        }
        let mut hosts = Hosts {
            router,
            clients: Vec::new(),
            children: Vec::new(),
        };
        match hosts.link(n, &tag) {
            Ok(()) => Some(hosts),
            Err(e) => {
                eprintln!("SKIPPED: cannot set up the namespaces' links: {e}");
                None
            }
        }
    }

    fn link(&mut self, n: usize, tag: &str) -> Result<(), String> {
        let hosts = self;
        must(&["-n", &hosts.router, "link", "set", "lo", "up"])?;
        // 10.77.<pid-derived>.<4i+1> on the router's side, .<4i+2> on the client's.
        let net = 16 + std::process::id() % 200;
        for i in 0..n {
            let ns = format!("{tag}c{i}");
            let (r_ip, c_ip) = (
                format!("10.77.{net}.{}", 4 * i + 1),
                format!("10.77.{net}.{}", 4 * i + 2),
            );
            must(&["netns", "add", &ns])?;
            // Owned from here on: removed on drop even if the rest fails.
            hosts.clients.push((ns.clone(), r_ip.clone(), c_ip.clone()));
            let (outer, inner) = (format!("{tag}r{i}"), format!("{tag}c{i}"));
            must(&[
                "link",
                "add",
                &outer,
                "netns",
                &hosts.router,
                "type",
                "veth",
                "peer",
                "name",
                &inner,
                "netns",
                &ns,
            ])?;
            must(&[
                "-n",
                &hosts.router,
                "addr",
                "add",
                &format!("{r_ip}/30"),
                "dev",
                &outer,
            ])?;
            must(&["-n", &hosts.router, "link", "set", &outer, "up"])?;
            must(&[
                "-n",
                &ns,
                "addr",
                "add",
                &format!("{c_ip}/30"),
                "dev",
                &inner,
            ])?;
            must(&["-n", &ns, "link", "set", &inner, "up"])?;
            must(&["-n", &ns, "link", "set", "lo", "up"])?;
        }
        Ok(())
    }

    /// `exe args...` inside namespace `ns`; its index in `children`.
    pub fn spawn(&mut self, exe: &str, ns: &str, args: &[&str], stdout: Stdio) -> usize {
        let child = Command::new("ip")
            .args(["netns", "exec", ns, exe])
            .args(args)
            // AUV_TEST_LOG=debug shows what each process saw when the test fails.
            .env(
                "AUV_LOG",
                std::env::var("AUV_TEST_LOG").unwrap_or_else(|_| "warn,zenoh=error".into()),
            )
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        self.children.push(child);
        self.children.len() - 1
    }

    /// Waits until the router accepts TCP connections from client namespace `i`.
    pub fn wait_router(&self, i: usize) {
        let (ns, r_ip, _) = &self.clients[i];
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let ok = Command::new("ip")
                .args(["netns", "exec", ns, "bash", "-c"])
                .arg(format!("exec 3<>/dev/tcp/{r_ip}/{PORT}"))
                .stderr(Stdio::null())
                .status()
                .map(|s| s.success())
                .unwrap_or(false);
            if ok {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "the router never listened in 20 s"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Hosts {
    /// Stops every process and returns what they wrote to stderr.
    pub fn logs(&mut self) -> String {
        let mut all = String::new();
        for mut c in self.children.drain(..) {
            let _ = c.kill();
            if let Ok(o) = c.wait_with_output() {
                all.push_str(&String::from_utf8_lossy(&o.stderr));
            }
        }
        all
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        for (ns, _, _) in &self.clients {
            let _ = ip(&["netns", "delete", ns]);
        }
        let _ = ip(&["netns", "delete", &self.router]);
    }
}

impl Hosts {
    /// `exe router` with the shipped `bridge/zenoh-router.json5` in the router's namespace,
    /// its certificate from `pki` naming every client-side address; returns once each client
    /// namespace reaches it.
    pub fn start_router(&mut self, exe: &str, pki: &crate::pki::Pki, dir: &std::path::Path) {
        use crate::pki::path;
        let router_ips: Vec<&str> = self.clients.iter().map(|(_, r, _)| r.as_str()).collect();
        let cfg = crate::pki::router_config(pki, &router_ips, dir);
        let (ns, listen) = (self.router.clone(), format!("tls/0.0.0.0:{PORT}"));
        let args = ["router", "--zenoh-config", &path(&cfg), "--listen", &listen];
        self.spawn(exe, &ns, &args, Stdio::null());
        for i in 0..self.clients.len() {
            self.wait_router(i);
        }
    }
}

/// The shipped `bridge/zenoh-client.json5` for a node whose certificate (from `pki`) names
/// role `cn`, reaching the router at `router_ip`; the file's path.
pub fn client_config(
    pki: &crate::pki::Pki,
    cn: &str,
    router_ip: &str,
    dir: &std::path::Path,
    name: &str,
) -> String {
    let endpoint = format!("tls/{router_ip}:{PORT}");
    crate::pki::path(&crate::pki::client_config_at(pki, cn, &endpoint, dir, name))
}
