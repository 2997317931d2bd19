//! The libtorch-free forward pass of `auv-policy` against tch, on every shipped model.
//!
//! Each model drives its own world for a few hundred steps in four environments (the tch
//! policy chooses; episodes end or are cut at [`CAP`] steps and restart, so rows reset at
//! different times). The recorded observations, masks and episode starts are then fed to both
//! paths: probabilities (DQN: masked Q-values) must agree within 1e-5, and the chosen action
//! must be the same wherever the top two entries are more than 1e-6 apart.

use auv_agents::baseline::{masked, rows_tensor};
use auv_agents::dqn::{self, DqnConfig};
use auv_agents::trpo::{self, TrpoConfig};
use auv_agents::{algo, checkpoint, model};
use auv_bridge::env::{InProcessEnv, VecEnv};
use auv_plugins::seed::episode_seed;
use auv_policy::act::{argmax, mask_outputs, probs_from_logits, softmax};
use auv_policy::{Algo, Checkpoint, Network};
use std::path::{Path, PathBuf};
use tch::{nn, Device, Kind, Tensor};

const ENVS: usize = 4;
const STEPS: usize = 500;
/// Episodes longer than this are cut and restarted, for more resets per recording.
const CAP: u32 = 180;

struct Recording {
    obs: Vec<Vec<f32>>,
    masks: Vec<Vec<u8>>,
    starts: Vec<Vec<bool>>,
}

fn model_dirs() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
        .expect("models/ exists")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("meta.json").is_file())
        .collect();
    dirs.sort();
    dirs
}

/// Real episodes of the model in its own world, driven by the tch policy.
fn record(dir: &Path) -> Recording {
    let setup = algo::eval_setup(dir, None, ENVS, false).unwrap();
    let mut policy = setup.policy;
    let mut env = InProcessEnv::new(setup.sim, ENVS);
    let mut next = 0;
    let mut starts = vec![true; ENVS];
    for i in 0..ENVS {
        let seed = episode_seed(17, next);
        next += 1;
        env.reset_one(i, seed).unwrap();
        policy.begin(i, seed);
    }
    let mut rec = Recording {
        obs: vec![],
        masks: vec![],
        starts: vec![],
    };
    let mut actions = [0u8; ENVS];
    for _ in 0..STEPS {
        rec.obs.push(env.batch().obs.clone());
        rec.masks.push(env.batch().action_mask.clone());
        rec.starts
            .push(std::mem::replace(&mut starts, vec![false; ENVS]));
        policy.act(env.batch(), &mut actions);
        env.step(&actions).unwrap();
        for (i, s) in starts.iter_mut().enumerate() {
            if env.batch().done(i) || env.batch().info[i].tick >= CAP {
                let seed = episode_seed(17, next);
                next += 1;
                env.reset_one(i, seed).unwrap();
                policy.begin(i, seed);
                *s = true;
            }
        }
    }
    rec
}

/// Largest and second largest entry.
fn top_two(x: &[f32]) -> (f32, f32) {
    let mut s: Vec<f32> = x.to_vec();
    s.sort_by(|a, b| b.total_cmp(a));
    (s[0], s[1])
}

#[derive(Default)]
struct Tally {
    decisions: usize,
    near_ties: usize,
    flipped_near_ties: usize,
    max_diff: f32,
}

impl Tally {
    /// Compares one row's outputs; `scale` is the tolerance's unit (1 for probabilities).
    fn row(&mut self, name: &str, t: usize, i: usize, tch: &[f32], ours: &[f32], relative: bool) {
        for (a, b) in tch.iter().zip(ours) {
            let tol = 1e-5 * if relative { a.abs().max(1.0) } else { 1.0 };
            let d = (a - b).abs();
            assert!(
                d <= tol,
                "{name}, step {t}, env {i}: tch {tch:?}, ours {ours:?}"
            );
            self.max_diff = self
                .max_diff
                .max(d / if relative { a.abs().max(1.0) } else { 1.0 });
        }
        self.decisions += 1;
        let (first, second) = top_two(tch);
        let same = argmax(tch) == argmax(ours);
        if first - second > 1e-6 {
            assert!(
                same,
                "{name}, step {t}, env {i}: tch {tch:?}, ours {ours:?}"
            );
        } else {
            self.near_ties += 1;
            self.flipped_near_ties += !same as usize;
        }
    }
}

