//! The collector's columns do not depend on how the environments are split over hosts, and
//! what a worker sends is checked before a learner uses it.

use auv_bridge::env::InProcessEnv;
use auv_policy::checkpoint::read_meta;
use auv_policy::config::PpoConfig;
use auv_policy::weights::Weights;
use auv_policy::Arch;
use auv_rollout::shard::{Expect, ShardError};
use auv_rollout::wire::{self, Rollout, PROTOCOL};
use auv_rollout::{Collector, PolicyWeights, Shard, Snapshot};
use std::path::Path;

const MODEL: &str = "../models/cpm-lstm-ppo-plus_multi-dynamic";
const STEPS: usize = 40;
const SEQ: usize = 16;

fn model() -> (PpoConfig, usize, Snapshot, Vec<u8>) {
    let dir = Path::new(MODEL);
    let meta = read_meta(dir).unwrap();
    let arch = Arch::read(dir).unwrap();
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let w = Weights::from_bytes("model", bytes.clone()).unwrap();
    let snap = Snapshot::new(&arch, &w, 7).unwrap();
    (meta.config, meta.obs_len, snap, bytes)
}

fn collector(cfg: &PpoConfig, first: u32, n: usize) -> Collector {
    let scene = auv_policy::eval::load_scene("multi-dynamic").unwrap();
    let env = InProcessEnv::new(cfg.sim_config(scene), n);
    let mut c = Collector::new(Box::new(env), first, 11);
    c.reset(0).unwrap();
    c
}

#[test]
fn columns_are_the_same_whatever_the_split() {
    let (cfg, _, snap, _) = model();
    let mut whole = collector(&cfg, 0, 5);
    let mut parts = [
        collector(&cfg, 0, 2),
        collector(&cfg, 2, 1),
        collector(&cfg, 3, 2),
    ];
    let mut episodes = 0;
    // Twelve updates: episodes and LSTM states carry over from one rollout to the next, and
    // episodes end and begin inside rollouts.
    for update in 0..12 {
        let one = whole.collect(&snap, update, STEPS, SEQ).unwrap();
        let shards: Vec<Shard> = parts
            .iter_mut()
            .map(|c| c.collect(&snap, update, STEPS, SEQ).unwrap())
            .collect();
        let joined = Shard::join(shards).unwrap();
        assert_eq!(joined, one, "update {update}");
        let want = Expect {
            version: 7,
            first_env: 0,
            envs: 5,
            steps: STEPS as u32,
            obs_len: one.obs_len,
            layers: one.layers,
            hidden: one.hidden,
        };
        one.check(&want, SEQ).unwrap();
        episodes += one.episodes.len();
    }
    assert!(
        episodes > 0,
        "no episode ended: the comparison saw no reset"
    );
}

fn a_shard() -> (Shard, Expect) {
    let (cfg, _, snap, _) = model();
    let s = collector(&cfg, 2, 2).collect(&snap, 0, STEPS, SEQ).unwrap();
    let want = Expect {
        version: 7,
        first_env: 2,
        envs: 2,
        steps: STEPS as u32,
        obs_len: s.obs_len,
        layers: s.layers,
        hidden: s.hidden,
    };
    s.check(&want, SEQ).unwrap();
    (s, want)
}

#[test]
fn malformed_shards_are_refused() {
    let (good, want) = a_shard();
    type Corrupt = Box<dyn Fn(&mut Shard)>;
    let cases: Vec<(&str, Corrupt)> = vec![
        ("stale", Box::new(|s| s.version = 6)),
        ("other envs", Box::new(|s| s.first_env = 0)),
        (
            "short obs",
            Box::new(|s| {
                s.obs.pop();
            }),
        ),
        ("NaN obs", Box::new(|s| s.obs[5] = f32::NAN)),
        ("inf reward", Box::new(|s| s.rewards[3] = f64::INFINITY)),
        ("NaN value", Box::new(|s| s.values[0] = f32::NAN)),
        ("action 6", Box::new(|s| s.actions[1] = 6)),
        (
            "missing state",
            Box::new(|s| {
                s.seq_states.pop();
            }),
        ),
        ("moved state", Box::new(|s| s.seq_states[0].row += 1)),
        (
            "short state",
            Box::new(|s| {
                s.seq_states[0].h.pop();
            }),
        ),
        (
            "episode out of range",
            Box::new(|s| {
                s.episodes.push(auv_rollout::EpisodeEnd {
                    t: STEPS as u32,
                    env: 2,
                    ret: 0.0,
                    length: 1,
                    outcome: auv_schemas::Outcome::Success,
                    seed: 0,
                })
            }),
        ),
    ];
    for (what, bad) in cases {
        let mut s = good.clone();
        bad(&mut s);
        let e = s.check(&want, SEQ);
        assert!(e.is_err(), "{what}: accepted");
        if what == "stale" {
            assert_eq!(e, Err(ShardError::Stale { got: 6, want: 7 }));
        }
    }
}

