//! Four "hosts" on one machine: network namespaces this test creates and removes, joined by
//! veth pairs to the router's namespace. The router runs `bridge/zenoh-router.json5` (mutual
//! TLS, access control); the plugins (one client each), the agent and the master each run in
//! a namespace of their own as its clients (`bridge/zenoh-client.json5`), with certificates
//! generated here.
//! One lockstep episode through the router prints exactly the JSON of the in-process episode.
//!
//! Needs root (`ip netns`); skips with a message where namespaces cannot be created.

use auv_tests::pki::{path, shipped, temp_dir, Pki};
use auv_tests::{unique_sim, wait_output};
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const PEER: &str = env!("CARGO_BIN_EXE_auv-test-peer");
const PORT: u16 = 7447;
const SCENE: &str = "multi-dynamic";
const POLICY: &str = "cpm-greedy";
const SEED: &str = "3";

fn ip(args: &[&str]) -> std::io::Result<Output> {
    Command::new("ip").args(args).stdin(Stdio::null()).output()
}

/// `ip args...`, or what it said when it failed.
fn must(args: &[&str]) -> Result<(), String> {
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
struct Hosts {
    router: String,
    /// (namespace, the router's address on its link, its own address)
    clients: Vec<(String, String, String)>,
    children: Vec<Child>,
}

impl Hosts {
    /// `n` client namespaces, each on its own /30 to the router's namespace. None, with a
    /// message, when this machine does not let us create namespaces and links.
    fn create(n: usize) -> Option<Self> {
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

    /// `auv-test-peer args...` inside namespace `ns`.
    fn spawn(&mut self, ns: &str, args: &[&str], stdout: Stdio) -> usize {
        let child = Command::new("ip")
            .args(["netns", "exec", ns, PEER])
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
    fn wait_router(&self, i: usize) {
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
    fn logs(&mut self) -> String {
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

fn client_config(pki: &Pki, cn: &str, router_ip: &str, dir: &Path, name: &str) -> String {
    let (cert, key) = pki.issue(cn);
    path(&shipped(
        "bridge/zenoh-client.json5",
        &[
            ("/etc/auv/tls/ca.pem", path(&pki.ca())),
            ("/etc/auv/tls/agent-key.pem", path(&key)),
            ("/etc/auv/tls/agent-cert.pem", path(&cert)),
            ("tls/localhost:7447", format!("tls/{router_ip}:{PORT}")),
        ],
        dir,
        &format!("{name}.json5"),
    ))
}

#[test]
fn an_episode_across_four_namespaces_through_the_secured_router_is_the_in_process_one() {
    let Some(mut hosts) = Hosts::create(3) else {
        return;
    };
    let tmp = temp_dir("netns");
    let pki = Pki::new(&tmp.0, "auv");
    let router_ips: Vec<&str> = hosts.clients.iter().map(|(_, r, _)| r.as_str()).collect();
    let (cert, key) = pki.issue_for("router", &router_ips);
    let router_cfg = shipped(
        "bridge/zenoh-router.json5",
        &[
            ("/etc/auv/tls/ca.pem", path(&pki.ca())),
            ("/etc/auv/tls/router-key.pem", path(&key)),
            ("/etc/auv/tls/router-cert.pem", path(&cert)),
        ],
        &tmp.0,
        "router.json5",
    );
    let router_ns = hosts.router.clone();
    hosts.spawn(
        &router_ns,
        &[
            "router",
            "--zenoh-config",
            &path(&router_cfg),
            "--listen",
            &format!("tls/0.0.0.0:{PORT}"),
        ],
        Stdio::null(),
    );
    for i in 0..3 {
        hosts.wait_router(i);
    }

    let sim = unique_sim("netns");
    let [(plugins_ns, plugins_r, _), (agent_ns, agent_r, _), (master_ns, master_r, _)] =
        <[_; 3]>::try_from(hosts.clients.clone()).unwrap();
    let plugins_cfg = client_config(&pki, "sim", &plugins_r, &tmp.0, "plugins");
    let agent_cfg = client_config(&pki, "agent", &agent_r, &tmp.0, "agent");
    let master_cfg = client_config(&pki, "sim", &master_r, &tmp.0, "master");
    let bus = |cfg: &str| -> Vec<String> {
        ["--bus", "zenoh", "--sim", &sim, "--zenoh-config", cfg]
            .map(String::from)
            .to_vec()
    };
    let with = |v: Vec<String>, more: &[&str]| -> Vec<String> {
        v.into_iter()
            .chain(more.iter().map(|s| s.to_string()))
            .collect()
    };
    let plugins = with(
        bus(&plugins_cfg),
        &["--scene", SCENE, "--action-conditioned"],
    );
    // One client per plugin, as `auv run` spawns them. AUV_TEST_GROUPS=a+b,c,... groups them
    // otherwise (docs/limitations.md: all six in one client stalls a tick in 2 runs of 10).
    for group in std::env::var("AUV_TEST_GROUPS")
        .unwrap_or_else(|_| "vehicle,obstacles,sonar,cpm,reward,observation".into())
        .split(',')
    {
        let mut args = vec!["plugin", group];
        args.extend(plugins.iter().map(String::as_str));
        hosts.spawn(&plugins_ns, &args, Stdio::null());
    }
    let agent = with(
        bus(&agent_cfg),
        &["--scene", SCENE, "--action-conditioned", "--policy", POLICY],
    );
    let mut args = vec!["agent"];
    args.extend(agent.iter().map(String::as_str));
    hosts.spawn(&agent_ns, &args, Stdio::null());
    let master = with(
        bus(&master_cfg),
        &[
            "--join",
            "--agent",
            "external",
            "--scene",
            SCENE,
            "--action-conditioned",
            "--seed",
            SEED,
            "--json",
            "--tracks",
        ],
    );
    let mut args = vec!["run"];
    args.extend(master.iter().map(String::as_str));
    let m = hosts.spawn(&master_ns, &args, Stdio::piped());
    let master = hosts.children.remove(m);
    let got = wait_output(master, Duration::from_secs(120));
    if !got.status.success() {
        panic!(
            "the master across namespaces failed: {}\nthe other processes said: {}",
            String::from_utf8_lossy(&got.stderr),
            hosts.logs()
        );
    }

    let want = Command::new(PEER)
        .args([
            "run", "--scene", SCENE, "--policy", POLICY, "--seed", SEED, "--json", "--tracks",
        ])
        .output()
        .unwrap();
    assert!(
        want.status.success(),
        "{}",
        String::from_utf8_lossy(&want.stderr)
    );
    assert!(!want.stdout.is_empty());
    assert_eq!(
        String::from_utf8_lossy(&want.stdout),
        String::from_utf8_lossy(&got.stdout),
        "the episode through the router differs from the in-process one"
    );
    let v: serde_json::Value = serde_json::from_slice(&got.stdout).unwrap();
    eprintln!(
        "{SCENE} {POLICY} seed {SEED} across 4 namespaces via the secured router: {} after {} \
         steps, same JSON",
        v["outcome"], v["steps"]
    );
}