/// The L1 norm of the value's output row and bias: a bound on the terms its last layer sums
/// (its inputs are tanh outputs). f32 rounding grows with those terms, not with their sum, and
/// a critic fitted to returns of ±30,000 sums large terms into small values.
fn value_layer_l1(dir: &Path, fc: usize) -> f32 {
    let w = auv_policy::weights::Weights::read(&dir.join("model.safetensors")).unwrap();
    let (row, bias) = match w.take("critic.out.weight", &[1, fc]) {
        Ok(row) => (row, w.take("critic.out.bias", &[1]).unwrap()[0]),
        Err(_) => {
            let n = auv_schemas::NUM_ACTIONS;
            let all = w.take("trunk.out.weight", &[n + 1, fc]).unwrap();
            let b = w.take("trunk.out.bias", &[n + 1]).unwrap();
            (all[n * fc..].to_vec(), b[n])
        }
    };
    row.iter().map(|x| x.abs()).sum::<f32>() + bias.abs()
}

fn compare_ppo(name: &str, dir: &Path, ck: Checkpoint, rec: &Recording, tally: &mut Tally) {
    let Network::Recurrent(net) = ck.net else {
        panic!("{name}: a PPO checkpoint loaded as feed-forward")
    };
    let tch_ck = auv_agents::Checkpoint::load(dir).unwrap();
    let agent = &tch_ck.agent;
    let clip = tch_ck.meta.config.obs_clip;
    let l = agent.obs_len;
    let mut state_t = agent.net.zero_state(ENVS as i64);
    let mut state = net.state(ENVS);
    let (mut logits, mut values) = (vec![0f32; ENVS * 6], vec![0f32; ENVS]);
    let mut obs_ours = vec![0f32; ENVS * l];
    let value_terms = value_layer_l1(dir, tch_ck.meta.config.fc_hidden);
    for (t, ((obs, masks), starts)) in rec.obs.iter().zip(&rec.masks).zip(&rec.starts).enumerate() {
        // tch, as `CheckpointPolicy` steps it.
        let s: Vec<f32> = starts.iter().map(|&s| s as u8 as f32).collect();
        state_t = model::reset_state(&state_t, &Tensor::from_slice(&s));
        let mut obs_t = obs.clone();
        if let Some(norm) = &agent.obs_norm {
            obs_t
                .chunks_exact_mut(l)
                .for_each(|row| norm.apply(row, clip));
        }
        let (p_t, v_t, next) = agent.step(&obs_t, masks, &state_t).unwrap();
        state_t = next;
        // Ours, with its own normaliser.
        for (i, &start) in starts.iter().enumerate() {
            if start {
                state.reset(i);
            }
        }
        obs_ours.copy_from_slice(obs);
        if let Some(norm) = &ck.arch.obs_norm {
            obs_ours
                .chunks_exact_mut(l)
                .for_each(|row| norm.apply(row, ck.arch.obs_clip));
        }
        assert_eq!(
            obs_t, obs_ours,
            "{name}, step {t}: normalised observations differ"
        );
        net.step(&obs_ours, &mut state, &mut logits, Some(&mut values));
        for i in 0..ENVS {
            let p = &mut logits[i * 6..(i + 1) * 6];
            mask_outputs(p, masks[i]);
            probs_from_logits(p);
            tally.row(name, t, i, &p_t[i * 6..(i + 1) * 6], p, false);
            let scale = v_t[i].abs().max(1.0).max(value_terms);
            assert!(
                (v_t[i] - values[i]).abs() <= 1e-5 * scale,
                "{name}, step {t}, env {i}: value {} vs {}",
                v_t[i],
                values[i]
            );
        }
    }
}

