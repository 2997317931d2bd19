//! Checkpoints built here, small and random: they load, step and reset as a recurrent policy
//! must, and every kind of bad file is an error that names what is wrong, never a panic.

use auv_policy::act::{probs_from_logits, MASKED_LOGIT};
use auv_policy::net::RecurrentNet;
use auv_policy::weights::Weights;
use auv_policy::{Arch, Checkpoint, Network, PolicyError, RecurrentPolicy};
use rand::{Rng, SeedableRng};
use safetensors::{Dtype, View};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const OBS: usize = 5;
const H: usize = 8;
const FC: usize = 6;

struct Tensor {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl View for &Tensor {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

fn f32_tensor(shape: &[usize], rng: &mut impl Rng) -> Tensor {
    let n: usize = shape.iter().product();
    Tensor {
        dtype: Dtype::F32,
        shape: shape.to_vec(),
        bytes: (0..n)
            .flat_map(|_| (rng.random::<f32>() - 0.5).to_le_bytes())
            .collect(),
    }
}

/// The tensors of a PPO network with `layers` LSTM layers and the `shared` head.
fn ppo_tensors(layers: usize, seed: u64) -> BTreeMap<String, Tensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut t = BTreeMap::new();
    for k in 0..layers {
        let inp = if k == 0 { OBS } else { H };
        t.insert(
            format!("lstm.weight_ih_l{k}"),
            f32_tensor(&[4 * H, inp], &mut rng),
        );
        t.insert(
            format!("lstm.weight_hh_l{k}"),
            f32_tensor(&[4 * H, H], &mut rng),
        );
        t.insert(format!("lstm.bias_ih_l{k}"), f32_tensor(&[4 * H], &mut rng));
        t.insert(format!("lstm.bias_hh_l{k}"), f32_tensor(&[4 * H], &mut rng));
    }
    mlp_tensors(&mut t, "trunk", H, 7, &mut rng);
    t
}

/// The tensors of `prefix`'s three tanh layers and output layer.
fn mlp_tensors(
    t: &mut BTreeMap<String, Tensor>,
    prefix: &str,
    inp: usize,
    out: usize,
    rng: &mut impl Rng,
) {
    for (name, i, o) in [
        ("l0", inp, FC),
        ("l1", FC, FC),
        ("l2", FC, FC),
        ("out", FC, out),
    ] {
        t.insert(format!("{prefix}.{name}.weight"), f32_tensor(&[o, i], rng));
        t.insert(format!("{prefix}.{name}.bias"), f32_tensor(&[o], rng));
    }
}

fn meta(layers: usize, norm: Option<usize>) -> String {
    let norm = match norm {
        Some(d) => format!(
            r#"{{"mean": {:?}, "var": {:?}, "count": 10.0}}"#,
            vec![0.5; d],
            vec![4.0; d]
        ),
        None => "null".into(),
    };
    format!(
        r#"{{"format": "auv-agents-checkpoint", "version": 1, "obs_layout_version": 1,
            "obs_len": {OBS}, "scene": "corridor", "some_future_field": [1, 2],
            "config": {{"algo": "cpm-lstm-ppo", "lstm_hidden": {H}, "lstm_layers": {layers},
                        "fc_hidden": {FC}, "heads": "shared", "obs_clip": 3.0}},
            "obs_norm": {norm}}}"#
    )
}

struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("auv-policy-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Dir(p)
    }

    fn write(&self, meta: &str, tensors: &BTreeMap<String, Tensor>) -> &Path {
        std::fs::write(self.0.join("meta.json"), meta).unwrap();
        let bytes =
            safetensors::serialize(tensors.iter().map(|(k, v)| (k.as_str(), v)), None).unwrap();
        std::fs::write(self.0.join("model.safetensors"), bytes).unwrap();
        &self.0
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn recurrent(dir: &Path) -> RecurrentNet {
    match Checkpoint::load(dir).unwrap().net {
        Network::Recurrent(net) => net,
        Network::FeedForward(_) => panic!("a PPO checkpoint loaded as feed-forward"),
    }
}

fn steps(
    net: &RecurrentNet,
    obs: &[Vec<f32>],
    n: usize,
    reset_at: Option<(usize, usize)>,
) -> Vec<f32> {
    let mut state = net.state(n);
    let mut logits = vec![0.0; n * 6];
    let mut values = vec![0.0; n];
    let mut all = Vec::new();
    for (t, x) in obs.iter().enumerate() {
        if let Some((rt, row)) = reset_at {
            if rt == t {
                state.reset(row);
            }
        }
        net.step(x, &mut state, &mut logits, Some(&mut values));
        all.extend_from_slice(&logits);
        all.extend_from_slice(&values);
    }
    all
}

#[test]
fn a_batch_steps_each_row_as_alone_and_a_reset_restarts_one_row() {
    let dir = Dir::new("batch");
    let net = recurrent(dir.write(&meta(2, None), &ppo_tensors(2, 1)));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let n = 6;
    let obs: Vec<Vec<f32>> = (0..7)
        .map(|_| {
            (0..n * OBS)
                .map(|_| rng.random::<f32>() * 4.0 - 2.0)
                .collect()
        })
        .collect();
    let batch = steps(&net, &obs, n, None);
    let per_step = n * 7;
    for row in 0..n {
        let alone: Vec<Vec<f32>> = obs
            .iter()
            .map(|x| x[row * OBS..(row + 1) * OBS].to_vec())
            .collect();
        let one = steps(&net, &alone, 1, None);
        for t in 0..obs.len() {
            let b = &batch[t * per_step..(t + 1) * per_step];
            let o = &one[t * 7..(t + 1) * 7];
            let got: Vec<f32> = b[row * 6..(row + 1) * 6]
                .iter()
                .chain([&b[n * 6 + row]])
                .copied()
                .collect();
            assert_eq!(got, o, "row {row}, step {t}: batch and alone differ");
        }
    }
    // Resetting row 2 at step 4: row 2 from then on is a fresh sequence, the others unchanged.
    let reset = steps(&net, &obs, n, Some((4, 2)));
    let fresh: Vec<Vec<f32>> = obs[4..]
        .iter()
        .map(|x| x[2 * OBS..3 * OBS].to_vec())
        .collect();
    let fresh = steps(&net, &fresh, 1, None);
    for t in 0..obs.len() {
        let (b, r) = (
            &batch[t * per_step..][..per_step],
            &reset[t * per_step..][..per_step],
        );
        for row in (0..n).filter(|&r| r != 2) {
            assert_eq!(b[row * 6..(row + 1) * 6], r[row * 6..(row + 1) * 6]);
        }
        if t >= 4 {
            assert_eq!(r[12..18], fresh[(t - 4) * 7..(t - 4) * 7 + 6], "step {t}");
            assert_ne!(b[12..18], r[12..18], "step {t}: the reset changed nothing");
        }
    }
}

#[test]
fn the_normaliser_is_applied_and_clipped() {
    let dir = Dir::new("norm");
    dir.write(&meta(1, Some(OBS)), &ppo_tensors(1, 2));
    let arch = Arch::read(&dir.0).unwrap();
    let norm = arch.obs_norm.expect("stored statistics");
    let mut row = [0.5f32, 2.5, 100.0, -100.0, 0.0];
    norm.apply(&mut row, arch.obs_clip);
    // (x - 0.5) / sqrt(4 + 1e-8), clipped to +-3.
    assert_eq!(row[0], 0.0);
    assert!((row[1] - 1.0).abs() < 1e-6);
    assert_eq!((row[2], row[3]), (3.0, -3.0));
    // The policy normalises before the network and masks after it.
    let raw = [0.5f32, 2.5, 100.0, -100.0, 0.0];
    let net = recurrent(&dir.0);
    let mut state = net.state(1);
    let mut want = [0f32; 6];
    net.step(&row, &mut state, &mut want, None);
    want[0] = MASKED_LOGIT;
    probs_from_logits(&mut want);
    let mut policy = RecurrentPolicy::new(recurrent(&dir.0), Some(norm.clone()), 3.0, 1, false);
    policy.step(&raw, &[0b11_1110]);
    assert_eq!(policy.probs(), want);
    assert_eq!(policy.probs()[0], 0.0);
    let mut unnormalised = RecurrentPolicy::new(recurrent(&dir.0), None, 3.0, 1, false);
    unnormalised.step(&raw, &[0b11_1110]);
    assert_ne!(unnormalised.probs(), want);
}

fn load_err(dir: &Path) -> PolicyError {
    match Checkpoint::load(dir) {
        Ok(_) => panic!("{} loaded", dir.display()),
        Err(e) => e,
    }
}

#[test]
fn a_missing_tensor_is_named() {
    let dir = Dir::new("missing");
    let mut t = ppo_tensors(1, 3);
    t.remove("trunk.l1.bias");
    let e = load_err(dir.write(&meta(1, None), &t));
    assert!(
        matches!(&e, PolicyError::MissingTensor { name, .. } if name == "trunk.l1.bias"),
        "{e}"
    );
    assert!(e.to_string().contains("trunk.l1.bias") && e.to_string().contains("model.safetensors"));
    // Two layers configured, one stored.
    let e = load_err(dir.write(&meta(2, None), &ppo_tensors(1, 3)));
    assert!(
        matches!(&e, PolicyError::MissingTensor { name, .. } if name == "lstm.weight_ih_l1"),
        "{e}"
    );
}

#[test]
fn a_wrong_shape_or_kind_is_named_with_both_shapes() {
    let dir = Dir::new("shape");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let mut t = ppo_tensors(1, 4);
    // Trained on another observation length.
    t.insert(
        "lstm.weight_ih_l0".into(),
        f32_tensor(&[4 * H, OBS + 1], &mut rng),
    );
    let e = load_err(dir.write(&meta(1, None), &t));
    match &e {
        PolicyError::Shape {
            name, got, want, ..
        } => {
            assert_eq!(name, "lstm.weight_ih_l0");
            assert_eq!(
                (got.as_slice(), want.as_slice()),
                (&[4 * H, OBS + 1][..], &[4 * H, OBS][..])
            );
        }
        other => panic!("{other}"),
    }
    let mut t = ppo_tensors(1, 4);
    let mut f64s = f32_tensor(&[7], &mut rng);
    f64s.dtype = Dtype::F64;
    f64s.bytes.extend(vec![0u8; 28]);
    t.insert("trunk.out.bias".into(), f64s);
    let e = load_err(dir.write(&meta(1, None), &t));
    assert!(
        matches!(&e, PolicyError::Shape { name, dtype, .. } if name == "trunk.out.bias" && dtype == "F64"),
        "{e}"
    );
}

#[test]
fn truncated_or_garbage_weights_are_errors() {
    let dir = Dir::new("truncated");
    let p = dir
        .write(&meta(1, None), &ppo_tensors(1, 5))
        .join("model.safetensors");
    let bytes = std::fs::read(&p).unwrap();
    for cut in [bytes.len() - 1, bytes.len() / 2, 12, 7, 0] {
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let e = load_err(&dir.0);
        assert!(
            matches!(e, PolicyError::Weights { .. }),
            "cut at {cut}: {e}"
        );
        assert!(Weights::read(&p).is_err());
    }
    std::fs::write(&p, b"garbage, not a safetensors file at all").unwrap();
    assert!(matches!(load_err(&dir.0), PolicyError::Weights { .. }));
    std::fs::remove_file(&p).unwrap();
    assert!(matches!(load_err(&dir.0), PolicyError::Io { .. }));
}

#[test]
fn bad_meta_is_an_error_that_says_why() {
    let dir = Dir::new("meta");
    let t = ppo_tensors(1, 6);
    let cases = [
        ("{not json", "bad meta.json"),
        (
            r#"{"format": "auv-agents-checkpoint", "version": 1}"#,
            "obs_layout_version",
        ),
        (
            &meta(1, None).replace("auv-agents-checkpoint", "something-else"),
            "unknown format",
        ),
        (
            &meta(1, None).replace(r#""version": 1"#, r#""version": 99"#),
            "v99",
        ),
        (
            &meta(1, None).replace(r#""obs_layout_version": 1"#, r#""obs_layout_version": 0"#),
            "layout",
        ),
        (&meta(1, Some(OBS - 1)), "normaliser"),
        (
            &meta(1, None).replace(r#""heads": "shared""#, r#""heads": "three""#),
            "bad meta.json",
        ),
    ];
    for (text, says) in cases {
        let e = load_err(dir.write(text, &t));
        assert!(matches!(e, PolicyError::Meta { .. }), "{text}: {e}");
        assert!(e.to_string().contains(says), "{text}: {e}");
    }
    let empty = Dir::new("empty");
    assert!(load_err(&empty.0).to_string().contains("meta.json"));
}

#[test]
fn a_baseline_checkpoint_loads_its_own_network() {
    let dir = Dir::new("dqn");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut t = BTreeMap::new();
    mlp_tensors(&mut t, "q", OBS, 6, &mut rng);
    let meta = format!(
        r#"{{"format": "auv-agents-baseline", "version": 1, "algo": "dqn", "obs_layout_version": 1,
            "obs_len": {OBS}, "config": {{"fc_hidden": {FC}, "eps_end": 0.1}}}}"#
    );
    let ck = Checkpoint::load(dir.write(&meta, &t)).unwrap();
    assert!(matches!(ck.net, Network::FeedForward(_)));
    assert_eq!(ck.arch.eps_end, 0.1);
    // A TRPO meta over the same file looks for `pi.*`.
    let e = load_err(dir.write(&meta.replace(r#""dqn""#, r#""trpo""#), &t));
    assert!(
        matches!(&e, PolicyError::MissingTensor { name, .. } if name == "pi.l0.weight"),
        "{e}"
    );
    let e = load_err(dir.write(&meta.replace(r#""dqn""#, r#""sac""#), &t));
    assert!(e.to_string().contains("unknown algorithm `sac`"), "{e}");
}
