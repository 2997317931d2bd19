//! Distributed training across simulated hosts: network namespaces this test creates and
//! removes, a router in one (`bridge/zenoh-router.json5`: mutual TLS, access control), the
//! learner in another and a worker in each of two more, all clients of the router with
//! certificates generated here (`learner`, `worker`). The run is the corridor learning test's
//! (`agents/tests/learning.rs`: `cpm-lstm-ppo+`, 40 000 steps, seed 7) and must pass its bar,
//! ≥ 75 % success over 200 held-out episodes; with a fixed set of workers it trains the bytes
//! of that in-process run.
//!
//! Needs root (`ip netns`); skips with a message where namespaces cannot be created.

use auv_tests::netns::{client_config, Hosts};
use auv_tests::pki::{path, temp_dir, Pki};
use auv_tests::wait_output;
use std::process::Stdio;
use std::time::Duration;

const EXE: &str = env!("CARGO_BIN_EXE_auv-train");

#[test]
fn training_across_four_namespaces_through_the_secured_router_learns_the_corridor() {
    let Some(mut hosts) = Hosts::create(3) else {
        return;
    };
    let tmp = temp_dir("netns-train");
    let pki = Pki::new(&tmp.0, "auv");
    hosts.start_router(EXE, &pki, &tmp.0);
    let client =
        |cn: &str, router_ip: &str, name: &str| client_config(&pki, cn, router_ip, &tmp.0, name);
    let [(learner_ns, learner_r, _), (w1_ns, w1_r, _), (w2_ns, w2_r, _)] =
        <[_; 3]>::try_from(hosts.clients.clone()).unwrap();
    let name = format!("netns-{}", std::process::id());
    for (ns, r, id) in [(&w1_ns, &w1_r, "host-a"), (&w2_ns, &w2_r, "host-b")] {
        let cfg = client("worker", r, id);
        hosts.spawn(
            EXE,
            ns,
            &[
                "worker",
                "--zenoh-config",
                &cfg,
                "--name",
                &name,
                "--id",
                id,
                "--envs",
                "8",
            ],
            Stdio::null(),
        );
    }
    let out = tmp.0.join("run");
    let cfg = client("learner", &learner_r, "learner");
    let l = hosts.spawn(
        EXE,
        &learner_ns,
        &[
            "learner",
            "--zenoh-config",
            &cfg,
            "--name",
            &name,
            "--workers-min",
            "2",
            "--algo",
            "cpm-lstm-ppo+",
            "--scene",
            "corridor",
            "--steps",
            "40000",
            "--seed",
            "7",
            "--out",
            &path(&out),
            "--quiet",
            "--json",
        ],
        Stdio::piped(),
    );
    let learner = hosts.children.remove(l);
    let got = wait_output(learner, Duration::from_secs(600));
    if !got.status.success() {
        panic!(
            "the learner across namespaces failed: {}\nthe other processes said: {}",
            String::from_utf8_lossy(&got.stderr),
            hosts.logs()
        );
    }
    let report: serde_json::Value = serde_json::from_slice(&got.stdout).unwrap();
    assert_eq!(
        report["workers"]["workers"],
        serde_json::json!(["host-a", "host-b"])
    );
    assert_eq!(report["workers"]["lost"], 0, "{report}");
    let (summary, _) =
        auv_agents::algo::eval_checkpoint(&out.join("final"), None, 200, 99, 8, false, false)
            .unwrap();
    eprintln!("corridor across namespaces: {summary:?}");
    assert!(summary.success_rate >= 0.75, "{summary:?}");
    drop(hosts);
}