fn compare_feed_forward(
    name: &str,
    dir: &Path,
    ck: Checkpoint,
    rec: &Recording,
    tally: &mut Tally,
) {
    let Network::FeedForward(net) = ck.net else {
        panic!("{name}: a baseline checkpoint loaded as recurrent")
    };
    let meta = checkpoint::read_baseline_meta(dir).unwrap();
    let mut vs = nn::VarStore::new(Device::Cpu);
    let tch_net = match ck.arch.algo {
        Algo::Dqn => {
            let cfg: DqnConfig = serde_json::from_value(meta.config.clone()).unwrap();
            dqn::q_net(&vs.root(), meta.obs_len, &cfg)
        }
        _ => {
            let cfg: TrpoConfig = serde_json::from_value(meta.config.clone()).unwrap();
            trpo::policy_net(&vs.root(), meta.obs_len, &cfg)
        }
    };
    checkpoint::load_weights(dir, &mut vs).unwrap();
    let dqn = ck.arch.algo == Algo::Dqn;
    let mut scratch = net.scratch(ENVS);
    let mut out = vec![0f32; ENVS * 6];
    for (t, (obs, masks)) in rec.obs.iter().zip(&rec.masks).enumerate() {
        let y = tch::no_grad(|| {
            let y = masked(
                &nn::Module::forward(&tch_net, &rows_tensor(obs, meta.obs_len)),
                masks,
            );
            let y = if dqn { y } else { y.softmax(-1, Kind::Float) };
            Vec::<f32>::try_from(y.view([-1])).unwrap()
        });
        net.forward(obs, ENVS, &mut scratch, &mut out);
        for i in 0..ENVS {
            let row = &mut out[i * 6..(i + 1) * 6];
            mask_outputs(row, masks[i]);
            if !dqn {
                softmax(row);
            }
            tally.row(name, t, i, &y[i * 6..(i + 1) * 6], row, dqn);
        }
    }
}

/// No shipped model has a critic with its own LSTM: one is trained here, for two updates on the
/// corridor, and its probabilities and values must be tch's step for step, the state of both
/// LSTMs carried across steps and reset at episode starts.
#[test]
fn a_critic_lstm_checkpoint_gives_tchs_outputs_without_libtorch() {
    let out = std::env::temp_dir().join(format!("auv-critic-lstm-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let cfg = auv_agents::PpoConfig {
        heads: auv_policy::config::Heads::CriticLstm,
        envs: 4,
        rollout_steps: 512,
        checkpoint_every: 1,
        ..auv_agents::PpoConfig::preset("lstm-ppo").unwrap()
    };
    let opts = auv_agents::train::TrainOptions::fresh("corridor", 4, out.clone(), 1024);
    let dir = auv_agents::train::train(cfg, &opts)
        .unwrap()
        .final_checkpoint;
    let ck = Checkpoint::load(&dir).unwrap();
    assert_eq!(ck.arch.state_layers(), 2);
    let rec = record(&dir);
    let mut tally = Tally::default();
    compare_ppo("critic-lstm", &dir, ck, &rec, &mut tally);
    assert_eq!(tally.decisions, STEPS * ENVS);
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn every_shipped_model_gives_tchs_probabilities_without_libtorch() {
    let dirs = model_dirs();
    assert!(dirs.len() >= 20, "{} models", dirs.len());
    let mut kinds = [0usize; 3];
    let mut total = Tally::default();
    for dir in &dirs {
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        let ck = Checkpoint::load(dir).unwrap_or_else(|e| panic!("{name}: {e}"));
        let rec = record(dir);
        let resets = rec.starts.iter().skip(1).flatten().filter(|&&s| s).count();
        assert!(
            resets >= ENVS,
            "{name}: only {resets} episode starts in the recording"
        );
        let mut tally = Tally::default();
        match ck.arch.algo {
            Algo::Ppo => {
                kinds[0] += 1;
                compare_ppo(&name, dir, ck, &rec, &mut tally)
            }
            algo => {
                kinds[if algo == Algo::Dqn { 1 } else { 2 }] += 1;
                compare_feed_forward(&name, dir, ck, &rec, &mut tally)
            }
        }
        eprintln!(
            "{name}: {} decisions, {resets} resets, largest difference {:.1e}, {} near ties \
             ({} flipped)",
            tally.decisions, tally.max_diff, tally.near_ties, tally.flipped_near_ties
        );
        total.decisions += tally.decisions;
        total.near_ties += tally.near_ties;
        total.flipped_near_ties += tally.flipped_near_ties;
        total.max_diff = total.max_diff.max(tally.max_diff);
    }
    assert!(
        kinds.iter().all(|&k| k >= 3),
        "PPO, DQN, TRPO models: {kinds:?}"
    );
    eprintln!(
        "{} models, {} decisions: largest difference {:.1e}; {} near ties, {} flipped",
        dirs.len(),
        total.decisions,
        total.max_diff,
        total.near_ties,
        total.flipped_near_ties
    );
}