/// Random bytes and random corruptions of a real rollout message decode to an error or to a
/// message that the checks refuse or accept; nothing panics.
#[test]
fn rollout_decoding_survives_any_bytes() {
    use proptest::prelude::*;
    let (good, want) = a_shard();
    let msg = wire::encode(&Rollout {
        protocol: PROTOCOL,
        run: "r".into(),
        worker: "w".into(),
        update: 0,
        shard: good,
    });
    let mut runner = proptest::test_runner::TestRunner::new(proptest::test_runner::Config {
        cases: 300,
        ..Default::default()
    });
    let len = msg.len();
    runner
        .run(
            &(
                proptest::collection::vec((0..len, any::<u8>()), 1..8),
                0..len + 1,
            ),
            |(flips, cut)| {
                let mut b = msg.clone();
                for (i, v) in flips {
                    b[i] = v;
                }
                b.truncate(cut.max(1));
                if let Ok(r) = wire::decode_versioned::<Rollout>(&b) {
                    let _ = r.shard.check(&want, SEQ);
                    let _ = Shard::join(vec![r.shard.clone(), r.shard]);
                }
                Ok(())
            },
        )
        .unwrap();
    for junk in [&b""[..], b"\x00", b"\xbf", &[0xa1, 0x61, 0x61][..]] {
        assert!(wire::decode_versioned::<Rollout>(junk).is_err());
    }
}

#[test]
fn weights_bytes_give_the_checkpoint_policy() {
    let (cfg, obs_len, snap, bytes) = model();
    let w = PolicyWeights {
        version: 7,
        obs_norm: read_meta(Path::new(MODEL)).unwrap().obs_norm,
        safetensors: bytes,
    };
    let back: PolicyWeights = wire::decode(&wire::encode(&w)).unwrap();
    assert_eq!(back, w);
    let from_wire = back.snapshot(&cfg, obs_len).unwrap();
    let a = collector(&cfg, 0, 3).collect(&snap, 0, STEPS, SEQ).unwrap();
    let b = collector(&cfg, 0, 3)
        .collect(&from_wire, 0, STEPS, SEQ)
        .unwrap();
    assert_eq!(a, b);
    let mut bad = w.clone();
    bad.safetensors.truncate(100);
    assert!(bad.snapshot(&cfg, obs_len).is_err());
}

/// The messages as encoded match `schemas/schema.cddl`, which a non-Rust worker can follow.
#[test]
fn messages_match_the_published_cddl() {
    let (shard, _) = a_shard();
    let (cfg, obs_len, _, bytes) = model();
    let cddl = |rule: &str| {
        format!(
            "root = {rule}\n{}",
            include_str!("../../schemas/schema.cddl")
        )
    };
    let weights = PolicyWeights {
        version: 3,
        obs_norm: read_meta(Path::new(MODEL)).unwrap().obs_norm,
        safetensors: bytes,
    };
    let job = wire::Job {
        protocol: PROTOCOL,
        spec: wire::RunSpec {
            run: "r".into(),
            seed: 1,
            scene: "multi-dynamic".into(),
            scene_toml: "name = \"x\"".into(),
            config: cfg,
            obs_len: obs_len as u32,
            step_delay_us: 0,
        },
        update: 3,
        reset: true,
        assignments: vec![wire::Assignment {
            worker: "a".into(),
            first_env: 2,
            envs: 2,
        }],
        weights,
    };
    let rollout = Rollout {
        protocol: PROTOCOL,
        run: "r".into(),
        worker: "a".into(),
        update: 3,
        shard,
    };
    let status = wire::Status {
        protocol: PROTOCOL,
        workers: vec!["a".into()],
        ..wire::Status::default()
    };
    for (rule, bytes) in [
        ("train-job", wire::encode(&job)),
        ("train-rollout", wire::encode(&rollout)),
        ("train-status", wire::encode(&status)),
    ] {
        cddl::validate_cbor_from_slice(&cddl(rule), &bytes, None)
            .unwrap_or_else(|e| panic!("{rule} does not match schema.cddl: {e}"));
    }
    assert!(
        cddl::validate_cbor_from_slice(&cddl("train-rollout"), &wire::encode(&status), None)
            .is_err()
    );
}
