//! `auv gym`: a preset's training world over JSON lines, step for step the world `auv train`
//! builds; bad requests are answered with an error and change nothing.

use auv_bridge::{InProcessEnv, VecEnv};
use auv_policy::config::PpoConfig;
use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

const AUV: &str = env!("CARGO_BIN_EXE_auv");

struct Gym {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl Gym {
    fn start(args: &[&str]) -> (Gym, Value) {
        let mut child = Command::new(AUV)
            .arg("gym")
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let stdin = child.stdin.take().unwrap();
        let stdout = BufReader::new(child.stdout.take().unwrap());
        let mut g = Gym {
            child,
            stdin,
            stdout,
        };
        let hello = g.read();
        (g, hello)
    }

    fn read(&mut self) -> Value {
        let mut line = String::new();
        self.stdout.read_line(&mut line).unwrap();
        serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line:?}"))
    }

    fn ask(&mut self, req: &str) -> Value {
        writeln!(self.stdin, "{req}").unwrap();
        self.read()
    }

    fn close(mut self) -> std::process::ExitStatus {
        drop(self.stdin);
        self.child.wait().unwrap()
    }
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// The world `auv train --algo cpm-lstm-ppo --scene corridor` trains in, hosting `n`.
fn in_process(n: usize) -> InProcessEnv {
    let cfg = PpoConfig::resolve("cpm-lstm-ppo", None, &[], Some(n)).unwrap();
    let scene = auv_policy::eval::load_scene("corridor").unwrap();
    InProcessEnv::new(cfg.sim_config(scene), n)
}

#[test]
fn gym_steps_the_training_world_and_refuses_bad_requests_without_moving() {
    let (mut gym, hello) = Gym::start(&[
        "--algo",
        "cpm-lstm-ppo",
        "--scene",
        "corridor",
        "--envs",
        "2",
    ]);
    assert_eq!(hello["gym"], 1);
    assert_eq!(hello["obs_len"], 6);
    assert_eq!(hello["envs"], 2);
    assert_eq!(hello["step_limit"], 200);

    // Stepping before a reset, and malformed requests: errors, nothing started.
    for bad in [
        r#"{"op":"step","actions":[0,0]}"#,
        "not json",
        r#"{"op":"jump"}"#,
        r#"{"op":"reset","seeds":[1]}"#,
    ] {
        let r = gym.ask(bad);
        assert!(r["error"].is_string(), "{bad} gave {r}");
    }

    let mut env = in_process(2);
    let seeds = [11u64, 12];
    let b = env.reset(&seeds).unwrap();
    let r = gym.ask(&json!({"op": "reset", "seeds": seeds}).to_string());
    assert_eq!(f32s(&r["obs"][0]), b.obs_row(0));
    assert_eq!(f32s(&r["obs"][1]), b.obs_row(1));

    // Env 0 heads for the target (+y, action 2), env 1 for the -x wall (action 1).
    let mut ended = false;
    for t in 0..200 {
        // A wrong action in the middle of the episode: refused, the episode goes on unchanged.
        if t == 3 {
            for bad in [
                r#"{"op":"step","actions":[2,9]}"#,
                r#"{"op":"step","actions":[2]}"#,
            ] {
                assert!(gym.ask(bad)["error"].is_string());
            }
        }
        let b = env.step(&[2, 1]).unwrap();
        let r = gym.ask(r#"{"op":"step","actions":[2,1]}"#);
        for i in 0..2 {
            assert_eq!(f32s(&r["obs"][i]), b.obs_row(i), "step {t} env {i}");
            assert_eq!(
                r["reward"][i].as_f64().unwrap(),
                b.reward[i],
                "step {t} env {i}"
            );
            assert_eq!(r["terminated"][i], b.terminated[i]);
            assert_eq!(r["truncated"][i], b.truncated[i]);
        }
        if b.terminated[1] {
            assert_eq!(r["outcome"][1], "out_of_bounds");
            assert_eq!(r["r3"][1].as_f64().unwrap(), -30000.0);
            ended = true;
            break;
        }
    }
    assert!(ended, "env 1 never left the box");

    // A new episode in env 1 only.
    let b = env.reset_one(1, 99).unwrap();
    let r = gym.ask(r#"{"op":"reset_one","env":1,"seed":99}"#);
    assert_eq!(f32s(&r["obs"][1]), b.obs_row(1));
    assert_eq!(r["terminated"][1], false);
    assert!(gym.ask(r#"{"op":"reset_one","env":2,"seed":1}"#)["error"].is_string());
    assert!(
        gym.close().success(),
        "end of input ends the server cleanly"
    );
}

#[test]
fn gym_takes_the_protocol_and_world_overrides_and_names_bad_ones() {
    let out = Command::new(AUV)
        .args([
            "gym",
            "--algo",
            "lstm-ppo",
            "--protocol",
            "paper",
            "--set",
            "world.reward.success=100",
            "--print-config",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cfg: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(cfg["world"]["fixed_phase"], true);
    assert_eq!(cfg["world"]["reward"]["success"], 100.0);
    assert_eq!(cfg["world"]["reward"]["use_cpm"], false);

    let out = Command::new(AUV)
        .args(["gym", "--set", "world.no_such_key=1"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no_such_key"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}
