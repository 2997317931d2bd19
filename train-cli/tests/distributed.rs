//! Distributed training over Zenoh: `auv learner` and `auv worker` processes on loopback.
//!
//! - Synchronous PPO with a fixed set of workers trains the bytes of in-process training with
//!   the same total number of environments, whatever the split and the start order.
//! - A worker killed mid-rollout is dropped once and training goes on; a late worker joins;
//!   a learner short of `--workers-min` waits and says so; a killed learner resumes from its
//!   newest checkpoint with the workers that waited.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const EXE: &str = env!("CARGO_BIN_EXE_auv-train");
/// A short PPO run on the corridor: 4 environments, 64 steps each per update.
const RUN: &[&str] = &[
    "--algo",
    "cpm-lstm-ppo",
    "--scene",
    "corridor",
    "--envs",
    "4",
    "--set",
    "rollout_steps=256",
    "--seed",
    "3",
    "--quiet",
];

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("auv-dist-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn read(dir: &Path, file: &str) -> Vec<u8> {
    std::fs::read(dir.join(file)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(file).display()))
}

fn run_ok(args: &[&str]) -> std::process::Output {
    let o = Command::new(EXE)
        .args(args)
        .env("AUV_LOG", "warn,zenoh=error")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn spawn(args: &[&str]) -> Child {
    Command::new(EXE)
        .args(args)
        .env("AUV_LOG", "warn,zenoh=error")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// [`spawn`] with stderr to the file `log`.
fn spawn_logged(log: &Path, args: &[&str]) -> Child {
    Command::new(EXE)
        .args(args)
        .env("AUV_LOG", "warn,zenoh=error")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap()
}

/// Kills the children left at the end of a test, whatever happened.
struct Reap(Vec<Child>);

impl Drop for Reap {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn port() -> (auv_bridge::bus::zenoh_bus::PortReservation, String) {
    let p = auv_bridge::bus::zenoh_bus::reserve_port().unwrap();
    let e = p.endpoint();
    (p, e)
}

fn worker(name: &str, endpoint: &str, id: &str, envs: &str, extra: &[&str]) -> Child {
    let mut a = vec![
        "worker",
        "--name",
        name,
        "--connect",
        endpoint,
        "--id",
        id,
        "--envs",
        envs,
        "--json",
    ];
    a.extend_from_slice(extra);
    spawn(&a)
}

fn updates(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("updates.jsonl"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

/// The global step after each update so far.
fn steps_of(dir: &Path) -> Vec<u64> {
    std::fs::read_to_string(dir.join("updates.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["global_step"].as_u64())
        .collect()
}

fn wait_until(what: &str, limit: Duration, ok: impl FnMut() -> bool) {
    wait_or(what, limit, ok, String::new)
}

/// [`wait_until`], with what `log` says in the message when it times out.
fn wait_or(what: &str, limit: Duration, mut ok: impl FnMut() -> bool, log: impl Fn() -> String) {
    let t0 = Instant::now();
    while !ok() {
        assert!(
            t0.elapsed() < limit,
            "timed out waiting for {what}\n{}",
            log()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn workers_train_the_in_process_bytes() {
    let steps = ["--steps", "2048"];
    let reference = scratch("in-process");
    run_ok(
        &[
            &["train", "--out", reference.to_str().unwrap()],
            RUN,
            &steps,
        ]
        .concat(),
    );
    let episodes = read(&reference, "episodes.jsonl");
    assert!(
        episodes.iter().filter(|&&b| b == b'\n').count() >= 8,
        "too few episodes to compare"
    );
    let same = |run: &Path, what: &str| {
        assert!(
            read(run, "episodes.jsonl") == episodes,
            "{what}: episodes differ"
        );
        for f in ["final/model.safetensors", "final/optimizer.safetensors"] {
            assert!(read(run, f) == read(&reference, f), "{what}: {f} differs");
        }
    };
    // The shortcut: the learner spawns the workers, 2 + 2 and 2 + 1 + 1 environments.
    for n in ["2", "3"] {
        let out = scratch(&format!("workers-{n}"));
        run_ok(
            &[
                &["train", "--out", out.to_str().unwrap(), "--workers", n],
                RUN,
                &steps,
            ]
            .concat(),
        );
        same(&out, &format!("--workers {n}"));
        let _ = std::fs::remove_dir_all(&out);
    }
    // Separate processes, the workers first: `auv learner` and two `auv worker`s.
    let (_hold, endpoint) = port();
    let name = format!("bytes-{}", std::process::id());
    let mut kids = Reap(vec![
        worker(&name, &endpoint, "b", "1", &[]),
        // Its environments' plugins as peer processes over iceoryx2.
        worker(&name, &endpoint, "a", "3", &["--bus", "iceoryx2"]),
    ]);
    drop(_hold);
    let out = scratch("learner");
    let o = Command::new(EXE)
        .args([
            "learner",
            "--name",
            &name,
            "--listen",
            &endpoint,
            "--workers-min",
            "2",
        ])
        .args(["--out", out.to_str().unwrap()])
        .args(RUN)
        .args(steps)
        .args(["--json"])
        .env("AUV_LOG", "warn,zenoh=error")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    same(
        &out,
        "auv learner with workers a (3 envs over iceoryx2) and b (1 env)",
    );
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["workers"]["workers"], serde_json::json!(["a", "b"]));
    assert_eq!(report["workers"]["lost"], 0);
    assert_eq!(report["workers"]["rejected"], 0);
    // The workers exit on their own once the run is over, each having served every update.
    for c in kids.0.drain(..) {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(r["rollouts"], 8, "{r}");
    }
    for d in [reference, out] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn a_killed_worker_is_dropped_once_and_training_goes_on() {
    let (_hold, endpoint) = port();
    let name = format!("kill-{}", std::process::id());
    let out = scratch("kill");
    let slow = ["--env-step-delay-ms", "2"];
    let mut learner = spawn_logged(
        &out.with_extension("err"),
        &[
            &[
                "learner",
                "--name",
                &name,
                "--listen",
                &endpoint,
                "--workers-min",
                "1",
            ][..],
            &["--out", out.to_str().unwrap(), "--steps", "4096", "--json"],
            RUN,
            &slow,
        ]
        .concat(),
    );
    drop(_hold);
    let mut kids = Reap(vec![
        worker(&name, &endpoint, "a", "2", &[]),
        worker(&name, &endpoint, "b", "2", &[]),
    ]);
    // Until an update took both workers' rollouts (256 rows; 128 from one worker).
    let both = || {
        let steps = steps_of(&out);
        steps.first() == Some(&256) || steps.windows(2).any(|w| w[1] - w[0] == 256)
    };
    wait_until(
        "an update with both workers",
        Duration::from_secs(120),
        both,
    );
    // Each rollout takes ≥ 64 steps × 2 envs × 2 ms: the kill lands mid-rollout.
    std::thread::sleep(Duration::from_millis(100));
    kids.0[1].kill().unwrap();
    let t0 = Instant::now();
    while learner.try_wait().unwrap().is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "the learner did not finish"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut stdout = String::new();
    learner
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    let _ = learner.wait();
    let err = std::fs::read_to_string(out.with_extension("err")).unwrap();
    assert_eq!(
        err.matches("worker b left").count(),
        1,
        "the learner should say once that b left:\n{err}"
    );
    // Every update took in whole shards only (128 rows each: 2 envs × 64 steps), both
    // workers' before the kill and a's alone after it.
    let steps = steps_of(&out);
    let sizes: Vec<u64> = std::iter::once(0)
        .chain(steps.iter().copied())
        .collect::<Vec<_>>()
        .windows(2)
        .map(|w| w[1] - w[0])
        .collect();
    assert!(sizes.iter().all(|&d| d == 128 || d == 256), "{sizes:?}");
    assert!(sizes.contains(&256), "{sizes:?}");
    assert_eq!(*sizes.last().unwrap(), 128, "{sizes:?}");
    assert!(*steps.last().unwrap() >= 4096, "{steps:?}\n{err}");
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["workers"]["lost"], 1, "{report}");
    assert_eq!(
        report["workers"]["workers"],
        serde_json::json!(["a"]),
        "{report}"
    );
    let _ = std::fs::remove_dir_all(&out);
    let _ = std::fs::remove_file(out.with_extension("err"));
}

#[test]
fn a_late_worker_joins_and_a_short_learner_waits() {
    let (_hold, endpoint) = port();
    let name = format!("late-{}", std::process::id());
    let out = scratch("late");
    let mut learner = spawn(
        &[
            &[
                "learner",
                "--name",
                &name,
                "--listen",
                &endpoint,
                "--workers-min",
                "1",
            ][..],
            &[
                "--out",
                out.to_str().unwrap(),
                "--steps",
                "3072",
                "--env-step-delay-ms",
                "1",
            ],
            RUN,
        ]
        .concat(),
    );
    drop(_hold);
    // No worker yet: the learner waits, says so, and trains nothing.
    let mut lines = BufReader::new(learner.stderr.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    assert!(
        first.contains("waiting for workers: 0 of --workers-min 1"),
        "{first}"
    );
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(updates(&out), 0);
    let mut kids = Reap(vec![worker(&name, &endpoint, "a", "2", &[])]);
    wait_until("an update", Duration::from_secs(120), || updates(&out) >= 1);
    kids.0.push(worker(&name, &endpoint, "b", "2", &[]));
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    assert!(learner.wait().unwrap().success(), "{rest:?}");
    assert!(
        rest.iter().any(|l| l.contains("worker b joined")),
        "{rest:?}"
    );
    let b = kids.0.pop().unwrap().wait_with_output().unwrap();
    let r: serde_json::Value = serde_json::from_slice(&b.stdout).unwrap();
    assert!(
        r["rollouts"].as_u64().unwrap() >= 1,
        "the late worker served nothing: {r}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_killed_learner_resumes_with_the_waiting_workers() {
    let (_hold, endpoint) = port();
    let name = format!("resume-{}", std::process::id());
    let out = scratch("resume");
    let learner_args = |extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = ["learner", "--name", &name, "--listen", &endpoint]
            .iter()
            .map(|s| s.to_string())
            .collect();
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let first: Vec<String> = learner_args(&[])
        .into_iter()
        .chain(
            [
                &["--out", out.to_str().unwrap(), "--steps", "4096"][..],
                RUN,
            ]
            .concat()
            .iter()
            .map(|s| s.to_string()),
        )
        .chain(["--set", "checkpoint_every=2", "--env-step-delay-ms", "1"].map(String::from))
        .collect();
    let mut learner = spawn(&first.iter().map(String::as_str).collect::<Vec<_>>());
    drop(_hold);
    let mut kids = Reap(vec![worker(&name, &endpoint, "a", "4", &[])]);
    wait_until("a checkpoint", Duration::from_secs(120), || {
        out.join("checkpoints/update-000004").is_dir()
    });
    learner.kill().unwrap();
    let _ = learner.wait();
    let resumed: Vec<String> = learner_args(&[
        "--resume",
        out.to_str().unwrap(),
        "--steps",
        "4096",
        "--quiet",
        "--json",
    ]);
    let o = Command::new(EXE)
        .args(&resumed)
        .env("AUV_LOG", "warn,zenoh=error")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["global_step"], 4096, "{report}");
    assert_eq!(report["workers"]["workers"], serde_json::json!(["a"]));
    // The worker that waited through the restart served the resumed run and then exited.
    let w = kids.0.pop().unwrap().wait_with_output().unwrap();
    assert!(w.status.success(), "{}", String::from_utf8_lossy(&w.stderr));
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn distributed_flags_are_checked() {
    for (args, says) in [
        (
            &["train", "--workers", "0", "--out", "/tmp/x"][..],
            "0 is not in 1..=64",
        ),
        (
            &[
                "train",
                "--workers",
                "2",
                "--bus",
                "zenoh",
                "--out",
                "/tmp/x",
            ],
            "cannot be used with",
        ),
        (&["worker", "--envs", "0"], "0 is not in 1..=4096"),
        (
            &["worker", "--id", "a/b", "--connect", "tcp/127.0.0.1:9"],
            "worker id `a/b`",
        ),
        (
            &[
                "train",
                "--algo",
                "dqn",
                "--workers",
                "2",
                "--out",
                "/tmp/auv-dist-dqn",
            ],
            "PPO only",
        ),
    ] {
        let o = Command::new(EXE)
            .args(args)
            .stdin(Stdio::null())
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?} should fail");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{args:?}: {err}");
    }
}
