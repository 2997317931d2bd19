//! Property-based fuzzing of every decoder: arbitrary bytes, and valid encodings (CBOR and the
//! compact layout) truncated or with flipped bytes. `decode` must never panic, and whatever it accepts must validate.
//! The case count is printed (run with `--nocapture`); `AUV_FUZZ_CASES` overrides it.

use auv_schemas::*;
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use std::sync::atomic::{AtomicU64, Ordering};

fn cases() -> u32 {
    std::env::var("AUV_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20_000)
}

/// The CBOR samples, then the same batches in the compact layout of the iceoryx2 fast path.
fn samples() -> Vec<Vec<u8>> {
    let cbor = cbor_samples();
    let compact: Vec<Vec<u8>> = cbor.iter().map(|b| compact_of(b)).collect();
    cbor.into_iter().chain(compact).collect()
}

/// Re-encodes a CBOR sample compactly, as the first message type that decodes it.
fn compact_of(b: &[u8]) -> Vec<u8> {
    fn one<T: Message>(b: &[u8]) -> Option<Vec<u8>> {
        decode::<T>(b).ok().map(|x| encode_compact(&x))
    }
    one::<Control>(b)
        .or_else(|| one::<ActionMsg>(b))
        .or_else(|| one::<Pose>(b))
        .or_else(|| one::<ObstacleTruth>(b))
        .or_else(|| one::<SonarFrame>(b))
        .or_else(|| one::<CpmRatings>(b))
        .or_else(|| one::<RewardMsg>(b))
        .or_else(|| one::<ObservationMsg>(b))
        .expect("every sample decodes")
}

fn cbor_samples() -> Vec<Vec<u8>> {
    let s = Stamp::new(1, 2, 3);
    vec![
        encode(&Batch::new(vec![Control {
            stamp: s,
            kind: ControlKind::Step,
            seed: 9,
        }])),
        encode(&Batch::new(vec![ActionMsg {
            stamp: s,
            action: 4,
        }])),
        encode(&Batch::new(vec![Pose {
            stamp: s,
            lattice: [1, 2, 3],
            position: [0.2, 0.4, 0.6],
            last_action: Some(2),
        }])),
        encode(&Batch::new(vec![ObstacleTruth {
            stamp: s,
            obstacles: vec![ObstacleState {
                id: 1,
                center: [1.0, 2.0, 3.0],
                half_extents: [0.5; 3],
                velocity: [0.1, 0.0, 0.0],
            }],
        }])),
        encode(&Batch::new(vec![SonarFrame {
            stamp: s,
            origin: [0.0, 1.0, 6.0],
            detections: vec![Detection {
                track: 3,
                center: [1.0, 5.0, 6.0],
                half_extents: [0.5; 3],
            }],
        }])),
        encode(&Batch::new(vec![CpmRatings {
            stamp: s,
            ratings: vec![TrackRating {
                track: 3,
                g: 20.0,
                rating: Rating::B,
                velocity: [0.0; 3],
            }],
            action_g: Some([31.4; 6]),
        }])),
        encode(&Batch::new(vec![RewardMsg {
            stamp: s,
            r1: 3.0,
            r2: 0.2,
            r3: 0.0,
            total: 3.2,
            outcome: Outcome::Running,
            dist_end: 40.0,
        }])),
        encode(&Batch::new(vec![ObservationMsg {
            stamp: s,
            mode: ObsMode::Paper,
            values: vec![0.1; 6],
            action_mask: 0x3f,
        }])),
    ]
}

/// Decodes `b` as every message type; an accepted batch must pass validation.
fn all_decoders(b: &[u8]) -> u32 {
    fn one<T: Message>(b: &[u8]) -> u32 {
        match decode::<T>(b) {
            Ok(batch) => {
                assert!(batch.items.iter().all(|m| m.validate().is_ok()));
                1
            }
            Err(_) => 0,
        }
    }
    one::<Control>(b)
        + one::<ActionMsg>(b)
        + one::<Pose>(b)
        + one::<ObstacleTruth>(b)
        + one::<SonarFrame>(b)
        + one::<CpmRatings>(b)
        + one::<RewardMsg>(b)
        + one::<ObservationMsg>(b)
}

/// Runs `decoders` on `cases()` arbitrary byte strings of up to `max_len` bytes, then on
/// `cases()` mutations of `samples` (bytes flipped, the tail cut); returns (inputs, accepted).
/// Any panic fails the test.
fn fuzz(samples: &[Vec<u8>], max_len: usize, decoders: fn(&[u8]) -> u32) -> (u64, u64) {
    let n = cases();
    let (ran, accepted) = (AtomicU64::new(0), AtomicU64::new(0));
    let config = || Config {
        cases: n,
        failure_persistence: None,
        ..Config::default()
    };
    TestRunner::new(config())
        .run(
            &proptest::collection::vec(any::<u8>(), 0..max_len),
            |bytes| {
                ran.fetch_add(1, Ordering::Relaxed);
                accepted.fetch_add(decoders(&bytes) as u64, Ordering::Relaxed);
                Ok(())
            },
        )
        .unwrap();
    let mutations = (
        0..samples.len(),
        any::<usize>(),
        proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        any::<bool>(),
    );
    TestRunner::new(config())
        .run(&mutations, |(which, cut, flips, truncate)| {
            ran.fetch_add(1, Ordering::Relaxed);
            let mut b = samples[which].clone();
            for (at, v) in flips {
                let i = at % b.len();
                b[i] ^= v;
            }
            if truncate {
                b.truncate(cut % (b.len() + 1));
            }
            accepted.fetch_add(decoders(&b) as u64, Ordering::Relaxed);
            Ok(())
        })
        .unwrap();
    let ran = ran.load(Ordering::Relaxed);
    assert_eq!(ran, 2 * n as u64);
    (ran, accepted.load(Ordering::Relaxed))
}

#[test]
fn decoders_never_panic() {
    let (ran, accepted) = fuzz(&samples(), 256, all_decoders);
    eprintln!(
        "fuzzed {ran} inputs x 8 decoders = {} decode calls, none panicked; {accepted} accepted \
         and valid, {} refused",
        ran * 8,
        ran * 8 - accepted
    );
}

/// Valid training messages (a job, a rollout, a status) and a served world: the seeds of the
/// mutations below.
fn protocol_samples() -> Vec<Vec<u8>> {
    use auv_rollout::shard::{SeqState, Shard};
    use auv_rollout::wire::{self, Assignment, Job, Rollout, RunSpec, Status, PROTOCOL};
    let scene = auv_plugins::scene::Scene::load("multi-dynamic").unwrap();
    let spec = RunSpec {
        run: "r".into(),
        seed: 1,
        scene: "multi-dynamic".into(),
        scene_toml: scene.source.clone(),
        config: auv_policy::config::PpoConfig::default(),
        obs_len: 40,
        step_delay_us: 0,
    };
    let job = Job {
        protocol: PROTOCOL,
        spec,
        update: 3,
        reset: true,
        assignments: vec![Assignment {
            worker: "w1".into(),
            first_env: 0,
            envs: 2,
        }],
        weights: auv_rollout::PolicyWeights {
            version: 3,
            obs_norm: Some(auv_policy::normalize::RunningMeanStd {
                mean: vec![0.5; 4],
                var: vec![1.0; 4],
                count: 10.0,
            }),
            safetensors: vec![7; 64],
        },
    };
    let shard = Shard {
        version: 3,
        envs: 1,
        steps: 2,
        obs_len: 2,
        layers: 1,
        hidden: 2,
        episode_seeds: vec![9],
        obs: vec![0.1; 4],
        mask: vec![0x3f; 2],
        actions: vec![1, 2],
        logp: vec![-1.0; 2],
        values: vec![0.5; 2],
        rewards: vec![1.0; 2],
        terminated: vec![false; 2],
        truncated: vec![false; 2],
        trunc_value: vec![0.0; 2],
        last_value: vec![0.0],
        starts: vec![true, false],
        seq_states: vec![SeqState {
            row: 0,
            h: vec![0.0; 2],
            ..SeqState::default()
        }],
        ..Shard::default()
    };
    let rollout = Rollout {
        protocol: PROTOCOL,
        run: "r".into(),
        worker: "w1".into(),
        update: 3,
        shard,
    };
    let status = Status {
        protocol: PROTOCOL,
        run: "r".into(),
        workers: vec!["w1".into()],
        ..Status::default()
    };
    let mut world = auv_bridge::SimConfig::new(scene);
    world.obs.shield = true;
    world.obs.shield_g = Some(-0.8);
    vec![
        wire::encode(&job),
        wire::encode(&rollout),
        wire::encode(&status),
        auv_bridge::world::encode(&world),
    ]
}

/// Decodes `b` as every message of the training protocol and as a served world; counts
/// the accepted ones. A world that decodes has passed its own validation and its digest.
fn protocol_decoders(b: &[u8]) -> u32 {
    use auv_rollout::wire::{decode_versioned, Job, Rollout, Status};
    decode_versioned::<Job>(b).is_ok() as u32
        + decode_versioned::<Rollout>(b).is_ok() as u32
        + decode_versioned::<Status>(b).is_ok() as u32
        + auv_bridge::world::decode(b).is_ok() as u32
}

/// The training protocol's decoders (job, rollout, status) and the world's: arbitrary bytes
/// and mutated valid messages never panic, and each input is either accepted or counted as
/// refused. `AUV_FUZZ_CASES` sets the cases of each of the two runs.
#[test]
fn protocol_and_world_decoders_never_panic() {
    let samples = protocol_samples();
    for (i, s) in samples.iter().enumerate() {
        assert_eq!(
            protocol_decoders(s),
            1,
            "sample {i} decodes as exactly its type"
        );
    }
    let (ran, accepted) = fuzz(&samples, 512, protocol_decoders);
    eprintln!(
        "fuzzed {ran} inputs x 4 decoders = {} decode calls, none panicked; {accepted} \
         accepted, {} refused",
        ran * 4,
        ran * 4 - accepted
    );
}
